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
        # the policy reads no "is_init" key: no InitTracker (and no FutureWarning about it)
        auto_register_policy_transforms=False,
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


class _PoseLogitsActor(VoxelActor):
    """Fixed translation logits plus rotation / gripper / collision logits peaked at given bins
    (so the executed pose is fully chosen by the test)."""

    def __init__(self, translation: torch.Tensor, rotation: torch.Tensor) -> None:
        super().__init__(TINY)
        self.translation, self.rotation = translation, rotation

    def forward(self, td):
        b = td.batch_size
        rot = torch.full((3, TINY.rotation_bins), -10.0)
        rot[torch.arange(3), self.rotation] = 10.0
        td.set(("logits", "translation"), self.translation.expand(*b, 16, 16, 16).clone())
        td.set(("logits", "rotation"), rot.expand(*b, 3, TINY.rotation_bins).clone())
        td.set(("logits", "gripper"), torch.tensor([-5.0, 5.0]).expand(*b, 2).clone())  # open
        td.set(("logits", "collision"), torch.tensor([-5.0, 5.0]).expand(*b, 2).clone())  # ignore
        return td


def test_env_executes_the_chosen_voxel_not_the_argmax(pickcube_env):
    """On a heatmap whose neighbourhood winner is not its argmax, the TCP after the move sits at
    the chosen voxel's centre -- computed here from the scene bounds, not by the decoder."""
    from uatorchrl.modules.decoder import encode_action

    env = pickcube_env
    start = env.reset(TensorDict(episode_seed=torch.tensor([3])))
    tcp, bounds = start["observation", "tcp_pose"], start["observation", "scene_bounds"]
    stay = torch.cat([tcp, torch.tensor([1.0, 1.0])])
    here = encode_action(stay, bounds, 16)
    i, j, k = here["translation"].tolist()
    # A: one voxel at logit 3 two voxels to +y; B: a 2x2x2 block at 2.5 two to four voxels to
    # -y, one below. tau = 2 (the 3x3x3 ball): mass near A e^3 = 20.1 < near B 8 e^2.5 = 97.5.
    z = torch.full((16, 16, 16), -20.0)
    z[i, j + 2, k] = 3.0
    z[i : i + 2, j - 4 : j - 2, k - 1 : k + 1] = 2.5
    actor = _PoseLogitsActor(z, here["rotation"])
    lo, hi = bounds[:3].double(), bounds[3:].double()
    size = (hi - lo) / 16
    for strategy in ("greedy", "ua-uncalibrated"):
        obs = env.reset(TensorDict(episode_seed=torch.tensor([3])))
        td = make_policy(actor, strategy, tau=2.0)(obs.clone())
        chosen = td["action_index", "translation"]
        argmax = torch.tensor([i, j + 2, k])
        if strategy == "greedy":
            assert chosen.tolist() == argmax.tolist()
        else:
            assert chosen.tolist() != argmax.tolist()
            assert i <= chosen[0] < i + 2 and j - 4 <= chosen[1] < j - 2
            assert k - 1 <= chosen[2] < k + 1
        centre = lo + (chosen.double() + 0.5) * size
        assert torch.allclose(td["action"][:3].double(), centre, atol=1e-6)
        out = env.step(td)["next"]
        assert not out["planning_failed"].item()
        reached = out["observation", "tcp_pose"][:3].double()
        # the planner's screw motion plus pd_joint_pos tracking without refine steps: within
        # 1 cm of the centre (measured on seed 3: 3.9 mm for the argmax, 6.9 mm for the chosen voxel),
        # inside the chosen voxel (5.3 cm wide) and far from the argmax's
        assert (reached - centre).norm() < 1e-2, (strategy, reached, centre)
        assert ((reached - lo) / size).floor().long().tolist() == chosen.tolist()
