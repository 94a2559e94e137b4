"""The policy chain end to end: a tiny untrained actor acting in a real ManiSkill env."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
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


class _FixedLogitsActor(VoxelActor):
    """A VoxelActor whose translation logits are a fixed, hand-made multimodal grid."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__(TINY)
        self.fixed = logits

    def forward(self, td):
        b = td.batch_size
        td.set(("logits", "translation"), self.fixed.expand(*b, *self.fixed.shape).clone())
        td.set(("logits", "rotation"), torch.zeros(*b, 3, TINY.rotation_bins))
        td.set(("logits", "gripper"), torch.zeros(*b, 2))
        td.set(("logits", "collision"), torch.zeros(*b, 2))
        return td


def test_three_strategies_pick_different_voxels_on_a_multimodal_grid():
    # Hand-computed with tau = 2 (Euclidean: the 3x3x3 neighbourhood). A: one voxel at logit 3;
    # B: a 2x2x2 block at 2.5; C: a 7x7x7 plateau at 1.0; elsewhere -20.
    #   greedy: A (3 > 2.5).
    #   T = 1:  mass near A e^3 = 20.1, B 8 e^2.5 = 97.5, C 27 e^1 = 73.4  -> a voxel of B.
    #   T = 10: A 1.35, B 8 e^0.25 = 10.3, C 27 e^0.1 = 29.8               -> inside C.
    z = torch.full((16, 16, 16), -20.0)
    z[2, 2, 2] = 3.0
    z[2:4, 12:14, 2:4] = 2.5
    z[8:15, 8:15, 8:15] = 1.0
    actor = _FixedLogitsActor(z)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 10.0})
    g = torch.Generator().manual_seed(0)
    obs = TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": torch.rand(64, 3, generator=g) - 0.5,
                    "rgb": torch.randint(0, 255, (64, 3), generator=g, dtype=torch.uint8),
                    "valid": torch.ones(64, dtype=torch.bool),
                },
                "proprio": torch.zeros(4),
                "scene_bounds": torch.tensor([-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]),
            },
            "language_instruction": "pick up the red cube",
            "task": "PickCube-v1",
        },
        batch_size=[],
    )
    picked = {}
    for s in ("greedy", "ua-uncalibrated", "ua-calibrated"):
        policy = make_policy(actor, s, scaler=scaler if s == "ua-calibrated" else None, tau=2.0)
        picked[s] = tuple(policy(obs.clone())["action_index", "translation"].tolist())
    assert picked["greedy"] == (2, 2, 2)
    b = picked["ua-uncalibrated"]
    assert 2 <= b[0] < 4 and 12 <= b[1] < 14 and 2 <= b[2] < 4
    c = picked["ua-calibrated"]
    assert all(9 <= x <= 13 for x in c)  # a voxel whose whole neighbourhood lies in C
