"""The online check: the sweep's best candidates and greedy on calib seeds, the winner by the
pre-registered rule (hand-made outcomes), the selector file it rewrites, resume and errors. The
branching run is replaced by a fake world here (tests/test_branching.py runs the real one)."""

from __future__ import annotations

import json

import pytest
from _tiny_policy import TASKS, tiny_policy_files

from uatorchrl.cli import main
from uatorchrl.config import OnlineCheckConfig, load_config
from uatorchrl.data.splits import split_seeds
from uatorchrl.envs.variations import get_variation
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation import branching
from uatorchrl.evaluation.online_check import choose_online, online_check, top_candidates
from uatorchrl.modules import TemperatureScaler

ROWS = [  # a sweep's candidate rows (hit rates offline)
    {"method": "greedy", "tau": None, "distance": None, "search_size": None, "hit_rate": 0.80},
    {"method": "exact", "tau": 5.0, "distance": "euclidean", "search_size": None, "hit_rate": 0.84},
    {"method": "exact", "tau": 2.0, "distance": "euclidean", "search_size": None, "hit_rate": 0.86},
    {"method": "restricted", "tau": 3.0, "distance": "euclidean", "search_size": None,
     "beta": 0.3, "hit_rate": 0.86},
    {"method": "sparse", "tau": 5.0, "distance": "euclidean", "search_size": 20.0,
     "search_step": 2, "alpha": 1e-6, "top_k": 4000, "center": "trunc", "ties": "released",
     "hit_rate": 0.85},
    {"method": "exact", "tau": 1.5, "distance": "euclidean", "search_size": None, "hit_rate": 0.10},
]  # fmt: skip


@pytest.fixture
def files(tmp_path):
    ckpt, temps = tiny_policy_files(tmp_path)
    sel = tmp_path / "selector.json"
    sel.write_text(json.dumps({"chosen": {"tau": 2.0, "distance": "euclidean",
                                          "selection": "exact"}, "candidates": ROWS}))  # fmt: skip
    return ckpt, temps, sel


def _cfg(files, tmp_path, *extra):
    ckpt, temps, sel = files
    return load_config(OnlineCheckConfig, None, [
        f"checkpoint={ckpt}", f"temperatures={temps}", f"selector_file={sel}", "episodes=4",
        f"out={tmp_path / 'oc'}", *extra])  # fmt: skip


# outcomes by seed index (4 seeds per task), per selector method/tau: candidate3 (sparse) wins
# by one episode per task over candidate1 (exact tau 2), which is a tie by the rule -> exact
WINS = {"greedy": [1, 0, 0, 0], ("exact", 2.0): [1, 1, 0, 0], ("restricted", 3.0): [1, 0, 0, 0],
        ("sparse", 5.0): [1, 1, 1, 0], ("exact", 5.0): [0, 0, 0, 0]}  # fmt: skip


def _fake_branching(calls):
    def fake(pending, policies, *, workers, max_keyframes, on_episode, **_):
        calls.append({k: list(v) for k, v in pending.items()})
        for (task, name), seeds in pending.items():
            sel = policies[name].module[-3] if name != "greedy" else None
            key = "greedy" if sel is None else (sel.method, sel.tau)
            for seed in seeds:
                i = seed - next(iter(split_seeds("calib", 500, 501)))
                on_episode(name, {"task": task, "seed": seed, "success": bool(WINS[key][i]),
                                  "truncated": False, "keyframes": 2, "planning_failures": 0,
                                  "keyframe_log": [{}], "branch": 1})  # fmt: skip

    return fake


def test_top_candidates_and_the_rule_by_hand():
    top = top_candidates({"candidates": ROWS}, 4)
    assert [(c["method"], c["tau"]) for c in top] == [
        ("exact", 2.0), ("restricted", 3.0), ("sparse", 5.0), ("exact", 5.0)]  # fmt: skip
    s = {"greedy": {"T": [0, 0]}, "a": {"T": [1, 0]}, "b": {"T": [1, 1]}}
    cands = {"a": {"method": "exact", "tau": 2.0}, "b": {"method": "exact", "tau": 3.0}}
    assert choose_online(s, cands)[0] == "a"  # b leads by one episode of 2: tied, smaller tau
    assert choose_online(s, cands, tie_episodes=0.0)[0] == "b"
    with pytest.raises(ConfigError, match="lists no candidates"):
        top_candidates({"candidates": ROWS[:1]}, 4)


