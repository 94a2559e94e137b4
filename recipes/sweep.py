"""Choose the selector's tau (and search size D) by k-fold cross-validation on the calib split.

Offline criterion, as the paper's parameter sweep but without robot time: for each held-out
calibration keyframe, does the selected voxel lie within ``--tolerance`` voxels (Euclidean, voxel
units) of the expert's? Per fold, the temperatures are fitted on the other folds' episodes
(folds split episodes, not keyframes), then every candidate selector runs on the held-out fold's
temperature-scaled translation logits. The candidate with the best mean held-out hit rate (tasks
weighted equally; ties to the smaller tau) is written to ``--out`` (default
``<checkpoint dir>/calibration/selector.json``), which ``recipes/evaluate.py`` reads with
``selector=<file>``. Confirm online by evaluating it against the default with ``evaluate.py``.

Examples:
    python recipes/sweep.py --checkpoint checkpoints/policy.pt --folds 5
    python recipes/sweep.py --checkpoint checkpoints/policy.pt --taus 1 2 3 5 8 --search-sizes 10 20
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uatorchrl.calibration.temperature_fit import fit_temperature
from uatorchrl.checkpoint import CheckpointError, load_actor
from uatorchrl.data.splits import CALIB_EPISODES
from uatorchrl.heads import unflatten_translation_index
from uatorchrl.modules.selector import select_voxel
from uatorchrl.training import calibration_set


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of the recipe."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/policy.pt")
    p.add_argument("--demos", default="data/demos")
    p.add_argument("--tasks", nargs="+", default=None, help="default: the checkpoint's tasks")
    p.add_argument("--split", default="calib")
    p.add_argument("--episodes", type=int, default=CALIB_EPISODES)
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--taus", type=float, nargs="+", default=[1.5, 2.0, 3.0, 4.0, 5.0, 7.0])
    p.add_argument(
        "--distances", nargs="+", default=["euclidean"], choices=["euclidean", "squared"]
    )
    p.add_argument(
        "--search-sizes",
        type=float,
        nargs="*",
        default=[],
        help="Algorithm 2's D values to try as well (default: exact Algorithm 1 only)",
    )
    p.add_argument("--tolerance", type=float, default=2.0, help="hit radius, voxels")
    p.add_argument("--uncalibrated", action="store_true", help="select on raw logits (T = 1)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--out", default=None)
    p.add_argument("--threads", type=int, default=None)
    return p


def candidates(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The selector settings to compare (greedy first, as the reference)."""
    out: list[dict[str, Any]] = [
        {"method": "greedy", "tau": None, "distance": None, "search_size": None}
    ]
    for d, t in itertools.product(args.distances, args.taus):
        out.append({"method": "exact", "tau": t, "distance": d, "search_size": None})
        for s in args.search_sizes:
            out.append({"method": "sparse", "tau": t, "distance": d, "search_size": s})
    return out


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


def sweep(args: argparse.Namespace) -> dict[str, Any]:
    """Run the cross-validated sweep; returns (and writes) the summary."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.folds < 2:
        raise ValueError(f"--folds must be >= 2, got {args.folds}")
    actor, info = load_actor(args.checkpoint)
    tasks = list(args.tasks or info["tasks"])
    cands = candidates(args)
    per_task: dict[str, list[list[float]]] = {}
    for task in tasks:
        kf, seeds, cache = calibration_set(
            actor, args.demos, task, args.split, args.episodes, args.batch
        )
        if len(seeds) < args.folds:
            raise ValueError(f"{task}: {len(seeds)} episodes cannot make {args.folds} folds")
        ep_of = np.array([int(s) for s in kf["episode_seed"].flatten().tolist()])
        scores = [[] for _ in cands]  # per candidate: hits over every held-out keyframe
        for fold in _folds(seeds, args.folds):
            test = torch.from_numpy(np.isin(ep_of, fold))
            train = ~test
            if args.uncalibrated:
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
                scores[i].extend(hits(scaled, target, c, args.tolerance).tolist())
        per_task[task] = [[float(np.mean(s))] for s in scores]
        best_i = int(np.argmax([s[0] for s in per_task[task]]))
        print(
            f"{task}: greedy hit rate {per_task[task][0][0]:.3f}; best {_name(cands[best_i])} "
            f"{per_task[task][best_i][0]:.3f}"
        )
    mean = [float(np.mean([per_task[t][i][0] for t in tasks])) for i in range(len(cands))]
    # ties (within one keyframe's worth) go to the smaller tau, then to exact over sparse
    order = sorted(range(1, len(cands)), key=lambda i: (-round(mean[i], 6), cands[i]["tau"], i))
    best = order[0]
    rows = [
        {**c, "hit_rate": mean[i], "per_task": {t: per_task[t][i][0] for t in tasks}}
        for i, c in enumerate(cands)
    ]
    c = cands[best]
    chosen = {"tau": c["tau"], "distance": c["distance"], "selection": c["method"]}
    if c["search_size"]:
        chosen["search_size"] = c["search_size"]
    result = {
        "checkpoint": str(args.checkpoint),
        "criterion": f"selected voxel within {args.tolerance} voxels of the expert's",
        "folds": args.folds,
        "episodes": args.episodes,
        "calibrated": not args.uncalibrated,
        "tasks": tasks,
        "chosen": chosen,
        "greedy_hit_rate": mean[0],
        "best_hit_rate": mean[best],
        "candidates": rows,
    }
    out = (
        Path(args.out)
        if args.out
        else Path(args.checkpoint).parent / "calibration" / "selector.json"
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


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    args = build_parser().parse_args(argv)
    try:
        sweep(args)
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
