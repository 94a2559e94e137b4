"""Failure before the first move on the ten-task study: the first keyframes of its calibration and
test rollouts regenerated from their seeds with every extra signal and the privileged reference,
then the first-keyframe predictors fitted on calibration rows only and judged on the test rows.

Resumable (each rollout folder's rows are appended as they come). Writes
``<out>/{calib,test}/first_keyframe.jsonl`` and ``docs/results/first_keyframe.json`` (the
predictors, and ``early_help``: help asked before the first move, beside today's rule).

Usage::

    python scripts/first_keyframe.py                     # every episode (a few hours on 2 cores)
    python scripts/first_keyframe.py --limit 5 --out /tmp/fk --results /tmp/fk.json   # a smoke run
    python scripts/first_keyframe.py --only test & python scripts/first_keyframe.py --only calib
    python scripts/first_keyframe.py                     # then the report
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uatorchrl.evaluation.store import log_lines
from uatorchrl.machine import machine_summary
from uatorchrl.studies.first_keyframe import (
    early_help_report,
    first_keyframe_report,
    first_keyframe_signals,
)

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
    p.add_argument("--tasks", nargs="*", default=None,
                   help="only these tasks (default: all); a second process on other tasks "
                   "writes to its own --out, merged afterwards with --merge")  # fmt: skip
    p.add_argument("--merge", nargs="*", default=[],
                   help="other --out folders whose rows are appended to --out's first")  # fmt: skip
    p.add_argument("--out", default="outputs/ten_task/first_keyframe")
    p.add_argument("--results", default="docs/results/first_keyframe.json")
    p.add_argument("--today", default="docs/results/uncertainty.json",
                   help="the failure report of the same test rollouts: today's help rule")  # fmt: skip
    p.add_argument("--only", choices=["calib", "test"], default=None,
                   help="regenerate this split's rows and stop (two processes, one per split; "
                   "a last run without it writes the report)")  # fmt: skip
    a = p.parse_args()
    for other in a.merge:
        _merge(ROOT / other, ROOT / a.out)
    rows = {}
    for split, folder in (("calib", a.calib), ("test", a.test)):
        if a.only not in (None, split):
            continue
        path = first_keyframe_signals(
            ROOT / a.checkpoint, ROOT / folder, a.strategy, ROOT / a.out / split,
            snapshots=[ROOT / s for s in a.snapshots], tta_draws=a.tta_draws, limit=a.limit,
            tasks=a.tasks,
            privileged=True,
        )  # fmt: skip
        rows[split] = [json.loads(x) for x in log_lines(path)]
        bad = [(r["task"], r["seed"]) for r in rows[split] if not r["matches_log"]]
        print(f"{split}: {len(rows[split])} first keyframes; not the logged observation: {bad}")
    if a.only:
        return
    doc = first_keyframe_report(rows["calib"], rows["test"])
    doc["early_help"] = early_help_report(rows["calib"], rows["test"])
    today = ROOT / a.today
    if today.is_file():  # today's rule (largest risk over the keyframes) on the same episodes
        keep = ("epsilon", "test_accepted_share", "test_failure_rate_accepted",
                "test_failure_rate_accepted_ci95", "test_help_keyframe_median",
                "test_help_early_share_of_failures")  # fmt: skip
        sel = json.loads(today.read_text())["selective"]
        doc["early_help"]["today"] = [{k: r.get(k) for k in keep} for r in sel]
    doc["machine"] = machine_summary()
    out = ROOT / a.results
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    for r in doc["rows"]:
        w = r["auroc_within_task"]["mean"]
        print(f"{r['name']:<18} prior={r['task_prior']!s:<5} AUROC {r['auroc']:.3f}  within-task "
              f"{'-' if w is None else f'{w:.3f}'}  TPR@FPR10 {r['tpr_at_fpr10']:.3f}")  # fmt: skip
    for r in doc["early_help"]["rows"]:
        f = r["test_failure_rate_accepted"]
        print(f"early help {r['name']:<18} eps {r['epsilon']:g}: accepted "
              f"{r['test_accepted_share']:.3f}, failure among accepted "
              f"{'-' if f is None else f'{f:.3f}'}")  # fmt: skip
    print(f"-> {out}")


def _merge(src: Path, dst: Path) -> None:
    """Append ``src``'s rows of each split that ``dst`` lacks (by task and seed) to ``dst``."""
    from uatorchrl.evaluation.store import EpisodeLog
    from uatorchrl.studies.first_keyframe import FIRST_KEYFRAME_FILE

    for split in ("calib", "test"):
        path = src / split / FIRST_KEYFRAME_FILE
        new = [json.loads(x) for x in log_lines(path)]
        if not new:
            continue
        target = dst / split / FIRST_KEYFRAME_FILE
        have = {(r["task"], r["seed"]) for r in map(json.loads, log_lines(target))}
        log = EpisodeLog(target)
        log.write_many([r for r in new if (r["task"], r["seed"]) not in have])
        log.close()
        print(f"{split}: {sum((r['task'], r['seed']) not in have for r in new)} rows from {src}")


if __name__ == "__main__":
    main()
