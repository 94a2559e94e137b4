"""Voxelizer against a brute-force per-point loop."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from uatorchrl.modules.voxelizer import Voxelizer, voxelize


def brute_force(xyz, rgb, valid, bounds, V):
    """Loop over points: accumulate per voxel, then average (PerAct's 10 channels)."""
    lo, hi = bounds[:3].tolist(), bounds[3:].tolist()
    grid = torch.zeros(10, V, V, V)
    acc: dict[tuple[int, int, int], list] = {}
    for p, c, ok in zip(xyz.tolist(), rgb.tolist(), valid.tolist()):
        if not ok:
            continue
        ijk = []
        for a in range(3):
            u = (p[a] - lo[a]) / (hi[a] - lo[a]) * V
            ijk.append(int(u // 1))
        if not all(0 <= i < V for i in ijk):
            continue
        acc.setdefault(tuple(ijk), []).append(p + [2 * x / 255 - 1 for x in c])
    for (i, j, k), pts in acc.items():
        for ch in range(6):
            grid[ch, i, j, k] = sum(q[ch] for q in pts) / len(pts)
        grid[9, i, j, k] = 1.0
    for i in range(V):
        for j in range(V):
            for k in range(V):
                grid[6:9, i, j, k] = torch.tensor([i, j, k]) / (V - 1)
    return grid


@pytest.mark.parametrize("seed", range(4))
def test_voxelize_equals_brute_force(seed):
    g = torch.Generator().manual_seed(seed)
    B, N, V = 2, 300, 6
    bounds = torch.tensor([-0.3, -0.2, 0.0, 0.3, 0.4, 0.5])
    xyz = torch.rand(B, N, 3, generator=g) * 0.9 - 0.3  # some points fall outside the box
    xyz[..., 2] += 0.25
    rgb = torch.randint(0, 256, (B, N, 3), generator=g, dtype=torch.uint8)
    valid = torch.rand(B, N, generator=g) > 0.2
    grid = voxelize(xyz, rgb, valid, bounds, V)
    for b in range(B):
        ref = brute_force(xyz[b], rgb[b], valid[b], bounds, V)
        torch.testing.assert_close(grid[b], ref, atol=1e-5, rtol=1e-5)


def test_per_sample_bounds_and_module():
    xyz = torch.tensor([[[0.5, 0.5, 0.5]], [[1.5, 1.5, 1.5]]])
    rgb = torch.zeros(2, 1, 3, dtype=torch.uint8)
    bounds = torch.tensor([[0.0, 0, 0, 1, 1, 1], [1.0, 1, 1, 2, 2, 2]])
    td = TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": xyz,
                    "rgb": rgb,
                    "valid": torch.ones(2, 1, dtype=torch.bool),
                },
                "scene_bounds": bounds,
            }
        },
        batch_size=[2],
    )
    grid = Voxelizer(voxels=4)(td)["voxel_grid"]
    assert grid.shape == (2, 10, 4, 4, 4)
    assert grid[0, 9, 2, 2, 2] == 1 and grid[1, 9, 2, 2, 2] == 1 and grid[:, 9].sum() == 2
    fixed = Voxelizer(voxels=4, bounds=(0.0, 0, 0, 1, 1, 1))(td.clone())["voxel_grid"]
    assert fixed[1, 9].sum() == 0  # the second cloud is outside the fixed box


def test_voxelize_errors():
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        voxelize(torch.zeros(5, 3), torch.zeros(5, 3), None, torch.zeros(6), 4)
    with pytest.raises(ValueError, match="min < max"):
        voxelize(
            torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), None, torch.tensor([0.0, 0, 0, 1, 0, 1]), 4
        )
