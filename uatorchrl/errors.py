"""The package's exceptions: one base class, so a caller (and the command line) can catch them all.

Every error the library raises for bad input is a :class:`UatorchrlError` whose message names
the problem and the fix, in one line where possible. The command line (:mod:`uatorchrl.cli`)
prints that message and exits with status 2.

Examples:
    >>> from uatorchrl.errors import ConfigError, UatorchrlError
    >>> issubclass(ConfigError, UatorchrlError)
    True
    >>> try:
    ...     raise ConfigError("episodes must be a positive integer, got 0: set episodes=N")
    ... except UatorchrlError as err:
    ...     print(err)
    episodes must be a positive integer, got 0: set episodes=N
"""

from __future__ import annotations

__all__ = ["ConfigError", "TaskNotInCheckpointError", "UatorchrlError"]


class UatorchrlError(Exception):
    """Base class of the errors uatorchrl raises for input it cannot use."""


class ConfigError(UatorchrlError, ValueError):
    """A configuration that cannot run: an unknown key, a bad value, a missing file."""


class TaskNotInCheckpointError(ConfigError):
    """A task was asked of a checkpoint that was not trained on it."""
