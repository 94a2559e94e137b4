"""The learning-rate schedule of a training run: constant, or linear warm-up then cosine decay,
and warm restarts when a finished run is extended.

Examples:
    >>> learning_rate(0, 1.0, "cosine", 10, 110), learning_rate(9, 1.0, "cosine", 10, 110)
    (0.1, 1.0)
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["learning_rate", "lr_cycle_rate"]


def learning_rate(step: int, lr: float, schedule: str, warmup: int, steps: int) -> float:
    """The learning rate of optimisation step ``step + 1`` (0-based ``step`` done so far).

    ``"constant"``: ``lr``. ``"cosine"``: a linear warm-up over ``warmup`` steps, then a cosine
    decay to 0 at ``steps``. Stateless (a function of the step), so a resumed run continues the
    same schedule.

    Examples:
        >>> learning_rate(0, 1.0, "cosine", 10, 110), learning_rate(9, 1.0, "cosine", 10, 110)
        (0.1, 1.0)
        >>> round(learning_rate(60, 1.0, "cosine", 10, 110), 3)
        0.5
    """
    if schedule == "constant":
        return lr
    if schedule != "cosine":
        raise ValueError(f"unknown lr_schedule {schedule!r}: use constant or cosine")
    if step < warmup:
        return lr * (step + 1) / warmup
    span = max(steps - warmup, 1)
    t = min(max(step - warmup, 0) / span, 1.0)
    return lr * 0.5 * (1.0 + math.cos(math.pi * t))


def lr_cycle_rate(step: int, cycles: list[dict[str, Any]]) -> float:
    """The learning rate of optimisation step ``step + 1`` under a run's schedule cycles.

    A run is one cycle ``{"start": 0, "end": steps, "lr", "schedule", "warmup"}``; a finished
    run that is extended (``uatorchrl train resume=true steps=<more>``) gains a second cycle
    that starts where the first ended: a warm restart (SGDR, Loshchilov & Hutter 2017), its own
    warm-up and cosine decay over ``end - start`` steps. The step's cycle is the last one that
    starts at or before it.

    Examples:
        >>> cycles = [
        ...     {"start": 0, "end": 110, "lr": 1.0, "schedule": "cosine", "warmup": 10},
        ...     {"start": 110, "end": 160, "lr": 0.5, "schedule": "cosine", "warmup": 0},
        ... ]
        >>> lr_cycle_rate(9, cycles), lr_cycle_rate(110, cycles), lr_cycle_rate(135, cycles)
        (1.0, 0.5, 0.25)
    """
    cycle = next(c for c in reversed(cycles) if c["start"] <= step)
    return learning_rate(
        step - cycle["start"],
        cycle["lr"],
        cycle["schedule"],
        cycle["warmup"],
        cycle["end"] - cycle["start"],
    )
