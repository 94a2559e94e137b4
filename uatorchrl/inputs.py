"""The recipes' input files, read so that a bad one is one ``error:`` line naming the fix.

A temperature file or a selector file that is missing, not JSON, of another kind or without
the entries the recipe needs raises :class:`~uatorchrl.errors.ConfigError` (the command line
prints it as one line and exits 2) instead of a traceback; the message names the config key,
the file, what is wrong and the command that writes a good one.

Examples:
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = os.path.join(d, "selector.json")
    ...     _ = open(p, "w").write("[1, 2]")
    ...     read_selector_file(p)
    Traceback (most recent call last):
    ...
    uatorchrl.errors.ConfigError: selector_file=...selector.json is not a selector file: it holds a JSON list, not an object with a 'chosen' selector; point it at the selector.json `uatorchrl sweep` wrote, or set selector_file=null
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from uatorchrl.errors import ConfigError
from uatorchrl.modules.temperature import TemperatureScaler

if TYPE_CHECKING:
    from uatorchrl.deployment_profile import DeploymentProfile

__all__ = ["read_profile", "read_selector_file", "read_temperature_file"]

_SWEEP_FIX = "point it at the selector.json `uatorchrl sweep` wrote, or set selector_file=null"


def read_temperature_file(
    path: str | os.PathLike, key: str = "temperatures", fix: str = "`uatorchrl calibrate`"
) -> TemperatureScaler:
    """The :class:`TemperatureScaler` saved at ``path``.

    Args:
        path: the file.
        key: the config key that named it (the message says ``<key>=<path>``).
        fix: what writes a good file (e.g. ``"`uatorchrl calibrate checkpoint=...`"``).

    Raises:
        ConfigError: no such file, not JSON, another format or version, no heads, bad values.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{key}={path}: no such file; {fix} writes one")
    try:
        return TemperatureScaler.load(path)
    except (ValueError, KeyError, TypeError) as err:  # not JSON, no heads, bad values
        raise ConfigError(
            f"{key}={path}: {err.args[0] if err.args else err}; point it at a file {fix} wrote"
        ) from err


def read_selector_file(
    path: str | os.PathLike, key: str = "selector_file", need: str = "chosen"
) -> dict[str, Any]:
    """The selector file at ``path`` (``uatorchrl sweep``'s ``selector.json``), checked to hold
    what the reader needs: a ``"chosen"`` selector with a ``"selection"`` method
    (``need="chosen"``: what ``evaluate`` deploys) or a non-empty ``"candidates"`` list
    (``need="candidates"``: what the online check ranks).

    Raises:
        ConfigError: no such file, not JSON, not an object, without what is needed.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{key}={path}: no such file; run `uatorchrl sweep` or set {key}=null")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(
            f"{key}={path} is not a JSON selector file ({err}); {_SWEEP_FIX}"
        ) from err
    if not isinstance(doc, dict):
        raise ConfigError(
            f"{key}={path} is not a selector file: it holds a JSON {type(doc).__name__}, not an "
            f"object with a 'chosen' selector; {_SWEEP_FIX}"
        )
    if need == "candidates":
        rows = doc.get("candidates")
        if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
            raise ConfigError(
                f"{key}={path} is not a selector file: no 'candidates' list of scored "
                f"selectors; {_SWEEP_FIX}"
            )
        return doc
    chosen = doc.get("chosen")
    if not isinstance(chosen, dict) or "selection" not in chosen:
        raise ConfigError(
            f"{key}={path} is not a selector file: no 'chosen' selector with a 'selection' "
            f"method; {_SWEEP_FIX}"
        )
    return doc


def read_profile(
    path: str | os.PathLike, tasks: Sequence[str], key: str = "profile"
) -> DeploymentProfile:
    """The deployment profile at ``path`` (``uatorchrl tune``'s ``profile.json``), checked to
    hold an entry for every task in ``tasks``.

    Raises:
        ConfigError: no such file, not a profile, or a task without an entry (the message names
            the tasks and the ``uatorchrl tune`` command that adds them).
    """
    from uatorchrl.deployment_profile import load_profile  # noqa: PLC0415

    try:
        profile = load_profile(path)
    except (OSError, ValueError) as err:
        raise ConfigError(
            f"{key}: {err}; point it at a profile `uatorchrl tune` wrote (profile.json)"
        ) from err
    missing = [t for t in tasks if t not in profile.tasks]
    if missing:
        raise ConfigError(
            f"{key}={path} has no entry for {missing} (it has {sorted(profile.tasks)}): tune "
            f"them (`uatorchrl tune tasks=[{','.join(missing)}]`) or leave them out of tasks"
        )
    return profile
