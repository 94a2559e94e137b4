"""Evaluate deployment strategies of a trained voxel actor on held-out seeds (paired, resumable).

Every strategy (greedy, ua-uncalibrated, ua-calibrated) meets the same test seeds, episodes run
through TorchRL collectors (locally, or on Ray with ``collector.backend=ray``), and each finished
episode is appended to ``<out>/episodes.jsonl`` at once: run the same command again after an
interruption and it continues; change tau and only the strategies tau affects run again. The
report (``results.md``/``.csv``/``.json``, ``figure2.png``) is rewritten after every block.

Usage (the same as ``uatorchrl evaluate``; keys: ``--help``)::

    python recipes/evaluate.py                                     # recipes/configs/evaluate.yaml
    python recipes/evaluate.py --config recipes/configs/evaluate_small.yaml episodes=20
    python recipes/evaluate.py selector.tau=1.5 "tasks=[PickCube-v1,PushCube-v1]" collector.workers=2
"""

from __future__ import annotations

import sys
from pathlib import Path

from uatorchrl.cli import parse, report_errors
from uatorchrl.evaluation.evaluate import evaluate


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("evaluate", argv)  # EvaluateConfig: recipes/configs/evaluate.yaml + overrides
    result = evaluate(cfg)
    print(Path(result["config"]["out"], "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
