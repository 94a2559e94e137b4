"""Choose the selector online: the sweep's best offline candidates vs greedy on calib-split seeds.

Runs the ``top`` best candidates of ``selector.json`` (``uatorchrl sweep``) and greedy as
``ua-calibrated`` policies on ``episodes`` calibration-split seeds per task, in one branching
run, picks the winner by mean success over tasks (ties to the paper's setting) and writes it
into ``selector.json`` with the evidence (``docs/study-plan.md``, "Choosing the selector").

Usage (the same as ``uatorchrl online-check``; keys: ``--help``)::

    python recipes/online_check.py checkpoint=runs/ten_task/policy.pt \
        selector_file=runs/ten_task/calibration/selector.json \
        temperatures=runs/ten_task/calibration/temperatures.json
"""

from __future__ import annotations

import sys

from uatorchrl.cli import run


def main(argv: list[str] | None = None) -> int:
    return run("online-check", argv)  # OnlineCheckConfig + overrides; 2 on an error


if __name__ == "__main__":
    sys.exit(main())
