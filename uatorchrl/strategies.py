"""The deployment strategies' names: one table, read by the policy, the store and the reports.

* ``"greedy"`` — argmax of every head (the pre-trained policy as is);
* ``"ua-uncalibrated"`` — Algorithm 1 on the raw logits (T = 1);
* ``"ua-calibrated"`` — Algorithm 1 on ``logits / T[task]``;
* ``"<strategy>+abstain"`` — ``<strategy>`` with a help request: an episode it accepts executes
  exactly ``<strategy>``'s actions.

This module imports nothing, so the reports and plots name strategies without loading the policy.

Examples:
    >>> from uatorchrl.strategies import STRATEGIES, base_strategy, is_abstain
    >>> [s for s in STRATEGIES if is_abstain(s)][0], base_strategy("ua-calibrated+abstain")
    ('greedy+abstain', 'ua-calibrated')
"""

from __future__ import annotations

from typing import Literal

__all__ = ["ABSTAIN", "BASE_STRATEGIES", "STRATEGIES", "Strategy", "base_strategy", "is_abstain"]

Strategy = Literal[
    "greedy",
    "ua-uncalibrated",
    "ua-calibrated",
    "greedy+abstain",
    "ua-uncalibrated+abstain",
    "ua-calibrated+abstain",
]
BASE_STRATEGIES: tuple[str, ...] = ("greedy", "ua-uncalibrated", "ua-calibrated")
ABSTAIN = "+abstain"
STRATEGIES: tuple[str, ...] = BASE_STRATEGIES + tuple(s + ABSTAIN for s in BASE_STRATEGIES)


def is_abstain(strategy: str) -> bool:
    """Whether ``strategy`` asks for help (``"<strategy>+abstain"``).

    Examples:
        >>> is_abstain("ua-calibrated+abstain"), is_abstain("released")
        (True, False)
    """
    return strategy.endswith(ABSTAIN)


def base_strategy(strategy: str) -> str:
    """The strategy whose actions ``strategy`` executes: ``"ua-calibrated+abstain"`` ->
    ``"ua-calibrated"``; any other name is its own.

    Examples:
        >>> base_strategy("ua-calibrated+abstain"), base_strategy("greedy")
        ('ua-calibrated', 'greedy')
    """
    return strategy.removesuffix(ABSTAIN)
