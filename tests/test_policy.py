"""The policy chain end to end: a tiny untrained actor acting in a real ManiSkill env."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict.nn import InteractionType
from torchrl.collectors import Collector

from uatorchrl.envs.keyframe_env import make_keyframe_env
from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.policy import make_policy

TINY = VoxelActorConfig(
    voxels=16, patch=4, feat_dim=8, n_latents=8, latent_dim=16, depth=1, heads=2
)


@pytest.mark.sim
def test_policy_runs_an_episode_through_a_collector():
    torch.manual_seed(0)
    actor = VoxelActor.from_config(TINY)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 2.0})
    policy = make_policy(actor, "ua-calibrated", scaler=scaler, tau=2.0)
    collector = Collector(
        functools.partial(make_keyframe_env, "PickCube-v1", keyframe_budget=2),
        policy,
        frames_per_batch=2,
        total_frames=2,
        exploration_type=InteractionType.DETERMINISTIC,
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch["action"].shape[-1] == 9
    assert batch["next", "done"][..., -1, :].all()  # the 2-keyframe budget ends the episode
    assert batch["scaled_logits", "translation"].shape[-3:] == (16, 16, 16)
    # the executed translation is the selected voxel's centre (the released code's bug (b) avoided)
    lo, hi = (
        batch["observation", "scene_bounds"][..., :3],
        batch["observation", "scene_bounds"][..., 3:],
    )
    centre = lo + (batch["action_index", "translation"] + 0.5) * (hi - lo) / 16
    assert torch.allclose(batch["action"][..., :3], centre, atol=1e-5)


def test_strategies_and_errors():
    actor = VoxelActor.from_config(TINY)
    names = lambda p: [type(m).__name__ for m in p.module]  # noqa: E731
    assert "TemperatureScaler" not in names(make_policy(actor, "ua-uncalibrated"))
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 2.0})
    assert "TemperatureScaler" in names(make_policy(actor, "ua-calibrated", scaler=scaler))
    with pytest.raises(ValueError, match="needs the fitted temperatures"):
        make_policy(actor, "ua-calibrated")
    with pytest.raises(ValueError, match="unknown strategy"):
        make_policy(actor, "boltzmann")
