"""Fit per-task temperatures of a trained voxel actor on the ``calib`` demonstrations.

For every task: run the actor over the keyframes of the first ``episodes`` calibration episodes,
fit the temperature that minimises their NLL (shared by the four heads as in the paper, or one
per head with ``per_head=true``), and report NLL / ECE before and after. Writes
``temperatures.json`` (what ``evaluate`` loads for ua-calibrated), ``calibration.{csv,json,md}``
and ``reliability/<task>_<head>.png`` under ``out`` (default ``<checkpoint dir>/calibration``).

Usage (the same as ``uatorchrl calibrate``; keys: ``--help``)::

    python recipes/calibrate.py
    python recipes/calibrate.py checkpoint=runs/ten/policy.pt "tasks=[PickCube-v1]" per_head=true
"""

from __future__ import annotations

import sys

from uatorchrl.calibration.calibrate import calibrate
from uatorchrl.cli import parse, report_errors


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("calibrate", argv)  # CalibrateConfig: recipes/configs/calibrate.yaml + overrides
    result = calibrate(cfg)
    print(f"temperatures: {result['temperatures']}; tables: {result['out']}/calibration.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
