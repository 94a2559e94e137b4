"""Choose the selector's tau (and search size D) by k-fold cross-validation on calibration demos.

Offline criterion, as the paper's parameter sweep but without robot time: for each held-out
calibration keyframe, does the selected voxel lie within ``tolerance`` voxels (Euclidean, voxel
units) of the expert's? Per fold, the temperature is fitted on the other folds' episodes (folds
split episodes, not keyframes), then every candidate selector runs on the held-out fold's
temperature-scaled translation logits. The candidate with the best mean held-out hit rate (tasks
weighted equally; ties to the smaller tau) is written to ``out`` (default
``<checkpoint dir>/calibration/selector.json``), which ``uatorchrl evaluate`` reads with
``selector_file=<file>``.

``temperature_modes`` (default ``["shared"]``, the paper) lets the sweep also choose how the
translation logits are scaled: ``"shared"`` divides them by the ``T`` fitted on all four heads,
``"per_head"`` by the translation head's own ``T`` (fitted on the same training folds; if the
translation head is separable there, it gets the shared ``T``, see
:func:`~uatorchrl.calibration.cross_validation.fit_head_temperatures`). With more than one mode,
every non-greedy candidate is crossed with the modes (each row and ``chosen`` then carry
``"temperature_mode"``; greedy, unaffected by ``T``, carries ``None``); ties go to the earlier
mode as listed. Deploy a ``per_head`` choice with temperatures from ``uatorchrl calibrate
per_head=true``.

Examples:
    >>> from uatorchrl.config import SweepConfig, load_config
    >>> cfg = load_config(SweepConfig, overrides=["taus=[1.5,5]"])
    >>> [c["tau"] for c in candidates(cfg)]
    [None, 1.5, 5.0]
    >>> cfg = load_config(SweepConfig, overrides=["taus=[2]", "temperature_modes=[shared,per_head]"])
    >>> [(c["tau"], c["temperature_mode"]) for c in candidates(cfg)]
    [(None, None), (2.0, 'shared'), (2.0, 'per_head')]
    >>> result = sweep(cfg)  # doctest: +SKIP
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uatorchrl.calibration.calibration_set import calibration_set
from uatorchrl.calibration.cross_validation import MODES, SEPARABLE_T, is_separable
from uatorchrl.checkpoint import check_tasks, load_actor
from uatorchrl.config import SweepConfig
from uatorchrl.errors import ConfigError
from uatorchrl.heads import unflatten_translation_index
from uatorchrl.metrics import head_confidence_correct
from uatorchrl.modules.selector import select_voxel
from uatorchrl.modules.temperature_fit import fit_temperature
from uatorchrl.shipped import check_writable

__all__ = ["candidates", "choose", "hits", "sweep"]

TRANSLATION = "translation"


def _modes(cfg: SweepConfig) -> list[str]:
    modes = list(getattr(cfg, "temperature_modes", None) or ["shared"])
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ConfigError(
            f"temperature_modes must be a non-empty list of {list(MODES)}, got {bad}: set "
            "temperature_modes=[shared,per_head]"
        )
    if len(set(modes)) != len(modes):
        raise ConfigError(f"temperature_modes lists a mode twice: {modes}")
    return modes


def _crossed(cfg: SweepConfig) -> bool:
    """Whether candidates carry a temperature mode (anything but the default ``["shared"]``)."""
    return _modes(cfg) != ["shared"]


def candidates(cfg: SweepConfig) -> list[dict[str, Any]]:
    """The selector settings to compare (greedy first, as the reference).

    With ``temperature_modes`` other than ``["shared"]``, each candidate but greedy is repeated
    once per mode (the mode varying fastest) and every candidate has a ``"temperature_mode"``
    (greedy: ``None``).
    """
    modes = _modes(cfg)
    crossed = _crossed(cfg)
    greedy: dict[str, Any] = {
        "method": "greedy",
        "tau": None,
        "distance": None,
        "search_size": None,
    }
    if crossed:
        greedy["temperature_mode"] = None
    out: list[dict[str, Any]] = [greedy]

    def add(c: dict[str, Any]) -> None:
        if crossed:
            out.extend({**c, "temperature_mode": m} for m in modes)
        else:
            out.append(c)

    for d, t in itertools.product(cfg.distances, cfg.taus):
        add({"method": "exact", "tau": t, "distance": d, "search_size": None})
        for s in cfg.search_sizes:
            add({"method": "sparse", "tau": t, "distance": d, "search_size": s})
        for beta in cfg.betas:
            add(
                {"method": "restricted", "tau": t, "distance": d, "search_size": None, "beta": beta}
            )
    for r in cfg.region_thresholds:
        add({"method": "region", "tau": None, "distance": None, "search_size": None,
             "region_threshold": r})  # fmt: skip
    if cfg.released:
        add(dict(RELEASED))
    return out


RELEASED: dict[str, Any] = {
    "method": "sparse",
    "tau": 5.0,
    "distance": "euclidean",
    "search_size": 20.0,
    "search_step": 2,
    "alpha": 1e-6,
    "top_k": 4000,
    "center": "trunc",
    "ties": "released",
}
"""The authors' released setting (Algorithm 2 as their code runs it): ``sweep released=true``."""

