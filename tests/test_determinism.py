"""Paired seeds meet the same episode: bit-identical across worker counts, processes, seed order
and reruns, including keyframes planned by RRTConnect; a one-voxel neighbourhood is greedy.

Episodes are compared by ``digest`` (:mod:`uatorchrl.evaluation.rollout`: a hash of every
executed action, reached TCP pose and rendered cloud), not by outcome alone.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from uatorchrl.evaluation.rollout import run_episodes
from uatorchrl.lockstep import LockstepPolicy
from uatorchrl.modules import VoxelActor, VoxelActorConfig
from uatorchrl.policy import make_policy

TASK = "PickCube-v1"
SEEDS = [2_000_000, 2_000_001, 2_000_002]
TINY = VoxelActorConfig(
    voxels=16, patch=4, feat_dim=8, n_latents=8, latent_dim=16, depth=1, heads=2
)


def _by_seed(results):
    return {r["seed"]: (r["digest"], r["success"], r["keyframes"]) for r in results}


_LOGGED = ("argmax_voxel", "chosen_voxel", "max_prob", "entropy", "planning_failed")


def _row(k):
    return tuple(str(k[x]) for x in _LOGGED)


def _frames(results):
    return {r["seed"]: [_row(k) for k in r["keyframe_log"]] for r in results}


@pytest.mark.sim
@pytest.mark.workers
def test_episodes_are_identical_across_workers_order_and_reruns():
    torch.manual_seed(0)
    actor = VoxelActor.from_config(TINY)
    greedy = make_policy(actor, "greedy")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        one = run_episodes(TASK, greedy, SEEDS, max_keyframes=2)
    # the collector keeps the env as built: no InitTracker asked for (torchrl 0.15 would add it)
    assert not [w for w in caught if "auto_register_policy_transforms" in str(w.message)]
    two = run_episodes(TASK, greedy, SEEDS, workers=2, max_keyframes=2)  # worker processes
    assert len({r["digest"] for r in one}) == len(SEEDS)  # the seeds do differ
    assert _by_seed(two) == _by_seed(one) and _frames(two) == _frames(one)
    # Algorithm 1 with a ball of one voxel (Euclidean tau 0.5) scores p(a) itself: greedy, seed
    # by seed -- here in the reverse order, so each seed has another history in the process
    point = make_policy(actor, "ua-uncalibrated", tau=0.5)
    same = run_episodes(TASK, point, SEEDS[::-1], max_keyframes=2)
    assert _by_seed(same) == _by_seed(one) and _frames(same) == _frames(one)
    assert all(k["moved_voxels"] == 0 for r in same for k in r["keyframe_log"])

    # Lockstep: one episode behind greedy; "point" agrees at every keyframe, so greedy's
    # episode is its episode (and its log is the one it logs alone); a tau-3 ball does not
    ball = make_policy(actor, "ua-uncalibrated", tau=3.0)
    lock = run_episodes(
        TASK,
        LockstepPolicy({"greedy": greedy, "point": point, "ball": ball}),
        SEEDS,
        max_keyframes=2,
    )
    assert _by_seed(lock) == _by_seed(one) and _frames(lock) == _frames(one)
    for r in lock:
        assert r["lockstep"]["point"]["agreed"]
        assert [_row(k) for k in r["lockstep"]["point"]["keyframe_log"]] == [
            _row(k) for k in next(x for x in same if x["seed"] == r["seed"])["keyframe_log"]
        ]
    assert not all(r["lockstep"]["ball"]["agreed"] for r in lock)
    for r in lock:  # where the ball chose another voxel, it did not agree
        moved = any(k["moved_voxels"] > 0 for k in r["lockstep"]["ball"]["keyframe_log"])
        assert r["lockstep"]["ball"]["agreed"] == (not moved)


def _wall_and_forced_rrt(env, monkeypatch):
    """Make every keyframe of ``env`` an RRTConnect plan around a wall of obstacle points."""
    planner = env._planner
    monkeypatch.setattr(planner, "move_to_pose_with_screw", lambda *a, **k: -1)
    tcp = env._tcp_pose().double().numpy()
    xs, zs = np.meshgrid(np.linspace(-0.2, 0.2, 40), np.linspace(0.0, tcp[2] + 0.12, 30))
    wall = np.stack([tcp[0] + xs.ravel(), np.full(xs.size, tcp[1] + 0.12), zs.ravel()], -1)
    monkeypatch.setattr(env, "_collision_points", lambda: wall)
    return torch.tensor([*(tcp[:3] + [0.0, 0.25, 0.0]), *tcp[3:], 1.0, 0.0], dtype=torch.float32)


@pytest.mark.sim
def test_rrt_connect_keyframes_reproduce_whatever_ran_before(pickcube_env, monkeypatch):
    # Unseeded, three RRTConnect plans of this move from the same state had 65, 78 and 67
    # waypoints (uatorchrl/envs/planner_seed.py); the env seeds each plan per keyframe.
    env = pickcube_env
    ends = []
    for history in range(3):
        with monkeypatch.context() as m:
            for _ in range(history):  # other plans first: they advance the samplers' state
                env.reset(TensorDict(episode_seed=torch.tensor([5])))
                env.step(TensorDict(action=_wall_and_forced_rrt(env, m)))
            env.reset(TensorDict(episode_seed=torch.tensor([3])))
            out = env.step(TensorDict(action=_wall_and_forced_rrt(env, m)))["next"]
        assert not out["planning_failed"].item()
        ends.append(
            (
                out["observation", "tcp_pose"].clone(),
                out["observation", "point_cloud", "xyz"].clone(),
            )
        )
    for tcp, xyz in ends[1:]:
        assert torch.equal(tcp, ends[0][0]) and torch.equal(xyz, ends[0][1])
