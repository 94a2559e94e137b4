"""Target-task calibration: metrics and reliability diagrams.

Examples:
    >>> import torch
    >>> from uatorchrl.calibration import expected_calibration_error
    >>> expected_calibration_error(torch.tensor([0.25, 0.75]), torch.tensor([False, True]), n_bins=2)
    0.25
"""

from uatorchrl.calibration.metrics import (
    BinStats,
    CalibrationReport,
    brier_score,
    calibration_bins,
    calibration_report,
    expected_calibration_error,
    head_confidence_correct,
    joint_confidence_correct,
    maximum_calibration_error,
    negative_log_likelihood,
)
from uatorchrl.calibration.reliability import plot_reliability_diagram
from uatorchrl.calibration.temperature_fit import (
    LogitCache,
    TemperatureFit,
    collect_logits,
    fit_temperature,
)

__all__ = [
    "BinStats",
    "CalibrationReport",
    "LogitCache",
    "TemperatureFit",
    "brier_score",
    "calibration_bins",
    "calibration_report",
    "collect_logits",
    "expected_calibration_error",
    "fit_temperature",
    "head_confidence_correct",
    "joint_confidence_correct",
    "maximum_calibration_error",
    "negative_log_likelihood",
    "plot_reliability_diagram",
]
