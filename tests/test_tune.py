"""``uatorchrl tune``: rounds of branching runs driven by the elimination rule, the profile it
writes, resume from the episode log, and its errors. The branching run is replaced by a fake
world with known outcomes per candidate and seed (tests/test_branching.py runs the real one)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _logs import raw_lines
from _tiny_policy import TASKS, tiny_policy_files

from uatorchrl.cli import main
from uatorchrl.config import TuneConfig, load_config
from uatorchrl.data.splits import split_seeds
from uatorchrl.deployment_profile import load_profile
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation import branching
from uatorchrl.evaluation.elimination import EliminationRule, TaskRace
from uatorchrl.evaluation.tune import CANDIDATES, tune
from uatorchrl.modules import TemperatureScaler

NAMES = ["greedy", "exact-5", "level-5", "region"]
LOOKS = (10, 20, 30)


def outcome(task: str, name: str, i: int) -> int:
    """The fake world: on PushCube exact-5 wins clearly and region loses every seed; on
    PickCube nothing beats greedy (level-5 equals it, exact-5 and region lose a little)."""
    g = int(i % 3 != 0)  # greedy: 2 of 3
    if task == "PushCube-v1":
        return {"greedy": g, "exact-5": 1, "level-5": g, "region": 0}[name]
    return {"greedy": g, "exact-5": g * int(i % 5 != 1), "level-5": g, "region": g * (i % 2)}[name]


def _fake_branching(calls):
    first = next(iter(split_seeds("calib", 2000, 2001)))

    def fake(pending, policies, *, workers, max_keyframes, on_episode, **_):
        calls.append({k: list(v) for k, v in pending.items()})
        for (task, name), seeds in pending.items():
            assert name in policies
            for seed in seeds:
                on_episode(name, {"task": task, "seed": seed,
                                  "success": bool(outcome(task, name, seed - first)),
                                  "truncated": False, "keyframes": 2, "planning_failures": 0,
                                  "keyframe_log": [{"argmax_voxel": [1, 2, 3],
                                                    "chosen_voxel": [1, 2, 4]}],
                                  "branch": 0})  # fmt: skip

    return fake


@pytest.fixture
def files(tmp_path):
    return tiny_policy_files(tmp_path)


def _cfg(files, tmp_path, *extra):
    ckpt, temps = files
    return load_config(TuneConfig, None, [
        f"checkpoint={ckpt}", f"temperatures={temps}", f"candidates={NAMES[1:]}",
        f"looks={list(LOOKS)}", f"out={tmp_path / 'tune'}", *extra])  # fmt: skip


def _reference(task: str) -> dict:
    """The same race fed the fake world's outcomes directly."""
    race = TaskRace(NAMES, EliminationRule(LOOKS, 0.1, 0.05))
    while not race.done:
        race.update({n: [outcome(task, n, i) for i in b] for n, b in race.seeds_to_run().items()})
    return race.decision()


