"""Behaviour-cloning loss, metrics and batch preparation for the voxel actor (PerAct's recipe).

* :func:`bc_loss`: the sum of the four heads' cross-entropies (rotation: the sum over its three
  euler axes), as PerAct's released training code does.
* :func:`head_metrics`: per-head top-1 accuracy and the translation error in cm (distance
  between the predicted and the target voxel centres).
* :func:`prepare_batch`: demo keyframes -> (actor input, labels): optional SE(3) augmentation
  (:mod:`uatorchrl.data.augmentation`), voxelisation, label encoding of the (augmented) actions.

Examples:
    >>> import torch
    >>> logits = {"translation": torch.zeros(2, 4, 4, 4), "rotation": torch.zeros(2, 3, 8),
    ...           "gripper": torch.zeros(2, 2), "collision": torch.zeros(2, 2)}
    >>> labels = {"translation": torch.zeros(2, 3, dtype=torch.long),
    ...           "rotation": torch.zeros(2, 3, dtype=torch.long),
    ...           "gripper": torch.zeros(2, dtype=torch.long), "collision": torch.ones(2, dtype=torch.long)}
    >>> loss, parts = bc_loss(logits, labels)
    >>> round(loss.item(), 4), round(parts["rotation"].item(), 4)
    (11.7835, 6.2383)
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase

from uatorchrl.data.augmentation import BOUNDS_KEY, VALID_KEY, XYZ_KEY, se3_augment
from uatorchrl.heads import HEADS, LOGITS_KEY, flatten_head, unflatten_translation_index
from uatorchrl.modules.decoder import encode_action

__all__ = [
    "bc_loss",
    "head_metrics",
    "instructions_of",
    "labelled_batches",
    "prepare_batch",
    "split_episodes",
]

PROPRIO_KEY = ("observation", "proprio")
RGB_KEY = ("observation", "point_cloud", "rgb")
INSTRUCTION_KEY = "language_instruction"


def _head_logits(logits: Mapping | TensorDictBase, head: str) -> torch.Tensor:
    """One head's logits from ``{head: tensor}`` or a TensorDict holding ``("logits", head)``."""
    if isinstance(logits, TensorDictBase):
        keys = logits.keys(include_nested=True)
        if (LOGITS_KEY, head) in keys:
            return logits.get((LOGITS_KEY, head))
        if head in keys:
            return logits.get(head)
        raise KeyError(
            f"no logits for head {head!r}: expected key {(LOGITS_KEY, head)} or {head!r}"
        )
    if head not in logits:
        raise KeyError(f"no logits for head {head!r}; got keys {sorted(logits)}")
    return logits[head]


