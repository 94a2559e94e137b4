"""Fit per-task temperatures of a voxel actor on calibration demonstrations, and report them.

For every task: run the actor (no augmentation) over the keyframes of the first ``episodes``
calibration episodes (:func:`~uatorchrl.calibration.calibration_set.calibration_set`), fit the
temperature that minimises their NLL (shared by the four heads as in the paper, or one per head
with ``per_head``), and report NLL / ECE before and after. Writes under ``out`` (default
``<checkpoint dir>/calibration``):

* ``temperatures.json`` — the :class:`~uatorchrl.modules.temperature.TemperatureScaler` that
  ``uatorchrl evaluate`` loads for ``ua-calibrated``;
* ``calibration.csv``, ``calibration.json`` and ``calibration.md`` — per task and head:
  keyframes, T, accuracy, NLL and ECE before / after, and (see below) the held-out NLL of
  ``T = 1``, the shared and the per-head ``T``, whether the head is separable, for
  translation the ECE's 95 % episode-bootstrap interval, and for translation and the joint
  action the NLL's;
* ``reliability/<task>_<head>.png`` — before / after reliability diagrams (translation, joint;
  ``plots=false``: none).

The in-sample "NLL after" cannot be worse than before (``T`` minimises it); whether a variant
generalises is read from the cross-validated columns (:mod:`uatorchrl.calibration.cross_validation`):
``cv_nll_t1``, ``cv_nll_shared`` and ``cv_nll_per_head`` are the mean held-out NLL over ``folds``
episode folds (``T`` fitted on the other folds; ``folds=0`` turns them off, ``null`` values).
``ece_{before,after}_{lo,hi}`` (translation rows) bound the ECE with a 95 % percentile interval
of an episode-level bootstrap (``bootstrap`` resamples, seed 0; ``bootstrap=0`` turns it off);
``nll_{before,after}_{lo,hi}`` (translation and joint rows) bound the NLL with the same resamples.

``compare_temperatures=<temperatures.json>`` (e.g. the nominal temperatures, when these demos
were recorded under a deployment variation) adds per row the other file's ``T`` and its NLL and
ECE on these keyframes (``temperature_compared``, ``nll_compared``, ``ece_compared``, and for
translation its bootstrap interval): the other ``T`` never saw these demos, so compare its NLL
with the cross-validated ``cv_nll_shared`` / ``cv_nll_per_head``, not with the in-sample "after".

Separable heads: a head whose own NLL-minimising ``T`` runs to the lower bound ``1e-4`` (every
calibration prediction correct; typical of the gripper and collision heads on 75-125 keyframes)
is flagged ``separable``. With ``per_head=true`` it gets the task's shared ``T`` instead of
``1e-4`` (:func:`~uatorchrl.calibration.cross_validation.fit_head_temperatures` says why); the
table marks its ``T`` with ``*``. With the shared ``T`` the flag is informational.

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

import numpy as np
import torch

from uatorchrl.calibration.calibration_set import calibration_set
from uatorchrl.calibration.cross_validation import (
    MODES,
    HeadTemperatures,
    bootstrap_ece,
    bootstrap_nll,
    cross_validate,
    fit_head_temperatures,
)
from uatorchrl.calibration.reliability import plot_reliability_diagram
from uatorchrl.checkpoint import check_tasks, load_actor
from uatorchrl.config import CalibrateConfig
from uatorchrl.errors import ConfigError
from uatorchrl.heads import HEADS
from uatorchrl.inputs import read_temperature_file
from uatorchrl.metrics import calibration_report
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.modules.temperature_fit import TemperatureFit, fit_temperature
from uatorchrl.shipped import check_writable

__all__ = ["calibrate"]

TEMPERATURES = "temperatures.json"
REPORT_HEADS = ("translation", "rotation", "gripper", "collision", "joint")
PLOT_HEADS = ("translation", "joint")
BOOTSTRAP_HEAD = "translation"
_FIT_RECORD = ("converged", "nll_before", "nll_after", "ece_before", "ece_after", "n_samples")


def calibrate(cfg: CalibrateConfig) -> dict[str, Any]:
    """Fit and report every task; returns ``{"rows", "temperatures", "out"}``.

    Raises:
        CheckpointError: the checkpoint is missing, corrupt or does not fit its config.
        DemosNotFoundError: no calibration demos for a task (the message names the command).
        ConfigError: a task the checkpoint was not trained on, ``episodes < 1``, ``folds`` 1 or
            negative, or ``bootstrap < 0``.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {cfg.episodes}: set episodes=N")
    if cfg.folds < 0 or cfg.folds == 1:
        raise ConfigError(f"folds must be 0 (off) or >= 2, got {cfg.folds}: set folds=K")
    if cfg.bootstrap < 0:
        raise ConfigError(f"bootstrap must be >= 0 (0: off), got {cfg.bootstrap}")
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    check_tasks(info["tasks"], tasks, cfg.checkpoint)
    other = _compared(cfg.compare_temperatures, tasks)
    out = Path(cfg.out) if cfg.out else Path(cfg.checkpoint).parent / "calibration"
    check_writable(out / "temperatures.json", "out", cfg.write_shipped)
    out.mkdir(parents=True, exist_ok=True)
    scaler = TemperatureScaler(per_head=cfg.per_head)
    rows: list[dict[str, Any]] = []
    for task in tasks:
        t0 = time.perf_counter()
        kf, seeds, cache = calibration_set(
            actor, cfg.demos, task, cfg.split, cfg.episodes, cfg.batch
        )
        ep_of = np.array([int(s) for s in kf["episode_seed"].flatten().tolist()])
        shared_fit = fit_temperature(cache.logits, cache.target, n_bins=cfg.bins)
        ht = fit_head_temperatures(cache.logits, cache.target, shared_fit=shared_fit)
        if cfg.per_head:
            scaler.set_temperature(task, {h: ht.treated[h] for h in HEADS})
        else:
            scaler.set_temperature(task, ht.shared)
        temps = scaler.temperature(task)
        scaled = {
            h: cache.logits[h] / (temps[h] if isinstance(temps, dict) else temps) for h in HEADS
        }
        before = calibration_report(cache.logits, cache.target, HEADS, n_bins=cfg.bins)
        after = calibration_report(scaled, cache.target, HEADS, n_bins=cfg.bins)
        converged = _record_fit(scaler, task, cfg.per_head, ht, shared_fit, before, after)
        cv = None
        if cfg.folds and len(seeds) >= 2:
            cv = cross_validate(cache.logits, cache.target, ep_of, cfg.folds, modes=MODES)
        elif cfg.folds:
            print(f"{task}: 1 calibration episode, no cross-validation (needs 2 or more)")
        boot: dict[str, tuple[float, float, float]] = {}
        if cfg.bootstrap:
            t_tr = temps[BOOTSTRAP_HEAD] if isinstance(temps, dict) else temps
            for when, t in (("before", 1.0), ("after", t_tr)):
                boot[when] = bootstrap_ece(
                    cache.logits,
                    cache.target,
                    BOOTSTRAP_HEAD,
                    ep_of,
                    n_boot=cfg.bootstrap,
                    seed=0,
                    n_bins=cfg.bins,
                    temperature=t,
                )
        nll_boot: dict[tuple[str, str], tuple[float, float, float]] = {}
        if cfg.bootstrap:  # NLL intervals of the translation head and of the joint action
            for when, t in (("before", 1.0), ("after", temps)):
                for head, hs in ((BOOTSTRAP_HEAD, BOOTSTRAP_HEAD), ("joint", HEADS)):
                    nll_boot[when, head] = bootstrap_nll(
                        cache.logits, cache.target, hs, ep_of, n_boot=cfg.bootstrap, seed=0,
                        temperature=t,
                    )  # fmt: skip
        compared, compared_boot = None, None
        if other is not None:
            t_other = other.temperature(task)
            compared = calibration_report(
                {h: cache.logits[h] / _head_t(t_other, h) for h in HEADS},
                cache.target,
                HEADS,
                n_bins=cfg.bins,
            )
            if cfg.bootstrap:
                compared_boot = bootstrap_ece(
                    cache.logits, cache.target, BOOTSTRAP_HEAD, ep_of, n_boot=cfg.bootstrap,
                    seed=0, n_bins=cfg.bins, temperature=_head_t(t_other, BOOTSTRAP_HEAD),
                )  # fmt: skip
        seconds = round(time.perf_counter() - t0, 2)
        for head in REPORT_HEADS:
            t_head = temps[head] if isinstance(temps, dict) and head in temps else temps
            row = {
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
                "converged": converged,
                "seconds": seconds,
                "separable": ht.separable.get(head) if head in HEADS else None,
                "cv_folds": cv["folds"] if cv else None,
                "cv_nll_t1": cv["t1"][head] if cv else None,
                "cv_nll_shared": cv["shared"][head] if cv else None,
                "cv_nll_per_head": cv["per_head"][head] if cv else None,
            }
            for when in ("before", "after"):
                b = boot.get(when) if head == BOOTSTRAP_HEAD else None
                row[f"ece_{when}_lo"] = b[1] if b else None
                row[f"ece_{when}_hi"] = b[2] if b else None
            for when in ("before", "after"):
                b = nll_boot.get((when, head))
                row[f"nll_{when}_lo"] = max(b[1], 0.0) if b else None
                row[f"nll_{when}_hi"] = max(b[2], 0.0) if b else None
            if compared is not None:
                t_o = other.temperature(task)
                row["temperature_compared"] = (
                    _head_t(t_o, head)
                    if head in HEADS
                    else (t_o if not isinstance(t_o, dict) else "")
                )
                row["nll_compared"] = max(compared[head].nll, 0.0)
                row["ece_compared"] = compared[head].ece
                b = compared_boot if head == BOOTSTRAP_HEAD else None
                row["ece_compared_lo"] = b[1] if b else None
                row["ece_compared_hi"] = b[2] if b else None
            rows.append(row)
        for head in PLOT_HEADS if cfg.plots else ():
            plot_reliability_diagram(
                before[head].bins,
                after[head].bins,
                out / "reliability" / f"{task}_{head}.png",
                title=f"{task} — {head} (T = {_fmt_t(temps)})",
            )
        sep = [h for h in HEADS if ht.separable.get(h)]
        note = ""
        if sep:
            note = f"; separable: {', '.join(sep)} (own T -> 1e-4; " + (
                f"using the shared T {ht.fallback:.3g})" if cfg.per_head else "shared T used)"
            )
        cv_note = ""
        if cv:
            cv_note = (
                f"; held-out joint NLL T=1 {cv['t1']['joint']:.3f}, shared "
                f"{cv['shared']['joint']:.3f}, per-head {cv['per_head']['joint']:.3f} "
                f"({cv['folds']} folds)"
            )
        print(
            f"{task}: T = {_fmt_t(temps)}; translation ECE {before['translation'].ece:.3f} -> "
            f"{after['translation'].ece:.3f}, joint NLL {before['joint'].nll:.3f} -> "
            f"{after['joint'].nll:.3f} ({kf.batch_size[0]} keyframes, {len(seeds)} episodes)"
            f"{cv_note}{note}"
        )
    scaler.save(out / TEMPERATURES)
    _write_tables(rows, out, cfg)
    return {"rows": rows, "temperatures": out / TEMPERATURES, "out": out}