_EXTRA = ("search_step", "alpha", "top_k", "center", "ties", "beta", "region_threshold")
"""Candidate keys passed to :func:`~uatorchrl.modules.selector.select_voxel` when present."""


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
    order = sorted(
        range(1, len(cands)),
        key=lambda i: (-round(mean[i], 6), cands[i]["tau"] or math.inf, i),  # region: no tau
    )
    return order[0], mean


def _folds(seeds: list[int], k: int) -> list[list[int]]:
    return [seeds[i::k] for i in range(k)]


def hits(
    logits: torch.Tensor, target: torch.Tensor, cand: dict[str, Any], tol: float
) -> np.ndarray:
    """0/1 per keyframe: is the candidate's voxel within ``tol`` voxels of the target?"""
    grid = tuple(logits.shape[-3:])
    kw: dict[str, Any] = {}
    if cand["method"] == "region":
        kw = {"region_threshold": cand["region_threshold"]}
    elif cand["method"] != "greedy":
        kw = {"tau": cand["tau"], "distance": cand["distance"]}
        if cand["search_size"]:
            kw["search_size"] = cand["search_size"]
        kw.update({k: cand[k] for k in _EXTRA if k in cand})
    sel = select_voxel(logits, cand["method"], **kw).index  # [B, 3]
    tgt = unflatten_translation_index(target.reshape(-1), grid)
    return ((sel.float() - tgt.float()).norm(dim=-1) <= tol).numpy().astype(np.float64)


