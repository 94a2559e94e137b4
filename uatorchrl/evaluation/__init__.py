"""Evaluation: running policies through TorchRL collectors, success statistics, figures."""

from uatorchrl.evaluation.plots import plot_success_bars
from uatorchrl.evaluation.rollout import EpisodeFolder, run_episodes
from uatorchrl.evaluation.stats import mcnemar_exact, paired_bootstrap, success_rate

__all__ = [
    "EpisodeFolder",
    "mcnemar_exact",
    "paired_bootstrap",
    "plot_success_bars",
    "run_episodes",
    "success_rate",
]