def _compared(path: str | None, tasks: list[str]) -> TemperatureScaler | None:
    """The temperatures to compare with, checked to cover the tasks."""
    if path is None:
        return None
    if not Path(path).is_file():
        raise ConfigError(f"compare_temperatures {path} not found; give a temperatures.json")
    other = read_temperature_file(path, "compare_temperatures")
    missing = [t for t in tasks if t not in other.tasks]
    if missing:
        raise ConfigError(
            f"compare_temperatures {path} has no temperature for {missing}; compare with a file "
            "that covers the tasks, or set tasks=[...]"
        )
    return other


def _head_t(t: float | dict[str, float], head: str) -> float:
    return t[head] if isinstance(t, dict) else t


def _record_fit(
    scaler: TemperatureScaler,
    task: str,
    per_head: bool,
    ht: HeadTemperatures,
    shared_fit: TemperatureFit,
    before: dict,
    after: dict,
) -> bool:
    """Store the fit report that ``temperatures.json`` carries (``set_temperature`` drops it).

    Shared mode: the shared fit's own report, as ``TemperatureScaler.fit`` stores it. Per-head
    mode: NLL / ECE of the temperatures actually set (separable heads treated), and
    ``converged`` = every head's own fit converged, or was treated with a converged shared fit.
    """
    if not per_head:
        record = {k: getattr(shared_fit, k) for k in _FIT_RECORD}
        converged = bool(shared_fit.converged)
    else:
        converged = all(
            (shared_fit.converged if ht.separable[h] else ht.head_fits[h].converged) for h in HEADS
        )
        record = {
            "converged": converged,
            "nll_before": before["joint"].nll,
            "nll_after": after["joint"].nll,
            "ece_before": {h: before[h].ece for h in REPORT_HEADS},
            "ece_after": {h: after[h].ece for h in REPORT_HEADS},
            "n_samples": int(shared_fit.n_samples),
        }
    # TemperatureScaler has no public setter for the fit report of a temperature set by hand.
    scaler._fits[task] = record
    return converged


