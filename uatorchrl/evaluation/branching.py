"""Evaluate every task and strategy on one worker pool, branching episodes where strategies part.

An episode is a deterministic function of its seed and its executed actions (the scene is
rebuilt from the seed, every plan is seeded per keyframe), and paired strategies of one actor
see the same observation until their actions differ. :func:`run_branching` exploits both:

* one ``MultiAsyncCollector`` over ``workers`` :class:`~uatorchrl.envs.study_env.StudyEnv`\\ s
  runs the episodes of *all* tasks and strategies (no collector and worker start-up per
  ``(task, strategy)``, no scene built for a seed nobody asked for); the main process hands them
  work items through a manager queue;
* per ``(task, seed)`` one episode starts with every pending strategy in its *group*, behind a
  lead (greedy where it is pending); a :class:`~uatorchrl.evaluation.branching_policy.BranchingPolicy` runs the
  voxelizer and the actor once per keyframe and every strategy's own stages;
* at the first keyframe ``j`` where a strategy's discrete action (every head,
  :func:`~uatorchrl.lockstep.agrees`) differs from the lead's, it leaves the group; those that
  left at ``j`` with the same action form a child group, queued at once as an episode that
  resets with the seed, *replays* the lead's actions of keyframes ``< j`` (no policy forward)
  and decides keyframe ``j`` itself. Its first observation must be bit-identical to the parent's
  at ``j`` (a hash is compared; otherwise :class:`BranchDivergenceError`).

:class:`BranchBook` keeps these trees: it turns frames into work items and, as each strategy's
episode ends, into the result :func:`~uatorchrl.evaluation.rollout.run_episodes` gives for that
strategy alone, key for key (``seed``, ``success``, ``truncated``, ``keyframes``,
``planning_failures``, ``changed``, ``keyframe_log`` of its own outputs at every keyframe,
``digest`` continued from the parent's hash, ``elapsed_seconds``), plus ``branch``: how many of
its keyframes it shared with another strategy (decided in an episode with another strategy still
in the group, or replayed from one).

Examples:
    A strategy that parts from greedy at keyframe 1 (hand-made frames: one head, two keyframes):

    >>> import torch
    >>> from tensordict import TensorDict
    >>> def frame(item, keyframe, chosen, done, lead="greedy"):
    ...     idx = lambda v: {"translation": torch.tensor([[v, 0, 0]]), "rotation": torch.zeros(1, 3),
    ...                      "gripper": torch.zeros(1), "collision": torch.zeros(1)}
    ...     return TensorDict({"study": {"item": torch.tensor([[item]])},
    ...         "keyframe": torch.tensor([[keyframe]]), "action": torch.zeros(1, 9),
    ...         "action_index": idx(chosen[lead]),
    ...         "lockstep": {s: {"action_index": idx(v)} for s, v in chosen.items()},
    ...         "next": {"done": torch.tensor([[done]]), "success": torch.tensor([[done]]),
    ...                  "truncated": torch.tensor([[False]]),
    ...                  "planning_failed": torch.tensor([[False]])}}, batch_size=[1])
    >>> book = BranchBook({("PickCube-v1", "greedy"): [7], ("PickCube-v1", "ua"): [7]},
    ...                   ["greedy", "ua"])
    >>> root = book.next_item()
    >>> (root["seed"], root["replay"], root["lead"])
    (7, [], 0)
    >>> book.add(frame(root["id"], 0, {"greedy": 1, "ua": 1}, False))
    []
    >>> book.add(frame(root["id"], 1, {"greedy": 1, "ua": 2}, False))  # ua leaves
    []
    >>> child = book.next_item()
    >>> (child["replay"], child["lead"])
    ([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], 1)
    >>> [(s, r["keyframes"], r["branch"]) for _, s, r in
    ...  book.add(frame(root["id"], 2, {"greedy": 1, "ua": 1}, True))]
    [('greedy', 3, 1)]
    >>> book.add(frame(child["id"], 1, {"greedy": 1, "ua": 2}, False, lead="ua"))
    []
    >>> [(s, r["keyframes"], r["branch"]) for _, s, r in
    ...  book.add(frame(child["id"], 2, {"greedy": 1, "ua": 2}, True, lead="ua"))]
    [('ua', 3, 1)]
    >>> book.finished
    True
"""

