"""UncertaintySignals against independent references: torch.softmax, scipy's entropy, hand values;
and the policy: a scaler given to greedy changes no action, only the calibrated signals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _observations import random_observation
from scipy.stats import entropy as scipy_entropy
from tensordict import TensorDict

from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.modules.signals import UncertaintySignals
from uatorchrl.policy import make_policy


def _td(seed: int = 0, batch: int = 3, v: int = 6, scaled_t: float | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    logits = {
        "translation": 3 * torch.randn(batch, v, v, v, generator=g),
        "rotation": torch.randn(batch, 3, 8, generator=g),
        "gripper": torch.randn(batch, 2, generator=g),
        "collision": torch.randn(batch, 2, generator=g),
    }
    chosen = torch.randint(0, v, (batch, 3), generator=g)
    greedy = torch.randint(0, v, (batch, 3), generator=g)
    lo = torch.tensor([-0.3, -0.3, 0.0])
    bounds = torch.cat([lo, lo + 0.6]).expand(batch, 6)  # 60 cm / v voxels
    td = TensorDict(
        {
            "logits": logits,
            "action_index": {"translation": chosen, "greedy_translation": greedy},
            "observation": {"scene_bounds": bounds},
        },
        batch_size=[batch],
    )
    if scaled_t is not None:
        td["scaled_logits"] = TensorDict({k: x / scaled_t for k, x in logits.items()}, [batch])
    return td


def test_signals_match_softmax_scipy_and_hand_values():
    td = _td(scaled_t=2.5)
    out = UncertaintySignals()(td.clone())
    v = 6
    for b in range(3):
        flat = td["logits", "translation"][b].reshape(-1).double()
        p = torch.softmax(flat, 0)
        assert float(out["signals", "max_prob"][b]) == pytest.approx(float(p.max()), rel=1e-5)
        assert float(out["signals", "entropy"][b]) == pytest.approx(
            scipy_entropy(p.numpy()), rel=1e-4
        )
        pc = torch.softmax(flat / 2.5, 0)
        assert float(out["signals", "calibrated", "max_prob"][b]) == pytest.approx(
            float(pc.max()), rel=1e-5
        )
        assert float(out["signals", "calibrated", "entropy"][b]) == pytest.approx(
            scipy_entropy(pc.numpy()), rel=1e-4
        )
        # rotation: three independent axes, the confidence of the argmax triple is the product
        rot = torch.softmax(td["logits", "rotation"][b].double(), -1).amax(-1)
        assert float(out["signals", "confidence", "rotation"][b]) == pytest.approx(
            float(rot.prod()), rel=1e-5
        )
        grip = torch.softmax(td["logits", "gripper"][b].double(), -1).max()
        assert float(out["signals", "confidence", "gripper"][b]) == pytest.approx(
            float(grip), rel=1e-6
        )
        d = td["action_index", "translation"][b] - td["action_index", "greedy_translation"][b]
        moved = math.sqrt(float((d.double() ** 2).sum()))
        assert float(out["signals", "moved_voxels"][b]) == pytest.approx(moved, abs=1e-6)
        assert float(out["signals", "moved_cm"][b]) == pytest.approx(moved * 60.0 / v, rel=1e-6)
    assert out["signals", "confidence", "translation"].equal(out["signals", "max_prob"])


def test_signals_without_scaled_logits_are_nan_and_partial_heads():
    out = UncertaintySignals()(_td())
    assert out["signals", "calibrated", "max_prob"].isnan().all()
    assert out["signals", "calibrated", "confidence", "gripper"].isnan().all()
    assert not out["signals", "max_prob"].isnan().any()
    td = _td(scaled_t=2.0)
    del td["scaled_logits", "rotation"]  # a scaler that scaled only some heads
    out = UncertaintySignals()(td)
    assert out["signals", "calibrated", "confidence", "rotation"].isnan().all()
    assert not out["signals", "calibrated", "confidence", "gripper"].isnan().any()


def test_uniform_heatmap_hand_values():
    td = _td(batch=1, v=4)
    td["logits", "translation"] = torch.zeros(1, 4, 4, 4)
    out = UncertaintySignals()(td)
    assert float(out["signals", "max_prob"]) == pytest.approx(1 / 64)
    assert float(out["signals", "entropy"]) == pytest.approx(math.log(64), rel=1e-6)


def test_greedy_with_scaler_changes_no_action():
    torch.manual_seed(0)
    cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1)
    actor = VoxelActor.from_config(cfg)
    obs = random_observation(["PickCube-v1"], ["pick the cube"], points=500, seed=1)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 3.0})
    plain = make_policy(actor, "greedy")(obs.clone())
    with_t = make_policy(actor, "greedy", scaler=scaler)(obs.clone())
    assert plain["action"].equal(with_t["action"])
    assert plain["signals", "calibrated", "max_prob"].isnan().all()
    assert with_t["signals", "calibrated", "max_prob"] < with_t["signals", "max_prob"]
    assert with_t["signals", "max_prob"].equal(plain["signals", "max_prob"])


def test_distractor_signals_against_a_loop_over_points():
    from uatorchrl.modules.signals import distractor_signals

    g = torch.Generator().manual_seed(3)
    grid, bounds = 8, torch.tensor([[-0.2, -0.2, 0.0, 0.2, 0.2, 0.4]] * 5)
    xyz = torch.rand(5, 200, 3, generator=g) * 0.4 + torch.tensor([-0.2, -0.2, 0.0])
    label = torch.randint(0, 3, (5, 200), generator=g, dtype=torch.uint8)
    label[3] = torch.where(label[3] == 2, 0, label[3])  # no distractor seen
    label[4] = torch.where(label[4] == 1, 2, label[4])  # no task object seen
    voxel = torch.randint(0, grid, (5, 3), generator=g)
    out = distractor_signals(voxel, xyz, label, bounds, grid)
    size = 0.4 / grid
    for b in range(5):
        c = [-0.2 + (int(voxel[b, 0]) + 0.5) * size, -0.2 + (int(voxel[b, 1]) + 0.5) * size,
             (int(voxel[b, 2]) + 0.5) * size]  # fmt: skip
        d = {1: math.inf, 2: math.inf}
        for p, lab in zip(xyz[b].tolist(), label[b].tolist()):
            if lab:
                d[lab] = min(d[lab], 100 * math.dist(p, c))
        for key, lab in (("distractor_cm", 2), ("task_cm", 1)):
            got = float(out[key][b])
            assert math.isnan(got) if d[lab] == math.inf else got == pytest.approx(d[lab], rel=1e-5)
        on = d[2] <= 100 * size * math.sqrt(3) and not d[1] <= d[2]
        assert float(out["on_distractor"][b]) == float(on)
    assert math.isnan(float(out["distractor_cm"][3])) and float(out["on_distractor"][3]) == 0.0
    assert math.isnan(float(out["task_cm"][4]))


def test_signals_add_the_distractor_columns_only_when_the_cloud_is_labelled():
    td = _td()
    plain = UncertaintySignals()(td.clone())

    def names(td):
        return {k if isinstance(k, str) else "/".join(k) for k in td["signals"].keys(True, True)}

    assert not any("distractor" in k for k in names(plain))
    g = torch.Generator().manual_seed(4)
    td.set(("observation", "point_cloud", "xyz"), torch.rand(3, 50, 3, generator=g) * 0.6 - 0.3)
    td.set(("observation", "point_cloud", "label"), torch.full((3, 50), 2, dtype=torch.uint8))
    out = UncertaintySignals()(td)
    for voxel in ("argmax", "chosen"):
        want = {f"{voxel}_distractor_cm", f"{voxel}_task_cm", f"{voxel}_on_distractor"}
        assert want <= names(out)
    assert torch.isnan(out["signals", "argmax_task_cm"]).all()  # no task object labelled


# ----------------------------------------------------------------------------------------
# The heatmaps' shape beyond the max
# ----------------------------------------------------------------------------------------
def _flood_fill_modes(logits: torch.Tensor, threshold: float, connectivity: int) -> dict:
    """The brute-force reference: a breadth-first flood fill over python lists, the
    neighbourhood written out by hand (faces: one axis differs by 1; edges: up to two; corners:
    up to three), probabilities from math.exp in float64."""
    X, Y, Z = logits.shape
    vals = logits.double().tolist()
    top = max(v for plane in vals for row in plane for v in row)
    w = {
        (x, y, z): math.exp(vals[x][y][z] - top)
        for x in range(X)
        for y in range(Y)
        for z in range(Z)
    }
    total = sum(w.values())
    p = {k: v / total for k, v in w.items()}
    keep = {k for k in p if vals[k[0]][k[1]][k[2]] - top >= math.log(threshold)}
    steps = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
             if 0 < abs(a) + abs(b) + abs(c) <= {6: 1, 18: 2, 26: 3}[connectivity]]  # fmt: skip
    regions, seen = [], set()
    for start in sorted(keep):
        if start in seen:
            continue
        seen.add(start)
        queue, members = [start], []
        while queue:
            v = queue.pop(0)
            members.append(v)
            for d in steps:
                n = (v[0] + d[0], v[1] + d[1], v[2] + d[2])
                if n in keep and n not in seen:
                    seen.add(n)
                    queue.append(n)
        regions.append(members)
    regions.sort(key=lambda r: -sum(p[v] for v in r))
    out = {"n_modes": len(regions), "first_mass": sum(p[v] for v in regions[0])}
    if len(regions) < 2:
        return {**out, "second_mass": 0.0, "second_ratio": 0.0, "second_voxels": float("nan")}
    peak = [max(r, key=lambda v: (p[v], [-c for c in v])) for r in regions[:2]]
    return {
        **out,
        "second_mass": sum(p[v] for v in regions[1]),
        "second_ratio": p[peak[1]] / max(p.values()),
        "second_voxels": math.dist(peak[0], peak[1]),
    }


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_heatmap_modes_against_a_flood_fill(connectivity):
    from uatorchrl.modules.signals import heatmap_modes

    g = torch.Generator().manual_seed(connectivity)
    grids = 4 * torch.randn(12, 6, 6, 6, generator=g)  # several modes at 0.1 of the peak
    grids[0] = -30.0
    grids[0, 2, 2, 2] = 0.0  # one mode
    got = heatmap_modes(grids.reshape(3, 4, 6, 6, 6), threshold=0.1, connectivity=connectivity)
    assert got["n_modes"].shape == (3, 4)
    counts = []
    for i, grid in enumerate(grids):
        want = _flood_fill_modes(grid, 0.1, connectivity)
        counts.append(want["n_modes"])
        for k, v in want.items():
            g_v = float(got[k].reshape(-1)[i])
            if math.isnan(v):
                assert math.isnan(g_v), (i, k)
            else:
                assert g_v == pytest.approx(v, rel=1e-5, abs=1e-6), (i, k, g_v, v)
    assert 1 in counts and max(counts) >= 3  # the grids do cover one and several modes

    # by hand: a sharp peak (logit 1) and a lower plateau of 8 voxels (logit 0) with more mass:
    # the plateau is the first mode, the peak the second, 4 voxels from the plateau's first voxel
    grid = torch.full((8, 8, 8), -30.0)
    grid[0, 0, 0] = 1.0
    grid[4:6, 4:6, 4:6] = 0.0
    got = heatmap_modes(grid)
    z = math.e + 8  # the normaliser, up to e**-31 terms
    assert float(got["first_mass"]) == pytest.approx(8 / z)
    assert float(got["second_mass"]) == pytest.approx(math.e / z)
    assert float(got["second_ratio"]) == pytest.approx(1.0)  # the second holds the peak
    assert float(got["second_voxels"]) == pytest.approx(math.dist((4, 4, 4), (0, 0, 0)))


def test_head_shape_against_scipy_and_hand_values():
    from uatorchrl.modules.signals import head_shape

    g = torch.Generator().manual_seed(3)
    rot = torch.randn(5, 3, 8, generator=g)
    got = head_shape("rotation", rot)
    p = torch.softmax(rot.double(), -1).numpy()
    want_h = [sum(scipy_entropy(p[b, a]) for a in range(3)) for b in range(5)]
    assert got["entropy"].tolist() == pytest.approx(want_h, rel=1e-5)
    srt = np.sort(p, -1)
    want_m = [min(srt[b, a, -1] - srt[b, a, -2] for a in range(3)) for b in range(5)]
    assert got["margin"].tolist() == pytest.approx(want_m, abs=1e-6)
    # a gripper at p = (0.8, 0.2): margin 0.6, entropy -0.8 ln 0.8 - 0.2 ln 0.2
    grip = head_shape("gripper", torch.tensor([[math.log(4.0), 0.0]]))
    assert float(grip["margin"]) == pytest.approx(0.6, abs=1e-6)
    assert float(grip["entropy"]) == pytest.approx(-0.8 * math.log(0.8) - 0.2 * math.log(0.2))


def test_shape_signals_are_opt_in_and_in_centimetres():
    from uatorchrl.modules.signals import heatmap_modes

    td = _td(batch=2)
    plain = UncertaintySignals()(td.clone())
    assert ("signals", "n_modes") not in plain.keys(True)
    out = UncertaintySignals(shape=True)(td.clone())
    modes = heatmap_modes(td["logits", "translation"])
    assert torch.equal(out["signals", "n_modes"], modes["n_modes"])
    voxel_cm = 60.0 / 6  # the scene is 60 cm wide on 6 voxels
    want = modes["second_voxels"] * voxel_cm
    assert torch.allclose(out["signals", "second_cm"], want, equal_nan=True)
    for h in ("rotation", "gripper", "collision"):
        assert ("signals", "margin", h) in out.keys(True)
        assert ("signals", "head_entropy", h) in out.keys(True)
    # the default columns are unchanged by the option
    for k in plain["signals"].keys(True, True):
        assert torch.allclose(plain["signals", k], out["signals", k], equal_nan=True), k
    with pytest.raises(ValueError, match="threshold must be in"):
        UncertaintySignals(shape=True, mode_threshold=0.0)
    with pytest.raises(ValueError, match="connectivity must be 6, 18 or 26"):
        UncertaintySignals(shape=True, mode_connectivity=8)
