"""Choose each task's selector by rollouts: greedy and the candidates on calib-split seeds.

Runs greedy and every candidate of ``uatorchrl/evaluation/tune.py`` (``CANDIDATES``) on the
calibrated logits, on paired calibration-split seeds from ``seed_offset``, in blocks
(``looks``); a candidate clearly worse than another is dropped at a look, the best at the cap
replaces greedy only if it beats greedy by a one-sided exact McNemar test (the guard). Writes a
deployment profile (``profile.json``) that ``uatorchrl evaluate profile=`` deploys, and
``tune.json`` with the evidence (``uatorchrl/evaluation/elimination.py`` states the rule).

Usage (the same as ``uatorchrl tune``; keys: ``--help``)::

    python recipes/tune.py checkpoint=checkpoints/ten_task/policy.pt \\
        temperatures=checkpoints/ten_task/calibration/temperatures.json out=outputs/tune
"""

from __future__ import annotations

import sys

from uatorchrl.cli import run


def main(argv: list[str] | None = None) -> int:
    return run("tune", argv)  # TuneConfig + overrides; 2 on an error


if __name__ == "__main__":
    sys.exit(main())
