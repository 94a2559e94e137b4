"""Over- and under-confident policies: each policy's fitted temperatures, its calibration
before and after, and how they move with training.

A policy's calibration is what ``uatorchrl calibrate`` wrote for it (``calibration.json``: per
task and head, T, NLL and ECE before / after, their episode-bootstrap intervals); a second run
with ``per_head=true`` adds each head's own T. :func:`calibration_summary` reads one policy's
pair of folders into one entry per task, :func:`temperature_figure` draws every policy's shared
T per task against its training steps (a policy is *over-confident* on a task when its fitted
T exceeds 1: dividing the logits by it flattens the heatmap).

Examples:
    >>> from uatorchrl.studies.regimes import calibration_summary
    >>> entry = calibration_summary("checkpoints/ten_task/calibration")  # doctest: +SKIP
    >>> entry["tasks"]["PushCube-v1"]["temperature"]  # doctest: +SKIP
    0.9968628724830345
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uatorchrl.errors import ConfigError

__all__ = ["OVERCONFIDENT_T", "calibration_summary", "studies_of", "temperature_figure"]

OVERCONFIDENT_T = 1.5
"""The shared T above which a task counts as clearly over-confident (the fourth study's rule:
the paper's PerAct temperatures are 2.6-6.9)."""

_HEADS = ("translation", "rotation", "gripper", "collision")


def _rows(folder: Path) -> list[dict[str, Any]]:
    path = Path(folder) / "calibration.json"
    if not path.is_file():
        raise ConfigError(
            f"{path} not found; run `uatorchrl calibrate checkpoint=<policy> out={folder}` first"
        )
    return json.loads(path.read_text())


def _ci(row: dict[str, Any], metric: str, when: str) -> list[float] | None:
    lo, hi = row.get(f"{metric}_{when}_lo"), row.get(f"{metric}_{when}_hi")
    return None if lo is None or hi is None else [float(lo), float(hi)]


def calibration_summary(
    shared: str | Path,
    per_head: str | Path | None = None,
    *,
    tasks: Sequence[str] | None = None,
) -> dict[str, Any]:
    """One policy's calibration, per task, from its ``uatorchrl calibrate`` folders.

    Args:
        shared: the folder of the shared-T calibration (its ``calibration.json``).
        per_head: the folder of the same policy's ``per_head=true`` calibration, or ``None``.
        tasks: the tasks counted in ``tasks_above`` and ``median_temperature`` (default:
            every task of ``shared``); every task is listed under ``tasks``.

    Returns:
        ``{"tasks": {task: {"temperature", "temperature_per_head", "episodes", "keyframes",
        "nll_before", "nll_after", "nll_before_ci95", "nll_after_ci95" (joint action),
        "ece_before", "ece_after", "ece_before_ci95", "ece_after_ci95" (translation),
        "translation_nll_before", "translation_nll_after", "cv_nll_t1", "cv_nll_shared"
        (joint, held out)}}, "median_temperature", "tasks_above": {"threshold", "count", "of"}}``.

    Raises:
        ConfigError: a folder without ``calibration.json``, or a task it lacks.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> rows = [{"task": t, "head": h, "temperature": T, "episodes": 25, "keyframes": 75,
        ...          "nll_before": 2.0, "nll_after": 1.9, "ece_before": 0.2, "ece_after": 0.1}
        ...         for t, T in (("A", 2.0), ("B", 0.8)) for h in ("translation", "joint")]
        >>> _ = (d / "calibration.json").write_text(json.dumps(rows))
        >>> s = calibration_summary(d)
        >>> s["median_temperature"], s["tasks_above"]
        (1.4, {'threshold': 1.5, 'count': 1, 'of': 2})
    """
    rows = _rows(Path(shared))
    by = {(r["task"], r["head"]): r for r in rows}
    heads = {}
    if per_head is not None:
        heads = {(r["task"], r["head"]): r for r in _rows(Path(per_head))}
    every = list(dict.fromkeys(r["task"] for r in rows))
    counted = list(tasks or every)
    missing = [t for t in counted if (t, "joint") not in by]
    if missing:
        raise ConfigError(f"{shared} has no calibration of {missing}; calibrate those tasks")
    out: dict[str, dict[str, Any]] = {}
    for task in every:
        joint, tr = by[task, "joint"], by.get((task, "translation"), {})
        own = None
        if heads:
            own = {
                h: float(heads[task, h]["temperature"]) for h in _HEADS if (task, h) in heads
            } or None
        out[task] = {
            "temperature": float(joint["temperature"]),
            "temperature_per_head": own,
            "episodes": joint.get("episodes"),
            "keyframes": joint.get("keyframes"),
            "nll_before": joint["nll_before"],
            "nll_after": joint["nll_after"],
            "nll_before_ci95": _ci(joint, "nll", "before"),
            "nll_after_ci95": _ci(joint, "nll", "after"),
            "cv_nll_t1": joint.get("cv_nll_t1"),
            "cv_nll_shared": joint.get("cv_nll_shared"),
            "translation_nll_before": tr.get("nll_before"),
            "translation_nll_after": tr.get("nll_after"),
            "ece_before": tr.get("ece_before"),
            "ece_after": tr.get("ece_after"),
            "ece_before_ci95": _ci(tr, "ece", "before"),
            "ece_after_ci95": _ci(tr, "ece", "after"),
        }
    temps = [out[t]["temperature"] for t in counted]
    return {
        "tasks": out,
        "median_temperature": float(np.median(temps)),
        "tasks_above": {
            "threshold": OVERCONFIDENT_T,
            "count": int(sum(t > OVERCONFIDENT_T for t in temps)),
            "of": len(temps),
        },
    }


_STUDY_KEYS = ("checkpoint_sha256", "seeds", "tasks", "comparisons")


def studies_of(sha256: str, reports: Sequence[str | Path]) -> dict[str, dict[str, Any]]:
    """The registered studies run on one policy: of ``uatorchrl study`` reports, those whose
    ``checkpoint_sha256`` is the policy's, each cut to its checkpoint, seeds, per-task counts
    and comparisons (``{a, b, pairs, diff_points, ci95, p_mcnemar, p_holm, ...}``).

    A policy is matched by its file's hash, not its name, so a copy shipped under another path
    (``checkpoints/overconfident/policy.pt`` is the fine-tune's ``policy_step600.pt``) still
    finds its studies, and a retrained file with the same name does not.

    Args:
        sha256: the policy file's SHA-256 (:func:`uatorchrl.evaluation.store.sha256_file`).
        reports: study report files; missing ones are skipped (a study not yet run).

    Returns:
        ``{report path: {checkpoint_sha256, seeds, tasks, comparisons}}``, in the order given.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> f = Path(tempfile.mkdtemp()) / "study.json"
        >>> _ = f.write_text(json.dumps({"checkpoint_sha256": "ab", "seeds": {}, "tasks": {},
        ...                              "comparisons": [], "bootstrap": {}}))
        >>> sorted(studies_of("ab", [f])[str(f)])
        ['checkpoint_sha256', 'comparisons', 'seeds', 'tasks']
        >>> studies_of("cd", [f])
        {}
    """
    out: dict[str, dict[str, Any]] = {}
    for report in reports:
        path = Path(report)
        if not path.is_file():
            continue
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not a study report (not JSON: {e}); rerun its "
                              "`uatorchrl study` step") from None  # fmt: skip
        missing = [k for k in _STUDY_KEYS if k not in doc]
        if missing:
            raise ConfigError(f"{path} is not a study report (no {', '.join(missing)}); rerun "
                              "its `uatorchrl study` step")  # fmt: skip
        if doc["checkpoint_sha256"] == sha256:
            out[str(report)] = {k: doc[k] for k in _STUDY_KEYS}
    return out


