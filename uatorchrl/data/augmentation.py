"""PerAct's SE(3) augmentation of a keyframe's point cloud and target action, together.

For every keyframe a random yaw about the world z axis through the scene-box centre (a multiple
of ``yaw_step_deg`` within ``±max_yaw_deg``) and a random translation (uniform, up to
``±translation_fraction`` of the box size per axis) are drawn and applied to the valid points'
xyz and to the target action: its position is moved like a point, its quaternion is rotated by
the same yaw (``q' = q_yaw * q``, world frame). A draw that moves the target position out of
the scene bounds is re-drawn, up to ``max_tries`` times; a keyframe without an in-bounds draw
is returned unchanged (as PerAct's augmentation does after its retries). Labels are re-discretised afterwards by
:func:`~uatorchrl.modules.decoder.encode_action`.

Action layout: ``[x, y, z, qw, qx, qy, qz, gripper_open, ignore_collisions]``.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> xyz = torch.rand(2, 100, 3)
    >>> action = torch.tensor([[0.5, 0.5, 0.5, 1.0, 0, 0, 0, 1, 0]]).expand(2, 9)
    >>> out = se3_augment(xyz, None, action, torch.tensor([0.0, 0, 0, 1, 1, 1]), g)
    >>> out.xyz.shape, out.action.shape, bool((out.action[:, :3] <= 1).all())
    (torch.Size([2, 100, 3]), torch.Size([2, 9]), True)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from tensordict import TensorDictBase

__all__ = ["AugmentationResult", "augment_keyframes", "quat_multiply", "se3_augment", "yaw_matrix"]

XYZ_KEY = ("observation", "point_cloud", "xyz")
VALID_KEY = ("observation", "point_cloud", "valid")
BOUNDS_KEY = ("observation", "scene_bounds")


class AugmentationResult(NamedTuple):
    """Output of :func:`se3_augment`.

    Attributes:
        xyz: ``[B, N, 3]`` transformed points (invalid points untouched).
        action: ``[B, 9]`` transformed actions.
        yaw: ``[B]`` applied yaw in radians (0 where the keyframe was left unchanged).
        shift: ``[B, 3]`` applied translation (0 where left unchanged).
        applied: ``[B]`` bool, whether an in-bounds draw was found and applied.
    """

    xyz: torch.Tensor
    action: torch.Tensor
    yaw: torch.Tensor
    shift: torch.Tensor
    applied: torch.Tensor


def yaw_matrix(yaw: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[*B, 3, 3]`` about z for angles ``yaw [*B]`` (radians)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*yaw.shape, 3, 3)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of ``[..., 4]`` quaternions in ``(w, x, y, z)`` order."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def _transform_points(
    p: torch.Tensor, yaw: torch.Tensor, shift: torch.Tensor, centre: torch.Tensor
) -> torch.Tensor:
    """``R(yaw) (p - centre) + centre + shift`` for ``p [B, N, 3]``, per-keyframe parameters."""
    rot = yaw_matrix(yaw).to(p.dtype)  # [B, 3, 3]
    c = centre.to(p.dtype)[:, None]
    return (p - c) @ rot.transpose(-1, -2) + c + shift.to(p.dtype)[:, None]


def se3_augment(
    xyz: torch.Tensor,
    valid: torch.Tensor | None,
    action: torch.Tensor,
    bounds: torch.Tensor,
    generator: torch.Generator | None = None,
    *,
    translation_fraction: float = 0.125,
    max_yaw_deg: float = 45.0,
    yaw_step_deg: float = 5.0,
    max_tries: int = 10,
) -> AugmentationResult:
    """Apply one random PerAct SE(3) augmentation per keyframe to points and target action.

    Args:
        xyz: ``[B, N, 3]`` world-frame points.
        valid: ``[B, N]`` bool mask of the points to move, or ``None`` (all).
        action: ``[B, 9]`` target actions ``[pos(3), quat wxyz(4), gripper, collision]``.
        bounds: ``[B, 6]`` or ``[6]`` scene bounds ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        generator: the random source (CPU generator); ``None`` uses torch's global one.
        translation_fraction: largest shift per axis, as a fraction of the box size.
        max_yaw_deg: largest yaw magnitude, degrees.
        yaw_step_deg: yaw resolution, degrees (the yaw is ``k * yaw_step_deg``, ``k`` integer).
        max_tries: draws per keyframe before leaving it unchanged.

    Returns:
        An :class:`AugmentationResult`; its ``xyz`` / ``action`` are new tensors.

    Raises:
        ValueError: badly shaped inputs or negative magnitudes.
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be [B, N, 3], got {tuple(xyz.shape)}")
    b = xyz.shape[0]
    if tuple(action.shape) != (b, 9):
        raise ValueError(f"action must be [{b}, 9] (one per keyframe), got {tuple(action.shape)}")
    if translation_fraction < 0 or max_yaw_deg < 0 or max_tries < 1:
        raise ValueError(
            "translation_fraction and max_yaw_deg must be >= 0 and max_tries >= 1, got "
            f"{translation_fraction}, {max_yaw_deg}, {max_tries}"
        )
    if max_yaw_deg > 0 and yaw_step_deg <= 0:
        raise ValueError(f"yaw_step_deg must be > 0, got {yaw_step_deg}")
    bounds = torch.as_tensor(bounds, dtype=torch.float64).reshape(-1, 6).expand(b, 6).cpu()
    lo, hi = bounds[:, :3], bounds[:, 3:]
    size, centre = hi - lo, (lo + hi) / 2
    pos = action[:, :3].detach().double().cpu()
    n_steps = int(math.floor(max_yaw_deg / yaw_step_deg + 1e-9)) if max_yaw_deg > 0 else 0

    yaw = torch.zeros(b, dtype=torch.float64)
    shift = torch.zeros(b, 3, dtype=torch.float64)
    applied = torch.zeros(b, dtype=torch.bool)
    for _ in range(max_tries):
        todo = (~applied).nonzero().flatten()
        if not len(todo):
            break
        k = torch.randint(-n_steps, n_steps + 1, (len(todo),), generator=generator)
        y = k.double() * math.radians(yaw_step_deg)
        u = torch.rand(len(todo), 3, generator=generator, dtype=torch.float64) * 2 - 1
        t = u * translation_fraction * size[todo]
        new = _transform_points(pos[todo, None], y, t, centre[todo])[:, 0]
        ok = ((new >= lo[todo]) & (new <= hi[todo])).all(-1)
        idx = todo[ok]
        yaw[idx], shift[idx], applied[idx] = y[ok], t[ok], True

    dev = xyz.device
    moved = _transform_points(xyz, yaw.to(dev), shift.to(dev), centre.to(dev))
    if valid is not None:
        moved = torch.where(valid.bool()[..., None], moved, xyz)
    out_action = action.clone()
    new_pos = _transform_points(pos[:, None], yaw, shift, centre)[:, 0]
    half = yaw / 2
    q_yaw = torch.stack([torch.cos(half), 0 * half, 0 * half, torch.sin(half)], -1)
    q = quat_multiply(q_yaw, action[:, 3:7].detach().double().cpu())
    out_action[:, :3] = new_pos.to(action)
    out_action[:, 3:7] = q.to(action)
    return AugmentationResult(moved, out_action, yaw.float(), shift.float(), applied)


def augment_keyframes(
    keyframes: TensorDictBase, generator: torch.Generator | None = None, **kwargs
) -> TensorDictBase:
    """:func:`se3_augment` applied to a ``[B]`` batch of demo keyframes (a new TensorDict).

    Reads and rewrites ``("observation", "point_cloud", "xyz")`` and ``"action"``; reads
    ``("observation", "point_cloud", "valid")`` (if present) and ``("observation",
    "scene_bounds")``. Other entries are shared with the input.

    Args:
        keyframes: ``[B]`` keyframes as :func:`~uatorchrl.data.demos.load_demos` returns them.
        generator: the random source.
        **kwargs: magnitudes, see :func:`se3_augment`.

    Returns:
        A shallow copy of ``keyframes`` with the transformed points and actions.
    """
    keys = keyframes.keys(include_nested=True)
    valid = keyframes.get(VALID_KEY) if VALID_KEY in keys else None
    res = se3_augment(
        keyframes.get(XYZ_KEY),
        valid,
        keyframes.get("action"),
        keyframes.get(BOUNDS_KEY),
        generator,
        **kwargs,
    )
    out = keyframes.copy()
    out.set(XYZ_KEY, res.xyz)
    out.set("action", res.action)
    return out
