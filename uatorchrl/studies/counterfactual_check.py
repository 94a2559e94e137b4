"""The counterfactual one-keyframe score of the tuning's candidates, per task, and how it ranks
them against their online success on the tuning rollouts.

For each task: the first ``episodes`` calibration demos, each candidate's executed translation at
each of their keyframes (the ua-calibrated policy with the candidate's selector, on the demo's
observation), and the success of the expert's episode with that one keyframe's translation
replaced (:mod:`uatorchrl.calibration.counterfactual`). The replays are logged per task
(``<out>/replays_<task>.jsonl``) as they finish, so a stopped run resumes. The tasks run in
``workers`` processes (one task at a time each).

Examples:
    >>> sorted(candidate_settings(["exact-5"]))
    ['exact-5', 'greedy']
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

__all__ = ["candidate_settings", "counterfactual_check", "task_scores"]


def candidate_settings(names: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Greedy and the tuning's candidates (``uatorchrl.evaluation.tune.CANDIDATES``, or the
    ``names`` of them), by name."""
    from uatorchrl.evaluation.tune import CANDIDATES  # noqa: PLC0415

    names = list(CANDIDATES) if names is None else list(names)
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        raise ValueError(f"unknown candidates {unknown}; the tuning's are {list(CANDIDATES)}")
    return {"greedy": {"method": "greedy"}, **{n: dict(CANDIDATES[n]) for n in names}}


def task_scores(
    task: str,
    checkpoint: str,
    temperatures: str,
    demos: str,
    episodes: int,
    out: str,
    candidates: Sequence[str] | None = None,
) -> dict[str, Any]:
    """One task's counterfactual scores (run in a worker process by :func:`counterfactual_check`)."""
    import torch  # noqa: PLC0415

    from uatorchrl.calibration.counterfactual import (  # noqa: PLC0415
        candidate_translations,
        counterfactual_scores,
    )
    from uatorchrl.checkpoint import load_actor  # noqa: PLC0415
    from uatorchrl.data.demos import first_episodes, load_demos  # noqa: PLC0415
    from uatorchrl.data.recorder import replay_episode  # noqa: PLC0415
    from uatorchrl.envs.keyframe_env import make_keyframe_env  # noqa: PLC0415
    from uatorchrl.evaluation.tune import candidate_policy_kwargs  # noqa: PLC0415
    from uatorchrl.modules import TemperatureScaler  # noqa: PLC0415
    from uatorchrl.policy import make_policy  # noqa: PLC0415

    torch.set_num_threads(1)
    actor, _ = load_actor(checkpoint)
    scaler = TemperatureScaler.load(temperatures)
    policies = {}
    for name, s in candidate_settings(candidates).items():
        if s["method"] == "greedy":
            policies[name] = make_policy(actor, "greedy", scaler=scaler)
        else:
            policies[name] = make_policy(
                actor, "ua-calibrated", scaler=scaler, **candidate_policy_kwargs(s)
            )
    kf, seeds = first_episodes(load_demos(demos, task, "calib", contiguous=True), episodes)
    kf = kf.to_tensordict()
    translations = candidate_translations(policies, kf)
    env = make_keyframe_env(task)
    try:
        res = counterfactual_scores(
            task,
            kf,
            translations,
            lambda seed, acts: bool(replay_episode(env, seed, acts)["next", "success"][-1]),
            log=Path(out) / f"replays_{task}.jsonl",
        )
    finally:
        env.close()
    res["seeds"] = seeds
    return res


def counterfactual_check(
    checkpoint: str | os.PathLike,
    temperatures: str | os.PathLike,
    demos: str | os.PathLike,
    tasks: Sequence[str],
    out: str | os.PathLike,
    *,
    episodes: int = 10,
    candidates: Sequence[str] | None = None,
    workers: int = 2,
) -> dict[str, Any]:
    """Every task's scores, into ``<out>/counterfactual.json`` (rewritten as tasks finish); the
    tasks run in ``workers`` spawned processes (``0``: in this one).

    Returns:
        ``{"checkpoint", "temperatures", "episodes", "candidates", "tasks": {task: scores}}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(candidate_settings(candidates))
    doc: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "temperatures": str(temperatures),
        "episodes": int(episodes),
        "candidates": names,
        "tasks": {},
    }
    args = [str(checkpoint), str(temperatures), str(demos), int(episodes), str(out), candidates]
    if workers < 1:  # in this process, task after task
        for t in tasks:
            doc["tasks"][t] = task_scores(t, *args)
            (out / "counterfactual.json").write_text(json.dumps(doc, indent=1))
        return doc
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
        futures = {t: ex.submit(task_scores, t, *args) for t in tasks}
        for t in tasks:
            doc["tasks"][t] = futures[t].result()
            (out / "counterfactual.json").write_text(json.dumps(doc, indent=1))
    return doc
