"""Where an uncertainty-aware selector moves the executed voxel, in the task's frame.

For each keyframe of an arm's episodes (an evaluation folder's keyframe log), the move
``chosen - argmax`` in centimetres, split into

* ``up``: its z component (the grid's last axis);
* ``towards``: its horizontal component along the direction from the argmax voxel's centre to
  the task's object (the cube) at the episode's start, positive towards it;
* ``side``: the rest of its horizontal length (``>= 0``).

The object's position comes from resetting the task's keyframe env with the episode's seed
(deterministic: the scene a seed draws), read at the start: later keyframes' components are
relative to where the object was, not where it is (it may have been pushed). Episodes are
labelled by their outcome and, against a paired baseline arm on the same seeds, as *won*
(only this arm succeeded), *lost* (only the baseline did) or *same*.

Examples:
    >>> import torch
    >>> bounds = (0.0, 0.0, 0.0, 0.48, 0.48, 0.48)      # 1 cm voxels on a 48^3 grid
    >>> c = move_components([10, 10, 10], [12, 10, 11], bounds, 48, torch.tensor([0.3, 0.105, 0.0]))
    >>> [round(v, 2) for v in c]  # 2 cm towards the object (along +x), 1 cm up, nothing sideways
    [1.0, 2.0, 0.0]
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["OBJECT_ATTR", "move_components", "move_directions", "object_positions", "plot_moves"]

OBJECT_ATTR: dict[str, str] = {"PushCube-v1": "obj", "PullCube-v1": "obj", "PickCube-v1": "cube"}
"""The ManiSkill actor each task's move is measured against (the cube the policy acts on)."""


def _centre(index: Sequence[int], bounds: Sequence[float], grid: int) -> np.ndarray:
    lo, hi = np.asarray(bounds[:3], float), np.asarray(bounds[3:], float)
    return lo + (np.asarray(index, float) + 0.5) * (hi - lo) / grid


def move_components(
    argmax: Sequence[int], chosen: Sequence[int], bounds: Sequence[float], grid: int, obj
) -> tuple[float, float, float]:
    """``(up, towards, side)`` in cm of the move ``chosen - argmax`` (module docstring).

    Args:
        argmax, chosen: voxel indices ``[i, j, k]``.
        bounds: the grid's box in metres ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        grid: voxels per axis.
        obj: the object's position in metres (``[3]``).
    """
    a, c = _centre(argmax, bounds, grid), _centre(chosen, bounds, grid)
    move = (c - a) * 100.0
    to_obj = (np.asarray(obj, float)[:2] - a[:2]) * 100.0
    norm = float(np.hypot(*to_obj))
    horizontal = move[:2]
    towards = float(horizontal @ to_obj / norm) if norm > 1e-9 else 0.0
    side = math.sqrt(max(0.0, float(horizontal @ horizontal) - towards * towards))
    return float(move[2]), towards, side


def object_positions(task: str, seeds: Sequence[int], **env_kwargs: Any) -> dict[int, np.ndarray]:
    """The task's object (:data:`OBJECT_ATTR`) position in metres after a reset with each seed.

    Raises:
        KeyError: a task without an entry in :data:`OBJECT_ATTR`.
    """
    import torch
    from tensordict import TensorDict

    from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

    if task not in OBJECT_ATTR:
        raise KeyError(f"no object is named for {task}; known: {sorted(OBJECT_ATTR)}")
    env = ManiSkillKeyframeEnv(task, **env_kwargs)
    try:
        out = {}
        for seed in seeds:
            env.reset(TensorDict(episode_seed=torch.tensor([int(seed)])))
            actor = getattr(env.unwrapped, OBJECT_ATTR[task])
            out[int(seed)] = actor.pose.p[0].detach().cpu().numpy().astype(float)
        return out
    finally:
        env.close()


