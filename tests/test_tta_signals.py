"""TTASignals against independent references: the identity transform equals the plain forward,
an actor that follows the scene barely spreads, and a constant actor's spread is the hand-computed
distance of its answers mapped back by each draw's inverse yaw and shift."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from uatorchrl.data.augmentation import se3_augment
from uatorchrl.modules import VoxelActor, VoxelActorConfig, Voxelizer
from uatorchrl.modules.tta_signals import TTASignals

V = 10
BOUNDS = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])  # 10 cm voxels


class FollowsTheCloud(nn.Module):
    """Puts its translation peak on the occupied voxels: it moves with the scene."""

    in_keys = ["voxel_grid"]

    def forward(self, td):
        occ = td.get("voxel_grid")[:, 9]
        td.set(("logits", "translation"), 20.0 * occ - 10.0)
        td.set(("logits", "gripper"), torch.tensor([[1.0, 0.0]]).expand(occ.shape[0], 2))
        return td


class Constant(nn.Module):
    """Always the voxel (1, 2, 3) of whatever frame it sees, gripper open."""

    in_keys = ["voxel_grid"]

    def forward(self, td):
        b = td.batch_size[0]
        t = torch.full((b, V, V, V), -10.0)
        t[:, 1, 2, 3] = 10.0
        td.set(("logits", "translation"), t)
        td.set(("logits", "gripper"), torch.tensor([[0.0, 1.0]]).expand(b, 2))
        return td


def _scene(actor) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    xyz = torch.tensor([0.53, 0.47, 0.21]) + 0.01 * torch.rand(1, 200, 3, generator=g)
    td = TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": xyz,
                    "rgb": torch.full((1, 200, 3), 128, dtype=torch.uint8),
                    "valid": torch.ones(1, 200, dtype=torch.bool),
                },
                "proprio": torch.zeros(1, 4),
                "scene_bounds": BOUNDS[None],
            }
        },
        batch_size=[1],
    )
    return actor(Voxelizer(voxels=V)(td))


def test_the_identity_transform_equals_the_plain_forward():
    torch.manual_seed(0)
    cfg = VoxelActorConfig(voxels=V, patch=5, feat_dim=8, n_latents=4, latent_dim=16, depth=1,
                           heads=2)  # fmt: skip
    actor = VoxelActor(cfg).eval()
    with torch.no_grad():
        td = _scene(lambda t: actor(t.set("language_instruction", "push the cube")))
    tta = TTASignals(Voxelizer(voxels=V), actor, draws=3, translation_fraction=0.0,
                     max_yaw_deg=0.0)  # fmt: skip
    sig = tta(td)["signals", "tta"]
    assert (float(sig["spread_cm"]), float(sig["js_translation"])) == (0.0, 0.0)
    assert float(sig["gripper_agreement"]) == 1.0


def test_an_actor_that_follows_the_scene_barely_spreads_and_a_constant_one_does():
    follow = TTASignals(Voxelizer(voxels=V), FollowsTheCloud(), draws=6, seed=3)
    s_follow = follow(_scene(FollowsTheCloud()))["signals", "tta"]
    # the cluster is 1 cm wide: mapped back, the peak lands in the deployed voxel or a
    # neighbour (discretisation), so within one voxel diagonal (17.3 cm)
    assert float(s_follow["spread_cm"]) <= 10 * math.sqrt(3) + 1e-6
    assert float(s_follow["gripper_agreement"]) == 1.0

    const = TTASignals(Voxelizer(voxels=V), Constant(), draws=6, seed=3)
    td = _scene(FollowsTheCloud())  # the deployed logits: the scene-following actor's
    before = td.clone()
    s_const = const(td)["signals", "tta"]
    # the draws' clouds and logits stay out of the deployed tensordict
    for key in (("logits", "translation"), ("observation", "point_cloud", "xyz"), "voxel_grid"):
        assert torch.equal(td[key], before[key]), key
    td = _scene(Constant())
    s_const = const(td)["signals", "tta"]
    # by hand: the same six draws (same generator, the deployed voxel's centre as the target),
    # voxel (1, 2, 3)'s centre of each moved frame mapped back by R(yaw)^T (q - c - shift) + c
    g = torch.Generator().manual_seed(3)
    a0 = np.array([0.15, 0.25, 0.35])
    target = torch.tensor([[*a0, 1.0, 0, 0, 0, 0, 0]], dtype=torch.float32)
    xyz = td["observation", "point_cloud", "xyz"]
    sq = []
    for _ in range(6):
        aug = se3_augment(xyz, None, target, BOUNDS, g)
        yaw, shift = float(aug.yaw[0]), aug.shift[0].double().numpy()
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        back = rot.T @ (a0 - 0.5 - shift) + 0.5
        sq.append(((back - a0) ** 2).sum())
    assert float(s_const["spread_cm"]) == pytest.approx(100 * math.sqrt(np.mean(sq)), rel=1e-5)
    assert float(s_const["spread_cm"]) > float(s_follow["spread_cm"])
    assert float(s_const["js_translation"]) > 0.1  # its mapped-back heatmaps move away


def test_draws_below_one_is_an_error():
    with pytest.raises(ValueError, match="draws must be >= 1"):
        TTASignals(Voxelizer(voxels=V), Constant(), draws=0)
