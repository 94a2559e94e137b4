"""Evaluation: running policies through TorchRL collectors, success statistics, figures."""

from uatorchrl.evaluation.plots import plot_success_bars
from uatorchrl.evaluation.rollout import EpisodeFolder, EvaluationError, run_episodes
from uatorchrl.evaluation.stats import (
    mcnemar_exact,
    paired_bootstrap,
    success_rate,
    wilson_interval,
)

__all__ = [
    "EpisodeFolder",
    "EvaluationError",
    "mcnemar_exact",
    "paired_bootstrap",
    "plot_success_bars",
    "run_episodes",
    "success_rate",
    "wilson_interval",
]
