"""Failure prediction, selective deployment and conformal voxel sets: the uncertainty report.

Fits the success predictor on the rollouts of the ``calib`` seed split (an ``uatorchrl
evaluate split=calib`` folder), judges it on the ``test`` split's rollouts (AUROC at the first
keyframe and over the episode, ECE and reliability of P(success), an ablation of the signals),
chooses a Learn-then-Test risk threshold per ``epsilon`` and measures it on the test episodes;
with ``conformal.checkpoint`` set, adds the conformal voxel sets of the expert keyframes
(quantile on the calib demos, coverage on the test demos). Writes ``uncertainty.json``,
``uncertainty.md``, ``success_model.json`` and PNGs under ``out``.

Usage (the same as ``uatorchrl failure``; keys: ``--help``)::

    python recipes/failure_report.py calib=outputs/calib test=outputs/evaluate
    python recipes/failure_report.py calib=outputs/calib test=outputs/evaluate \
        conformal.checkpoint=runs/ten/policy.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

from uatorchrl.cli import parse, report_errors
from uatorchrl.studies.failure_report import TABLES_FILE, failure


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("failure", argv)  # FailureConfig: recipes/configs/failure.yaml + overrides
    failure(cfg)
    print(Path(cfg.out, TABLES_FILE).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
