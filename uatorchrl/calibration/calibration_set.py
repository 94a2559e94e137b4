"""The calibration set of a task: the first demos of a split and the actor's logits on them.

What :mod:`uatorchrl.calibration.calibrate` fits temperatures on and
:mod:`uatorchrl.calibration.sweep` chooses the selector on: the keyframes of the first
``episodes`` episodes (by seed) of ``<root>/<task>/<split>``, run through the actor without
augmentation, with every head's logits kept in a
:class:`~uatorchrl.modules.temperature_fit.LogitCache` (exact at 10^6 voxels).

Examples:
    >>> from uatorchrl.checkpoint import load_actor  # doctest: +SKIP
    >>> actor, _ = load_actor("checkpoints/policy.pt")  # doctest: +SKIP
    >>> kf, seeds, cache = calibration_set(actor, "data/demos", "PickCube-v1", "calib", 25)  # doctest: +SKIP
    >>> len(seeds), cache.logits["translation"].shape[0] == kf.batch_size[0]  # doctest: +SKIP
    (25, True)
"""

from __future__ import annotations

import os

from uatorchrl.data.demos import first_episodes, load_demos
from uatorchrl.heads import HEADS
from uatorchrl.modules.temperature_fit import LogitCache, collect_logits
from uatorchrl.modules.voxelizer import Voxelizer
from uatorchrl.training import labelled_batches

__all__ = ["calibration_set"]


def calibration_set(
    actor, root: str | os.PathLike, task: str, split: str, episodes: int, batch: int = 8
) -> tuple:
    """The actor's cached logits on the first ``episodes`` demos of ``task``/``split``.

    Returns:
        ``(keyframes, seeds, cache)``: the keyframes used, their episode seeds and a
        :class:`LogitCache` of the four heads.

    Raises:
        uatorchrl.data.demos.DemosNotFoundError: no such demos (the message names the command
            that makes them).
    """
    kf = load_demos(root, task, split)
    kf, seeds = first_episodes(kf, episodes)
    cfg = actor.config
    batches = labelled_batches(kf, Voxelizer(cfg.voxels), cfg, batch)
    cache: LogitCache = collect_logits(actor, batches, HEADS)
    return kf, seeds, cache
