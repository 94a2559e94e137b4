"""Deployment profiles: per task, how to deploy it and the evidence that chose it.

A profile is a JSON file::

    {"format": "uatorchrl-deployment-profile", "version": 1,
     "tasks": {"PushCube-v1": {"temperature_mode": "shared",
                               "selector": {"method": "exact", "tau": 5.0},
                               "evidence": {"calib_pairs": 80, "p_mcnemar": 0.003}}}}

``selector`` holds :class:`~uatorchrl.modules.selector.UncertaintyAwareSelector` keyword
arguments (``method``, ``tau``, ``distance``, ``beta``, ``tau_cm``, ...), ``temperature_mode``
the temperatures it was chosen with (``"shared"`` or ``"per_head"``), ``evidence`` whatever chose
it (free JSON, kept as written). :meth:`DeploymentProfile.selector_table` is what
:func:`~uatorchrl.policy.make_policy`'s ``per_task=`` takes.

Examples:
    >>> import os, tempfile
    >>> profile = DeploymentProfile({
    ...     "PushCube-v1": TaskProfile({"method": "exact", "tau": 5.0}),
    ...     "PickCube-v1": TaskProfile({"method": "greedy"}, evidence={"p_mcnemar": 0.4}),
    ... })
    >>> with tempfile.TemporaryDirectory() as d:
    ...     path = os.path.join(d, "profile.json")
    ...     _ = profile.save(path)
    ...     load_profile(path).selector_table()["PushCube-v1"]
    {'method': 'exact', 'tau': 5.0}
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uatorchrl.fileformat import read_format_file

__all__ = ["FORMAT", "TEMPERATURE_MODES", "DeploymentProfile", "TaskProfile", "load_profile"]

FORMAT = "uatorchrl-deployment-profile"
VERSION = 1
TEMPERATURE_MODES = ("shared", "per_head")


@dataclass
class TaskProfile:
    """One task's deployment: its selector settings, temperature mode and evidence."""

    selector: dict[str, Any]
    temperature_mode: str = "shared"
    evidence: dict[str, Any] = field(default_factory=dict)


@dataclass
class DeploymentProfile:
    """Per task, a :class:`TaskProfile` (see the module docstring).

    Raises:
        ValueError: no task, a temperature mode other than ``"shared"`` / ``"per_head"``, or
            selector settings the selector refuses (the message names the task).
    """

    tasks: dict[str, TaskProfile]

    def __post_init__(self) -> None:
        from uatorchrl.modules.selector import UncertaintyAwareSelector

        if not self.tasks:
            raise ValueError("a deployment profile needs at least one task")
        for task, tp in self.tasks.items():
            if tp.temperature_mode not in TEMPERATURE_MODES:
                raise ValueError(
                    f"{task}: temperature_mode must be one of {TEMPERATURE_MODES}, got "
                    f"{tp.temperature_mode!r}"
                )
            if not isinstance(tp.selector, Mapping) or "method" not in tp.selector:
                raise ValueError(
                    f"{task}: selector must be a mapping with a method (greedy, exact, sparse, "
                    f"restricted, region), got {tp.selector!r}"
                )
            try:  # the settings fail here, not at the first keyframe of that task
                UncertaintyAwareSelector(**tp.selector)
            except (TypeError, ValueError) as err:
                raise ValueError(f"{task}: selector settings {dict(tp.selector)}: {err}") from err

    def selector_table(self) -> dict[str, dict[str, Any]]:
        """``{task: selector settings}``, what ``make_policy(per_task=...)`` takes."""
        return {task: dict(tp.selector) for task, tp in self.tasks.items()}

    def check_temperatures(self, per_head: bool) -> None:
        """Raise ``ValueError`` unless every task was chosen with the temperature kind a scaler
        of ``per_head`` holds (a setting chosen on the other kind is one nobody chose)."""
        have = "per_head" if per_head else "shared"
        other = sorted(t for t, tp in self.tasks.items() if tp.temperature_mode != have)
        if other:
            raise ValueError(
                f"the profile chose {other} with the other temperatures than the {have} ones "
                "given: pass the temperature file of the kind it names (temperature_mode)"
            )

    def to_dict(self) -> dict[str, Any]:
        """The file's content."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "tasks": {
                task: {
                    "temperature_mode": tp.temperature_mode,
                    "selector": dict(tp.selector),
                    "evidence": dict(tp.evidence),
                }
                for task, tp in self.tasks.items()
            },
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the profile (atomically); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        os.replace(tmp, path)
        return path


def load_profile(path: str | os.PathLike) -> DeploymentProfile:
    """Read a profile written by :meth:`DeploymentProfile.save` (or by hand).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not JSON, another format or version, a task entry without a selector, or
            settings :class:`DeploymentProfile` refuses; the message names the file.
    """
    path = Path(path)
    doc = read_format_file(path, FORMAT, VERSION, "deployment profile")
    tasks = doc.get("tasks")
    if not isinstance(tasks, dict):
        raise ValueError(f"{path}: 'tasks' must map task names to their entries")
    entries = {}
    for task, entry in tasks.items():
        if not isinstance(entry, dict) or "selector" not in entry:
            raise ValueError(f"{path}: {task}'s entry has no 'selector' (its settings)")
        entries[task] = TaskProfile(
            selector=dict(entry["selector"]),
            temperature_mode=entry.get("temperature_mode", "shared"),
            evidence=dict(entry.get("evidence") or {}),
        )
    try:
        return DeploymentProfile(entries)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err
