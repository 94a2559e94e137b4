"""Moved to :mod:`uatorchrl.metrics` (2026-12-23: ``uatorchrl.modules`` uses it, and imports nothing from
``uatorchrl.calibration``); this name still reaches it, with a ``DeprecationWarning``. The names
``uatorchrl.calibration`` exports are unchanged."""

from uatorchrl._moved import forward

__getattr__ = forward(globals(), "uatorchrl.metrics")
