"""A branching run's workers when something goes wrong: a worker that raises is quoted, a worker
that hangs past the episode time limit stops the run naming the episode, and no process of the
run outlives its parent after a SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import torch

from uatorchrl.evaluation.branching import run_branching
from uatorchrl.evaluation.rollout import EvaluationError
from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.policy import make_policy

ROOT = Path(__file__).resolve().parents[1]
CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)
TASK = "PushCube-v1"
SEED = 2_000_000


def _policies(scaler=None):
    torch.manual_seed(0)
    actor = VoxelActor.from_config(CFG)
    out = {"greedy": make_policy(actor, "greedy", scaler=scaler, signals=False)}
    if scaler is not None:
        out["ua-calibrated"] = make_policy(actor, "ua-calibrated", scaler=scaler, signals=False)
    return out


@pytest.mark.sim
@pytest.mark.workers
def test_a_worker_that_raises_is_quoted_with_its_own_exception():
    # a temperature file without PushCube: the strict scaler raises in the worker's forward at
    # PushCube's first keyframe, after PickCube's episode (its first task) has run
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 2.0})
    policies = _policies(scaler)
    pending = {(t, s): [SEED] for t in ("PickCube-v1", TASK) for s in policies}
    done = []
    with pytest.raises(EvaluationError) as info:
        run_branching(pending, policies, workers=1, max_keyframes=1,
                      on_episode=lambda s, r: done.append((r["task"], s)))  # fmt: skip
    msg = str(info.value)
    assert "a collector worker raised KeyError" in msg, msg
    assert f"[the policy's forward pass on {TASK}]" in msg  # where: the task
    assert "temperature.py:" in msg  # the last frame of the worker's traceback
    assert f"{TASK} greedy: 1 seed(s)" in msg  # what has no result
    assert sorted(done) == [("PickCube-v1", "greedy"), ("PickCube-v1", "ua-calibrated")]
    # one that raises while the worker starts (its first forward on the first task)
    with pytest.raises(EvaluationError, match="a collector worker failed to start: KeyError"):
        run_branching({(TASK, "greedy"): [SEED]}, policies, workers=1, max_keyframes=1)


@pytest.mark.sim
@pytest.mark.workers
def test_an_episode_past_the_time_limit_stops_the_run_naming_it():
    policies = _policies()
    finished = []
    with pytest.raises(EvaluationError) as info:
        # building the env alone takes longer than 2 s: the worker counts as hung
        run_branching({(TASK, "greedy"): [SEED]}, policies, workers=1, episode_timeout=2.0,
                      on_episode=lambda s, r: finished.append(r))  # fmt: skip
    msg = str(info.value)
    assert f"the episode of {TASK} seed {SEED} ran" in msg and "limit of 2 s" in msg, msg
    assert "collector.episode_timeout_s" in msg
    assert info.value.missing == [SEED]
    assert finished == []  # stopped at the limit, before the episode could end
    with pytest.raises(ValueError, match="episode_timeout must be > 0"):
        run_branching({(TASK, "greedy"): [SEED]}, policies, episode_timeout=0)


SCRIPT = f"""
import sys, torch
sys.path.insert(0, {str(ROOT / "tests")!r})
from test_worker_failures import _policies
from uatorchrl.evaluation.branching import run_branching
policies = _policies()
print("started", flush=True)
# short episodes (2 keyframes; a random actor's would run the task's 25): the run is still
# busy with the other 39 seeds when the test kills it after the first
run_branching({{({TASK!r}, "greedy"): list(range({SEED}, {SEED} + 40))}}, policies, workers=2,
              max_keyframes=2, on_episode=lambda s, r: print("episode", r["seed"], flush=True))
"""


@pytest.mark.sim
@pytest.mark.workers
def test_no_process_of_the_run_outlives_a_sigkilled_parent():
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    kids = []
    try:
        assert proc.stdout.readline().strip() == "started"
        # running: an episode has ended, the manager, the resource tracker and two collector
        # workers are up (a kill while a worker still imports, before its env factory sets
        # its parent-death signal, is not covered: that worker ends at its first message)
        assert proc.stdout.readline().startswith("episode")
        kids = psutil.Process(proc.pid).children(recursive=True)
        assert len(kids) >= 4, [k.cmdline()[:3] for k in kids]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        _, alive = psutil.wait_procs(kids, timeout=10)
        waited = time.monotonic() - t0
        assert not alive, (
            f"{len(alive)} process(es) outlived the parent by {waited:.0f} s: "
            f"{[a.cmdline()[:4] for a in alive]}"
        )
    finally:  # the script's processes only, not those of other tests in this process
        proc.kill()
        for k in kids:
            try:
                k.kill()
            except psutil.Error:
                pass
