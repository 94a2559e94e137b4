"""Where an evaluation's time goes: wall seconds per stage, per process, off unless asked for.

The study loop's workers are separate processes (collector workers), so a profiler in the main
process does not see their episodes. With the environment variable ``UATORCHRL_STAGE_CLOCK`` set
to a folder, every process that imports this module keeps a :data:`CLOCK`; the evaluation's
stages (the keyframe env's reset, scene rebuild, planning, rendering; a branch's replay; the
policy's voxelizer, actor and per-strategy stages; waiting for work) time themselves with
:meth:`StageClock.stage`, and a worker writes its totals to ``<folder>/<pid>.json``
(:meth:`StageClock.dump`) after every episode. :func:`read_stage_clocks` sums them.
``benchmarks/study_loop.py`` prints the table.

Times are *self* times: a stage nested in another (the render inside a reset) counts for the
inner one only, and is recorded under its path (``"reset/render"``), so the totals add up to the
instrumented time without double counting. Unset (the default), :meth:`StageClock.stage` costs
one attribute test.

Examples:
    >>> clock = StageClock(enabled=True)
    >>> with clock.stage("reset"):
    ...     with clock.stage("render"):
    ...         pass
    >>> sorted(clock.spent)
    ['reset', 'reset/render']
    >>> clock.calls["reset/render"]
    1
    >>> with StageClock(enabled=False).stage("reset"):  # off: nothing recorded
    ...     pass
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["CLOCK", "ENV_VAR", "StageClock", "read_stage_clocks"]

ENV_VAR = "UATORCHRL_STAGE_CLOCK"


def _process_age() -> float:
    """Seconds since this process started (Linux ``/proc``; 0 elsewhere)."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


class StageClock:
    """Self wall time and calls per stage path (see the module docstring).

    Args:
        enabled: record (default: whether ``UATORCHRL_STAGE_CLOCK`` is set).
        folder: where :meth:`dump` writes (default: ``$UATORCHRL_STAGE_CLOCK``).
    """

    def __init__(self, enabled: bool | None = None, folder: str | os.PathLike | None = None):
        env = os.environ.get(ENV_VAR)
        self.enabled = bool(env) if enabled is None else bool(enabled)
        self.folder = Path(folder) if folder is not None else (Path(env) if env else None)
        self.spent: dict[str, float] = collections.defaultdict(float)
        self.calls: dict[str, int] = collections.defaultdict(int)
        self.counts: dict[str, int] = collections.defaultdict(int)
        self._path: list[str] = []
        self._inner: list[float] = []
        # the process's life before this module was imported (spawn, interpreter, imports)
        self.role = "worker"  # or "main": the process that runs the pool (run_branching)
        self.imported = time.perf_counter()
        self.born = self.imported - _process_age()

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as stage ``name`` (nested in whatever stage is open)."""
        if not self.enabled:
            yield
            return
        self._path.append(name)
        self._inner.append(0.0)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            key = "/".join(self._path)
            self._path.pop()
            self.spent[key] += dt - self._inner.pop()
            self.calls[key] += 1
            if self._inner:
                self._inner[-1] += dt

    def count(self, name: str, n: int = 1) -> None:
        """Count an event (e.g. ``"episodes"``) without timing it."""
        if self.enabled:
            self.counts[name] += n

    def as_dict(self) -> dict[str, Any]:
        """Totals so far: ``{"pid", "role", "alive_s", "start_up_s", "max_rss_mb", "spent",
        "calls", "counts"}`` (``start_up_s``: the process's life before this module was
        imported; ``max_rss_mb``: its peak resident memory)."""
        import resource

        return {
            "pid": os.getpid(),
            "role": self.role,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "alive_s": time.perf_counter() - self.born,
            "start_up_s": self.imported - self.born,
            "spent": dict(self.spent),
            "calls": dict(self.calls),
            "counts": dict(self.counts),
        }

    def dump(self) -> None:
        """Write :meth:`as_dict` to ``<folder>/<pid>.json`` (atomically; a no-op when off)."""
        if not self.enabled or self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{os.getpid()}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.as_dict()))
        os.replace(tmp, path)


CLOCK = StageClock()
"""This process's clock (on when ``UATORCHRL_STAGE_CLOCK`` is set at import)."""


def read_stage_clocks(folder: str | os.PathLike) -> list[dict[str, Any]]:
    """Every process's totals written to ``folder`` (one dict per process, by pid).

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> c = StageClock(enabled=True, folder=d)
        >>> with c.stage("render"):
        ...     pass
        >>> c.dump()
        >>> [sorted(r["spent"]) for r in read_stage_clocks(d)]
        [['render']]
    """
    return [
        json.loads(p.read_text())
        for p in sorted(Path(folder).glob("*.json"), key=lambda p: int(p.stem))
    ]
