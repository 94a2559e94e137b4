"""Moved to :mod:`uatorchrl.studies.proxy_check` (2026-12-23) (the studies' analyses live in :mod:`uatorchrl.studies`, apart from running evaluations); this name still
reaches it, with a ``DeprecationWarning``."""

from uatorchrl._moved import forward

__getattr__ = forward(globals(), "uatorchrl.studies.proxy_check")
