"""Target-task calibration: metrics and reliability diagrams, selective deployment with a
guarantee (:mod:`~uatorchrl.calibration.selective`) and conformal voxel sets
(:mod:`~uatorchrl.calibration.conformal_sets`).

Examples:
    >>> import torch
    >>> from uatorchrl.calibration import expected_calibration_error
    >>> expected_calibration_error(torch.tensor([0.25, 0.75]), torch.tensor([False, True]), n_bins=2)
    0.25
"""

from uatorchrl.calibration.conformal_sets import (
    ConformalEvaluation,
    ConformalQuantile,
    conformal_quantile,
    conformal_set,
    evaluate_conformal_sets,
    nonconformity_scores,
)
from uatorchrl.calibration.reliability import plot_reliability_diagram
from uatorchrl.calibration.selective import (
    SelectiveEvaluation,
    SelectiveThreshold,
    evaluate_threshold,
    learn_then_test,
    plot_risk_coverage,
    risk_coverage_curve,
)
from uatorchrl.metrics import (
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
from uatorchrl.modules.temperature_fit import (
    LogitCache,
    TemperatureFit,
    collect_logits,
    fit_temperature,
)

__all__ = [
    "BinStats",
    "CalibrationReport",
    "ConformalEvaluation",
    "ConformalQuantile",
    "LogitCache",
    "SelectiveEvaluation",
    "SelectiveThreshold",
    "TemperatureFit",
    "brier_score",
    "calibration_bins",
    "calibration_report",
    "collect_logits",
    "conformal_quantile",
    "conformal_set",
    "evaluate_conformal_sets",
    "evaluate_threshold",
    "expected_calibration_error",
    "fit_temperature",
    "head_confidence_correct",
    "joint_confidence_correct",
    "learn_then_test",
    "maximum_calibration_error",
    "negative_log_likelihood",
    "nonconformity_scores",
    "plot_reliability_diagram",
    "plot_risk_coverage",
    "risk_coverage_curve",
]
