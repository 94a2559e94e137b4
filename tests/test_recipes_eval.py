"""Smoke runs of the calibrate, sweep and evaluate commands (``uatorchrl.cli``, what the recipes
run) on tiny real data: a tiny untrained actor, PushCube calibration demos, real ManiSkill
episodes."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest
import torch
from _logs import raw_lines

from uatorchrl.checkpoint import CheckpointError, export_policy, load_actor
from uatorchrl.cli import run
from uatorchrl.config import EvaluateConfig, load_config
from uatorchrl.data.demos import first_episodes, generate_demos, load_demos
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.evaluate import resolve
from uatorchrl.evaluation.store import read_keyframes, sha256_file
from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.modules.instruction import WordEmbeddingEncoder

ROOT = Path(__file__).resolve().parents[1]
TASK = "PushCube-v1"
TINY = VoxelActorConfig(
    voxels=16, patch=4, feat_dim=8, n_latents=8, latent_dim=16, depth=1, heads=2, lang_dim=16
)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    actor = VoxelActor(TINY, encoder=WordEmbeddingEncoder(dim=16, max_tokens=16))
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    export_policy(actor, path, tasks=[TASK, "PickCube-v1"], metadata={"steps": 0})
    return path


@pytest.fixture(scope="module")
def calib_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    generate_demos(root, TASK, "calib", 3, progress=False)
    return root


def test_policy_checkpoint_round_trip_and_errors(tiny_checkpoint, tmp_path):
    actor, info = load_actor(tiny_checkpoint)
    assert info["tasks"] == [TASK, "PickCube-v1"] and actor.config == TINY
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_actor(bad)
    ckpt = torch.load(tiny_checkpoint, weights_only=False)
    ckpt["config"]["latent_dim"] = 32  # weights no longer fit the config
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not fit its config"):
        load_actor(tmp_path / "mismatch.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an actor checkpoint"):
        load_actor(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        load_actor(tmp_path / "missing.pt")


@pytest.mark.sim
def test_calibrate_and_sweep_smoke(tiny_checkpoint, calib_demos, tmp_path):
    out = tmp_path / "cal"
    argv = [f"checkpoint={tiny_checkpoint}", f"demos={calib_demos}", f"tasks=[{TASK}]"]
    assert run("calibrate", argv + ["episodes=3", f"out={out}"]) == 0
    scaler = TemperatureScaler.load(out / "temperatures.json")
    assert scaler.tasks == (TASK,)
    assert (out / "reliability" / f"{TASK}_translation.png").is_file()
    rows = json.loads((out / "calibration.json").read_text())
    assert {r["head"] for r in rows} == {"translation", "rotation", "gripper", "collision", "joint"}
    joint = next(r for r in rows if r["head"] == "joint")
    assert joint["nll_after"] <= joint["nll_before"] + 1e-9  # the fit minimises this NLL
    assert "| task | head |" in (out / "calibration.md").read_text()
    # a task without calibration demos: the error names the command that makes them
    assert run("calibrate", argv[:-1] + ["tasks=[PickCube-v1]", f"out={out / 'x'}"]) == 2

    sel = tmp_path / "selector.json"
    code = run("sweep", argv + ["episodes=3", "folds=3", "taus=[2,5]", f"out={sel}"])
    assert code == 0
    res = json.loads(sel.read_text())
    assert [c["method"] for c in res["candidates"]] == ["greedy", "exact", "exact"]
    # folds split the 3 episodes, so each of their keyframes is held out exactly once
    n_kf = first_episodes(load_demos(calib_demos, TASK, "calib"), 3)[0].batch_size[0]
    for c in res["candidates"]:
        assert c["hit_rate"] == pytest.approx(sum(c["per_task"].values()) / len(c["per_task"]))
        hit = c["per_task"][TASK] * n_kf
        assert hit == pytest.approx(round(hit), abs=1e-9)
    # the chosen one: the best non-greedy hit rate, ties (to 6 decimals) to the smaller tau
    best = min(res["candidates"][1:], key=lambda c: (-round(c["hit_rate"], 6), c["tau"]))
    assert res["chosen"] == {
        "tau": best["tau"],
        "distance": best["distance"],
        "selection": best["method"],
    }
    assert res["best_hit_rate"] == best["hit_rate"]
    assert res["greedy_hit_rate"] == res["candidates"][0]["hit_rate"]


@pytest.mark.sim
def test_evaluate_smoke_resume_and_errors(tiny_checkpoint, tmp_path, capsys):
    temps = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={TASK: 2.0}).save(temps)
    out = tmp_path / "ev"
    common = [
        f"checkpoint={tiny_checkpoint}",
        f"temperatures={temps}",
        "selector_file=null",
        f"tasks=[{TASK}]",
        "episodes=2",
        "collector.max_keyframes=1",
        "collector.workers=1",
        "progress=false",
        f"out={out}",
    ]
    assert run("evaluate", common) == 0
    rows = [json.loads(x) for x in raw_lines(out / "episodes.jsonl")]
    assert len(rows) == 6
    assert {(r["strategy"], r["seed"]) for r in rows} == {
        (s, x)
        for s in ("greedy", "ua-uncalibrated", "ua-calibrated")
        for x in (2_000_000, 2_000_001)
    }
    assert all(r["keyframes"] == 1 for r in rows)
    res = json.loads((out / "results.json").read_text())
    assert res["per_task"][TASK]["greedy"]["episodes"] == 2
    assert "ua-calibrated - greedy" in res["comparisons"]
    assert (out / "figure2.png").is_file() and (out / "results.csv").is_file()

    # the keyframe log: one line per keyframe of every episode, tagged like its episode
    kfs = read_keyframes(out, rows)
    assert [(k["strategy"], k["seed"]) for k in kfs] == [(r["strategy"], r["seed"]) for r in rows]
    for k in kfs:
        assert k["keyframe"] == 0 and k["signal_temperatures_sha256"] == sha256_file(temps)
        moved = sum((a - b) ** 2 for a, b in zip(k["chosen_voxel"], k["argmax_voxel"])) ** 0.5
        assert k["moved_voxels"] == pytest.approx(moved, abs=1e-5)
        if k["strategy"] == "greedy":
            assert k["chosen_voxel"] == k["argmax_voxel"]
        # T = 2 flattens the heatmap: calibrated max prob below the raw one, entropy above
        assert k["calibrated/max_prob"] < k["max_prob"]
        assert k["calibrated/entropy"] > k["entropy"]
        assert 0 < k["confidence/translation"] == pytest.approx(k["max_prob"])

    # lockstep (strategies in one episode behind greedy, re-run where they chose otherwise):
    # the same rows and keyframe logs
    lock_out = tmp_path / "ev_lockstep"
    assert run("evaluate", common + [f"out={lock_out}", "collector.lockstep=true"]) == 0
    lock_rows = [json.loads(x) for x in raw_lines(lock_out / "episodes.jsonl")]
    same = ("strategy", "seed", "success", "keyframes", "planning_failures", "changed", "digest")
    key = lambda r: (r["strategy"], r["seed"])  # noqa: E731
    assert sorted(tuple(r[k] for k in same) for r in lock_rows) == sorted(
        tuple(r[k] for k in same) for r in rows
    )
    dump = functools.partial(json.dumps, sort_keys=True)
    assert sorted(map(dump, read_keyframes(lock_out, lock_rows))) == sorted(map(dump, kfs))
    assert sorted(map(key, lock_rows)) == sorted(map(key, rows))

    # resume: a torn last line is dropped and only that episode runs again
    text = raw_lines(out / "episodes.jsonl")
    (out / "episodes.jsonl.gz").unlink()  # as an older run left it: plain, its last line torn
    (out / "episodes.jsonl").write_text("\n".join(text[:-1]) + "\n" + text[-1][:10])
    capsys.readouterr()
    assert run("evaluate", common) == 0
    assert "5 of 6 episodes already" in capsys.readouterr().out
    assert len(raw_lines(out / "episodes.jsonl")) == 6
    assert run("evaluate", common) == 0
    assert "6 of 6 episodes already" in capsys.readouterr().out

    # another tau: the greedy episodes are reused, the uncertainty-aware ones re-run
    assert run("evaluate", common + ["selector.tau=3"]) == 0
    assert "2 of 6 episodes already" in capsys.readouterr().out
    assert len(raw_lines(out / "episodes.jsonl")) == 10
    res = json.loads((out / "results.json").read_text())
    assert res["per_task"][TASK]["ua-calibrated"]["episodes"] == 2  # only the tau = 3 rows count

    # bad configurations are clear errors, and nothing is deleted
    assert run("evaluate", common + ["tasks=[NoSuchTask-v1]"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert run("evaluate", common + ["tasks=[StackCube-v1]"]) == 2
    assert "was trained on" in capsys.readouterr().err
    assert run("evaluate", common + [f"temperatures={tmp_path / 'none.json'}"]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 10)
    assert run("evaluate", common + [f"checkpoint={bad}"]) == 2
    assert "cannot read checkpoint" in capsys.readouterr().err
    assert run("evaluate", common + ["episods=3"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert len(raw_lines(out / "episodes.jsonl")) == 10


@pytest.mark.sim
@pytest.mark.workers
def test_evaluate_two_collector_workers(tiny_checkpoint, tmp_path):
    out = tmp_path / "ev2"
    args = [
        f"checkpoint={tiny_checkpoint}",
        "selector_file=null",
        f"tasks=[{TASK}]",
        "strategies=[greedy]",
        "episodes=3",
        "collector.max_keyframes=1",
        "collector.workers=2",
        "video=1",
        "logger=csv",
        "progress=false",
        f"out={out}",
    ]
    assert run("evaluate", args) == 0
    rows = [json.loads(x) for x in raw_lines(out / "episodes.jsonl")]
    assert sorted(r["seed"] for r in rows) == [2_000_000, 2_000_001, 2_000_002]
    # video=1: the first seed is filmed (inside a collector worker) and linked from the report
    videos = sorted((out / "videos").rglob("*.mp4"))
    assert [v.relative_to(out).as_posix() for v in videos] == [f"videos/greedy/{TASK}_02000000.mp4"]
    import imageio.v2 as imageio

    frames = imageio.get_reader(videos[0]).count_frames()
    assert frames >= 2  # the reset frame and the keyframe's
    assert f"(videos/greedy/{TASK}_02000000.mp4)" in (out / "results.md").read_text()
    # logger=csv: the success table also goes to a torchrl logger
    logged = out / "evaluation" / "scalars" / "success" / TASK / "greedy.csv"
    rate = json.loads((out / "results.json").read_text())["per_task"][TASK]["greedy"]["success"]
    step, value = logged.read_text().strip().split(",")
    assert (int(float(step)), float(value)) == (3, rate)


def test_selector_file_and_explicit_overrides(tiny_checkpoint, tmp_path):
    sel = tmp_path / "selector.json"
    sel.write_text(
        json.dumps({"chosen": {"tau": 2.0, "distance": "squared", "selection": "exact"}})
    )
    base = [f"checkpoint={tiny_checkpoint}", f"selector_file={sel}", "strategies=[ua-uncalibrated]"]

    def resolved(overrides):
        return resolve(load_config(EvaluateConfig, None, overrides))

    cfg = resolved(base)
    assert (cfg["tau"], cfg["distance"]) == (2.0, "squared")
    assert cfg["tasks"] == [TASK, "PickCube-v1"]  # the checkpoint's tasks by default
    cfg = resolved(base + ["selector.tau=4"])
    assert (cfg["tau"], cfg["distance"]) == (4.0, "squared")  # the command line wins
    with pytest.raises(ConfigError, match="selector_file=.*no such file"):
        resolved(base[:1] + [f"selector_file={tmp_path / 'x'}"])
    with pytest.raises(ConfigError, match="not key=value"):
        load_config(EvaluateConfig, None, ["episodes"])
    with pytest.raises(ConfigError, match="unknown strategy"):
        resolved(base[:2] + ["strategies=[boltzmann]"])


def test_the_selector_file_s_temperature_mode_must_match_the_temperatures(
    tiny_checkpoint, tmp_path
):
    # the online check may choose a per-head candidate: evaluating it with shared temperatures
    # (or the reverse) would deploy a setting nobody chose
    tasks = [TASK, "PickCube-v1"]
    shared, per_head = tmp_path / "shared.json", tmp_path / "per_head.json"
    TemperatureScaler(temperatures={t: 2.0 for t in tasks}).save(shared)
    heads = TemperatureScaler(per_head=True).heads
    TemperatureScaler(
        per_head=True, temperatures={t: dict.fromkeys(heads, 2.0) for t in tasks}
    ).save(per_head)
    sel = tmp_path / "selector.json"
    chosen = {"tau": 2.0, "distance": "euclidean", "selection": "exact"}

    def resolved(mode, temps):
        sel.write_text(
            json.dumps({"chosen": {**chosen, **({"temperature_mode": mode} if mode else {})}})
        )
        args = [f"checkpoint={tiny_checkpoint}", f"selector_file={sel}", f"temperatures={temps}"]
        return resolve(load_config(EvaluateConfig, None, [*args, "strategies=[ua-calibrated]"]))

    assert resolved("per_head", per_head)["temperatures"] == str(per_head)
    assert resolved("shared", shared)["temperatures"] == str(shared)
    assert resolved(None, per_head)["temperatures"] == str(per_head)  # an older file: no check
    with pytest.raises(
        ConfigError, match=r"per_head temperatures.*holds shared ones.*per_head=true"
    ):
        resolved("per_head", shared)
    with pytest.raises(ConfigError, match="shared temperatures.*holds per_head ones"):
        resolved("shared", per_head)


def test_new_selector_settings_keep_old_fingerprints(tiny_checkpoint):
    import hashlib

    from uatorchrl.evaluation.store import FINGERPRINT_KEYS, fingerprint

    base = [f"checkpoint={tiny_checkpoint}", "strategies=[greedy,ua-uncalibrated]"]
    exact = resolve(load_config(EvaluateConfig, None, base))
    assert exact["selector_extra"] is None
    # the hash of the keys the first results files used: unchanged, so old episodes resume
    old = json.dumps(
        {k: exact.get(k) for k in FINGERPRINT_KEYS["ua-uncalibrated"]}, sort_keys=True, default=str
    )
    assert fingerprint(exact, "ua-uncalibrated") == hashlib.sha256(old.encode()).hexdigest()[:16]
    region = resolve(load_config(EvaluateConfig, None, base + ["selector.method=region"]))
    assert region["selector_extra"] == {"region_threshold": 0.05, "connectivity": 6}
    assert fingerprint(region, "ua-uncalibrated") != fingerprint(exact, "ua-uncalibrated")
    assert fingerprint(region, "greedy") == fingerprint(exact, "greedy")
    cm = resolve(load_config(EvaluateConfig, None, base + ["selector.tau_cm=7.3"]))
    assert cm["selector_extra"] == {"tau_cm": 7.3}
    with pytest.raises(ConfigError, match="selector.method must be one of"):
        resolve(load_config(EvaluateConfig, None, base + ["selector.method=boltzmann"]))


@pytest.mark.sim
def test_evaluate_under_a_variation(tiny_checkpoint, tmp_path, capsys, pickcube_env):
    # pickcube_env: a live env keeps the software renderer warm for the in-process ones here
    out = tmp_path / "ev_var"
    common = [
        f"checkpoint={tiny_checkpoint}",
        "selector_file=null",
        f"tasks=[{TASK}]",
        "strategies=[greedy]",
        "episodes=1",
        "collector.max_keyframes=1",
        "collector.workers=1",
        "progress=false",
        f"out={out}",
    ]
    assert run("evaluate", common + ["variation.preset=depth_noise"]) == 0
    config = json.loads((out / "run.json").read_text())["config"]
    assert config["variation"]["name"].startswith("depth_noise")
    (varied,) = [json.loads(x) for x in raw_lines(out / "episodes.jsonl")]
    # the nominal env is another setting: its episode is not the varied one
    capsys.readouterr()
    assert run("evaluate", common) == 0
    assert "0 of 1 episodes already" in capsys.readouterr().out
    rows = [json.loads(x) for x in raw_lines(out / "episodes.jsonl")]
    assert len(rows) == 2 and rows[1]["fingerprint"] != varied["fingerprint"]
    # each command's start is recorded, with what the folder held: which machine played what
    sessions = [json.loads(x) for x in (out / "sessions.jsonl").read_text().splitlines()]
    assert [s["episodes_on_disk"] for s in sessions] == [0, 1]
    assert rows[1]["digest"] != varied["digest"]  # the noise changed the cloud it saw
    assert run("evaluate", common + ["variation.preset=nosuch"]) == 2
    assert "unknown variation preset" in capsys.readouterr().err
    # with distractors the keyframe log says where the argmax and the chosen voxel lay
    assert run("evaluate", common + ["variation.preset=distractors"]) == 0
    kf = json.loads(raw_lines(out / "keyframes.jsonl")[-1])
    assert kf["argmax_on_distractor"] in (0.0, 1.0) and kf["chosen_on_distractor"] in (0.0, 1.0)
    assert kf["argmax_distractor_cm"] >= 0.0 and kf["argmax_task_cm"] >= 0.0
    summary = json.loads((out / "results.json").read_text())["distractors"][TASK]["greedy"]
    assert summary["keyframes"] == 1
    assert summary["argmax_on_distractor"] == kf["argmax_on_distractor"]
    # the one seed is lured exactly when that keyframe's argmax lay on a distractor
    ep = json.loads(raw_lines(out / "episodes.jsonl")[-1])
    assert summary["lured_seeds"] == int(kf["argmax_on_distractor"])
    split = "success_lured" if kf["argmax_on_distractor"] else "success_not_lured"
    assert summary[split] == float(ep["success"])
    assert "lured seeds" in (out / "results.md").read_text()


@pytest.mark.parametrize(
    "kind, override, names",
    [
        ("negative tau", ["selector.tau=-1"], "tau must be a finite number > 0"),
        ("unknown distance", ["selector.distance=manhattan"], "selector:"),
        ("not JSON", ["temperatures={not_json}"], "is not a JSON temperature file"),
        ("no heads", ["temperatures={no_heads}"], "temperatures="),
    ],
)
def test_bad_selector_values_and_temperature_files_end_in_one_error_line(
    tiny_checkpoint, tmp_path, capsys, kind, override, names
):
    # each is one `error:` line naming the problem and the fix, exit 2, before any episode
    not_json = tmp_path / "not_json.json"
    not_json.write_text("T = 2.0\n")
    no_heads = tmp_path / "no_heads.json"
    TemperatureScaler(temperatures={TASK: 2.0}).save(no_heads)
    doc = json.loads(no_heads.read_text())
    doc.pop("heads")
    no_heads.write_text(json.dumps(doc))
    good = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={TASK: 2.0}).save(good)
    argv = [
        f"checkpoint={tiny_checkpoint}",
        f"temperatures={good}",
        "selector_file=null",
        f"tasks=[{TASK}]",
        "episodes=1",
        "progress=false",
        f"out={tmp_path / 'ev'}",
    ] + [o.format(not_json=not_json, no_heads=no_heads) for o in override]
    capsys.readouterr()
    assert run("evaluate", argv) == 2, kind
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert names in err[0]
    assert not raw_lines(tmp_path / "ev" / "episodes.jsonl")


def _profile(path: Path, entries: dict) -> Path:
    from uatorchrl.deployment_profile import DeploymentProfile, TaskProfile

    DeploymentProfile({t: TaskProfile(s) for t, s in entries.items()}).save(path)
    return path


def test_a_profile_gives_each_task_its_selector_and_fingerprint(tiny_checkpoint, tmp_path):
    from uatorchrl.evaluation.store import fingerprint

    temps = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={TASK: 2.0, "PickCube-v1": 1.0}).save(temps)
    base = [f"checkpoint={tiny_checkpoint}", f"temperatures={temps}"]
    a = {TASK: {"method": "exact", "tau": 3.0}, "PickCube-v1": {"method": "greedy"}}
    b = {**a, "PickCube-v1": {"method": "level", "tau": 5.0, "beta": 0.0}}

    def resolved(entries, *extra, name="p.json"):
        prof = _profile(tmp_path / name, entries)
        return resolve(load_config(EvaluateConfig, None, [*base, f"profile={prof}", *extra]))

    ra, rb = resolved(a), resolved(b, name="q.json")
    assert ra["profile"] == a and ra["profile_file"] == str(tmp_path / "p.json")
    plain = resolve(load_config(EvaluateConfig, None, base))
    for s in ("ua-uncalibrated", "ua-calibrated"):
        # another task's entry leaves a task's episodes valid; its own entry does not
        assert fingerprint(ra, s, TASK) == fingerprint(rb, s, TASK)
        assert fingerprint(ra, s, "PickCube-v1") != fingerprint(rb, s, "PickCube-v1")
        assert fingerprint(ra, s, TASK) != fingerprint(plain, s, TASK)
        with pytest.raises(ValueError, match="pass task="):
            fingerprint(ra, s)
    assert (
        fingerprint(ra, "greedy", TASK) == fingerprint(plain, "greedy") == fingerprint(ra, "greedy")
    )
    # only the run's tasks count: a profile with more tasks is fine
    assert resolved(a, f"tasks=[{TASK}]")["profile"] == {TASK: a[TASK]}
    with pytest.raises(ConfigError, match=r"no entry for \['PickCube-v1'\].*uatorchrl tune"):
        resolved({TASK: a[TASK]})
    with pytest.raises(ConfigError, match="selector.tau would too: set one"):
        resolved(a, "selector.tau=2")
    sel = tmp_path / "selector.json"
    sel.write_text(json.dumps({"chosen": {"tau": 2.0, "distance": "euclidean"}}))
    with pytest.raises(ConfigError, match="selector_file would too"):
        resolved(a, f"selector_file={sel}")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ConfigError, match="profile: .*bad.json"):
        resolve(load_config(EvaluateConfig, None, [*base, f"profile={tmp_path / 'bad.json'}"]))


@pytest.mark.sim
def test_evaluate_with_a_profile_plays_each_task_s_own_selector(tiny_checkpoint, tmp_path):
    """A profile run's episodes equal, digest for digest, runs of each task's selector alone."""
    temps = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={TASK: 2.0, "PickCube-v1": 0.5}).save(temps)
    common = [f"checkpoint={tiny_checkpoint}", f"temperatures={temps}", "episodes=1",
              "collector.max_keyframes=1", "collector.workers=1", "progress=false"]  # fmt: skip
    prof = _profile(tmp_path / "profile.json", {TASK: {"method": "exact", "tau": 3.0},
                                                "PickCube-v1": {"method": "greedy"}})  # fmt: skip

    def rows(out, *extra):
        assert run("evaluate", [*common, f"out={out}", *extra]) == 0
        lines = raw_lines(out / "episodes.jsonl")
        return {(r["task"], r["strategy"]): r["digest"] for r in map(json.loads, lines)}

    tuned = rows(tmp_path / "tuned", f"profile={prof}", "strategies=[greedy,ua-calibrated]")
    alone = rows(tmp_path / "alone", f"tasks=[{TASK}]", "selector.method=exact", "selector.tau=3",
                 "strategies=[ua-calibrated]")  # fmt: skip
    assert tuned[TASK, "ua-calibrated"] == alone[TASK, "ua-calibrated"]
    assert tuned["PickCube-v1", "ua-calibrated"] == tuned["PickCube-v1", "greedy"]
