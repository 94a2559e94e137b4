"""Choose the selector's tau (and search size D) by k-fold cross-validation on calibration demos.

Offline criterion, as the paper's parameter sweep but without robot time: for each held-out
calibration keyframe, does the selected voxel lie within ``tolerance`` voxels (Euclidean, voxel
units) of the expert's? Per fold, the temperature is fitted on the other folds' episodes (folds
split episodes, not keyframes), then every candidate selector runs on the held-out fold's
temperature-scaled translation logits. The candidate with the best mean held-out hit rate (tasks
weighted equally; ties to the smaller tau) is written to ``out`` (default
``<checkpoint dir>/calibration/selector.json``), which ``uatorchrl evaluate`` reads with
``selector_file=<file>``.

Examples:
    >>> from uatorchrl.config import SweepConfig, load_config
    >>> cfg = load_config(SweepConfig, overrides=["taus=[1.5,5]"])
    >>> [c["tau"] for c in candidates(cfg)]
    [None, 1.5, 5.0]
    >>> result = sweep(cfg)  # doctest: +SKIP
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uatorchrl.calibration.calibration_set import calibration_set
from uatorchrl.calibration.temperature_fit import fit_temperature
from uatorchrl.checkpoint import check_tasks, load_actor
from uatorchrl.config import SweepConfig
from uatorchrl.errors import ConfigError
from uatorchrl.heads import unflatten_translation_index
from uatorchrl.modules.selector import select_voxel

__all__ = ["candidates", "choose", "hits", "sweep"]


def candidates(cfg: SweepConfig) -> list[dict[str, Any]]:
    """The selector settings to compare (greedy first, as the reference)."""
    out: list[dict[str, Any]] = [
        {"method": "greedy", "tau": None, "distance": None, "search_size": None}
    ]
    for d, t in itertools.product(cfg.distances, cfg.taus):
        out.append({"method": "exact", "tau": t, "distance": d, "search_size": None})
        for s in cfg.search_sizes:
            out.append({"method": "sparse", "tau": t, "distance": d, "search_size": s})
    return out


def choose(
    cands: Sequence[dict[str, Any]], per_task: Mapping[str, Sequence[float]]
) -> tuple[int, list[float]]:
    """The winning candidate: the best mean held-out hit rate over tasks (weighted equally).

    Args:
        cands: :func:`candidates`' list; index 0 (greedy, the reference) never wins.
        per_task: task -> hit rate of every candidate, in ``cands``' order.

    Returns:
        ``(index of the winner, every candidate's mean hit rate)``. Rates equal to 6 decimals tie;
        ties go to the smaller tau, then to the earlier candidate (exact before sparse).

    Examples:
        >>> cands = [{"tau": None}, {"tau": 3.0}, {"tau": 1.5}, {"tau": 5.0}]
        >>> choose(cands, {"a": [0.5, 0.75, 0.75, 0.5], "b": [0.5, 0.5, 0.5, 0.5]})  # a tie
        (2, [0.5, 0.625, 0.625, 0.5])
    """
    tasks = list(per_task)
    mean = [float(np.mean([per_task[t][i] for t in tasks])) for i in range(len(cands))]
    # ties (equal to 6 decimals) go to the smaller tau, then to exact over sparse
    order = sorted(range(1, len(cands)), key=lambda i: (-round(mean[i], 6), cands[i]["tau"], i))
    return order[0], mean


def _folds(seeds: list[int], k: int) -> list[list[int]]:
    return [seeds[i::k] for i in range(k)]


def hits(
    logits: torch.Tensor, target: torch.Tensor, cand: dict[str, Any], tol: float
) -> np.ndarray:
    """0/1 per keyframe: is the candidate's voxel within ``tol`` voxels of the target?"""
    grid = tuple(logits.shape[-3:])
    kw: dict[str, Any] = {}
    if cand["method"] != "greedy":
        kw = {"tau": cand["tau"], "distance": cand["distance"]}
        if cand["search_size"]:
            kw["search_size"] = cand["search_size"]
    sel = select_voxel(logits, cand["method"], **kw).index  # [B, 3]
    tgt = unflatten_translation_index(target.reshape(-1), grid)
    return ((sel.float() - tgt.float()).norm(dim=-1) <= tol).numpy().astype(np.float64)


def sweep(cfg: SweepConfig) -> dict[str, Any]:
    """Run the cross-validated sweep; returns (and writes) the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.folds < 2:
        raise ConfigError(f"folds must be >= 2, got {cfg.folds}: set folds=K")
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    check_tasks(info["tasks"], tasks, cfg.checkpoint)
    cands = candidates(cfg)
    per_task: dict[str, list[list[float]]] = {}
    for task in tasks:
        kf, seeds, cache = calibration_set(
            actor, cfg.demos, task, cfg.split, cfg.episodes, cfg.batch
        )
        if len(seeds) < cfg.folds:
            raise ConfigError(
                f"{task}: {len(seeds)} calibration episodes cannot make {cfg.folds} folds; "
                "lower folds= or record more demos"
            )
        ep_of = np.array([int(s) for s in kf["episode_seed"].flatten().tolist()])
        scores = [[] for _ in cands]  # per candidate: hits over every held-out keyframe
        for fold in _folds(seeds, cfg.folds):
            test = torch.from_numpy(np.isin(ep_of, fold))
            train = ~test
            if not cfg.calibrated:
                t = 1.0
            else:
                fit = fit_temperature(
                    {h: v[train] for h, v in cache.logits.items()},
                    {h: v[train] for h, v in cache.target.items()},
                    compute_ece=False,
                )
                t = float(fit.temperature)
            scaled = cache.logits["translation"][test].float() / t
            target = cache.target["translation"][test]
            for i, c in enumerate(cands):
                scores[i].extend(hits(scaled, target, c, cfg.tolerance).tolist())
        per_task[task] = [[float(np.mean(s))] for s in scores]
        best_i = int(np.argmax([s[0] for s in per_task[task]]))
        print(
            f"{task}: greedy hit rate {per_task[task][0][0]:.3f}; best {_name(cands[best_i])} "
            f"{per_task[task][best_i][0]:.3f}"
        )
    best, mean = choose(cands, {t: [r[0] for r in per_task[t]] for t in tasks})
    rows = [
        {**c, "hit_rate": mean[i], "per_task": {t: per_task[t][i][0] for t in tasks}}
        for i, c in enumerate(cands)
    ]
    c = cands[best]
    chosen = {"tau": c["tau"], "distance": c["distance"], "selection": c["method"]}
    if c["search_size"]:
        chosen["search_size"] = c["search_size"]
    result = {
        "checkpoint": str(cfg.checkpoint),
        "criterion": f"selected voxel within {cfg.tolerance} voxels of the expert's",
        "folds": cfg.folds,
        "episodes": cfg.episodes,
        "calibrated": cfg.calibrated,
        "tasks": tasks,
        "chosen": chosen,
        "greedy_hit_rate": mean[0],
        "best_hit_rate": mean[best],
        "candidates": rows,
    }
    out = (
        Path(cfg.out) if cfg.out else Path(cfg.checkpoint).parent / "calibration" / "selector.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"chosen {chosen} (hit rate {mean[best]:.3f}; greedy {mean[0]:.3f}) -> {out}")
    return result


def _name(c: dict[str, Any]) -> str:
    if c["method"] == "greedy":
        return "greedy"
    extra = f", D {c['search_size']:g}" if c["search_size"] else ""
    return f"{c['method']} tau {c['tau']:g} ({c['distance']}{extra})"
