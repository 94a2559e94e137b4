"""Failure before the first move on the ten-task study: the first keyframes of its calibration and
test rollouts regenerated from their seeds with every extra signal and the privileged reference,
then the first-keyframe predictors fitted on calibration rows only and judged on the test rows.

Resumable (each rollout folder's rows are appended as they come). Writes
``<out>/{calib,test}/first_keyframe.jsonl`` and ``docs/results/first_keyframe.json``.

Usage::

    python scripts/first_keyframe.py                     # every episode (a few hours on 2 cores)
    python scripts/first_keyframe.py --limit 5 --out /tmp/fk --results /tmp/fk.json   # a smoke run
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uatorchrl.evaluation.store import log_lines
from uatorchrl.machine import machine_summary
from uatorchrl.studies.first_keyframe import first_keyframe_report, first_keyframe_signals

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/ten_task/policy.pt")
    p.add_argument("--snapshots", nargs="*", default=["checkpoints/ten_task/policy_step1500.pt",
                                                      "checkpoints/ten_task/policy_step3000.pt"])  # fmt: skip
    p.add_argument("--calib", default="outputs/ten_task/calib")
    p.add_argument("--test", default="outputs/ten_task/study")
    p.add_argument("--strategy", default="ua-calibrated")
    p.add_argument("--tta-draws", type=int, default=4)
    p.add_argument("--limit", type=int, default=None, help="episodes per task (default: all)")
    p.add_argument("--out", default="outputs/ten_task/first_keyframe")
    p.add_argument("--results", default="docs/results/first_keyframe.json")
    a = p.parse_args()
    rows = {}
    for split, folder in (("calib", a.calib), ("test", a.test)):
        path = first_keyframe_signals(
            ROOT / a.checkpoint, ROOT / folder, a.strategy, ROOT / a.out / split,
            snapshots=[ROOT / s for s in a.snapshots], tta_draws=a.tta_draws, limit=a.limit,
            privileged=True,
        )  # fmt: skip
        rows[split] = [json.loads(x) for x in log_lines(path)]
        bad = [(r["task"], r["seed"]) for r in rows[split] if not r["matches_log"]]
        print(f"{split}: {len(rows[split])} first keyframes; not the logged observation: {bad}")
    doc = first_keyframe_report(rows["calib"], rows["test"])
    doc["machine"] = machine_summary()
    out = ROOT / a.results
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    for r in doc["rows"]:
        w = r["auroc_within_task"]["mean"]
        print(f"{r['name']:<18} prior={r['task_prior']!s:<5} AUROC {r['auroc']:.3f}  within-task "
              f"{'-' if w is None else f'{w:.3f}'}  TPR@FPR10 {r['tpr_at_fpr10']:.3f}")  # fmt: skip
    print(f"-> {out}")


if __name__ == "__main__":
    main()