def temperature_figure(
    policies: Sequence[dict[str, Any]],
    path: str | Path,
    *,
    tasks: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Shared T per task against training steps, one series per training run.

    Args:
        policies: entries with ``"run"`` (the series' label), ``"training_steps"`` and
            ``"calibration"`` (a :func:`calibration_summary`).
        path: the PNG to write.
        tasks: the tasks drawn (default: every task of the first policy).
        title: the figure's title.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not policies:
        raise ValueError("no policies to draw; pass at least one calibration summary")
    tasks = list(tasks or policies[0]["calibration"]["tasks"])
    runs = list(dict.fromkeys(p["run"] for p in policies))
    fig, ax = plt.subplots(figsize=(8, 4.8))
    colours = plt.get_cmap("tab10")
    markers = "osD^v"
    for i, task in enumerate(tasks):
        for j, run in enumerate(runs):
            pts = sorted(
                (p["training_steps"], p["calibration"]["tasks"][task]["temperature"])
                for p in policies
                if p["run"] == run and task in p["calibration"]["tasks"]
            )
            if not pts:
                continue
            x, y = zip(*pts)
            ax.plot(x, y, marker=markers[j % len(markers)], color=colours(i % 10), lw=1,
                    ms=4, alpha=0.8, ls="-" if j == 0 else "--",
                    label=task.removesuffix("-v1") if j == 0 else None)  # fmt: skip
    for j, run in enumerate(runs):
        pts = sorted(
            (p["training_steps"], float(np.median(
                [p["calibration"]["tasks"][t]["temperature"] for t in tasks
                 if t in p["calibration"]["tasks"]])))
            for p in policies if p["run"] == run
        )  # fmt: skip
        x, y = zip(*pts)
        ax.plot(x, y, marker=markers[j % len(markers)], color="black", lw=2.5,
                ls="-" if j == 0 else "--", label=f"median: {run}")  # fmt: skip
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.axhline(OVERCONFIDENT_T, color="grey", lw=0.8, ls=":")
    ax.text(ax.get_xlim()[0], OVERCONFIDENT_T, f" T = {OVERCONFIDENT_T} ", va="bottom",
            fontsize=8, color="grey")  # fmt: skip
    ax.set_xlabel("training steps (batch 8)")
    ax.set_ylabel("fitted shared temperature T")
    ax.set_title(title or "Calibration-fitted temperature against training (T > 1: over-confident)")
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