def test_online_check_chooses_writes_the_winner_and_resumes(files, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    ev = online_check(_cfg(files, tmp_path))
    (pending,) = calls
    seeds = list(split_seeds("calib", 500, 504))
    assert set(pending) == {(t, n) for t in TASKS for n in
                            ["greedy", "candidate1", "candidate2", "candidate3", "candidate4"]}  # fmt: skip
    assert all(v == seeds for v in pending.values())  # calib seeds past the demos, never test
    c = ev["candidates"]
    assert c["greedy"]["success"] == 0.25 and c["candidate3"]["success"] == 0.75
    assert c["candidate1"]["success"] == 0.5
    assert c["candidate3"]["discordance_with_greedy"] == 0.5  # seeds 1 and 2 of each task
    assert ev["winner"] == "candidate1"  # 0.75 vs 0.5 is one episode per task: the exact one
    written = json.loads(files[2].read_text())
    assert written["chosen"] == {"tau": 2.0, "distance": "euclidean", "selection": "exact"}
    assert written["offline_chosen"] == {"tau": 2.0, "distance": "euclidean", "selection": "exact"}
    assert written["online"]["winner"] == "candidate1" and written["candidates"] == ROWS
    # a stricter tie rule picks the released setting, with all its settings for evaluate
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    ev = online_check(_cfg(files, tmp_path, "tie_episodes=0.5"))
    assert len(calls) == 1  # every episode was on record: nothing ran again
    assert ev["winner"] == "candidate3"
    # the evidence names each candidate by all its settings (the sweep's row less its tables)
    assert ev["candidates"]["candidate3"]["offline"] == ROWS[4]
    chosen = json.loads(files[2].read_text())["chosen"]
    assert chosen == {"tau": 5.0, "distance": "euclidean", "selection": "sparse",
                      "search_size": 20.0, "search_step": 2, "alpha": 1e-6, "top_k": 4000,
                      "center": "trunc", "ties": "released"}  # fmt: skip
    # evaluate reads it key for key
    from uatorchrl.config import EvaluateConfig
    from uatorchrl.evaluation.evaluate import resolve

    run = resolve(load_config(EvaluateConfig, None, [
        f"checkpoint={files[0]}", f"temperatures={files[1]}", f"selector_file={files[2]}"]))  # fmt: skip
    assert run["selection"] == "sparse" and run["search_size"] == 20.0
    assert run["selector_extra"] == {"search_step": 2, "alpha": 1e-6, "center": "trunc",
                                     "ties": "released"}  # fmt: skip


def test_online_check_errors(files, tmp_path, capsys):
    with pytest.raises(ConfigError, match="calibration-split seeds only"):
        online_check(_cfg(files, tmp_path, "split=test"))
    with pytest.raises(ConfigError, match="not found; run `uatorchrl sweep`"):
        online_check(_cfg(files, tmp_path, f"selector_file={tmp_path / 'none.json'}"))
    rows = [dict(ROWS[2], temperature_mode="per_head")]
    files[2].write_text(json.dumps({"candidates": rows}))
    with pytest.raises(ConfigError, match="needs the per_head temperatures"):
        online_check(_cfg(files, tmp_path))
    assert main(["online-check", f"selector_file={files[2]}", "split=test"]) == 2
    assert "calibration-split seeds only" in capsys.readouterr().err


def test_online_check_under_a_variation_runs_varied_envs_and_keeps_its_own_records(
    files, tmp_path, monkeypatch
):
    calls, kwargs = [], []
    fake = _fake_branching(calls)

    def spy(pending, policies, **kw):
        kwargs.append(kw.get("env_kwargs"))
        return fake(pending, policies, **kw)

    monkeypatch.setattr(branching, "run_branching", spy)
    online_check(_cfg(files, tmp_path))  # nominal first, into the same out folder
    ev = online_check(_cfg(files, tmp_path, "variation.preset=distractors"))
    assert kwargs[0] is None  # the nominal env
    assert kwargs[1] == {"variation": get_variation("distractors").to_dict()}
    assert ev["variation"] == get_variation("distractors").to_dict()
    assert calls[1] == calls[0]  # no nominal episode was taken for a varied one
    ev = online_check(_cfg(files, tmp_path, "variation.preset=distractors"))
    assert len(calls) == 2  # the varied episodes resume
    with pytest.raises(ConfigError, match="variation"):
        online_check(_cfg(files, tmp_path, "variation.preset=fog"))


def test_include_released_adds_the_authors_setting_whatever_its_offline_rank(
    files, tmp_path, monkeypatch
):
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    ev = online_check(_cfg(files, tmp_path, "top=1", "include_released=true", "tie_episodes=0.5"))
    assert set(ev["candidates"]) == {"greedy", "candidate1", "released"}
    assert ev["candidates"]["released"]["offline"] == ROWS[4]  # the sweep's row, hit rate kept
    assert ev["winner"] == "released"  # one episode per task ahead, beyond a 0.5 tie margin
    chosen = json.loads(files[2].read_text())["chosen"]
    assert chosen["selection"] == "sparse" and chosen["tau"] == 5.0 and chosen["top_k"] == 4000
    # already among the top candidates: not run twice
    ev = online_check(_cfg(files, tmp_path, "top=3", "include_released=true"))
    assert set(ev["candidates"]) == {"greedy", "candidate1", "candidate2", "candidate3"}
    # a sweep that did not score it: the setting alone, with the shared T
    files[2].write_text(json.dumps({"candidates": ROWS[:4]}))
    n = len(calls)
    ev = online_check(_cfg(files, tmp_path, "top=1", "include_released=true"))
    rel = ev["candidates"]["released"]["offline"]
    assert (
        rel["method"] == "sparse" and rel["temperature_mode"] == "shared" and "hit_rate" not in rel
    )
    # every episode was on record from the first call (the fingerprint is the settings)
    assert len(calls) == n


def test_recalibrated_temperatures_rerun_every_candidate_not_greedy(files, tmp_path, monkeypatch):
    # a candidate's episodes depend on the temperatures it selects with: a recalibration written
    # to the same path must not reuse the old temperatures' episodes (greedy reads none)
    calls = []
    monkeypatch.setattr(branching, "run_branching", _fake_branching(calls))
    online_check(_cfg(files, tmp_path))
    online_check(_cfg(files, tmp_path))
    assert len(calls) == 1  # unchanged: everything on record
    TemperatureScaler(temperatures={"PickCube-v1": 1.5, "PushCube-v1": 0.8}).save(files[1])
    online_check(_cfg(files, tmp_path))
    assert len(calls) == 2
    seeds = list(split_seeds("calib", 500, 504))
    candidates = ["candidate1", "candidate2", "candidate3", "candidate4"]
    assert calls[1] == {(t, n): seeds for t in TASKS for n in candidates}