from __future__ import annotations

import collections
import functools
import hashlib
import itertools
import multiprocessing
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from typing import Any

import torch
from tensordict import TensorDictBase

from uatorchrl.envs.keyframe_env import _die_with_parent
from uatorchrl.envs.study_env import ITEM_KEY, make_study_env
from uatorchrl.evaluation.branching_policy import BranchingPolicy
from uatorchrl.evaluation.rollout import (
    _CHANGED_KEYS,
    _DIGEST_KEYS,
    _SIGNAL_PROBE,
    EvaluationError,
    FrozenPolicy,
    _keyframe_rows,
)
from uatorchrl.lockstep import _DISCRETE, HELP_KEY, LOCKSTEP_KEY, agrees
from uatorchrl.profiling import CLOCK

__all__ = ["DEFAULT_EPISODE_TIMEOUT", "BranchBook", "BranchDivergenceError", "run_branching"]

DEFAULT_EPISODE_TIMEOUT = 1800.0
"""Seconds an episode may run before its worker counts as hung: generous, the longest study
episodes (16 keyframes with a replayed prefix) take about 2 minutes on a 2-core machine."""

_OBS_KEYS = (
    ("observation", "point_cloud", "xyz"),
    ("observation", "point_cloud", "rgb"),
    ("observation", "point_cloud", "valid"),
    ("observation", "tcp_pose"),
    ("observation", "proprio"),
    ("keyframe",),
)
"""What a branch's first observation must share, bit for bit, with its parent's at that
keyframe: the rendered cloud, the TCP pose, the proprio (gripper and time feature)."""


class BranchDivergenceError(EvaluationError):
    """A branch's replay did not reproduce the episode it branched from."""


@dataclass
class _Track:
    """One strategy's episode so far."""

    log: list[dict[str, Any]] = field(default_factory=list)
    changed: int = 0
    shared: int = 0


@dataclass
class _Node:
    """One episode of a tree: a group of strategies behind a lead, from keyframe ``start``."""

    id: int
    task: str
    seed: int
    lead: str
    active: list[str]
    replay: list[list[float]]
    tracks: dict[str, _Track]
    digest: Any = field(default_factory=hashlib.sha256)
    planning_failures: int = 0
    check: str | None = None
    actions: list[list[float]] = field(default_factory=list)

    @property
    def start(self) -> int:
        return len(self.replay)


def _obs_hash(row: TensorDictBase) -> str:
    h = hashlib.sha256()
    keys = row.keys(include_nested=True)
    for key in _OBS_KEYS:
        k = key[0] if len(key) == 1 else key
        if k in keys:
            h.update(row.get(k).contiguous().numpy().tobytes())
    return h.hexdigest()


def _discrete(row: TensorDictBase, strategy: str) -> tuple[int, ...]:
    parts = [row.get((LOCKSTEP_KEY, strategy, "action_index", h)).reshape(-1) for h in _DISCRETE]
    asked = row.get((LOCKSTEP_KEY, strategy, HELP_KEY), None)  # absent: never asks
    parts.append(torch.zeros(1) if asked is None else asked.reshape(-1))
    return tuple(torch.cat([p.long() for p in parts]).tolist())


