"""Fit per-task temperatures of a voxel actor on calibration demonstrations, and report them.

For every task: run the actor (no augmentation) over the keyframes of the first ``episodes``
calibration episodes (:func:`~uatorchrl.calibration.calibration_set.calibration_set`), fit the
temperature that minimises their NLL (shared by the four heads as in the paper, or one per head
with ``per_head``), and report NLL / ECE before and after. Writes under ``out`` (default
``<checkpoint dir>/calibration``):

* ``temperatures.json`` — the :class:`~uatorchrl.modules.temperature.TemperatureScaler` that
  ``uatorchrl evaluate`` loads for ``ua-calibrated``;
* ``calibration.csv``, ``calibration.json`` and ``calibration.md`` — per task and head:
  keyframes, T, accuracy, NLL and ECE before / after;
* ``reliability/<task>_<head>.png`` — before / after reliability diagrams (translation, joint).

Examples:
    >>> from uatorchrl.config import CalibrateConfig, load_config
    >>> cfg = load_config(CalibrateConfig, overrides=["tasks=[PickCube-v1]"])
    >>> result = calibrate(cfg)  # doctest: +SKIP
    >>> result["temperatures"]  # doctest: +SKIP
    PosixPath('checkpoints/calibration/temperatures.json')
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import torch

from uatorchrl.calibration.calibration_set import calibration_set
from uatorchrl.calibration.metrics import calibration_report
from uatorchrl.calibration.reliability import plot_reliability_diagram
from uatorchrl.checkpoint import check_tasks, load_actor
from uatorchrl.config import CalibrateConfig
from uatorchrl.errors import ConfigError
from uatorchrl.heads import HEADS
from uatorchrl.modules.temperature import TemperatureScaler

__all__ = ["calibrate"]

TEMPERATURES = "temperatures.json"
REPORT_HEADS = ("translation", "rotation", "gripper", "collision", "joint")
PLOT_HEADS = ("translation", "joint")


def calibrate(cfg: CalibrateConfig) -> dict[str, Any]:
    """Fit and report every task; returns ``{"rows", "temperatures", "out"}``.

    Raises:
        CheckpointError: the checkpoint is missing, corrupt or does not fit its config.
        DemosNotFoundError: no calibration demos for a task (the message names the command).
        ConfigError: a task the checkpoint was not trained on, or ``episodes < 1``.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {cfg.episodes}: set episodes=N")
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    check_tasks(info["tasks"], tasks, cfg.checkpoint)
    out = Path(cfg.out) if cfg.out else Path(cfg.checkpoint).parent / "calibration"
    out.mkdir(parents=True, exist_ok=True)
    scaler = TemperatureScaler(per_head=cfg.per_head)
    rows: list[dict[str, Any]] = []
    for task in tasks:
        t0 = time.perf_counter()
        kf, seeds, cache = calibration_set(
            actor, cfg.demos, task, cfg.split, cfg.episodes, cfg.batch
        )
        fit = scaler.fit(task, cache.logits, cache.target, n_bins=cfg.bins)
        temps = scaler.temperature(task)
        scaled = {
            h: cache.logits[h] / (temps[h] if isinstance(temps, dict) else temps) for h in HEADS
        }
        before = calibration_report(cache.logits, cache.target, HEADS, n_bins=cfg.bins)
        after = calibration_report(scaled, cache.target, HEADS, n_bins=cfg.bins)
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
    _write_tables(rows, out, cfg)
    return {"rows": rows, "temperatures": out / TEMPERATURES, "out": out}


def _fmt_t(temps: float | dict[str, float]) -> str:
    if isinstance(temps, dict):
        return ", ".join(f"{h} {t:.3g}" for h, t in temps.items())
    return f"{temps:.3g}"


def _write_tables(rows: list[dict[str, Any]], out: Path, cfg: CalibrateConfig) -> None:
    with open(out / "calibration.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"Calibration of `{cfg.checkpoint}` on the `{cfg.split}` split "
        f"({cfg.episodes} episodes per task), {'per-head' if cfg.per_head else 'shared'} "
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
