"""TorchRL loggers for training and evaluation, with a clear error when a backend is missing.

``kind`` is one of :data:`LOGGERS`: ``"csv"`` (always available; ``<out>/logs/scalars/<group>/
<name>.csv``, what :mod:`uatorchrl.training.learning_curve` reads), ``"tensorboard"``, ``"wandb"``
(offline unless ``WANDB_MODE`` says otherwise) or ``"mlflow"`` (a file store under ``<out>``
unless ``MLFLOW_TRACKING_URI`` is set). The three optional ones are the project's extras:
``pip install -e ".[tensorboard]"`` and so on.

Examples:
    >>> import tempfile
    >>> logger = make_logger("csv", tempfile.mkdtemp())
    >>> logger.log_scalar("train/loss", 1.5, step=1)
    >>> make_logger("nope", "x")
    Traceback (most recent call last):
    ...
    uatorchrl.errors.ConfigError: unknown logger 'nope': choose one of csv, tensorboard, wandb, mlflow
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from uatorchrl.errors import ConfigError

__all__ = ["LOGGERS", "check_logger", "make_logger"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
_PACKAGE = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def check_logger(kind: str) -> None:
    """Raise :class:`ConfigError` if ``kind`` is unknown or its package is not installed."""
    if kind not in LOGGERS:
        raise ConfigError(f"unknown logger {kind!r}: choose one of {', '.join(LOGGERS)}")
    if kind in _PACKAGE and importlib.util.find_spec(_PACKAGE[kind]) is None:
        raise ConfigError(
            f'logger={kind} needs the {_PACKAGE[kind]} package: pip install -e ".[{kind}]" '
            "(or use logger=csv)"
        )


def make_logger(kind: str, out: str | os.PathLike, exp_name: str = "logs"):
    """A torchrl logger writing under ``out``.

    Args:
        kind: one of :data:`LOGGERS`.
        out: the run directory.
        exp_name: the experiment name (the CSV logger's sub-directory).

    Raises:
        ConfigError: an unknown kind, or its package is not installed (the message names the
            extra to install).
    """
    if kind not in LOGGERS:
        raise ConfigError(f"unknown logger {kind!r}: choose one of {', '.join(LOGGERS)}")
    out = Path(out)
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(out))
    if importlib.util.find_spec(_PACKAGE[kind]) is None:
        raise ConfigError(
            f'logger={kind} needs the {_PACKAGE[kind]} package: pip install -e ".[{kind}]" '
            "(or use logger=csv)"
        )
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(out / "tensorboard"))
    if kind == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        offline = os.environ.get("WANDB_MODE", "offline") == "offline"
        return WandbLogger(exp_name=exp_name, offline=offline, save_dir=str(out))
    from torchrl.record.loggers.mlflow import MLFlowLogger

    uri = os.environ.get("MLFLOW_TRACKING_URI") or (out / "mlruns").resolve().as_uri()
    return MLFlowLogger(exp_name=exp_name, tracking_uri=uri)
