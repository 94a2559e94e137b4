"""Old import names of modules that moved: a shim module calls :func:`forward` and keeps working,
with a ``DeprecationWarning`` that names the new place."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any


def forward(namespace: dict[str, Any], new: str) -> Callable[[str], Any]:
    """Point the shim module whose globals are ``namespace`` at module ``new``: sets its
    ``__all__``, warns once at import, and returns the module ``__getattr__`` that reads every
    other name from ``new``."""
    moved = importlib.import_module(new)
    namespace["__all__"] = list(getattr(moved, "__all__", ()))
    warnings.warn(
        f"{namespace['__name__']} moved to {new}; import it from there",
        DeprecationWarning,
        stacklevel=3,
    )

    def __getattr__(name: str) -> Any:
        return getattr(moved, name)

    return __getattr__
