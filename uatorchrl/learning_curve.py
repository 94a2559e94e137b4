"""Moved to :mod:`uatorchrl.training.learning_curve` (2026-12-23); this name still
reaches it, with a ``DeprecationWarning``."""

from uatorchrl._moved import forward

__getattr__ = forward(globals(), "uatorchrl.training.learning_curve")
