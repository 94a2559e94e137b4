"""The study's machine-readable results: ``study.json`` and the gain-per-task figure.

Pairs the arms (a strategy in a ``uatorchrl evaluate`` folder) per task and seed and writes, per
comparison, the equal-weight paired difference with a stratified bootstrap 95 % interval,
McNemar's exact p and (secondary comparisons) Holm's adjusted p; per task the same
(``docs/study-plan.md``, "Analysis").

Usage (the same as ``uatorchrl study``; keys: ``--help``)::

    python recipes/study.py "arms=[greedy=outputs/study,ua-calibrated=outputs/study]" \
        "secondary=[]" out=docs/results/study.json
"""

from __future__ import annotations

import sys

from uatorchrl.cli import run


def main(argv: list[str] | None = None) -> int:
    return run("study", argv)  # StudyConfig: recipes/configs/study.yaml + overrides; 2 on error


if __name__ == "__main__":
    sys.exit(main())