class BranchBook:
    """The branching trees of an evaluation: work items out, frames in, results out.

    Args:
        pending: ``(task, strategy) -> seeds`` still to run.
        strategies: the policy's strategies, in the order ``("study", "lead")`` indexes
            (:attr:`~uatorchrl.evaluation.branching_policy.BranchingPolicy.strategies`).

    Each ``(task, seed)`` starts as one root item whose group is every strategy pending on it,
    led by greedy where it is pending (else the first); roots are handed out task by task, in
    seed order, and a child (a group that left its parent) before any root.

    Raises:
        ValueError: a pending strategy not in ``strategies``.
    """

    def __init__(self, pending: Mapping[tuple[str, str], Iterable[int]], strategies: Sequence[str]):
        self.strategies = list(strategies)
        unknown = sorted({s for _, s in pending} - set(self.strategies))
        if unknown:
            raise ValueError(
                f"pending strategies {unknown} are not among the policy's {self.strategies}"
            )
        wanted = {key: {int(x) for x in seeds} for key, seeds in pending.items()}
        self.tasks = list(dict.fromkeys(t for (t, _), seeds in wanted.items() if seeds))
        self.nodes: dict[int, _Node] = {}
        self._ids = itertools.count()
        self._roots: collections.deque[int] = collections.deque()
        self._children: collections.deque[int] = collections.deque()
        self.expected = 0
        self.delivered = 0
        self.handed: dict[int, float] = {}  # item id -> when it was handed out (not finished)
        for task in self.tasks:
            seeds = sorted(set().union(*(v for (t, _), v in wanted.items() if t == task)))
            for seed in seeds:
                group = [s for s in self.strategies if seed in wanted.get((task, s), ())]
                if not group:
                    continue
                lead = "greedy" if "greedy" in group else group[0]
                node = self._new_node(task, seed, lead, group, [], {s: _Track() for s in group})
                self._roots.append(node.id)
                self.expected += len(group)
        self._t0 = time.perf_counter()

    def _new_node(self, task, seed, lead, group, replay, tracks, **kw) -> _Node:
        node = _Node(next(self._ids), task, seed, lead, group, replay, tracks, **kw)
        self.nodes[node.id] = node
        return node

    @property
    def finished(self) -> bool:
        """Every pending ``(task, strategy, seed)`` has its result."""
        return self.delivered == self.expected

    @property
    def missing(self) -> dict[tuple[str, str], list[int]]:
        """``(task, strategy) -> seeds`` without a result yet."""
        out: dict[tuple[str, str], list[int]] = collections.defaultdict(list)
        for node in self.nodes.values():
            for s in node.tracks:
                out[node.task, s].append(node.seed)
        return {k: sorted(v) for k, v in out.items()}

    def next_item(self) -> dict[str, Any] | None:
        """The next work item to run (children first), or ``None`` if none is waiting."""
        queue = self._children if self._children else self._roots
        if not queue:
            return None
        node = self.nodes[queue.popleft()]
        self.handed[node.id] = time.perf_counter()
        return {
            "id": node.id,
            "task": node.task,
            "seed": node.seed,
            "replay": node.replay,
            "lead": self.strategies.index(node.lead),
        }

    def add(self, frames: TensorDictBase) -> list[tuple[str, str, dict[str, Any]]]:
        """Consume collector frames (any batch shape; one item's frames in order); returns
        ``(task, strategy, result)`` for every strategy whose episode they ended.

        Raises:
            BranchDivergenceError: a branch's first observation is not its parent's.
            RuntimeError: a frame of an unknown item, or an item's frames out of order.
        """
        frames = frames.reshape(-1)
        n = frames.shape[0]
        items = frames.get(ITEM_KEY).reshape(n).tolist()
        if all(i < 0 for i in items):
            return []
        keys = frames.keys(include_nested=True)
        keyframes = frames.get("keyframe").reshape(n).tolist()
        done = frames.get(("next", "done")).reshape(n).tolist()
        success = frames.get(("next", "success")).reshape(n).tolist()
        truncated = frames.get(("next", "truncated")).reshape(n).tolist()
        failed = frames.get(("next", "planning_failed")).reshape(n).tolist()
        has_digest = all(k in keys for k in _DIGEST_KEYS)
        per: dict[str, dict[str, Any]] = {}
        for s in self.strategies:
            if (LOCKSTEP_KEY, s, "action_index", "translation") not in keys:
                continue
            p = (LOCKSTEP_KEY, s)
            info: dict[str, Any] = {"agree": agrees(frames, s).reshape(n).tolist()}
            if all(p + k in keys for k in _CHANGED_KEYS):
                a = frames.get(p + _CHANGED_KEYS[0]).reshape(n, -1)
                b = frames.get(p + _CHANGED_KEYS[1]).reshape(n, -1)
                info["changed"] = (a != b).any(-1).tolist()
                if p + _SIGNAL_PROBE in keys and p + ("neighbourhood_score",) in keys:
                    info["rows"] = _keyframe_rows(frames, p)
            per[s] = info
        finished = []
        for i, item in enumerate(items):
            if item < 0:
                continue  # an idle worker's frame
            node = self.nodes.get(item)
            if node is None:
                raise RuntimeError(f"a frame of work item {item}, which is not running")
            row = frames[i]
            k = int(keyframes[i])
            if k != node.start + len(node.actions):
                raise RuntimeError(
                    f"work item {item}: frame of keyframe {k}, expected "
                    f"{node.start + len(node.actions)} (frames out of order?)"
                )
            if not node.actions and node.check is not None and _obs_hash(row) != node.check:
                raise BranchDivergenceError(
                    f"{node.task} seed {node.seed}: the branch of {node.active} replayed "
                    f"keyframes 0-{k - 1} of the episode it left, but its observation at "
                    f"keyframe {k} differs from that episode's, so the episodes are not a "
                    "function of seed and actions here (a changed env, a variation drawn "
                    "outside the seed?); evaluate without collector.branching",
                    task=node.task,
                    missing=[node.seed],
                )
            missing = [s for s in node.active if s not in per]
            if missing:
                raise RuntimeError(
                    f"frames hold no ('lockstep', strategy) outputs for {missing}: run them "
                    "with a BranchingPolicy of every strategy"
                )
            leavers = [s for s in node.active if s != node.lead and not per[s]["agree"][i]]
            if leavers:
                here = _obs_hash(row)
                groups: dict[tuple[int, ...], list[str]] = {}
                for s in leavers:
                    groups.setdefault(_discrete(row, s), []).append(s)
                for members in groups.values():
                    child = self._new_node(
                        node.task,
                        node.seed,
                        members[0],
                        members,
                        node.replay + node.actions,
                        {s: node.tracks.pop(s) for s in members},
                        digest=node.digest.copy(),
                        planning_failures=node.planning_failures,
                        check=here,
                    )
                    self._children.append(child.id)
                node.active = [s for s in node.active if s not in leavers]
            shared = len(node.active) > 1
            for s in node.active:
                track = node.tracks[s]
                if "rows" in per[s]:
                    track.log.append({"keyframe": k, **per[s]["rows"][i]})
                track.changed += int(per[s].get("changed", [False] * n)[i])
                track.shared += int(shared)
            if has_digest:
                for key in _DIGEST_KEYS:
                    node.digest.update(row.get(key).contiguous().numpy().tobytes())
            node.planning_failures += int(failed[i])
            node.actions.append(row.get("action").reshape(-1).tolist())
            if done[i]:
                asked = row.get(HELP_KEY, None)
                asked = asked is not None and bool(asked.any())
                finished += self._finish(node, k + 1, bool(success[i]), bool(truncated[i]), asked)
        return finished

    def _finish(
        self, node: _Node, keyframes: int, success: bool, truncated: bool, asked: bool = False
    ):
        del self.nodes[node.id]
        self.handed.pop(node.id, None)
        digest = node.digest.hexdigest()[:16]
        elapsed = round(time.perf_counter() - self._t0, 2)
        out = []
        for s in node.active:
            track = node.tracks[s]
            res: dict[str, Any] = {
                "task": node.task,
                "seed": node.seed,
                "success": success,
                "truncated": truncated and not success,
                "keyframes": keyframes,
                "planning_failures": node.planning_failures,
                "changed": track.changed,
            }
            if asked:  # as run_episodes: only an episode that handed over carries the keys
                res["asked_for_help"] = True
                res["help_keyframe"] = keyframes - 1
            if track.log:
                res["keyframe_log"] = track.log
            res["digest"] = digest
            res["branch"] = track.shared
            res["elapsed_seconds"] = elapsed
            out.append((node.task, s, res))
        self.delivered += len(out)
        return out


