"""The first keyframe of finished rollouts, regenerated from their seeds in the real env: the same
observation the episode saw (its logged keyframe-0 signals and chosen voxel come back), the extra
signals added, an identical snapshot disagreeing by nothing, and a rerun adding no row."""

from __future__ import annotations

import json

import pytest
from _tiny_policy import tiny_policy_files

from uatorchrl.cli import run
from uatorchrl.evaluation.store import log_lines
from uatorchrl.studies.first_keyframe import FIRST_KEYFRAME_FILE, first_keyframe_signals

TASK = "PickCube-v1"


@pytest.mark.sim
def test_first_keyframes_come_back_with_the_extra_signals(tmp_path, pickcube_env):
    # pickcube_env: the session's env keeps the renderer warm for the envs built here
    ckpt, temps = tiny_policy_files(tmp_path)
    rollouts = tmp_path / "rollouts"
    args = [f"checkpoint={ckpt}", f"temperatures={temps}", "selector_file=null",
            f"tasks=[{TASK}]", "strategies=[greedy,ua-calibrated]", "episodes=2",
            "selector.tau=2", "collector.max_keyframes=2", "progress=false",
            f"out={rollouts}"]  # fmt: skip
    assert run("evaluate", args) == 0
    out = tmp_path / "first"
    path = first_keyframe_signals(ckpt, rollouts, "ua-calibrated", out, snapshots=[ckpt],
                                  tta_draws=2)  # fmt: skip
    rows = [json.loads(x) for x in log_lines(path)]
    assert sorted(r["seed"] for r in rows) == [2_000_000, 2_000_001]
    episodes = {json.loads(x)["seed"]: json.loads(x) for x in log_lines(rollouts / "episodes.jsonl")
                if json.loads(x)["strategy"] == "ua-calibrated"}  # fmt: skip
    for r in rows:
        assert r["matches_log"], r  # the episode's own first observation
        assert r["success"] == episodes[r["seed"]]["success"]
        for col in ("n_modes", "second_cm", "margin/gripper", "ensemble/js_translation",
                    "tta/spread_cm", "calibrated/max_prob"):  # fmt: skip
            assert col in r, col
        # the snapshot is the deployed checkpoint itself
        assert r["ensemble/argmax_spread_cm"] == 0.0 and r["ensemble/gripper_agreement"] == 1.0
    # resumed: nothing to add
    first_keyframe_signals(ckpt, rollouts, "ua-calibrated", out, snapshots=[ckpt], tta_draws=2)
    assert len(log_lines(out / FIRST_KEYFRAME_FILE)) == 2
    with pytest.raises(ValueError, match="is not the checkpoint"):
        first_keyframe_signals(temps, rollouts, "ua-calibrated", out)
    with pytest.raises(ValueError, match="has no ua-uncalibrated episodes"):
        first_keyframe_signals(ckpt, rollouts, "ua-uncalibrated", out)
