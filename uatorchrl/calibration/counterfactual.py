"""An offline score of selectors that asks the simulator: one keyframe of the candidate inside the
expert's episode.

The sweep's hit rate (:mod:`uatorchrl.calibration.sweep`) counts how often a selector's voxel lies
near the expert's; it cannot tell a near miss that still grasps from one that knocks the cube
over, nor a far move that pushes as well as the expert's. The *counterfactual one-keyframe
score* replays, for a calibration demo and a keyframe ``k``, the expert's keyframes before
``k``, then the expert's keyframe ``k`` with its translation replaced by the one the candidate
executes there (the centre of its selected voxel, from the policy's own logits on the demo's
observation at ``k``), then the expert's keyframes after ``k``, and records whether the episode
succeeds. A candidate's score on a task is the mean success over its demos' keyframes. Only the
translation is the candidate's: every selector shares the policy's rotation, gripper and
collision heads, so the score measures the choice a selector makes and nothing else.

Candidates that execute the same translation at a keyframe share one replay
(:func:`counterfactual_scores` keys the replays by task, seed, keyframe and translation), and the
replays are appended to a log as they finish, so an interrupted run resumes.

Examples:
    >>> import torch
    >>> expert = torch.arange(27.0).reshape(3, 9)
    >>> spliced_actions(expert, 1, (0.5, 0.25, 0.125))[1, :3].tolist()
    [0.5, 0.25, 0.125]
    >>> torch.equal(spliced_actions(expert, 1, (0.5, 0.25, 0.125))[[0, 2]], expert[[0, 2]])
    True
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["candidate_translations", "counterfactual_scores", "spliced_actions"]

_DIGITS = 5  # translations are voxel centres: 0.01 mm rounding keys them exactly


def spliced_actions(expert: torch.Tensor, k: int, xyz: Sequence[float]) -> torch.Tensor:
    """The expert's keyframe actions ``[K, 9]`` with keyframe ``k``'s translation set to ``xyz``
    (rotation, gripper and collision flag stay the expert's)."""
    out = expert.clone()
    out[k, :3] = torch.as_tensor(xyz, dtype=out.dtype)
    return out


def _key(xyz: Sequence[float]) -> tuple[float, ...]:
    return tuple(round(float(v), _DIGITS) for v in xyz)


@torch.no_grad()
def candidate_translations(
    policies: Mapping[str, Callable[[TensorDictBase], TensorDictBase]],
    keyframes: TensorDictBase,
) -> dict[str, list[tuple[float, ...]]]:
    """Per candidate, the translation it executes at each demo keyframe (``[N]`` keyframes, as
    :func:`~uatorchrl.data.demos.load_demos` returns them): ``action[:3]`` of its policy on the
    keyframe's observation.

    The policies are :func:`~uatorchrl.policy.make_policy` outputs of one actor; they run on one
    shared forward pass (:class:`~uatorchrl.lockstep.LockstepPolicy`), one keyframe at a time.
    """
    from uatorchrl.lockstep import LOCKSTEP_KEY, LockstepPolicy  # noqa: PLC0415

    names = list(policies)
    lock = LockstepPolicy(dict(policies), lead=names[0])
    out: dict[str, list[tuple[float, ...]]] = {n: [] for n in names}
    for i in range(keyframes.shape[0]):
        res = lock(keyframes[i : i + 1].to_tensordict().exclude("action", "next"))
        for n in names:
            action = res["action"] if n == names[0] else res[LOCKSTEP_KEY, n, "action"]
            out[n].append(_key(action.reshape(-1)[:3].tolist()))
    return out


def counterfactual_scores(
    task: str,
    keyframes: TensorDictBase,
    translations: Mapping[str, Sequence[Sequence[float]]],
    play: Callable[[int, torch.Tensor], bool],
    *,
    log: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Each candidate's counterfactual one-keyframe score on ``task``.

    Args:
        task: the task (a key of the log's rows).
        keyframes: the demos' keyframes ``[N]`` (``"episode_seed"``, ``"keyframe"``,
            ``"action"``), every keyframe of each demo.
        translations: per candidate, the translation it executes at each of the ``N`` keyframes
            (:func:`candidate_translations`).
        play: ``play(seed, actions) -> success`` (e.g. :func:`~uatorchrl.data.recorder.
            replay_episode` through a keyframe env, reading its last ``("next", "success")``).
        log: a JSON-lines file of finished replays (``task``, ``seed``, ``keyframe``, ``xyz``,
            ``success``); replays it holds are not run again. ``None``: no log.

    Returns:
        ``{"task", "candidates": {name: {"score", "replays"}}, "replays": distinct replays,
        "keyframes": N, "expert_replays_succeed": share of demos whose own replay succeeded}``
        (a demo whose expert replay fails is left out: no counterfactual can be read from it).
    """
    seeds = keyframes["episode_seed"].reshape(-1).tolist()
    ks = keyframes["keyframe"].reshape(-1).tolist()
    actions = keyframes["action"].reshape(len(seeds), -1)
    episodes: dict[int, dict[int, int]] = {}
    for i, (s, k) in enumerate(zip(seeds, ks)):
        episodes.setdefault(int(s), {})[int(k)] = i
    for s, rows in episodes.items():
        if sorted(rows) != list(range(len(rows))):
            raise ValueError(f"demo {s} of {task} lacks keyframes: give every keyframe of a demo")
    names = list(translations)
    for n in names:
        if len(translations[n]) != len(seeds):
            raise ValueError(f"{n}: {len(translations[n])} translations for {len(seeds)} keyframes")
    done: dict[tuple, bool] = {}
    path = Path(log) if log is not None else None
    if path is not None and path.is_file():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a torn last line: that replay runs again
                continue
            if r.get("task") == task:
                done[int(r["seed"]), int(r["keyframe"]), _key(r["xyz"])] = bool(r["success"])

    def run(seed: int, k: int | None, xyz) -> bool:
        key = (seed, -1 if k is None else k, _key(xyz))
        if key not in done:
            order = [episodes[seed][j] for j in range(len(episodes[seed]))]
            expert = actions[order]
            acts = expert if k is None else spliced_actions(expert, k, xyz)
            done[key] = bool(play(seed, acts))
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                with path.open("a") as f:
                    f.write(json.dumps({"task": task, "seed": seed, "keyframe": key[1],
                                        "xyz": list(key[2]), "success": done[key]}) + "\n")  # fmt: skip
        return done[key]

    valid = {s: run(s, None, ()) for s in episodes}  # the expert's own replay (xyz unused)
    scores: dict[str, list[bool]] = {n: [] for n in names}
    distinct = set()
    for i, (s, k) in enumerate(zip(seeds, ks)):
        s, k = int(s), int(k)
        if not valid[s]:
            continue
        for n in names:
            xyz = _key(translations[n][i])
            distinct.add((s, k, xyz))
            scores[n].append(run(s, k, xyz))
    return {
        "task": task,
        "candidates": {
            n: {"score": float(np.mean(v)) if v else None, "replays": len(v)}
            for n, v in scores.items()
        },
        "replays": len(distinct),
        "keyframes": len(seeds),
        "expert_replays_succeed": float(np.mean(list(valid.values()))) if valid else None,
    }
