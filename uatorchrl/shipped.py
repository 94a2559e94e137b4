"""The files the repository ships (checkpoints, their calibrations, the documented results) are
never overwritten by a command unless it is told to.

Running the user guide's workflow as written would otherwise replace, say, the shipped
``checkpoints/calibration/selector.json`` or ``docs/results/study.json`` with the results of a
smaller run. :func:`check_writable` refuses a write under the repository's ``checkpoints/`` or
``docs/`` unless ``write_shipped=true`` (the studies' driver, ``scripts/run_study.sh``, passes it
where it updates them on purpose).

Examples:
    >>> from pathlib import Path
    >>> is_shipped(ROOT / "checkpoints" / "calibration" / "selector.json"), is_shipped("outputs/x")
    (True, False)
"""

from __future__ import annotations

import os
from pathlib import Path

from uatorchrl.errors import ConfigError

__all__ = ["ROOT", "SHIPPED_DIRS", "check_writable", "is_shipped"]

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (the folder holding the package)."""
SHIPPED_DIRS = ("checkpoints", "docs")
"""Folders of the repository whose files are shipped results."""


def is_shipped(path: str | os.PathLike) -> bool:
    """Whether ``path`` (relative to the working directory) lies in a shipped folder of this
    repository (only when the package runs from its repository: an installed copy ships none)."""
    if not (ROOT / "pyproject.toml").is_file():
        return False
    p = Path(path).resolve()
    return any(p.is_relative_to(ROOT / d) for d in SHIPPED_DIRS)


def check_writable(path: str | os.PathLike, key: str, write_shipped: bool) -> None:
    """Raise unless ``path`` may be written: outside the shipped folders, or ``write_shipped``.

    Raises:
        ConfigError: naming ``key``, the path and both ways out.
    """
    if write_shipped or not is_shipped(path):
        return
    rel = os.path.relpath(Path(path).resolve(), ROOT)
    raise ConfigError(
        f"{key}: {rel} is a file the repository ships; write your results elsewhere "
        f"({key}=outputs/...) or pass write_shipped=true to update the shipped one"
    )
