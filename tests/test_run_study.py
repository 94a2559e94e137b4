"""``scripts/run_study.sh``: every stage's commands are valid ``uatorchrl`` commands, wired to the
files the earlier stages write.

The study runs for many hours; a wrong key in its 15th stage would only show then. Here a
stand-in ``uatorchrl`` parses each command with the real config schemas
(:func:`uatorchrl.cli.parse`: an unknown key or a wrong type fails) and records it; nothing
runs. The decision files the stages read (the sweep's ``selector.json``, the screen's results,
the experts' table, the degradation runs) are hand-made, so the expected choices are known.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_study.sh"
TASKS = ["PickCube-v1", "PushCube-v1", "PullCubeTool-v1"]

STAND_IN = f"""#!{sys.executable}
import json, os, sys
from uatorchrl.cli import parse
parse(sys.argv[1], sys.argv[2:])  # the real schema: an unknown key or a bad value raises
with open(os.environ["STAND_IN_LOG"], "a") as f:
    f.write(json.dumps([sys.argv[1], *sys.argv[2:]]) + "\\n")
"""


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@pytest.fixture
def study(tmp_path):
    """Run stages of the script with the stand-in; returns (run, log, paths)."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "uatorchrl").write_text(STAND_IN)
    (bin_ / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    for f in bin_.iterdir():
        f.chmod(0o755)
    paths = {
        "BIN": bin_,
        "RUN": tmp_path / "run",
        "CKPT": tmp_path / "ckpt" / "policy.pt",
        "CAL": tmp_path / "cal",
        "OUT": tmp_path / "out",
        "RESULTS": tmp_path / "results",
        "OC": tmp_path / "oc",
        "OC_RUN": tmp_path / "oc_run",
        "LONG_KEEP": tmp_path / "run_state",  # not the repository's committed one
    }
    log = tmp_path / "commands.jsonl"
    env = {**os.environ, **{k: str(v) for k, v in paths.items()}, "STAND_IN_LOG": str(log)}

    def run(*stages: str, **more: str) -> subprocess.CompletedProcess:
        """The stages, with ``more`` environment variables (e.g. another stage's paths)."""
        log.unlink(missing_ok=True)
        return subprocess.run(["bash", str(SCRIPT), *stages], env={**env, **more},
                              capture_output=True, text=True, timeout=300)  # fmt: skip

    def commands() -> list[list[str]]:
        return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []

    return run, commands, paths


def _write_screen(out: Path) -> None:
    """The screen's results: greedy's successes of 30 per task (PullCubeTool-v1: none)."""
    screened = {"PickCube-v1": 20, "PushCube-v1": 3, "PullCubeTool-v1": 0}
    _write(out / "screen" / "results.json",
           {"per_task": {t: {"greedy": {"episodes": 30, "success": s / 30}}
                         for t, s in screened.items()}})  # fmt: skip


def _args(cmd: list[str]) -> dict[str, str]:
    return dict(a.split("=", 1) for a in cmd[1:] if "=" in a)


def test_the_policy_stage_refuses_an_unfinished_run_and_copies_a_finished_one(study):
    run, _, p = study
    p["RUN"].mkdir()
    torch.save({"step": 5000}, p["RUN"] / "checkpoint.pt")
    res = run("policy")
    assert res.returncode != 0 and "at step 5000 of 6000: finish training first" in res.stderr
    torch.save({"step": 6000}, p["RUN"] / "checkpoint.pt")
    for name in ("policy.pt", "policy_step1500.pt", "policy_step3000.pt"):
        (p["RUN"] / name).write_text(name)
    p["CKPT"].parent.mkdir()
    res = run("policy")
    assert res.returncode == 0, res.stderr
    assert p["CKPT"].read_text() == "policy.pt"
    assert (p["CKPT"].parent / "policy_step3000.pt").read_text() == "policy_step3000.pt"
    # a snapshot exported on another checkout is only in the committed folder: kept
    (p["RUN"] / "policy_step1500.pt").unlink()
    assert run("policy").returncode == 0
    (p["CKPT"].parent / "policy_step1500.pt").unlink()
    res = run("policy")
    assert res.returncode != 0 and "policy_step1500.pt is in neither" in res.stderr


def test_a_failed_check_stops_the_script_before_its_command_runs(study):
    # kept_tasks runs inside "$(...)", where set -e does not look: without the screen's results
    # the calib rollouts would otherwise run with tasks= (null: every task of the checkpoint)
    run, commands, p = study
    _write(p["CAL"] / "selector.json", {"chosen": {"temperature_mode": "shared"}})
    res = run("calib_rollouts", "calibrate")
    assert commands() == []  # neither the rollouts nor the later stage's calibrate ran
    assert res.returncode != 0
    assert "screen/results.json" in res.stderr and "the check above failed" in res.stderr


def test_every_stage_is_a_valid_command_wired_to_the_files_before_it(study):
    run, commands, p = study
    cal, out, var = p["CAL"], p["OUT"], p["OUT"] / "variations"
    # the stages that choose, on an empty calibration folder
    res = run("calib_demos", "calibrate", "sweep")
    assert res.returncode == 0, res.stderr
    cmds = commands()
    assert [c[0] for c in cmds] == ["demos", "calibrate", "calibrate", "sweep"]
    assert _args(cmds[0])["split"] == "calib" and _args(cmds[0])["episodes"] == "25"
    assert _args(cmds[2])["per_head"] == "true"
    assert _args(cmds[2])["out"] == f"{cal}/per_head"
    assert _args(cmds[3])["temperature_modes"] == "[shared,per_head]"

    # what they would have written: the winner is per-head with discordance 0.3 (> 0.25:
    # 200 seeds per task); PullCubeTool failed its 30 screened seeds (dropped)
    _write(
        cal / "selector.json",
        {
            "chosen": {"temperature_mode": "per_head", "method": "exact", "tau": 2.0},
            "online": {"winner": "w", "candidates": {"w": {"discordance_with_greedy": 0.3}}},
        },
    )
    screened = {"PickCube-v1": 20, "PushCube-v1": 3, "PullCubeTool-v1": 0}
    _write(
        out / "screen" / "results.json",
        {
            "per_task": {
                t: {"greedy": {"episodes": 30, "success": s / 30}} for t, s in screened.items()
            }
        },
    )
    stages = "online screen calib_rollouts failure_calib study released quality report test_demos"
    res = run(*stages.split())
    assert res.returncode == 0, res.stderr
    by_out = {_args(c).get("out"): c for c in commands()}
    per_head = f"{cal}/per_head/temperatures.json"
    assert _args(by_out[f"{out}/screen"])["temperatures"] == per_head
    assert _args(by_out[f"{out}/screen"])["strategies"] == "[greedy]"
    calib = _args(by_out[f"{out}/calib"])
    assert (calib["split"], calib["seed_offset"], calib["episodes"]) == ("calib", "1000", "50")
    assert calib["tasks"] == "[PickCube-v1,PushCube-v1]"
    st = _args(by_out[f"{out}/study"])
    assert st["episodes"] == "200" and st["tasks"] == "[PickCube-v1,PushCube-v1]"
    assert st["temperatures"] == per_head
    assert st["abstain.report"] == f"{out}/failure_calib/uncertainty.json"
    # episodes end at twice each task's longest demo (the manifest's keyframes), online too
    cuts = yaml.safe_load(st["collector.max_keyframes_per_task"])
    assert cuts["PickCube-v1"] == 6 and cuts["StackPyramid-v1"] == 16 and len(cuts) == 10
    online = next(c for c in commands() if c[0] == "online-check")
    assert _args(online)["max_keyframes_per_task"] == st["collector.max_keyframes_per_task"]
    rel = _args(by_out[f"{out}/released"])
    assert rel["temperatures"] == f"{cal}/temperatures.json"  # the released setting: shared T
    assert rel["selector.tau"] == "5.0" and rel["selector.method"] == "sparse"
    q = _args(by_out[f"{out}/quality_step1500"])
    assert q["checkpoint"] == f"{p['CKPT'].parent}/policy_step1500.pt"
    assert q["temperatures"] == f"{cal}/step1500/per_head/temperatures.json"
    rep = _args(by_out[f"{p['RESULTS']}/study.json"])
    assert rep["quality"].endswith(f"final@6000={out}/study]")
    assert rep["secondary_seeds"] == "100"
    # the held-out test demos: the study's tasks only (the screen dropped PullCubeTool here)
    test_demos = next(c for c in commands() if c[0] == "demos" and _args(c)["split"] == "test")
    assert _args(test_demos)["tasks"] == "[PickCube-v1,PushCube-v1]"

    # the second study: PushCube's experts replay 9 of 20 under distractors (dropped there)
    DROPPED = ("distractors", "PushCube-v1")  # noqa: N806
    rows = [
        # the rows as scripts/variation_experts.py writes them: '<preset>@<magnitude>'
        {"variation": f"{v}@1", "task": t, "replay_success": 9 if (v, t) == DROPPED else 15}
        for v in ("distractors", "camera_shift", "stale_calibration", "depth_noise")
        for t in TASKS
    ]
    _write(var / "experts.json", rows)
    for preset, drop in [("distractors", 5), ("camera_shift", 12), ("stale_calibration", 1)]:
        _write(
            var / "degradation" / f"{preset}@1" / "results.json",
            {"per_task": {"PickCube-v1": {"greedy": {"success": (20 - drop) / 30}}}},
        )
    _write(
        var / "degradation" / "depth_noise@1" / "results.json",
        {"per_task": {"PickCube-v1": {"greedy": {"success": 20 / 30}}}},
    )
    # the variation's online winner, with shared T
    _write(cal / "distractors" / "selector.json", {"chosen": {"temperature_mode": "shared"}})
    res = run("var_degradation", "var_choose", "var_calib_demos", "var_calibrate", "var_online",
              "var_study")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (var / "second_variation").read_text() == "camera_shift"
    by_out = {_args(c).get("out"): c for c in commands()}
    deg = _args(by_out[f"{var}/degradation/distractors@2"])
    assert deg["tasks"] == "[PickCube-v1]" and deg["variation.magnitude"] == "2"
    assert (
        _args(by_out[f"{var}/degradation/camera_shift@1"])["tasks"] == "[PickCube-v1,PushCube-v1]"
    )
    vo = _args(by_out[f"{var}/distractors/online_check"])
    assert vo["include_released"] == "true" and vo["variation.preset"] == "distractors"
    assert vo["selector_file"] == f"{cal}/distractors/selector.json"
    vs = _args(by_out[f"{var}/distractors/study"])
    assert vs["tasks"] == "[PickCube-v1]" and vs["variation.preset"] == "distractors"
    assert vs["selector_file"] == f"{cal}/distractors/selector.json"
    assert vs["temperatures"] == f"{cal}/distractors/temperatures.json"
    assert _args(by_out["data/demos_distractors"])["variation.preset"] == "distractors"

    # the report: the registered family, the second variation's comparison in it, and every
    # preset x magnitude, a studied variation's m = 1 entry from its own study run
    (var / "distractors" / "study").mkdir(parents=True)
    res = run("var_report")
    assert res.returncode == 0, res.stderr
    (rep,) = commands()
    rep = _args(rep)
    d, c = f"{var}/distractors/study", f"{var}/camera_shift/study"
    assert rep["out"] == f"{p['RESULTS']}/distractors/study.json"
    assert rep["arms"] == (
        f"[greedy={d},ua-calibrated={d},ua-uncalibrated={d},greedy@camera_shift={c}:greedy,"
        f"ua-calibrated@camera_shift={c}:ua-calibrated]"
    )
    assert rep["secondary"] == (
        "[ua-uncalibrated vs greedy,ua-calibrated vs ua-uncalibrated,"
        "ua-calibrated@camera_shift vs greedy@camera_shift]"
    )
    assert rep["gain_figures"] == "[ua-calibrated@camera_shift vs greedy@camera_shift]"
    assert rep["temperatures"] == f"{cal}/distractors/temperatures.json"
    specs = rep["variations"].strip("[]").split(",")
    assert specs[0] == f"nominal@0={out}/study" and len(specs) == 1 + 4 * 3
    assert f"distractors@1={d}" in specs  # camera_shift has no study folder here
    assert f"camera_shift@1={var}/degradation/camera_shift@1" in specs

    # a mistyped key anywhere fails the stage with the schema's message
    (p["BIN"] / "uatorchrl").write_text(
        STAND_IN.replace("sys.argv[2:])", "sys.argv[2:] + ['episods=1'])")
    )
    res = run("screen")
    assert res.returncode != 0 and "unknown config key 'episods'" in res.stderr


def test_the_third_study_s_stages_tune_freeze_and_run_on_the_registered_seeds(study):
    run, commands, p = study
    cal, out = p["CAL"], p["OUT"]
    _write_screen(out)  # PullCubeTool at 0 of 30: dropped
    res = run("tune")
    assert res.returncode == 0, res.stderr
    (tune,) = commands()
    a = _args(tune)
    assert tune[0] == "tune" and a["tasks"] == "[PickCube-v1,PushCube-v1]"
    assert (a["seed_offset"], a["looks"], a["alpha"], a["guard_alpha"]) == (
        "2000", "[20,40,60,80]", "0.1", "0.05")  # fmt: skip
    assert yaml.safe_load(a["max_keyframes_per_task"])["PickCube-v1"] == 6
    # freezing refuses an unfinished tuning (tune.json is written when every race is done)
    res = run("tune_freeze")
    assert res.returncode != 0 and not (cal / "profile.json").exists()
    _write(out / "tune" / "tune.json", {"tasks": {"PickCube-v1": {}}})
    res = run("tune_freeze")
    assert res.returncode != 0 and "not ['PickCube-v1', 'PushCube-v1']" in res.stderr
    _write(out / "tune" / "tune.json", {"tasks": {"PickCube-v1": {}, "PushCube-v1": {}}})
    _write(out / "tune" / "profile.json", {"format": "uatorchrl-deployment-profile"})
    assert run("tune_freeze").returncode == 0 and (cal / "profile.json").is_file()
    res = run("tuned_study", "tuned_global", "tuned_report")
    assert res.returncode == 0, res.stderr
    first, second, glob, rep = commands()
    for c, n, strategies in [(first, "100", "[greedy,ua-calibrated,ua-uncalibrated]"),
                             (second, "200", "[greedy,ua-calibrated]")]:  # fmt: skip
        a = _args(c)
        assert (a["split"], a["seed_offset"], a["episodes"]) == ("test", "150", n)
        assert a["strategies"] == strategies and a["profile"] == f"{cal}/profile.json"
        assert a["out"] == f"{out}/tuned_study" and a["collector.branching"] == "true"
    g = _args(glob)
    assert (g["seed_offset"], g["episodes"], g["strategies"]) == ("150", "100", "[ua-calibrated]")
    assert g["selector_file"] == f"{cal}/selector.json"
    r = _args(rep)
    assert r["primary"] == "[tuned vs greedy]" and r["secondary_seeds"] == "100"
    assert r["out"] == f"{p['RESULTS']}/tuned_study.json" and r["profile"] == f"{cal}/profile.json"


def test_the_held_out_ece_stage_fits_by_cross_validation_on_calib_and_reads_the_global_arm(study):
    run, commands, p = study
    out = p["OUT"]
    _write(out / "failure_cv" / "uncertainty.json", {"fit_choice": {}})  # the stand-in writes none
    res = run("failure_cv")
    assert res.returncode == 0, res.stderr
    (c,) = commands()
    a = _args(c)
    assert c[0] == "failure" and a["calib"] == f"{out}/calib" and a["test"] == f"{out}/tuned_global"
    assert (a["cv_folds"], a["cv_C"], a["cv_weightings"]) == (
        "5", "[0.1,1.0,10.0]", "[keyframe,episode]")  # fmt: skip
    assert a["selective_risk"] == "max"
    assert (p["RESULTS"] / "uncertainty_cv.json").is_file()


def test_the_fourth_study_s_stages_choose_the_registered_snapshot_and_seeds(study):
    run, commands, p = study
    oc, out, results = p["OC"], p["OUT"], p["RESULTS"]
    res = run("oc_train")
    assert res.returncode == 0, res.stderr
    (train,) = commands()
    a = _args(train)
    assert train[0] == "train" and a["init"] == str(p["CKPT"]) and a["out"] == str(p["OC_RUN"])
    assert (a["episodes_per_task"], a["augment"], a["lr_schedule"], a["steps"], a["resume"]) == (
        "10", "false", "constant", "6000", "true")  # fmt: skip
    snaps = yaml.safe_load(a["snapshots"])
    assert [round(f * 6000) for f in snaps] == list(range(300, 6000, 300))
    # the plan's rule: the first snapshot with T > 1.5 on at least 4 of the 8 study tasks
    pols = []
    for step, count in ((300, 2), (600, 4), (900, 6)):
        ckpt = p["OC_RUN"] / f"policy_step{step}.pt"
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"step%d" % step)
        name = f"oc_run_step{step}"
        _write(out / "regimes" / name / "shared" / "temperatures.json", {"step": step})
        pols.append({"run": "fine-tune", "name": name, "training_steps": 6000 + step,
                     "checkpoint": str(ckpt),
                     "calibration": {"tasks_above": {"count": count, "of": 8}}})  # fmt: skip
    _write(results / "regimes.json", {"policies": pols[:1]})
    res = run("oc_choose")
    assert res.returncode != 0 and "no snapshot has T > 1.5" in res.stderr
    assert not (oc / "policy.pt").exists()
    _write(results / "regimes.json", {"policies": pols[::-1]})
    res = run("oc_choose")
    assert res.returncode == 0, res.stderr
    assert (oc / "policy.pt").read_bytes() == b"step600"
    assert json.loads((oc / "calibration" / "temperatures.json").read_text()) == {"step": 600}
    (cal,) = commands()
    a = _args(cal)
    assert (
        cal[0] == "calibrate" and a["per_head"] == "true" and a["checkpoint"] == f"{oc}/policy.pt"
    )
    # the selector on calib seeds 1,000,600+, then the test seeds 2,000,400-499
    _write_screen(out)  # PullCubeTool at 0 of 30: dropped
    res = run("oc_select")
    assert res.returncode == 0, res.stderr
    sweep, online = commands()
    assert sweep[0] == "sweep" and _args(sweep)["out"] == f"{oc}/calibration/selector.json"
    o = _args(online)
    assert online[0] == "online-check" and (o["split"] if "split" in o else "calib") == "calib"
    assert (o["seed_offset"], o["tasks"]) == ("600", "[PickCube-v1,PushCube-v1]")
    _write(oc / "calibration" / "selector.json", {"chosen": {"temperature_mode": "shared"}})
    res = run("oc_study", "oc_report")
    assert res.returncode == 0, res.stderr
    ev, rep = commands()
    e = _args(ev)
    assert (e["split"] if "split" in e else "test", e["seed_offset"], e["episodes"]) == (
        "test", "400", "100")  # fmt: skip
    assert e["strategies"] == "[greedy,ua-uncalibrated,ua-calibrated]"
    assert e["checkpoint"] == f"{oc}/policy.pt"
    assert e["temperatures"] == f"{oc}/calibration/temperatures.json"
    r = _args(rep)
    assert r["primary"] == "[ua-calibrated vs ua-uncalibrated]"
    assert r["secondary"] == "[ua-calibrated vs greedy]"


