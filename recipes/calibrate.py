"""Fit per-task temperatures of a trained voxel actor on the ``calib`` demonstrations.

For every task: run the actor (no augmentation, deterministic) over the keyframes of the first
``--episodes`` calibration episodes, fit the temperature that minimises their NLL (shared by the
four heads as in the paper, or one per head with ``--per-head``), and report NLL / ECE before and
after. Writes, under ``--out`` (default: ``<checkpoint dir>/calibration``):

* ``temperatures.json`` — the :class:`~uatorchrl.modules.temperature.TemperatureScaler` that
  ``recipes/evaluate.py`` loads for ``ua-calibrated``;
* ``calibration.csv`` and ``calibration.md`` — per task and head: keyframes, T, NLL and ECE
  before / after;
* ``reliability/<task>_<head>.png`` — before / after reliability diagrams (translation, joint).

Examples:
    python recipes/calibrate.py --checkpoint checkpoints/policy.pt
    python recipes/calibrate.py --checkpoint runs/six/policy.pt --tasks PickCube-v1 --per-head
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from uatorchrl.calibration.metrics import calibration_report
from uatorchrl.calibration.reliability import plot_reliability_diagram
from uatorchrl.checkpoint import CheckpointError, load_actor
from uatorchrl.data.splits import CALIB_EPISODES
from uatorchrl.heads import HEADS
from uatorchrl.modules import TemperatureScaler
from uatorchrl.training import calibration_set

TEMPERATURES = "temperatures.json"
REPORT_HEADS = ("translation", "rotation", "gripper", "collision", "joint")
PLOT_HEADS = ("translation", "joint")


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of the recipe."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint", default="checkpoints/policy.pt", help="policy or training checkpoint"
    )
    p.add_argument("--demos", default="data/demos", help="demo root directory")
    p.add_argument("--tasks", nargs="+", default=None, help="default: the checkpoint's tasks")
    p.add_argument("--split", default="calib")
    p.add_argument(
        "--episodes", type=int, default=CALIB_EPISODES, help="calibration episodes per task"
    )
    p.add_argument("--per-head", action="store_true", help="one temperature per head")
    p.add_argument("--bins", type=int, default=15, help="reliability bins")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--out", default=None, help="default: <checkpoint dir>/calibration")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    return p


def calibrate(args: argparse.Namespace) -> dict[str, Any]:
    """Fit and report every task; returns ``{"rows", "temperatures", "out"}``.

    Raises:
        CheckpointError: the checkpoint is missing, corrupt or does not fit its config.
        FileNotFoundError: no calibration demos for a task (the message names the command).
        ValueError: a task the checkpoint was not trained on, or ``--episodes < 1``.
    """
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    actor, info = load_actor(args.checkpoint)
    tasks = list(args.tasks or info["tasks"])
    unknown = [t for t in tasks if info["tasks"] and t not in info["tasks"]]
    if unknown:
        raise ValueError(
            f"the checkpoint {args.checkpoint} was trained on {info['tasks']}, not on {unknown}"
        )
    out = Path(args.out) if args.out else Path(args.checkpoint).parent / "calibration"
    out.mkdir(parents=True, exist_ok=True)
    scaler = TemperatureScaler(per_head=args.per_head)
    rows: list[dict[str, Any]] = []
    for task in tasks:
        t0 = time.perf_counter()
        kf, seeds, cache = calibration_set(
            actor, args.demos, task, args.split, args.episodes, args.batch
        )
        fit = scaler.fit(task, cache.logits, cache.target, n_bins=args.bins)
        temps = scaler.temperature(task)
        scaled = {
            h: cache.logits[h] / (temps[h] if isinstance(temps, dict) else temps) for h in HEADS
        }
        before = calibration_report(cache.logits, cache.target, HEADS, n_bins=args.bins)
        after = calibration_report(scaled, cache.target, HEADS, n_bins=args.bins)
        for head in REPORT_HEADS:
            t_head = temps[head] if isinstance(temps, dict) and head in temps else temps
            rows.append(
                {
                    "task": task,
                    "head": head,
                    "episodes": len(seeds),
                    "keyframes": int(kf.batch_size[0]),
                    "temperature": t_head if not isinstance(t_head, dict) else "",
                    "nll_before": max(before[head].nll, 0.0),  # -1e-12 is float noise
                    "nll_after": max(after[head].nll, 0.0),
                    "ece_before": before[head].ece,
                    "ece_after": after[head].ece,
                    "accuracy": float(
                        (before[head].bins.accuracy * before[head].bins.count).sum()
                        / max(int(before[head].bins.count.sum()), 1)
                    ),
                    "converged": fit.converged,
                    "seconds": round(time.perf_counter() - t0, 2),
                }
            )
        for head in PLOT_HEADS:
            plot_reliability_diagram(
                before[head].bins,
                after[head].bins,
                out / "reliability" / f"{task}_{head}.png",
                title=f"{task} — {head} (T = {_fmt_t(temps)})",
            )
        print(
            f"{task}: T = {_fmt_t(temps)}; translation ECE {before['translation'].ece:.3f} -> "
            f"{after['translation'].ece:.3f}, joint NLL {before['joint'].nll:.3f} -> "
            f"{after['joint'].nll:.3f} ({kf.batch_size[0]} keyframes, {len(seeds)} episodes)"
        )
    scaler.save(out / TEMPERATURES)
    _write_tables(rows, out, args)
    return {"rows": rows, "temperatures": out / TEMPERATURES, "out": out}


def _fmt_t(temps: float | dict[str, float]) -> str:
    if isinstance(temps, dict):
        return ", ".join(f"{h} {t:.3g}" for h, t in temps.items())
    return f"{temps:.3g}"


def _write_tables(rows: list[dict[str, Any]], out: Path, args: argparse.Namespace) -> None:
    with open(out / "calibration.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"Calibration of `{args.checkpoint}` on the `{args.split}` split "
        f"({args.episodes} episodes per task), {'per-head' if args.per_head else 'shared'} "
        "temperature.",
        "",
        "| task | head | keyframes | T | accuracy | NLL before | NLL after | ECE before | ECE after |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        t = f"{r['temperature']:.3f}" if isinstance(r["temperature"], float) else "—"
        lines.append(
            f"| {r['task']} | {r['head']} | {r['keyframes']} | {t} | {r['accuracy']:.3f} | "
            f"{r['nll_before']:.3f} | {r['nll_after']:.3f} | {r['ece_before']:.3f} | "
            f"{r['ece_after']:.3f} |"
        )
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    (out / "calibration.json").write_text(json.dumps(rows, indent=1, default=str))


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    args = build_parser().parse_args(argv)
    try:
        result = calibrate(args)
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"temperatures: {result['temperatures']}; tables: {result['out']}/calibration.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
