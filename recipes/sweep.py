"""Choose the selector's tau (and Algorithm 2's D) by k-fold cross-validation on calib demos.

For each held-out calibration keyframe: does the selected voxel lie within ``tolerance`` voxels
of the expert's? Temperatures are refitted per fold on the other folds' episodes. The best
candidate (tasks weighted equally, ties to the smaller tau) goes to ``out`` (default
``<checkpoint dir>/calibration/selector.json``), which ``evaluate`` reads as ``selector_file``.
Confirm it online with ``evaluate``: the offline criterion is a proxy.

Usage (the same as ``uatorchrl sweep``; keys: ``--help``)::

    python recipes/sweep.py
    python recipes/sweep.py checkpoint=runs/ten/policy.pt "taus=[1,2,3,5,8]" "search_sizes=[10,20]"
"""

from __future__ import annotations

import sys

from uatorchrl.calibration.sweep import sweep
from uatorchrl.cli import parse, report_errors


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("sweep", argv)  # SweepConfig: recipes/configs/sweep.yaml + overrides
    sweep(cfg)  # prints the per-task hit rates and the choice
    return 0


if __name__ == "__main__":
    sys.exit(main())
