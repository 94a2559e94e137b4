"""The four output heads of a PerAct-style voxel actor, and the key names the library uses.

A voxel actor writes one tensor of raw logits per head under ``("logits", head)``:

=============== ===================== ====================== ==========================
head            logits shape          target (label) shape   one categorical over
=============== ===================== ====================== ==========================
``translation`` ``[*B, V, V, V]``     ``[*B, 3]`` (or flat   the ``V**3`` voxels
                                      ``[*B]``)
``rotation``    ``[*B, 3, R]``        ``[*B, 3]``            ``R`` bins, once per euler axis
``gripper``     ``[*B, 2]``           ``[*B]``               open / closed
``collision``   ``[*B, 2]``           ``[*B]``               ignore-collisions off / on
=============== ===================== ====================== ==========================

The translation grid's dims ``(-3, -2, -1)`` are the voxel axes ``(x, y, z)``; a voxel index
``[i, j, k]`` addresses ``logits[..., i, j, k]``. Temperature-scaled logits go to
``("scaled_logits", head)``, the task name (a string) to ``"task"`` and labels to
``("target", head)``.

Examples:
    >>> import torch
    >>> from uatorchrl.heads import flatten_head
    >>> logits, target = flatten_head("rotation", torch.zeros(4, 3, 72), torch.zeros(4, 3, dtype=torch.long))
    >>> logits.shape, target.shape
    (torch.Size([12, 72]), torch.Size([12]))
"""

from __future__ import annotations

import torch

HEADS: tuple[str, ...] = ("translation", "rotation", "gripper", "collision")
"""Head names, in the order the library iterates them."""

EVENT_DIMS: dict[str, int] = {"translation": 3, "rotation": 1, "gripper": 1, "collision": 1}
"""How many trailing dims of a head's logits form one categorical distribution."""

SUB_DISTRIBUTIONS: dict[str, int] = {"translation": 1, "rotation": 3, "gripper": 1, "collision": 1}
"""How many independent categoricals a head holds per sample (rotation: one per euler axis)."""

LOGITS_KEY = "logits"
SCALED_LOGITS_KEY = "scaled_logits"
TARGET_KEY = "target"
TASK_KEY = "task"


def check_head(head: str) -> None:
    """Raise a clear error for an unknown head name."""
    if head not in EVENT_DIMS:
        raise ValueError(f"unknown head {head!r}; the heads are {HEADS}")


def select_heads(logit_keys, target_keys, heads=None, purpose: str = "use") -> list[str]:
    """The heads to work on, in :data:`HEADS` order, with clear errors for mismatched inputs.

    With ``heads=None`` every head with logits is used and logits and labels must name the same
    heads; otherwise the requested heads must be present in both.

    Examples:
        >>> select_heads(["gripper", "translation"], ["translation", "gripper"])
        ['translation', 'gripper']
    """
    logit_keys, target_keys = list(logit_keys), list(target_keys)
    for k in logit_keys + target_keys:
        if not isinstance(k, str):
            raise ValueError(f"head names must be strings, got key {k!r}; use one of {HEADS}")
        check_head(k)
    if heads is None:
        unlabelled = [k for k in logit_keys if k not in target_keys]
        orphans = [k for k in target_keys if k not in logit_keys]
        if unlabelled or orphans:
            raise ValueError(
                f"logits and target must hold the same heads, got {sorted(logit_keys)} and "
                f"{sorted(target_keys)}"
                + (f"; no target for head(s) {unlabelled}" if unlabelled else "")
                + (
                    f"; target has labels for head(s) {orphans} but logits has no entry for them"
                    if orphans
                    else ""
                )
                + "; pass the missing entries, or pick a common subset with heads=..."
            )
        wanted = set(logit_keys)
    else:
        heads = [heads] if isinstance(heads, str) else list(heads)
        for h in heads:
            check_head(h)
            for where, keys in (("logits", logit_keys), ("target", target_keys)):
                if h not in keys:
                    raise ValueError(
                        f"head {h!r} was requested but {where} has no entry for it: {h!r} is "
                        f"not in {where} (keys {sorted(keys)})"
                    )
        wanted = set(heads)
    chosen = [h for h in HEADS if h in wanted]
    if not chosen:
        raise ValueError(
            f"no heads to {purpose}; pass logits and targets for at least one of {HEADS}"
        )
    return chosen


