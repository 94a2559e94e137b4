"""Point cloud -> PerAct voxel grid, as a TensorDict module.

PerAct scatters the merged world-frame point cloud into a ``V^3`` grid over the scene bounds and
gives every voxel 10 channels: the mean xyz of its points (3), their mean rgb scaled to [-1, 1]
(3), the voxel's own index normalised to [0, 1] (3, for every voxel, occupied or not) and an
occupancy flag (1). Points outside the bounds, and points flagged invalid, are dropped.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

VOXEL_CHANNELS = 10


def voxelize(
    xyz: torch.Tensor,
    rgb: torch.Tensor,
    valid: torch.Tensor | None,
    bounds: torch.Tensor,
    voxels: int,
) -> torch.Tensor:
    """Scatter-mean a batch of point clouds into PerAct voxel grids.

    Args:
        xyz: ``[B, N, 3]`` world-frame points.
        rgb: ``[B, N, 3]`` colours, uint8 (0-255) or float in [0, 1].
        valid: ``[B, N]`` bool mask, or ``None`` (all valid).
        bounds: ``[B, 6]`` or ``[6]``: ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        voxels: ``V``, voxels per axis.

    Returns:
        ``[B, 10, V, V, V]`` float32: mean xyz, mean rgb in [-1, 1], index / (V - 1), occupancy.
        Voxel ``[i, j, k]`` spans ``lo + [i, i + 1) * (hi - lo) / V`` on x (and likewise y, z).

    Examples:
        >>> xyz = torch.tensor([[[0.05, 0.05, 0.05], [0.06, 0.04, 0.05], [0.95, 0.95, 0.95]]])
        >>> rgb = torch.tensor([[[255, 0, 0], [255, 255, 0], [0, 0, 255]]], dtype=torch.uint8)
        >>> grid = voxelize(xyz, rgb, None, torch.tensor([0.0, 0, 0, 1, 1, 1]), 10)
        >>> grid.shape, grid[0, 9].sum().item(), grid[0, 3:6, 0, 0, 0].tolist()
        (torch.Size([1, 10, 10, 10, 10]), 2.0, [1.0, 0.0, -1.0])
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be [B, N, 3], got {tuple(xyz.shape)}")
    if rgb.shape != xyz.shape:
        raise ValueError(f"rgb must match xyz {tuple(xyz.shape)}, got {tuple(rgb.shape)}")
    if voxels < 1:
        raise ValueError(f"voxels must be >= 1, got {voxels}")
    b, n, _ = xyz.shape
    device = xyz.device
    bounds = torch.as_tensor(bounds, dtype=torch.float32, device=device).reshape(-1, 6)
    bounds = bounds.expand(b, 6)
    lo, hi = bounds[:, None, :3], bounds[:, None, 3:]
    if not bool((hi > lo).all()):
        raise ValueError(f"scene bounds need min < max on every axis, got {bounds.tolist()}")
    xyz = xyz.float()
    colour = rgb.float() / 255.0 if not rgb.dtype.is_floating_point else rgb.float()
    idx = torch.floor((xyz - lo) / (hi - lo) * voxels).long()
    keep = ((idx >= 0) & (idx < voxels)).all(-1) & torch.isfinite(xyz).all(-1)
    if valid is not None:
        keep &= valid.bool()
    v3 = voxels**3
    flat = (idx[..., 0] * voxels + idx[..., 1]) * voxels + idx[..., 2]
    flat = flat + torch.arange(b, device=device)[:, None] * v3
    flat, feats = flat[keep], torch.cat([xyz, colour * 2.0 - 1.0], -1)[keep]
    counts = torch.zeros(b * v3, device=device).index_add_(
        0, flat, torch.ones_like(flat, dtype=torch.float32)
    )
    sums = torch.zeros(b * v3, 6, device=device).index_add_(0, flat, feats)
    mean = sums / counts.clamp(min=1.0)[:, None]
    ax = torch.arange(voxels, device=device, dtype=torch.float32) / max(voxels - 1, 1)
    index = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), 0)  # [3, V, V, V]
    grid = torch.empty(b, VOXEL_CHANNELS, voxels, voxels, voxels, device=device)
    grid[:, :6] = mean.reshape(b, voxels, voxels, voxels, 6).permute(0, 4, 1, 2, 3)
    grid[:, 6:9] = index
    grid[:, 9] = (counts > 0).float().reshape(b, voxels, voxels, voxels)
    return grid


class Voxelizer(TensorDictModuleBase):
    """Reads the env's point cloud and scene bounds, writes ``"voxel_grid"`` ``[*B, 10, V, V, V]``.

    Args:
        voxels: ``V`` (PerAct: 100).
        bounds: a fixed ``(xmin, ymin, zmin, xmax, ymax, zmax)``; ``None`` reads them per sample
            from ``("observation", "scene_bounds")`` (multi-task: each task has its own box).
        prefix: where the point cloud lives.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"point_cloud": {
        ...     "xyz": torch.rand(2, 500, 3), "rgb": torch.randint(0, 255, (2, 500, 3), dtype=torch.uint8),
        ...     "valid": torch.ones(2, 500, dtype=torch.bool)},
        ...     "scene_bounds": torch.tensor([0.0, 0, 0, 1, 1, 1]).expand(2, 6)}}, batch_size=[2])
        >>> Voxelizer(voxels=16)(td)["voxel_grid"].shape
        torch.Size([2, 10, 16, 16, 16])
    """

    def __init__(
        self,
        voxels: int = 100,
        bounds: tuple[float, float, float, float, float, float] | None = None,
        prefix: NestedKey = ("observation", "point_cloud"),
        out_key: NestedKey = "voxel_grid",
    ) -> None:
        super().__init__()
        self.voxels = int(voxels)
        self.bounds = None if bounds is None else torch.tensor(bounds, dtype=torch.float32)
        prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        self.in_keys = [prefix + ("xyz",), prefix + ("rgb",), prefix + ("valid",)]
        if bounds is None:
            self.in_keys.append(("observation", "scene_bounds"))
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        xyz, rgb, valid = (tensordict.get(k) for k in self.in_keys[:3])
        batch = xyz.shape[:-2]
        bounds = self.bounds if self.bounds is not None else tensordict.get(self.in_keys[3])
        bounds = torch.as_tensor(bounds).reshape(-1, 6)

        def flat(t: torch.Tensor) -> torch.Tensor:  # [*B, ...] -> [prod(B) or 1, ...]
            return t.reshape(-1, *t.shape[len(batch) :]) if batch else t.unsqueeze(0)

        grid = voxelize(flat(xyz), flat(rgb), flat(valid), bounds, self.voxels)
        tensordict.set(self.out_keys[0], grid.reshape(*batch, *grid.shape[1:]))
        return tensordict