def test_tune_runs_the_race_in_rounds_writes_the_profile_and_resumes(files, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    doc = tune(_cfg(files, tmp_path))
    seeds = list(split_seeds("calib", 2000, 2030))
    # round 1: every policy on the first 10 seeds of both tasks
    assert calls[0] == {(t, n): seeds[:10] for t in TASKS for n in NAMES}
    # PushCube's region loses 10 of 10 discordant seeds to exact-5 (p 1/1024 < 0.1 / 6):
    # it plays no more
    assert ("PushCube-v1", "region") not in calls[1]
    assert calls[1][("PushCube-v1", "exact-5")] == seeds[10:20]
    for t in TASKS:
        assert doc["tasks"][t] == json.loads(json.dumps(_reference(t)))
    push, pick = doc["tasks"]["PushCube-v1"], doc["tasks"]["PickCube-v1"]
    assert push["chosen"] == "exact-5" and push["guard_passed"]
    assert push["policies"]["region"]["eliminated"]["look"] == 10
    assert pick["chosen"] == "greedy" and not pick["guard_passed"]
    assert doc["policy_episodes"] == push["episodes"] + pick["episodes"] < 2 * 4 * 30
    profile = load_profile(tmp_path / "tune" / "profile.json")
    assert profile.selector_table() == {"PushCube-v1": CANDIDATES["exact-5"],
                                        "PickCube-v1": {"method": "greedy"}}  # fmt: skip
    ev = profile.tasks["PushCube-v1"].evidence
    assert ev["calib_seeds"] == {"first": seeds[0], "count": 30} and ev["p_guard"] < 0.05
    rows = [json.loads(x) for x in raw_lines(tmp_path / "tune" / "episodes.jsonl")]
    assert rows[0]["voxels"] == [[[1, 2, 3], [1, 2, 4]]] and "keyframe_log" not in rows[0]
    assert len(rows) == doc["policy_episodes"]
    prov = json.loads((tmp_path / "tune" / "provenance.json").read_text())
    assert [r["policy_episodes"] for r in prov["sessions"][0]["rounds"]] == [
        sum(map(len, c.values())) for c in calls]  # fmt: skip
    # everything on record: nothing runs again, the same decisions
    n_calls = len(calls)
    again = tune(_cfg(files, tmp_path))
    assert len(calls) == n_calls and again["tasks"] == doc["tasks"]


def test_new_temperatures_rerun_the_candidates_not_greedy(files, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    tune(_cfg(files, tmp_path))
    TemperatureScaler(temperatures={"PickCube-v1": 1.5, "PushCube-v1": 3.0}).save(files[1])
    n_calls = len(calls)
    tune(_cfg(files, tmp_path))
    rerun = calls[n_calls]
    assert rerun and all(n != "greedy" for _, n in rerun)
    assert {n for _, n in rerun} == {"exact-5", "level-5", "region"}


def test_a_cut_change_reruns_only_its_task(files, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    tune(_cfg(files, tmp_path, "max_keyframes_per_task={PickCube-v1: 6, PushCube-v1: 6}"))
    n_calls = len(calls)
    tune(_cfg(files, tmp_path, "max_keyframes_per_task={PickCube-v1: 6, PushCube-v1: 8}"))
    assert {t for c in calls[n_calls:] for t, _ in c} == {"PushCube-v1"}


def test_tune_errors(files, tmp_path, capsys):
    with pytest.raises(ConfigError, match="not known; choose among"):
        tune(_cfg(files, tmp_path, "candidates=[exact-9]"))
    with pytest.raises(ConfigError, match="strictly increasing"):
        tune(_cfg(files, tmp_path, "looks=[20,10]"))
    with pytest.raises(ConfigError, match="temperatures="):
        tune(_cfg(files, tmp_path, f"temperatures={tmp_path / 'none.json'}"))
    with pytest.raises(ConfigError, match="not the checkpoint's"):
        tune(_cfg(files, tmp_path, "tasks=[StackCube-v1]"))
    ckpt, temps = files
    code = main(["tune", f"checkpoint={ckpt}", f"temperatures={temps}", "candidates=[nope]",
                 f"out={tmp_path / 't'}"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "nope" in err[0]


def test_every_candidate_builds_a_selector():
    from uatorchrl.modules.selector import UncertaintyAwareSelector

    for settings in CANDIDATES.values():
        UncertaintyAwareSelector(**settings)  # raises on a bad setting
    assert np.unique([json.dumps(c, sort_keys=True) for c in CANDIDATES.values()]).size == len(
        CANDIDATES
    )


def test_a_run_stopped_midway_keeps_the_record_of_its_rounds(files, tmp_path, monkeypatch):
    calls = []
    fake = _fake_branching(calls)

    def stops_in_round_two(pending, policies, **kw):
        if calls:
            raise KeyboardInterrupt  # the session ends
        fake(pending, policies, **kw)

    monkeypatch.setattr(branching, "run_branching", stops_in_round_two)
    with pytest.raises(KeyboardInterrupt):
        tune(_cfg(files, tmp_path))
    prov = json.loads((tmp_path / "tune" / "provenance.json").read_text())
    (session,) = prov["sessions"]
    assert session["finished"] is None and len(session["rounds"]) == 1
    assert session["rounds"][0]["policy_episodes"] == sum(map(len, calls[0].values()))
    assert not (tmp_path / "tune" / "tune.json").exists()  # nothing decided yet
