"""Disjoint episode-seed ranges for the train, calibration and test splits.

An episode seed fixes a task's initial scene exactly (see
:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv`). Each split owns a block of
:data:`SPLIT_SIZE` consecutive seeds starting at :data:`SPLIT_SEED_BASE` ``[split]``, so no scene
used for training is ever used to calibrate or to evaluate, whatever the number of episodes.

Examples:
    >>> from uatorchrl.data.splits import split_seeds, split_of_seed
    >>> list(split_seeds("calib", start=0, stop=3))
    [1000000, 1000001, 1000002]
    >>> split_of_seed(2_000_005)
    'test'
"""

from __future__ import annotations

from collections.abc import Iterator

from uatorchrl.errors import ConfigError

SPLITS: tuple[str, ...] = ("train", "calib", "test")
"""The split names, in order."""

SPLIT_SIZE = 1_000_000
"""Seeds per split: split ``s`` owns ``[SPLIT_SEED_BASE[s], SPLIT_SEED_BASE[s] + SPLIT_SIZE)``."""

SPLIT_SEED_BASE: dict[str, int] = {"train": 0, "calib": 1_000_000, "test": 2_000_000}
"""First episode seed of each split."""

CALIB_EPISODES = 25
"""Calibration demonstrations per task (the paper's 25)."""


def check_split(split: str) -> str:
    """Return ``split`` if it is a known split name.

    Raises:
        ConfigError (a ValueError): ``split`` is not one of :data:`SPLITS`.

    Examples:
        >>> check_split("train")
        'train'
    """
    if split not in SPLIT_SEED_BASE:
        raise ConfigError(f"unknown split {split!r}: expected one of {', '.join(SPLITS)}")
    return split


def split_seeds(split: str, start: int = 0, stop: int | None = None) -> Iterator[int]:
    """Episode seeds of ``split``, in order, from offset ``start`` to ``stop`` (exclusive).

    Args:
        split: ``"train"``, ``"calib"`` or ``"test"``.
        start: offset of the first seed inside the split (``0`` is the split's first seed).
        stop: offset to stop before; ``None`` runs to the end of the split (:data:`SPLIT_SIZE`
            seeds, effectively unbounded).

    Raises:
        ConfigError (a ValueError): unknown split, or offsets outside ``[0, SPLIT_SIZE]``.

    Examples:
        >>> list(split_seeds("test", start=5, stop=7))
        [2000005, 2000006]
    """
    check_split(split)
    stop = SPLIT_SIZE if stop is None else stop
    if not 0 <= start <= SPLIT_SIZE or not 0 <= stop <= SPLIT_SIZE:
        raise ConfigError(
            f"seed offsets must lie in [0, {SPLIT_SIZE}] (one split's range), got start={start}, "
            f"stop={stop}"
        )
    base = SPLIT_SEED_BASE[split]
    return iter(range(base + start, base + max(start, stop)))


def split_of_seed(seed: int) -> str:
    """The split an episode seed belongs to.

    Raises:
        ValueError: the seed is in no split's range.

    Examples:
        >>> split_of_seed(3)
        'train'
    """
    for name, base in SPLIT_SEED_BASE.items():
        if base <= seed < base + SPLIT_SIZE:
            return name
    raise ConfigError(
        f"episode seed {seed} belongs to no split ({SPLIT_SEED_BASE}, {SPLIT_SIZE} each)"
    )