def _train_demos(
    path: Path, counts: dict[str, int], swap: dict[str, tuple[str, str]] | None = None
) -> None:
    """A demo manifest holding the first ``counts[t]`` train seeds the run's reference manifest
    kept for each task, with ``swap[t] = (old, new)``: seed old lost, seed new kept in its place."""
    ref = json.loads((ROOT / "checkpoints/ten_task/demos_manifest.json").read_text())["tasks"]
    tasks = {}
    for t, n in counts.items():
        kept = dict(list(ref[t]["splits"]["train"]["kept"].items())[:n])
        if t in (swap or {}):
            kept[swap[t][1]] = kept.pop(swap[t][0])
        tasks[t] = {"splits": {"train": {"summary": {"kept": n}, "kept": kept}}}
    _write(path, {"tasks": tasks})


def _regenerations(run_folder: Path) -> list[dict]:
    return [
        json.loads(x) for x in (run_folder / "demo_regenerations.jsonl").read_text().splitlines()
    ]


def test_the_fifth_study_extends_the_ten_task_run_on_its_own_demos(study, tmp_path):
    run, commands, p = study
    res = run("long_demos")
    assert res.returncode == 0, res.stderr
    want = json.loads((ROOT / "checkpoints/ten_task/demos_manifest.json").read_text())["tasks"]
    # two processes on disjoint tasks, every task of the run's manifest once
    groups = []
    for demos_cmd in commands():
        a = _args(demos_cmd)
        assert demos_cmd[0] == "demos" and (a["split"], a["episodes"]) == ("train", "80")
        assert a["reference_manifest"] == "checkpoints/ten_task/demos_manifest.json"
        groups.append(yaml.safe_load(a["tasks"]))
    assert len(groups) == 2 and sorted(groups[0] + groups[1]) == sorted(want)
    # the training state is the ten-task run's final one, with its logs
    p["CKPT"].parent.mkdir(parents=True)
    torch.save({"step": 6000}, p["CKPT"].parent / "checkpoint.pt")
    (p["CKPT"].parent / "logs").mkdir()
    (p["CKPT"].parent / "logs" / "scalars.csv").write_text("step,loss\n")
    demos, long_run = tmp_path / "demos", tmp_path / "long"

    def long_train(counts: dict[str, int], swap=None) -> subprocess.CompletedProcess:
        _train_demos(demos / "manifest.json", counts, swap)
        return run("long_train", DEMOS=str(demos), LONG_RUN=str(long_run))

    res = long_train({t: 80 for t in want} | {"PullCube-v1": 11})  # what the fine-tune left
    assert res.returncode != 0 and "'PullCube-v1': 11" in res.stderr
    assert "run long_demos first" in res.stderr and not long_run.exists()
    res = long_train({t: 80 for t in want})
    assert res.returncode == 0, res.stderr
    (train,) = commands()
    a = _args(train)
    assert train[0] == "train" and a["out"] == str(long_run) and a["resume"] == "true"
    assert (a["steps"], a["lr"], a["lr_schedule"], a["warmup"], a["augment"]) == (
        "12000", "5e-4", "cosine", "200", "true")  # fmt: skip
    assert [round(f * 12000) for f in yaml.safe_load(a["snapshots"])] == [9000]
    assert torch.load(long_run / "checkpoint.pt")["step"] == 6000
    assert (long_run / "logs" / "scalars.csv").is_file()
    # which demos the run trains on from here: the reference's own
    ((line,),) = [_regenerations(long_run)]
    assert (line["run_step"], line["episodes"], line["differs_from_reference"]) == (6000, 800, {})
    # a rerun resumes the run's own state: the copy is not made again, and the same demos are
    # not recorded twice
    torch.save({"step": 6050}, long_run / "checkpoint.pt")
    assert long_train({t: 80 for t in want}).returncode == 0
    assert torch.load(long_run / "checkpoint.pt")["step"] == 6050
    assert len(_regenerations(long_run)) == 1
    # demos made again, one seed lost to the expert and the next one kept in its place
    seeds = list(want["PlaceSphere-v1"]["splits"]["train"]["kept"])
    res = long_train({t: 80 for t in want}, {"PlaceSphere-v1": (seeds[3], "9999")})
    assert res.returncode == 0, res.stderr
    first, second = _regenerations(long_run)
    assert second["run_step"] == 6050 and second["fingerprint"] != first["fingerprint"]
    assert second["differs_from_reference"] == {
        "PlaceSphere-v1": {"here_only": ["9999"], "reference_only": [seeds[3]]}}  # fmt: skip