def bc_loss(
    logits: Mapping[str, torch.Tensor] | TensorDictBase, labels: Mapping[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """PerAct's behaviour-cloning loss: the sum of the four heads' mean cross-entropies.

    The rotation head contributes the sum of its three per-axis cross-entropies. Logits are
    cast to float32 (so bf16 autocast logits give a float32 loss).

    Args:
        logits: ``{head: logits}`` or a TensorDict with ``("logits", head)`` entries (shapes
            as in :mod:`uatorchrl.heads`).
        labels: ``{head: labels}`` as :func:`~uatorchrl.modules.decoder.encode_action` gives.

    Returns:
        ``(loss, per_head)``: the scalar total loss (with gradient) and ``{head: loss}``
        (detached).
    """
    total = None
    parts: dict[str, torch.Tensor] = {}
    for head in HEADS:
        lg = _head_logits(logits, head).float()
        target = torch.as_tensor(labels[head]).to(lg.device)
        if head == "rotation":
            flat, tgt = flatten_head(head, lg, target)
            flat, tgt = flat.reshape(-1, 3, flat.shape[-1]), tgt.reshape(-1, 3)
            loss = sum(F.cross_entropy(flat[:, a], tgt[:, a]) for a in range(3))
        else:
            flat, tgt = flatten_head(head, lg, target)
            loss = F.cross_entropy(flat, tgt)
        parts[head] = loss.detach()
        total = loss if total is None else total + loss
    return total, parts


@torch.no_grad()
def head_metrics(
    logits: Mapping[str, torch.Tensor] | TensorDictBase,
    labels: Mapping[str, torch.Tensor],
    bounds: torch.Tensor,
    voxels: int,
) -> dict[str, float]:
    """Per-head top-1 accuracy and the translation error (cm) of a batch.

    Args:
        logits: as for :func:`bc_loss`.
        labels: as for :func:`bc_loss` (translation as a ``[*B, 3]`` voxel index).
        bounds: ``[*B, 6]`` or ``[6]`` scene bounds, metres.
        voxels: the translation grid's ``V``.

    Returns:
        ``translation_acc`` (exact voxel), ``translation_error_cm`` (mean distance between the
        argmax voxel's centre and the target voxel's centre), ``rotation_acc`` (all three axes
        right), ``rotation_axis_acc`` (mean over axes), ``gripper_acc``, ``collision_acc``.
    """
    out: dict[str, float] = {}
    lt = _head_logits(logits, "translation").float()
    grid = tuple(lt.shape[-3:])
    flat, tgt = flatten_head(
        "translation", lt, torch.as_tensor(labels["translation"]).to(lt.device)
    )
    pred_idx = unflatten_translation_index(flat.argmax(-1), grid)
    tgt_idx = unflatten_translation_index(tgt, grid)
    b = torch.as_tensor(bounds, dtype=torch.float32, device=lt.device).reshape(-1, 6)
    b = b.expand(pred_idx.shape[0], 6)
    vsize = (b[:, 3:] - b[:, :3]) / voxels
    err = ((pred_idx - tgt_idx).float() * vsize).norm(dim=-1) * 100.0
    out["translation_acc"] = (flat.argmax(-1) == tgt).float().mean().item()
    out["translation_error_cm"] = err.mean().item()
    lr = _head_logits(logits, "rotation").float()
    flat, tgt = flatten_head("rotation", lr, torch.as_tensor(labels["rotation"]).to(lr.device))
    right = (flat.argmax(-1) == tgt).reshape(-1, 3)
    out["rotation_acc"] = right.all(-1).float().mean().item()
    out["rotation_axis_acc"] = right.float().mean().item()
    for head in ("gripper", "collision"):
        lg = _head_logits(logits, head).float()
        flat, tgt = flatten_head(head, lg, torch.as_tensor(labels[head]).to(lg.device))
        out[f"{head}_acc"] = (flat.argmax(-1) == tgt).float().mean().item()
    return out


def instructions_of(keyframes: TensorDictBase) -> list[str]:
    """The ``"language_instruction"`` strings of a ``[B]`` batch of keyframes, as a list."""
    raw: Any = keyframes.get(INSTRUCTION_KEY)
    if isinstance(raw, NonTensorStack):
        raw = raw.tolist()
    elif isinstance(raw, NonTensorData):
        raw = raw.data
    if isinstance(raw, str):
        return [raw] * keyframes.batch_size[0]
    return [str(s) for s in raw]


def prepare_batch(
    keyframes: TensorDictBase,
    voxelizer,
    cfg,
    augment: bool = False,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    **augment_kwargs: Any,
) -> tuple[TensorDict, dict[str, torch.Tensor]]:
    """Demo keyframes -> (actor input, labels).

    Args:
        keyframes: ``[B]`` keyframes (:func:`~uatorchrl.data.demos.load_demos` rows).
        voxelizer: a :class:`~uatorchrl.modules.voxelizer.Voxelizer` (``voxels`` must equal
            ``cfg.voxels``).
        cfg: the actor's :class:`~uatorchrl.modules.actor.VoxelActorConfig`.
        augment: apply :func:`~uatorchrl.data.augmentation.se3_augment` to points and actions.
        generator: the augmentation's random source.
        device: where the returned tensors go (default: the points' device).
        **augment_kwargs: magnitudes for :func:`~uatorchrl.data.augmentation.se3_augment`.

    Returns:
        ``(td, labels)``: ``td`` ``[B]`` holds ``"voxel_grid"``, ``("observation", "proprio")``,
        ``("observation", "scene_bounds")``, ``"action"`` (the possibly augmented target) and
        ``"language_instruction"``; ``labels`` is :func:`encode_action` of that action.

    Raises:
        ValueError: the voxelizer's and the config's grid sizes differ.
    """
    if int(voxelizer.voxels) != int(cfg.voxels):
        raise ValueError(
            f"the voxelizer makes {voxelizer.voxels}^3 grids but the actor config expects "
            f"voxels={cfg.voxels}"
        )
    if keyframes.batch_dims != 1:
        raise ValueError(f"keyframes must be a [B] batch, got batch size {keyframes.batch_size}")
    b = keyframes.batch_size[0]
    xyz = keyframes.get(XYZ_KEY)
    keys = keyframes.keys(include_nested=True)
    valid = keyframes.get(VALID_KEY) if VALID_KEY in keys else None
    action = keyframes.get("action").float()
    bounds = keyframes.get(BOUNDS_KEY).float().reshape(b, 6)
    if augment:
        res = se3_augment(xyz, valid, action, bounds, generator, **augment_kwargs)
        xyz, action = res.xyz, res.action
    device = torch.device(device) if device is not None else xyz.device
    td = TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": xyz,
                    "rgb": keyframes.get(RGB_KEY),
                    "valid": valid
                    if valid is not None
                    else torch.ones(xyz.shape[:-1], dtype=torch.bool),
                },
                "proprio": keyframes.get(PROPRIO_KEY).float(),
                "scene_bounds": bounds,
            },
            "action": action,
        },
        batch_size=[b],
    ).to(device)
    td = voxelizer(td)
    del td["observation", "point_cloud"]
    td[INSTRUCTION_KEY] = instructions_of(keyframes)
    labels = encode_action(action.cpu(), bounds.cpu(), cfg.voxels, cfg.rotation_bins)
    labels = {k: v.to(device) for k, v in labels.items()}
    return td, labels


def labelled_batches(
    keyframes: TensorDictBase, voxelizer, cfg, size: int = 8
) -> Iterator[TensorDict]:
    """Un-augmented actor inputs with ``("target", head)`` labels, ``size`` keyframes at a time
    (what :func:`~uatorchrl.modules.temperature_fit.collect_logits` reads)."""
    for i in range(0, keyframes.batch_size[0], size):
        td, labels = prepare_batch(keyframes[i : i + size], voxelizer, cfg, augment=False)
        td["target"] = TensorDict(labels, batch_size=td.batch_size)
        yield td


def split_episodes(
    seeds_per_task: dict[str, list[int]], fraction: float, seed: int
) -> dict[str, list[int]]:
    """Held-out episode seeds per task: ``round(fraction * n)`` episodes, at least one where
    ``fraction > 0`` and the task has two or more episodes, never all of them.

    Examples:
        >>> held = split_episodes({"A": [1, 2, 3, 4, 5]}, 0.2, seed=0)
        >>> len(held["A"])
        1
    """
    g = torch.Generator().manual_seed(seed)
    out = {}
    for task, seeds in sorted(seeds_per_task.items()):
        seeds = sorted(seeds)
        n = len(seeds)
        k = int(round(fraction * n))
        if fraction > 0 and n >= 2:
            k = max(k, 1)
        k = min(k, n - 1) if n else 0
        perm = torch.randperm(n, generator=g).tolist()
        out[task] = sorted(seeds[i] for i in perm[:k])
    return out