def flat_translation_index(index: torch.Tensor, grid_shape: tuple[int, int, int]) -> torch.Tensor:
    """Voxel index ``[..., 3]`` -> flat index ``[...]`` into a C-ordered ``grid_shape`` grid."""
    vx, vy, vz = grid_shape
    index = index.long()
    return (index[..., 0] * vy + index[..., 1]) * vz + index[..., 2]


def unflatten_translation_index(
    flat: torch.Tensor, grid_shape: tuple[int, int, int]
) -> torch.Tensor:
    """Flat index ``[...]`` -> voxel index ``[..., 3]`` (inverse of :func:`flat_translation_index`)."""
    _, vy, vz = grid_shape
    flat = flat.long()
    return torch.stack((flat // (vy * vz), (flat // vz) % vy, flat % vz), dim=-1)


def flatten_head(head: str, logits: torch.Tensor, target: torch.Tensor | None = None):
    """Reshape one head's logits (and labels) to ``[M, C]`` rows of one categorical each.

    Rows are ordered sample-major: a sample's ``SUB_DISTRIBUTIONS[head]`` rows are contiguous.

    Args:
        head: one of :data:`HEADS`.
        logits: the head's logits, shaped as in the module docstring.
        target: the head's labels, or ``None``.

    Returns:
        ``(logits [M, C], target [M] or None)``.

    Raises:
        ValueError: unknown head, a logits/target shape mismatch, or a target out of range.
    """
    check_head(head)
    ev = EVENT_DIMS[head]
    if logits.dim() < ev + (1 if head == "rotation" else 0):
        raise ValueError(f"{head} logits must be shaped {_SHAPES[head]}, got {tuple(logits.shape)}")
    if head == "translation":
        grid = tuple(logits.shape[-3:])
        batch = logits.shape[:-3]
        flat_logits = logits.reshape(-1, grid[0] * grid[1] * grid[2])
    elif head == "rotation":
        if logits.shape[-2] != 3:
            raise ValueError(
                f"rotation logits must be shaped [*B, 3, R] (one row per euler axis), got {tuple(logits.shape)}"
            )
        batch = logits.shape[:-2]
        flat_logits = logits.reshape(-1, logits.shape[-1])
    else:
        if logits.shape[-1] != 2:
            raise ValueError(f"{head} logits must be shaped [*B, 2], got {tuple(logits.shape)}")
        batch = logits.shape[:-1]
        flat_logits = logits.reshape(-1, 2)
    if target is None:
        return flat_logits, None

    target = torch.as_tensor(target)
    if target.dtype.is_floating_point or target.dtype == torch.bool:
        if target.dtype.is_floating_point and not torch.equal(target, target.round()):
            raise ValueError(
                f"{head} target must hold integer class indices, got {target.dtype} values"
            )
        target = target.long()
    if head == "translation":
        if tuple(target.shape) == tuple(batch) + (3,):
            for axis in range(3):
                _check_range(head, target[..., axis], grid[axis], f"voxel axis {axis}")
            flat_target = flat_translation_index(target, grid).reshape(-1)
        elif tuple(target.shape) == tuple(batch):
            _check_range(head, target, grid[0] * grid[1] * grid[2], "flat voxel index")
            flat_target = target.reshape(-1)
        else:
            raise ValueError(
                f"translation target must be shaped {tuple(batch) + (3,)} (voxel index) or "
                f"{tuple(batch)} (flat index) for logits {tuple(logits.shape)}, got {tuple(target.shape)}"
            )
    else:
        expected = tuple(batch) + ((3,) if head == "rotation" else ())
        if tuple(target.shape) != expected:
            raise ValueError(
                f"{head} target must be shaped {expected} for logits {tuple(logits.shape)}, "
                f"got {tuple(target.shape)}"
            )
        _check_range(head, target, flat_logits.shape[-1], "class index")
        flat_target = target.reshape(-1)
    return flat_logits, flat_target.long()


_SHAPES = {
    "translation": "[*B, V, V, V]",
    "rotation": "[*B, 3, R]",
    "gripper": "[*B, 2]",
    "collision": "[*B, 2]",
}


def _check_range(head: str, target: torch.Tensor, n: int, what: str) -> None:
    if target.numel() and (int(target.min()) < 0 or int(target.max()) >= n):
        raise ValueError(
            f"{head} target out of range: {what} must lie in [0, {n - 1}], "
            f"got values in [{int(target.min())}, {int(target.max())}]"
        )
