"""EnsembleSignals against independent references: scipy's Jensen-Shannon distance, hand-computed
spreads and agreements, and identical members (zero disagreement)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from scipy.spatial.distance import jensenshannon
from tensordict import TensorDict
from torch import nn

from uatorchrl.modules import VoxelActor, VoxelActorConfig
from uatorchrl.modules.ensemble_signals import EnsembleSignals, js_divergence

CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)
V = 6


class FixedActor(nn.Module):
    """A member that writes given logits, whatever it reads."""

    in_keys = ["voxel_grid"]

    def __init__(self, translation_voxel, rotation_bins, gripper):
        super().__init__()
        self.voxel, self.rot, self.grip = translation_voxel, rotation_bins, gripper

    def forward(self, td):
        b = td.batch_size[0]
        t = torch.full((b, V, V, V), -5.0)
        t[:, self.voxel[0], self.voxel[1], self.voxel[2]] = 5.0
        r = torch.zeros(b, 3, 4)
        for axis, k in enumerate(self.rot):
            r[:, axis, k] = 3.0
        g = torch.zeros(b, 2)
        g[:, self.grip] = 2.0
        td.set(("logits", "translation"), t)
        td.set(("logits", "rotation"), r)
        td.set(("logits", "gripper"), g)
        return td


def _td(batch: int = 1) -> TensorDict:
    td = TensorDict(
        {
            "voxel_grid": torch.zeros(batch, 1),
            ("observation", "scene_bounds"): torch.tensor([[0.0, 0, 0, 0.6, 0.6, 0.6]]).expand(
                batch, 6
            ),
        },
        batch_size=[batch],
    )
    return FixedActor((0, 0, 0), (1, 2, 3), 0)(td)  # the deployed actor's logits


def test_js_divergence_against_scipy():
    g = torch.Generator().manual_seed(0)
    a, b = 2 * torch.randn(4, 5, 5, 5, generator=g), 2 * torch.randn(4, 5, 5, 5, generator=g)
    got = js_divergence(a, b, 3)
    for i in range(4):
        p = torch.softmax(a[i].double().flatten(), 0).numpy()
        q = torch.softmax(b[i].double().flatten(), 0).numpy()
        assert float(got[i]) == pytest.approx(jensenshannon(p, q) ** 2, rel=1e-9)  # base e
    assert float(js_divergence(a[:1], a[:1].clone(), 3)) == 0.0


def test_spread_and_agreement_by_hand():
    # deployed argmax (0,0,0); members at (2,0,0) and (0,2,0): mean (2/3, 2/3, 0), squared
    # distances 8/9, 20/9, 20/9 -> RMS sqrt(48/27) voxels; a voxel is 60 cm / 6 = 10 cm
    members = [FixedActor((2, 0, 0), (1, 2, 3), 1), FixedActor((0, 2, 0), (1, 2, 0), 0)]
    out = EnsembleSignals(members)(_td(batch=2))
    sig = out["signals", "ensemble"]
    assert sig["argmax_spread_cm"].tolist() == pytest.approx([10 * math.sqrt(48 / 27)] * 2)
    assert sig["rotation_agreement"].tolist() == [0.5, 0.5]  # the second differs on one axis
    assert sig["gripper_agreement"].tolist() == [0.5, 0.5]  # the first closes instead
    # the members' logits did not replace the deployed actor's
    assert out["logits", "translation"][0].flatten().argmax() == 0
    # three peaked, pairwise almost disjoint heatmaps: JS of each pair close to ln 2
    assert sig["js_translation"].tolist() == pytest.approx([math.log(2)] * 2, rel=0.02)


def test_identical_members_disagree_by_nothing():
    torch.manual_seed(0)
    deployed = VoxelActor(CFG).eval()
    td = TensorDict(
        {"voxel_grid": torch.rand(3, 10, 8, 8, 8), ("observation", "proprio"): torch.rand(3, 4),
         ("observation", "scene_bounds"): torch.tensor([[0.0, 0, 0, 0.8, 0.8, 0.8]]).expand(3, 6)},
        batch_size=[3],
    )  # fmt: skip
    td["language_instruction"] = "push the cube"
    with torch.no_grad():
        td = deployed(td)
    out = EnsembleSignals([copy.deepcopy(deployed), copy.deepcopy(deployed)])(td)
    sig = out["signals", "ensemble"]
    assert sig["argmax_spread_cm"].tolist() == [0.0] * 3
    assert sig["js_translation"].tolist() == [0.0] * 3
    assert sig["rotation_agreement"].tolist() == sig["gripper_agreement"].tolist() == [1.0] * 3
    # a member with other weights does disagree
    torch.manual_seed(1)
    other = EnsembleSignals([VoxelActor(CFG)])(td.clone())["signals", "ensemble"]
    assert (other["js_translation"] > 0).all()


def test_no_member_is_an_error():
    with pytest.raises(ValueError, match="at least one member"):
        EnsembleSignals([])