def move_directions(
    folder: str | os.PathLike,
    strategy: str,
    *,
    baseline: tuple[str | os.PathLike, str] | None = None,
    tasks: Sequence[str] = tuple(OBJECT_ATTR),
    grid: int | None = None,
    positions: Mapping[str, Mapping[int, Any]] | None = None,
) -> dict[str, Any]:
    """Every keyframe move of ``strategy`` in ``folder`` on ``tasks``, with its components.

    Args:
        folder, strategy: the evaluation folder and the arm's strategy in it.
        baseline: ``(folder, strategy)`` of the paired arm that labels episodes won / lost.
        grid: voxels per axis (``None``: the folder's checkpoint's).
        positions: ``{task: {seed: object xyz}}`` (``None``: from env resets).

    Returns:
        ``{"strategy", "baseline", "tasks": {task: {"moves": [{"seed", "keyframe", "up",
        "towards", "side", "success", "outcome"}], "summary": {...}}}}``; ``summary`` per
        keyframe group (``"first"``: keyframe 0, ``"later"``) and outcome: the number of
        moves, the mean ``up`` / ``towards`` / ``side``, the medians of ``up`` / ``towards``,
        the mean length and the shares of moves more than 10 cm down (``down_10cm``) or up.
    """
    from uatorchrl.checkpoint import read_checkpoint
    from uatorchrl.envs.tasks import get_task
    from uatorchrl.evaluation.store import read_keyframes
    from uatorchrl.studies.study_report import load_arm

    arm, run = load_arm(folder, strategy)
    if grid is None:
        grid = int(read_checkpoint(run["checkpoint"])["config"]["voxels"])
    base = load_arm(*baseline)[0] if baseline is not None else None
    rows = read_keyframes(Path(folder), list(arm.values()))
    doc: dict[str, Any] = {"strategy": strategy, "baseline": baseline and list(map(str, baseline))}
    doc["tasks"] = {}
    for task in tasks:
        eps = {seed: r for (t, seed), r in arm.items() if t == task}
        if not eps:
            continue
        pos = (positions or {}).get(task) or object_positions(task, sorted(eps))
        bounds = get_task(task).scene_bounds
        moves = []
        for k in rows:
            if k["task"] != task or k["argmax_voxel"] == k["chosen_voxel"]:
                continue
            seed = int(k["seed"])
            up, towards, side = move_components(
                k["argmax_voxel"], k["chosen_voxel"], bounds, grid, pos[seed]
            )
            ok = bool(eps[seed]["success"])
            outcome = "same"
            if base is not None and (task, seed) in base:
                other = bool(base[task, seed]["success"])
                outcome = "won" if ok and not other else "lost" if other and not ok else "same"
            moves.append({"seed": seed, "keyframe": int(k["keyframe"]), "up": up,
                          "towards": towards, "side": side, "success": ok,
                          "outcome": outcome})  # fmt: skip
        summary: dict[str, Any] = {}
        for group, keep in (("first", lambda m: m["keyframe"] == 0),
                            ("later", lambda m: m["keyframe"] > 0)):  # fmt: skip
            for outcome in ("won", "lost", "same", "all"):
                sel = [m for m in moves if keep(m) and outcome in ("all", m["outcome"])]
                if not sel:
                    continue
                summary[f"{group}/{outcome}"] = {
                    "moves": len(sel),
                    "episodes": len({m["seed"] for m in sel}),
                    **{c: float(np.mean([m[c] for m in sel])) for c in ("up", "towards", "side")},
                    **{f"{c}_median": float(np.median([m[c] for m in sel]))
                       for c in ("up", "towards")},
                    # the jumps to another mode: more than 10 cm down or up
                    "down_10cm": float(np.mean([m["up"] < -10 for m in sel])),
                    "up_10cm": float(np.mean([m["up"] > 10 for m in sel])),
                    "length": float(np.mean([math.sqrt(m["up"] ** 2 + m["towards"] ** 2
                                                       + m["side"] ** 2) for m in sel])),
                }  # fmt: skip
        doc["tasks"][task] = {"episodes": len(eps), "moves": moves, "summary": summary}
    return doc


def plot_moves(doc: Mapping[str, Any], path: str | os.PathLike, footnote: str = "") -> Path:
    """Per task, the first keyframe's moves and the later ones: ``towards`` against ``up`` (cm),
    coloured by the paired outcome (won, lost, same)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(doc["tasks"])
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 7.6), squeeze=False)
    colours = {"won": "tab:green", "lost": "tab:red", "same": "tab:gray"}
    for col, task in enumerate(tasks):
        moves = doc["tasks"][task]["moves"]
        for row, (name, keep) in enumerate(
            (
                ("keyframe 0", lambda m: m["keyframe"] == 0),
                ("keyframes 1+", lambda m: m["keyframe"] > 0),
            )
        ):
            ax = axes[row][col]
            rng = np.random.default_rng(0)  # jitter: moves are multiples of a voxel
            for outcome in ("same", "lost", "won"):
                sel = [m for m in moves if keep(m) and m["outcome"] == outcome]
                if sel:
                    x = np.array([m["towards"] for m in sel]) + rng.normal(0, 0.12, len(sel))
                    y = np.array([m["up"] for m in sel]) + rng.normal(0, 0.12, len(sel))
                    ax.scatter(x, y, s=10, alpha=0.55, c=colours[outcome],
                               label=f"{outcome} ({len({m['seed'] for m in sel})} episodes)")  # fmt: skip
            ax.axhline(0, color="k", lw=0.5)
            ax.axvline(0, color="k", lw=0.5)
            ax.set_title(f"{task}: {name}", fontsize=10)
            ax.set_xlabel("towards the object (cm)")
            ax.set_ylabel("up (cm)")
            ax.legend(fontsize=7, loc="best")
    base = doc.get("baseline")
    fig.suptitle(
        f"Moves of {doc['strategy']} from the argmax voxel"
        + (f"; episodes won / lost against {base[1]} on the same seeds" if base else ""),
        fontsize=11,
    )
    if footnote:
        fig.text(0.01, 0.005, footnote, fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.02, 1, 0.96))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