def test_the_fifth_study_s_run_state_is_kept_for_git_and_resumed_in_a_fresh_checkout(
    study, tmp_path
):
    run, commands, p = study
    long_run, keep, demos = tmp_path / "long", tmp_path / "keep", tmp_path / "demos"
    env = {"LONG_RUN": str(long_run), "LONG_KEEP": str(keep), "DEMOS": str(demos)}
    res = run("long_keep", **env)
    assert res.returncode == 2 and "run long_train first" in res.stderr and not keep.exists()
    long_run.mkdir()
    torch.save({"step": 7150}, long_run / "checkpoint.pt")
    (long_run / "logs" / "scalars").mkdir(parents=True)
    (long_run / "logs" / "scalars" / "loss.csv").write_text("7150,6.9\n")
    (long_run / "policy_step9000.pt").write_text("snapshot")
    (long_run / "policy_step6000.pt").write_text("the restart's export of the 6,000-step model")
    (long_run / "policy.pt").write_text("not a snapshot")
    (long_run / "demo_regenerations.jsonl").write_text('{"fingerprint": "an earlier session"}\n')
    res = run("long_keep", **env)
    assert res.returncode == 0 and "step 7150" in res.stderr, res.stderr
    assert torch.load(keep / "checkpoint.pt")["step"] == 7150
    assert (keep / "logs" / "scalars" / "loss.csv").read_text() == "7150,6.9\n"
    assert sorted(f.name for f in keep.iterdir()) == ["checkpoint.pt", "demo_regenerations.jsonl",
                                                      "logs", "policy_step9000.pt"]  # fmt: skip
    # the finished run's policy is kept too: long_choose then needs no run folder
    torch.save({"step": 12000}, long_run / "checkpoint.pt")
    (long_run / "policy.pt").write_text("the 12,000-step policy")
    assert run("long_keep", **env).returncode == 0
    assert (keep / "policy.pt").read_text() == "the 12,000-step policy"
    for state in (long_run, keep):  # back to the unfinished run
        torch.save({"step": 7150}, state / "checkpoint.pt")
    (keep / "policy.pt").unlink()
    # a checkout made afresh: no run folder; training resumes from the kept state, not step 6,000
    p["CKPT"].parent.mkdir(parents=True)
    (p["CKPT"].parent / "checkpoint.pt").write_bytes(b"step 6000")
    want = json.loads((ROOT / "checkpoints/ten_task/demos_manifest.json").read_text())["tasks"]
    _train_demos(demos / "manifest.json", {t: 80 for t in want})
    for f in sorted(long_run.rglob("*"), reverse=True):
        f.unlink() if f.is_file() else f.rmdir()
    long_run.rmdir()
    res = run("long_train", **env)
    assert res.returncode == 0, res.stderr
    (train,) = commands()
    assert train[0] == "train" and _args(train)["resume"] == "true"
    assert torch.load(long_run / "checkpoint.pt")["step"] == 7150
    assert (long_run / "logs" / "scalars" / "loss.csv").is_file()
    assert (long_run / "policy_step9000.pt").read_text() == "snapshot"
    # the earlier sessions' demo record goes on, with this checkout's regeneration
    earlier, now = _regenerations(long_run)
    assert earlier == {"fingerprint": "an earlier session"} and now["run_step"] == 7150