def run_branching(
    pending: Mapping[tuple[str, str], Sequence[int]],
    policies: Mapping[str, Any] | BranchingPolicy,
    *,
    workers: int = 1,
    max_keyframes: int | Mapping[str, int | None] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    on_episode: Callable[[str, dict[str, Any]], None] | None = None,
    progress: Any = None,
    poll_seconds: float = 0.2,
    episode_timeout: float | None = DEFAULT_EPISODE_TIMEOUT,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Run every pending ``(task, strategy, seed)`` on one worker pool, branching (module doc).

    Args:
        pending: ``(task, strategy) -> seeds`` to run (seeds paired across strategies share
            episodes while the strategies agree).
        policies: strategy -> :func:`uatorchrl.policy.make_policy` output (one actor), or a
            :class:`~uatorchrl.evaluation.branching_policy.BranchingPolicy` of them.
        workers: collector worker processes; each keeps one keyframe env per task it meets.
        max_keyframes: keyframes after which an episode is truncated (``None``: each task's
            budget), as :func:`~uatorchrl.evaluation.rollout.run_episodes`' ``max_keyframes``;
            or ``{task: cut}`` (:func:`~uatorchrl.envs.tasks.keyframe_cut`).
        env_kwargs: extra keyframe-env arguments for every task (no seeds or videos).
        on_episode: called with ``(strategy, result)`` as each strategy's episode ends.
        progress: an object with ``update(n)`` (a tqdm bar), advanced per result.
        poll_seconds: how long an idle worker waits for work before it reports in.
        episode_timeout: seconds a work item (one episode, from when it is handed out) may run
            before its worker counts as hung: the workers are then killed and the run stops
            with an :class:`EvaluationError` naming the task, the seed and the limit. ``None``:
            no limit.

    Returns:
        ``(task, strategy) -> results`` in the order they finished, one per pending seed; each
        result is the one :func:`~uatorchrl.evaluation.rollout.run_episodes` returns for that
        strategy alone, plus ``"branch"`` (see :class:`BranchBook`).

    Raises:
        ValueError: a pending strategy without a policy, ``workers < 1``, a timeout <= 0.
        BranchDivergenceError: a branch that did not reproduce its parent's episode.
        EvaluationError: a worker that failed (the message quotes the exception the worker
            raised: type, message, last frame, task and seed) or hung past
            ``episode_timeout``; the results already handed to ``on_episode`` stand.

    Examples:
        >>> from uatorchrl.policy import make_policy
        >>> pending = {("PickCube-v1", s): [2000000, 2000001] for s in ("greedy", "ua-uncalibrated")}
        >>> res = run_branching(pending, {s: make_policy(actor, s) for s in ("greedy",
        ...     "ua-uncalibrated")}, workers=2, max_keyframes=4)  # doctest: +SKIP
        >>> [r["branch"] for r in res["PickCube-v1", "ua-uncalibrated"]]  # doctest: +SKIP
        [1, 4]
    """
    from tensordict.nn import InteractionType
    from torchrl.collectors import MultiAsyncCollector

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if episode_timeout is not None and not episode_timeout > 0:
        raise ValueError(f"episode_timeout must be > 0 seconds or None, got {episode_timeout!r}")
    policy = policies if isinstance(policies, BranchingPolicy) else BranchingPolicy(policies)
    book = BranchBook(pending, policy.strategies)
    results: dict[tuple[str, str], list[dict[str, Any]]] = {key: [] for key in pending}
    if book.finished:
        return results
    workers = min(workers, book.expected)
    # the manager's server process ends with this one (a SIGKILL of the evaluation otherwise
    # left it, and with it multiprocessing's resource tracker, running on)
    manager = SyncManager(ctx=multiprocessing.get_context("spawn"))
    manager.start(initializer=_die_with_parent)
    hung: list[tuple[str, int, float]] = []
    stop_watch = threading.Event()
    try:
        work, errors = manager.Queue(), manager.Queue()
        policy.errors = errors  # the workers report what they raise here
        for _ in range(workers):
            item = book.next_item()
            if item is not None:
                work.put(item)
        make = functools.partial(
            make_study_env,
            work,
            book.tasks,
            max_keyframes=max_keyframes,
            env_kwargs=env_kwargs,
            poll_seconds=poll_seconds,
            errors=errors,
        )
        try:
            collector = MultiAsyncCollector(
                [make] * workers,
                policy,
                frames_per_batch=1,
                total_frames=-1,
                exploration_type=InteractionType.DETERMINISTIC,
                weight_updater=FrozenPolicy(),  # no weight-sync scheme in the workers (see there)
                auto_register_policy_transforms=False,  # no InitTracker (see rollout's collectors)
            )
        except Exception as err:  # a worker's start-up (env build, first forward) raised
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise _failed(
                book, f"a collector worker failed to start: {type(err).__name__}: {first}"
            ) from err
        finally:
            policy.errors = None
        if episode_timeout is not None:
            threading.Thread(
                target=_watch,
                args=(book, collector, float(episode_timeout), hung, stop_watch),
                daemon=True,
            ).start()
        try:
            it = iter(collector)
            while not book.finished:
                try:
                    batch = next(it)
                except Exception as err:
                    if hung:
                        task, seed, ran = hung[0]
                        raise _failed(
                            book,
                            f"the episode of {task} seed {seed} ran {ran:.0f} s, past the "
                            f"episode time limit of {episode_timeout:g} s: its worker counted "
                            "as hung and the workers were stopped (if such episodes are "
                            "expected, raise collector.episode_timeout_s)",
                        ) from err
                    reports = _drain(errors)
                    why = (
                        f"a collector worker raised {reports[0]}"
                        if reports
                        else f"a collector worker failed ({err})"
                    )
                    raise _failed(book, why) from err
                for task, strategy, res in book.add(batch):
                    results.setdefault((task, strategy), []).append(res)
                    if on_episode is not None:
                        on_episode(strategy, res)
                    if progress is not None:
                        progress.update(1)
                while work.qsize() < 1:
                    item = book.next_item()
                    if item is None:
                        break
                    work.put(item)
        finally:
            stop_watch.set()
            for _ in range(workers):
                work.put(None)  # a worker waiting for work gets an idle episode, then stops
            try:
                collector.shutdown()
            except Exception as err:
                warnings.warn(f"collector shutdown failed: {err}", RuntimeWarning, stacklevel=2)
    finally:
        manager.shutdown()
        CLOCK.role = "main"
        CLOCK.dump()  # the main process's peak memory (a no-op unless the stage clock is on)
    return results


def _drain(errors: Any) -> list[str]:
    """The worker error reports on the queue so far (a short wait: the report may be in
    flight while the worker's death is already seen)."""
    out = []
    deadline = time.monotonic() + 2.0
    while True:
        try:
            out.append(errors.get(timeout=max(0.0, deadline - time.monotonic()) if not out else 0))
        except Exception:  # noqa: BLE001 - queue.Empty, or a manager that is gone
            return out


def _watch(book: BranchBook, collector, limit: float, hung: list, stop: threading.Event) -> None:
    """Kill the collector's workers when a work item has run longer than ``limit`` seconds;
    the main loop then sees a dead worker and names the item (``hung``)."""
    while not stop.wait(min(5.0, limit / 4)):
        now = time.perf_counter()
        for nid, handed in list(book.handed.items()):
            node = book.nodes.get(nid)
            if node is not None and now - handed > limit:
                hung.append((node.task, node.seed, now - handed))
                for proc in getattr(collector, "procs", []):
                    try:
                        proc.kill()
                    except Exception:  # noqa: BLE001 - already gone
                        pass
                return


def _failed(book: BranchBook, why: str) -> EvaluationError:
    missing = book.missing
    shown = "; ".join(f"{t} {s}: {len(v)} seed(s)" for (t, s), v in sorted(missing.items()))
    return EvaluationError(
        f"branching evaluation failed: {why}; without a result: {shown or 'none'}. Fix the "
        "cause and run again (the evaluation recipe resumes from its episodes.jsonl)",
        task=next(iter(missing))[0] if missing else None,
        missing=sorted({x for v in missing.values() for x in v}),
    )
