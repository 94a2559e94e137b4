"""Does the offline proxy rank the selectors as rollouts do? Per task, on the tuning rollouts.

The sweep (:mod:`uatorchrl.calibration.sweep`) scores a selector offline by its hit rate: how
often the selected voxel lies within 2 voxels of the expert's on held-out calibration keyframes.
``uatorchrl tune`` measures each candidate's success online. :func:`proxy_agreement` pairs the
two per task, for the candidates the sweep scored: the Spearman rank correlation across them,
and whether the proxy's best is the rollouts' best. Online success is taken on the seeds every
policy played (the first look's block: an eliminated candidate stops there), so no candidate is
scored on seeds the others did not see.

Examples:
    >>> rows = [{"method": "greedy", "per_task": {"T": 0.5}},
    ...         {"method": "exact", "tau": 2.0, "temperature_mode": "shared", "per_task": {"T": 0.6}}]
    >>> sweep_row(rows, {"method": "exact", "tau": 2.0})["per_task"]
    {'T': 0.6}
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["proxy_agreement", "sweep_row"]

_KEYS = ("tau", "search_size", "search_step", "alpha", "top_k", "center", "ties", "beta",
         "region_threshold")  # fmt: skip


def sweep_row(rows: Sequence[Mapping[str, Any]], settings: Mapping[str, Any]) -> dict | None:
    """The sweep row (shared T) of selector ``settings`` (``method`` and its keys), or ``None``
    if the sweep did not score it."""
    if settings["method"] == "greedy":
        return next((dict(r) for r in rows if r["method"] == "greedy"), None)
    for r in rows:
        if r["method"] != settings["method"] or (r.get("temperature_mode") or "shared") != "shared":
            continue
        if all(r.get(k) == settings.get(k) for k in _KEYS if settings.get(k) is not None):
            # the row's own extra settings must be the selector's defaults where unset
            extra = [k for k in _KEYS if r.get(k) is not None and settings.get(k) is None]
            if settings["method"] in ("sparse",) and extra:
                continue
            return dict(r)
    return None


def proxy_agreement(
    tune_folder: str | os.PathLike,
    selector_file: str | os.PathLike | None = None,
    *,
    seeds: int | None = None,
    offline: Mapping[str, Mapping[str, float]] | None = None,
) -> dict[str, Any]:
    """Per task: offline hit rate and online success of each candidate the sweep scored, their
    Spearman correlation and whether the two agree on the best.

    Args:
        tune_folder: a ``uatorchrl tune`` out folder (``tune.json``, ``episodes.jsonl``).
        selector_file: the sweep's ``selector.json`` (per-task hit rates of its candidates).
        seeds: online success on the first this many seeds of each task (``None``: the first
            look's, which every policy played).
        offline: another offline score instead of the sweep's hit rate: candidate name (the
            tuning's, ``"greedy"`` included) -> task -> score (e.g. the counterfactual
            one-keyframe score, :mod:`uatorchrl.studies.counterfactual_check`).

    Returns:
        ``{"seeds", "tasks": {task: {"candidates": {name: {"offline", "online"}}, "spearman",
        "offline_best", "online_best", "agree"}}, "agree_tasks", "unscored"}``.
    """
    from scipy.stats import spearmanr

    from uatorchrl.evaluation.store import read_episodes
    from uatorchrl.evaluation.tune import CANDIDATES, TUNE_FILE

    folder = Path(tune_folder)
    doc = json.loads((folder / TUNE_FILE).read_text())
    if (selector_file is None) == (offline is None):
        raise ValueError("give one offline score: selector_file (the sweep's) or offline")
    n = int(seeds or doc["rule"]["looks"][0])
    first = doc["seeds"]["first"]
    wanted = set(range(first, first + n))
    names = ["greedy", *doc["candidates"]]
    settings = {"greedy": {"method": "greedy"}, **{k: CANDIDATES[k] for k in doc["candidates"]}}
    if offline is None:
        rows = json.loads(Path(selector_file).read_text())["candidates"]
        table = {k: sweep_row(rows, s) for k, s in settings.items()}
    else:
        table = {k: ({"per_task": dict(offline[k])} if k in offline else None) for k in names}
    scored = [k for k in names if table[k] is not None]
    online: dict[tuple[str, str], list[int]] = {}
    for r in read_episodes(folder):
        if r.get("seed") in wanted:
            online.setdefault((r["task"], r["candidate"]), []).append(int(r["success"]))
    out: dict[str, Any] = {
        "seeds": n,
        "tasks": {},
        "unscored": [k for k in names if k not in scored],
    }
    for task in doc["tasks"]:
        cands = {}
        for k in scored:
            got = online.get((task, k), [])
            score = table[k]["per_task"].get(task)
            if len(got) == n and score is not None:
                cands[k] = {"offline": float(score),
                            "online": float(np.mean(got))}  # fmt: skip
        if len(cands) < 3:
            continue
        off = [c["offline"] for c in cands.values()]
        on = [c["online"] for c in cands.values()]
        rho = spearmanr(off, on).statistic
        best_on = max(on)
        off_best = max(cands, key=lambda k: cands[k]["offline"])
        out["tasks"][task] = {
            "candidates": cands,
            "spearman": None if rho != rho else float(rho),
            "offline_best": off_best,
            "online_best": [k for k in cands if cands[k]["online"] == best_on],
            "agree": cands[off_best]["online"] == best_on,
        }
    out["agree_tasks"] = sum(t["agree"] for t in out["tasks"].values())
    return out