def test_the_fifth_study_s_stages_choose_the_final_policy_and_the_registered_seeds(study):
    run, commands, p = study
    out, results = p["OUT"], p["RESULTS"]
    long_run, long = p["OUT"].parent / "long_run", p["OUT"].parent / "long"
    long_run.mkdir()
    torch.save({"step": 9000}, long_run / "checkpoint.pt")

    def stages(*names):
        return run(*names, LONG_RUN=str(long_run), LONG=str(long))

    res = stages("long_choose")
    assert res.returncode != 0 and "at step 9000 of 12000: finish training first" in res.stderr
    assert not (long / "policy.pt").exists()
    torch.save({"step": 12000}, long_run / "checkpoint.pt")
    for name in ("policy.pt", "policy_step9000.pt"):
        (long_run / name).write_text(name)
    res = stages("long_choose")
    assert res.returncode == 0, res.stderr
    assert (long / "policy.pt").read_text() == "policy.pt"
    assert (long / "policy_step9000.pt").read_text() == "policy_step9000.pt"
    shared, heads = commands()
    # a fresh checkout: no run folder, the state long_keep committed (unfinished, then finished)
    fresh, keep = long.parent / "fresh", p["LONG_KEEP"]
    keep.mkdir()
    torch.save({"step": 11950}, keep / "checkpoint.pt")
    res = run("long_choose", LONG_RUN=str(long.parent / "gone"), LONG=str(fresh))
    assert res.returncode != 0 and "at step 11950 of 12000: finish training first" in res.stderr
    torch.save({"step": 12000}, keep / "checkpoint.pt")
    for name in ("policy.pt", "policy_step9000.pt"):
        (keep / name).write_text(f"kept {name}")
    res = run("long_choose", LONG_RUN=str(long.parent / "gone"), LONG=str(fresh))
    assert res.returncode == 0, res.stderr
    assert (fresh / "policy.pt").read_text() == "kept policy.pt"
    assert (fresh / "policy_step9000.pt").read_text() == "kept policy_step9000.pt"
    res = run("long_choose", LONG_RUN=str(long.parent / "gone"), LONG=str(fresh),
              LONG_KEEP=str(long.parent / "none"))  # fmt: skip
    assert res.returncode == 2 and "run long_train" in res.stderr
    assert shared[0] == heads[0] == "calibrate"
    assert _args(shared)["out"] == f"{long}/calibration" and "per_head" not in _args(shared)
    assert _args(heads)["per_head"] == "true"
    _write_screen(out)  # PullCubeTool at 0 of 30: dropped
    res = stages("long_select")
    assert res.returncode == 0, res.stderr
    sweep, online = commands()
    assert sweep[0] == "sweep" and _args(sweep)["checkpoint"] == f"{long}/policy.pt"
    o = _args(online)
    assert (o["seed_offset"], o["tasks"]) == ("640", "[PickCube-v1,PushCube-v1]")
    _write(long / "calibration" / "selector.json", {"chosen": {"temperature_mode": "per_head"}})
    res = stages("long_study", "long_base", "long_default", "long_default_base",
                 "long_default_shipped", "long_report")  # fmt: skip
    assert res.returncode == 0, res.stderr
    ev, base, default, default_base, default_shipped, rep, rep_default = commands()
    e, b, d, r = map(_args, (ev, base, default, rep))
    assert (e["checkpoint"], e["seed_offset"], e["episodes"]) == (f"{long}/policy.pt", "400", "100")
    assert e["temperatures"] == f"{long}/calibration/per_head/temperatures.json"  # the winner's
    assert e["strategies"] == "[greedy,ua-uncalibrated,ua-calibrated]"
    # the 6,000-step model on the same seeds and tasks, greedy only
    assert (b["checkpoint"], b["seed_offset"], b["episodes"], b["tasks"]) == (
        str(p["CKPT"]), "400", "100", e["tasks"])  # fmt: skip
    assert b["strategies"] == "[greedy]"
    # the default-checkpoint rule: the six-task model's six tasks, its seeds, its cut
    assert (d["seed_offset"], d["episodes"], d["collector.max_keyframes"]) == ("0", "50", "10")
    assert yaml.safe_load(d["tasks"]) == ["PickCube-v1", "PushCube-v1", "PullCube-v1",
                                          "StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1"]  # fmt: skip
    assert "collector.max_keyframes_per_task" not in d
    assert d["checkpoint"] == f"{long}/policy.pt" and d["out"] == f"{out}/long/default"
    # beside it, played here on the same seeds and cut: the 6,000-step and the six-task model
    for cmd, ckpt, folder in ((default_base, str(p["CKPT"]), "default_base"),
                              (default_shipped, "checkpoints/six_task/policy.pt", "default_shipped")):  # fmt: skip
        a = _args(cmd)
        assert (a["checkpoint"], a["out"]) == (ckpt, f"{out}/long/{folder}")
        assert {k: a[k] for k in ("tasks", "seed_offset", "episodes", "collector.max_keyframes",
                                  "strategies")} == {k: d[k] for k in ("tasks", "seed_offset",
                                  "episodes", "collector.max_keyframes", "strategies")}  # fmt: skip
    rd = _args(rep_default)
    assert rep_default[0] == "study" and rd["out"] == f"{results}/long_default.json"
    assert rd["primary"] == "[]" and rd["across_policies"] == "true"  # exploratory: no primary
    # both write the shipped docs/results/ files (the guard refuses them otherwise)
    assert rd["write_shipped"] == r["write_shipped"] == "true"
    assert f"greedy-12000={out}/long/default:greedy" in rd["arms"]
    assert f"six-task={out}/long/default_shipped:greedy" in rd["arms"]
    assert f"greedy-6000={out}/long/default_base:greedy" in rd["arms"]
    assert rep[0] == "study" and r["across_policies"] == "true"
    assert r["primary"] == "[ua-calibrated vs greedy]"
    assert r["secondary"] == "[greedy vs greedy-6000,ua-calibrated vs ua-uncalibrated]"
    assert f"greedy-6000={out}/long/base:greedy" in r["arms"]
    assert r["out"] == f"{results}/long_study.json"
