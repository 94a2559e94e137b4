"""Moved to :mod:`uatorchrl.training.learning_curve` (2026-12-23); this name still reaches it, with a
``DeprecationWarning``."""

import importlib
import warnings

_moved = importlib.import_module("uatorchrl.training.learning_curve")
__all__ = list(_moved.__all__)
warnings.warn(
    "uatorchrl.learning_curve moved to uatorchrl.training.learning_curve; import it from there",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str):
    return getattr(_moved, name)
