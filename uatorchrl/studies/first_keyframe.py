"""The first keyframe of finished rollouts, seen again: extra uncertainty signals without rerunning
an episode.

An episode's first observation depends only on its task and seed (the keyframe env resets
deterministically), so the signals a policy could have computed before its first move can be
added to rollouts already on disk: :func:`first_keyframe_signals` resets the task's env with each
episode's seed, runs the run's own deployed policy (rebuilt from its ``run.json``) with
:class:`~uatorchrl.modules.signals.UncertaintySignals` ``(shape=True)``, and optionally
:class:`~uatorchrl.modules.ensemble_signals.EnsembleSignals` (training snapshots) and
:class:`~uatorchrl.modules.tta_signals.TTASignals`, and appends one row per episode to
``<out>/first_keyframe.jsonl``: task, seed, the episode's logged outcome, and every signal. Rows
already there are skipped (an interrupted run resumes). Each row also checks itself: the
regenerated keyframe's ``max_prob`` and chosen voxel must equal those the episode logged at its
keyframe 0 (``"matches_log"``), or the observation was not the episode's.

Examples:
    >>> from uatorchrl.studies.first_keyframe import first_keyframe_signals
    >>> first_keyframe_signals("checkpoints/ten_task/policy.pt", "outputs/ten_task/study",
    ...                        "ua-calibrated", "outputs/ten_task/first_keyframe")  # doctest: +SKIP
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from uatorchrl.evaluation.store import (
    EpisodeLog,
    current_rows,
    read_episodes,
    read_keyframes,
)

__all__ = ["FIRST_KEYFRAME_FILE", "first_keyframe_signals"]

FIRST_KEYFRAME_FILE = "first_keyframe.jsonl"


def _policy(run: dict[str, Any], strategy: str, actor, scaler, snapshots, tta_draws: int):
    """The run's deployed policy for ``strategy``, its signals with the shape columns, and the
    extra signal modules before the decoder."""
    from tensordict.nn import TensorDictSequential

    from uatorchrl.evaluation.evaluate import _selector_kwargs
    from uatorchrl.modules import EnsembleSignals, TTASignals, Voxelizer
    from uatorchrl.modules.signals import UncertaintySignals
    from uatorchrl.policy import make_policy

    if run.get("profile"):
        policy = make_policy(actor, strategy, scaler=scaler, per_task=run["profile"])
    else:
        kwargs = _selector_kwargs(run["tau"], run["search_size"], dict(run["selector_extra"] or {}))
        policy = make_policy(
            actor, strategy, scaler=scaler, distance=run["distance"], selection=run["selection"],
            **kwargs,
        )  # fmt: skip
    from uatorchrl.modules import KeyframeActionDecoder

    # without the pose decoder: nothing here executes
    modules = [
        m for m in policy.module if not isinstance(m, (UncertaintySignals, KeyframeActionDecoder))
    ]
    voxelizer = next(m for m in modules if isinstance(m, Voxelizer))
    extra = [UncertaintySignals(shape=True)]
    if snapshots:
        extra.append(EnsembleSignals(list(snapshots)))
    if tta_draws:
        extra.append(TTASignals(voxelizer, actor, draws=tta_draws))
    return TensorDictSequential(*modules, *extra)


def first_keyframe_signals(
    checkpoint: str | Path,
    folder: str | Path,
    strategy: str,
    out: str | Path,
    *,
    temperatures: str | Path | None = None,
    snapshots: Sequence[str | Path] = (),
    tta_draws: int = 4,
    tasks: Sequence[str] | None = None,
    limit: int | None = None,
) -> Path:
    """Append the first-keyframe signals of ``strategy``'s episodes in ``folder`` to
    ``<out>/first_keyframe.jsonl`` (see the module docstring); returns that path.

    Args:
        checkpoint: the run's policy (its SHA-256 must be the one in ``run.json``).
        folder: an evaluation's output folder (``run.json``, ``episodes.jsonl``,
            ``keyframes.jsonl``).
        strategy: whose episodes (``"ua-calibrated"``, ``"greedy"``, ...).
        out: where the rows go.
        temperatures: the run's temperature file (default: the one in ``run.json``).
        snapshots: policy files of training snapshots for the ensemble signals (none: skipped).
        tta_draws: test-time augmentation draws (0: skipped).
        tasks: only these tasks; limit: at most this many episodes per task (in seed order).

    Raises:
        ValueError: a checkpoint other than the run's, or a strategy the run did not play.
    """
    from uatorchrl.checkpoint import load_actor
    from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
    from uatorchrl.evaluation.store import sha256_file
    from uatorchrl.modules import TemperatureScaler

    folder, out = Path(folder), Path(out)
    run = json.loads((folder / "run.json").read_text())["config"]
    if sha256_file(checkpoint) != run["checkpoint_sha256"]:
        raise ValueError(f"{checkpoint} is not the checkpoint {folder}/run.json ran")
    if strategy not in run["strategies"]:
        raise ValueError(
            f"{folder} has no {strategy} episodes (its strategies: {run['strategies']})"
        )
    rows = [r for r in current_rows(run, read_episodes(folder)) if r["strategy"] == strategy]
    rows.sort(key=lambda r: (r["task"], r["seed"]))
    if tasks is not None:
        rows = [r for r in rows if r["task"] in set(tasks)]
    if limit is not None:
        kept, per = [], {}
        for r in rows:
            per[r["task"]] = per.get(r["task"], 0) + 1
            if per[r["task"]] <= limit:
                kept.append(r)
        rows = kept
    logged = {(k["task"], k["seed"]): k for k in read_keyframes(folder, rows) if k["keyframe"] == 0}
    out.mkdir(parents=True, exist_ok=True)
    path = out / FIRST_KEYFRAME_FILE
    done = {(r["task"], r["seed"]) for r in _read_rows(path)}
    todo = [r for r in rows if (r["task"], r["seed"]) not in done]
    if not todo:
        return path
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    actor, _ = load_actor(checkpoint)
    temps = temperatures or run["temperatures"]
    scaler = TemperatureScaler.load(temps) if Path(temps).is_file() else None
    members = [load_actor(s)[0] for s in snapshots]
    policy = _policy(run, strategy, actor, scaler, members, tta_draws)
    log = EpisodeLog(path)
    env, env_task = None, None
    try:
        for r in todo:
            if r["task"] != env_task:
                if env is not None:
                    env.close()
                env, env_task = ManiSkillKeyframeEnv(r["task"]), r["task"]
            td = env.reset(TensorDict(episode_seed=torch.tensor([r["seed"]])))
            with torch.no_grad():
                td = policy(td)
            row = {"task": r["task"], "seed": r["seed"], "strategy": strategy,
                   "success": bool(r["success"])}  # fmt: skip
            sig = td.get("signals")
            for key in sig.keys(include_nested=True, leaves_only=True):
                name = "/".join((key,) if isinstance(key, str) else key)
                v = float(sig.get(key))
                row[name] = None if v != v else v  # NaN -> null
            row["chosen_voxel"] = td.get(("action_index", "translation")).tolist()
            ref = logged.get((r["task"], r["seed"]))
            row["matches_log"] = ref is not None and (
                abs(ref["max_prob"] - row["max_prob"]) <= 1e-6
                and list(ref["chosen_voxel"]) == row["chosen_voxel"]
            )
            log.write(row)
    finally:
        log.close()
        if env is not None:
            env.close()
    return path


def _read_rows(path: Path) -> list[dict[str, Any]]:
    from uatorchrl.evaluation.store import _read_jsonl

    return _read_jsonl(path)
