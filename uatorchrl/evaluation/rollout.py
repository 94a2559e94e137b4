"""Run a policy on given episode seeds through TorchRL collectors and return one result per episode.

:func:`run_episodes` splits the seeds round-robin over ``workers`` environments, each built
with :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv`'s ``episode_seeds`` (collectors
reset without arguments, so each worker's env consumes its own seed list), and iterates a
``torchrl.collectors.Collector`` (one worker) or ``MultiSyncCollector`` (several) under
deterministic exploration. Frames are folded into per-episode results as they arrive and
handed to ``on_episode`` (e.g. to append them to a results file, which is what makes an
evaluation resumable). A worker whose list is spent keeps running on seeds of the env's own
generator; those episodes are not reported.

For clusters the same loop runs on ``Collector(..., backend="ray")``
(``torchrl.collectors.distributed.RayCollector`` underneath): pass ``collector_kwargs``.

Examples:
    >>> from uatorchrl.evaluation.rollout import EpisodeFolder
    >>> import torch
    >>> from tensordict import TensorDict
    >>> frames = TensorDict({
    ...     "episode_seed": torch.tensor([[7], [7]]),
    ...     "next": {"done": torch.tensor([[False], [True]]),
    ...              "success": torch.tensor([[False], [True]]),
    ...              "truncated": torch.tensor([[False], [False]]),
    ...              "planning_failed": torch.tensor([[True], [False]])},
    ... }, batch_size=[2])
    >>> folder = EpisodeFolder(wanted={7})
    >>> [(r["seed"], r["success"], r["keyframes"], r["planning_failures"]) for r in folder.add(frames)]
    [(7, True, 2, 1)]
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from tensordict import TensorDictBase

from uatorchrl.envs.keyframe_env import make_keyframe_env

__all__ = ["EpisodeFolder", "run_episodes"]

_CHANGED_KEYS = (("action_index", "translation"), ("action_index", "greedy_translation"))


class EpisodeFolder:
    """Folds collector frames into per-episode results (episodes may span batches).

    Args:
        wanted: the seeds to report; episodes on other seeds are dropped.
    """

    def __init__(self, wanted: Iterable[int]) -> None:
        self.wanted = {int(s) for s in wanted}
        self.done: set[int] = set()
        self._open: dict[tuple[int, int], dict[str, Any]] = {}
        self._t0 = time.perf_counter()

    @property
    def remaining(self) -> set[int]:
        """Wanted seeds without a result yet."""
        return self.wanted - self.done

    def add(self, batch: TensorDictBase, worker_dim: bool = False) -> list[dict[str, Any]]:
        """Consume a collector batch (``[T]``, or ``[W, T]`` with ``worker_dim``); returns the
        episodes it completed."""
        if not worker_dim:
            batch = batch.unsqueeze(0)
        keys = batch.keys(include_nested=True)
        has_changed = all(k in keys for k in _CHANGED_KEYS)
        finished = []
        for w in range(batch.shape[0]):
            rows = batch[w]
            seeds = rows["episode_seed"].reshape(-1).tolist()
            done = rows["next", "done"].reshape(-1).tolist()
            success = rows["next", "success"].reshape(-1).tolist()
            truncated = rows["next", "truncated"].reshape(-1).tolist()
            failed = rows["next", "planning_failed"].reshape(-1).tolist()
            if has_changed:
                a = rows.get(_CHANGED_KEYS[0]).reshape(len(seeds), -1)
                b = rows.get(_CHANGED_KEYS[1]).reshape(len(seeds), -1)
                changed = (a != b).any(-1).tolist()
            else:
                changed = [False] * len(seeds)
            for i, seed in enumerate(seeds):
                key = (w, int(seed))
                ep = self._open.setdefault(
                    key, {"keyframes": 0, "planning_failures": 0, "changed": 0}
                )
                ep["keyframes"] += 1
                ep["planning_failures"] += int(failed[i])
                ep["changed"] += int(changed[i])
                if done[i]:
                    del self._open[key]
                    s = int(seed)
                    if s in self.wanted and s not in self.done:
                        self.done.add(s)
                        now = time.perf_counter()
                        finished.append(
                            {
                                "seed": s,
                                "success": bool(success[i]),
                                "truncated": bool(truncated[i]) and not bool(success[i]),
                                **ep,
                                "elapsed_seconds": round(now - self._t0, 2),
                            }
                        )
        return finished


def _split(seeds: Sequence[int], workers: int) -> list[list[int]]:
    return [list(seeds[i::workers]) for i in range(workers)]


def run_episodes(
    task: str,
    policy: Callable,
    seeds: Sequence[int],
    *,
    workers: int = 1,
    max_keyframes: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    progress: Any = None,
    collector_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run ``policy`` on ``task`` for every seed in ``seeds``; one result dict per seed.

    Args:
        task: a keyframe task name.
        policy: a TensorDict module writing ``"action"`` (e.g. :func:`uatorchrl.policy.make_policy`).
        seeds: the episode seeds (distinct).
        workers: collector workers (1: ``Collector``; more: ``MultiSyncCollector``).
        max_keyframes: keyframes after which the collector truncates an episode (its
            ``max_frames_per_traj``); ``None``: the task's budget. The env keeps its own budget,
            so the proprio's time feature is the one the policy was trained with.
        env_kwargs: extra :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` arguments.
        on_episode: called with each result as soon as its episode ends.
        progress: an object with ``update(n)`` (a tqdm bar), advanced per finished episode.
        collector_kwargs: extra collector arguments (e.g. ``backend="ray"``).

    Returns:
        Results ``{"task", "seed", "success", "truncated", "keyframes", "planning_failures",
        "changed", "elapsed_seconds"}`` (``elapsed_seconds``: since the collector started) in the order episodes finished.

    Raises:
        ValueError: repeated seeds or ``workers < 1``.
    """
    from tensordict.nn import InteractionType  # noqa: PLC0415
    from torchrl.collectors import Collector, MultiSyncCollector  # noqa: PLC0415

    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds must be distinct")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not seeds:
        return []
    workers = min(workers, len(seeds))
    env_kwargs = dict(env_kwargs or {})
    fns = [
        functools.partial(make_keyframe_env, task, episode_seeds=chunk, **env_kwargs)
        for chunk in _split(seeds, workers)
    ]
    kw: dict[str, Any] = dict(
        frames_per_batch=workers,
        total_frames=-1,
        exploration_type=InteractionType.DETERMINISTIC,
        **(collector_kwargs or {}),
    )
    if max_keyframes is not None:
        kw["max_frames_per_traj"] = int(max_keyframes)
    if workers == 1:
        collector = Collector(fns[0], policy, **kw)
    else:
        collector = MultiSyncCollector(fns, policy, cat_results="stack", **kw)
    folder = EpisodeFolder(seeds)
    results: list[dict[str, Any]] = []
    try:
        for batch in collector:
            for res in folder.add(batch, worker_dim=workers > 1):
                res = {"task": task, **res}
                results.append(res)
                if on_episode is not None:
                    on_episode(res)
                if progress is not None:
                    progress.update(1)
            if not folder.remaining:
                break
    finally:
        collector.shutdown()
    return results
