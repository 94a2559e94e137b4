"""Moved to :mod:`uatorchrl.training.trainer` (2026-12-23); this name still reaches it, with a
``DeprecationWarning``."""

import importlib
import warnings

_moved = importlib.import_module("uatorchrl.training.trainer")
__all__ = list(_moved.__all__)
warnings.warn(
    "uatorchrl.trainer moved to uatorchrl.training.trainer; import it from there",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str):
    return getattr(_moved, name)