def sweep(cfg: SweepConfig) -> dict[str, Any]:
    """Run the cross-validated sweep; returns (and writes) the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.folds < 2:
        raise ConfigError(f"folds must be >= 2, got {cfg.folds}: set folds=K")
    out = (
        Path(cfg.out) if cfg.out else Path(cfg.checkpoint).parent / "calibration" / "selector.json"
    )
    check_writable(out, "out", cfg.write_shipped)  # before the sweep, not after it
    modes = _modes(cfg)
    if not cfg.calibrated and _crossed(cfg):
        raise ConfigError(
            f"temperature_modes={modes} needs calibrated=true (uncalibrated logits use T = 1 "
            "in every mode); drop temperature_modes or set calibrated=true"
        )
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    check_tasks(info["tasks"], tasks, cfg.checkpoint)
    cands = candidates(cfg)
    per_task: dict[str, list[list[float]]] = {}
    swings: dict[str, list[tuple[float, float]]] = {}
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
                t_of = {modes[0]: 1.0}
            else:
                t_of = _fold_temperatures(cache, train, modes)
            target = cache.target["translation"][test]
            scaled = {m: cache.logits["translation"][test].float() / t for m, t in t_of.items()}
            for i, c in enumerate(cands):
                z = scaled[c.get("temperature_mode") or modes[0]]
                scores[i].extend(hits(z, target, c, cfg.tolerance).tolist())
        per_task[task] = [[float(np.mean(s))] for s in scores]
        g = np.asarray(scores[0], dtype=bool)
        # per candidate: keyframes greedy misses and it hits (rescued), and the reverse (lost)
        swings[task] = [
            (float(np.mean(~g & np.asarray(x, bool))), float(np.mean(g & ~np.asarray(x, bool))))
            for x in scores
        ]
        best_i = int(np.argmax([s[0] for s in per_task[task]]))
        print(
            f"{task}: greedy hit rate {per_task[task][0][0]:.3f}; best {_name(cands[best_i])} "
            f"{per_task[task][best_i][0]:.3f}"
        )
    best, mean = choose(cands, {t: [r[0] for r in per_task[t]] for t in tasks})
    rows = [
        {
            **c,
            "hit_rate": mean[i],
            "per_task": {t: per_task[t][i][0] for t in tasks},
            "rescued": {t: swings[t][i][0] for t in tasks},
            "lost": {t: swings[t][i][1] for t in tasks},
        }
        for i, c in enumerate(cands)
    ]
    # the offline headroom per task: how often greedy misses, and the best candidate's swing
    headroom = {}
    for t in tasks:
        j = (
            max(range(1, len(cands)), key=lambda i: (per_task[t][i][0], -i))
            if len(cands) > 1
            else 0
        )
        headroom[t] = {
            "greedy_miss": 1.0 - per_task[t][0][0],
            "best_candidate": _name(cands[j]),
            "best_hit_rate": per_task[t][j][0],
            "rescued": swings[t][j][0],
            "lost": swings[t][j][1],
        }
    c = cands[best]
    chosen = {"tau": c["tau"], "distance": c["distance"], "selection": c["method"]}
    if c["search_size"]:
        chosen["search_size"] = c["search_size"]
    chosen.update({k: c[k] for k in _EXTRA if k in c})  # evaluate's selector.* keys
    if c["method"] == "region":  # evaluate needs numbers: region ignores them
        chosen["tau"], chosen["distance"] = 5.0, "euclidean"
    if _crossed(cfg):
        chosen["temperature_mode"] = c["temperature_mode"]
    result = {
        "checkpoint": str(cfg.checkpoint),
        "criterion": f"selected voxel within {cfg.tolerance} voxels of the expert's",
        "folds": cfg.folds,
        "episodes": cfg.episodes,
        "calibrated": cfg.calibrated,
        **({"temperature_modes": modes} if _crossed(cfg) else {}),
        "tasks": tasks,
        "chosen": chosen,
        "greedy_hit_rate": mean[0],
        "best_hit_rate": mean[best],
        "headroom": headroom,
        "candidates": rows,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"chosen {chosen} (hit rate {mean[best]:.3f}; greedy {mean[0]:.3f}) -> {out}")
    return result


def _fold_temperatures(cache: Any, train: torch.Tensor, modes: Sequence[str]) -> dict[str, float]:
    """The translation logits' ``T`` per mode, fitted on the ``train`` keyframes.

    ``shared``: one ``T`` for all heads (the paper). ``per_head``: the translation head's own
    ``T``; if translation is separable on these keyframes (its ``T`` runs to the lower bound,
    :func:`~uatorchrl.calibration.cross_validation.is_separable`), the shared ``T`` instead (or
    ``1`` when that is at the bound too).
    """
    logits = {h: v[train] for h, v in cache.logits.items()}
    target = {h: v[train] for h, v in cache.target.items()}
    out: dict[str, float] = {}
    shared: float | None = None
    if "shared" in modes:
        shared = float(fit_temperature(logits, target, compute_ece=False).temperature)
        out["shared"] = shared
    if "per_head" in modes:
        own = fit_temperature(
            {TRANSLATION: logits[TRANSLATION]},
            {TRANSLATION: target[TRANSLATION]},
            compute_ece=False,
        )
        t = float(own.temperature)
        acc = None
        if t <= SEPARABLE_T:
            _, correct = head_confidence_correct(
                logits[TRANSLATION], target[TRANSLATION], TRANSLATION
            )
            acc = float(correct.double().mean())
        if is_separable(t, own.converged, acc):
            if shared is None:
                shared = float(fit_temperature(logits, target, compute_ece=False).temperature)
            t = shared if shared > SEPARABLE_T else 1.0
        out["per_head"] = t
    return {m: out[m] for m in modes}


def _name(c: dict[str, Any]) -> str:
    if c["method"] == "greedy":
        return "greedy"
    if c["method"] == "region":
        return f"region threshold {c['region_threshold']:g}"
    if c == RELEASED or {k: c.get(k) for k in RELEASED} == RELEASED:
        mode = f", {c['temperature_mode']} T" if c.get("temperature_mode") else ""
        return f"released setting (sparse, alpha 1e-6, D 20 step 2, tau 5{mode})"
    extra = f", D {c['search_size']:g}" if c["search_size"] else ""
    extra += f", beta {c['beta']:g}" if "beta" in c else ""
    mode = f", {c['temperature_mode']} T" if c.get("temperature_mode") else ""
    return f"{c['method']} tau {c['tau']:g} ({c['distance']}{extra}{mode})"