def _fmt_t(temps: float | dict[str, float]) -> str:
    if isinstance(temps, dict):
        return ", ".join(f"{h} {t:.3g}" for h, t in temps.items())
    return f"{temps:.3g}"


def _write_tables(rows: list[dict[str, Any]], out: Path, cfg: CalibrateConfig) -> None:
    with open(out / "calibration.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cv_folds = next((r["cv_folds"] for r in rows if r["cv_folds"]), None)
    # the episodes each task had (cfg.episodes is at most: a folder may hold fewer demos)
    lo, hi = min(r["episodes"] for r in rows), max(r["episodes"] for r in rows)
    used = f"{lo}" if lo == hi else f"{lo}-{hi}"
    lines = [
        f"Calibration of `{cfg.checkpoint}` on the `{cfg.split}` split "
        f"({used} episodes per task), {'per-head' if cfg.per_head else 'shared'} "
        "temperature.",
        "",
        "| task | head | keyframes | T | accuracy | NLL before | NLL after | ECE before | ECE after "
        "| CV NLL T=1 | CV NLL shared | CV NLL per-head | ECE before 95% CI | ECE after 95% CI "
        "| NLL before 95% CI | NLL after 95% CI |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        t = f"{r['temperature']:.3f}" if isinstance(r["temperature"], float) else "—"
        if r["separable"]:
            t += "*"
        lines.append(
            f"| {r['task']} | {r['head']} | {r['keyframes']} | {t} | {r['accuracy']:.3f} | "
            f"{r['nll_before']:.3f} | {r['nll_after']:.3f} | {r['ece_before']:.3f} | "
            f"{r['ece_after']:.3f} | {_num(r['cv_nll_t1'])} | {_num(r['cv_nll_shared'])} | "
            f"{_num(r['cv_nll_per_head'])} | {_ci(r, 'before')} | {_ci(r, 'after')} | "
            f"{_ci(r, 'before', 'nll')} | {_ci(r, 'after', 'nll')} |"
        )
    lines += [
        "",
        "CV NLL: mean held-out NLL over "
        + (f"{cv_folds} episode folds" if cv_folds else "episode folds (off: folds=0)")
        + " with T fitted on the other folds (per-head: separable heads get the fold's shared "
        "T). ECE and NLL 95% CI: percentile intervals of an episode-level bootstrap "
        f"({cfg.bootstrap} resamples; the ECE's for translation, the NLL's for translation "
        "and the joint action).",
    ]
    if any(r["separable"] for r in rows):
        lines += [
            "",
            "\\* separable head: every calibration prediction is correct and its own "
            "NLL-minimising T runs to the lower bound 1e-4 (infinitely confident); "
            + (
                "per-head mode uses the task's shared T for it instead."
                if cfg.per_head
                else "informational here: the shared T is used for every head."
            ),
        ]
    if "nll_compared" in rows[0]:
        lines += [
            "",
            f"Compared with `{cfg.compare_temperatures}` applied to the same keyframes (it never "
            "saw them: read its NLL against the CV columns):",
            "",
            "| task | head | T | NLL | ECE | ECE 95% CI |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for r in rows:
            t = r["temperature_compared"]
            lines.append(
                f"| {r['task']} | {r['head']} | {t:.3f} | {r['nll_compared']:.3f} | "
                f"{r['ece_compared']:.3f} | {_ci(r, 'compared')} |"
                if isinstance(t, float)
                else f"| {r['task']} | {r['head']} | — | {r['nll_compared']:.3f} | "
                f"{r['ece_compared']:.3f} | {_ci(r, 'compared')} |"
            )
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    (out / "calibration.json").write_text(json.dumps(rows, indent=1, default=str))


def _num(x: float | None) -> str:
    return "—" if x is None else f"{x:.3f}"


def _ci(r: dict[str, Any], when: str, metric: str = "ece") -> str:
    lo, hi = r.get(f"{metric}_{when}_lo"), r.get(f"{metric}_{when}_hi")
    return "—" if lo is None else f"[{lo:.3f}, {hi:.3f}]"
