"""Every task of a study behind one TorchRL env, fed episode by episode from a work queue.

:class:`StudyEnv` is what a branching evaluation's collector workers run
(:func:`uatorchrl.evaluation.branching.run_branching`): one worker pool for all tasks and
strategies instead of one collector per ``(task, strategy)``. Each reset takes the next *work
item* from a queue shared with the main process (a ``multiprocessing`` manager's ``Queue``,
passed through the env factory)::

    {"id": 7, "task": "PickCube-v1", "seed": 2000003, "replay": [[x, y, z, qw, qx, qy, qz,
     gripper_open, ignore_collisions], ...], "lead": 1}

and starts that episode: it resets the task's keyframe env with the seed (building the env the
first time it meets the task, then keeping it), replays the ``replay`` actions through that env's
own ``step`` (so the keyframe counter, the budget, the time feature and the last rendered cloud,
which the planner's obstacles come from, are those of the unbranched episode) and returns the
observation of the first keyframe still to decide. Every observation also carries the item's id
under ``("study", "item")`` and the strategy the policy executes under ``("study", "lead")``
(an index into the policy's strategies, :class:`~uatorchrl.evaluation.branching_policy.BranchingPolicy`).

The env truncates an episode after ``max_keyframes`` keyframes itself, replayed ones included
(a collector's ``max_frames_per_traj`` counts only the steps it saw).

A reset that finds the queue empty for ``poll_seconds`` returns an *idle* episode: a blank
observation with item id ``-1`` that ends at its first step, without simulating. The collector
resets an env inside the step that ends an episode, before it hands that step's frame over; a
reset that blocked until new work arrived would hold back the last frame of the episode the main
process is waiting for. A ``None`` item stops the env: from then on every reset is idle at once.

Examples:
    >>> import multiprocessing
    >>> work = multiprocessing.Manager().Queue()  # doctest: +SKIP
    >>> env = StudyEnv(work, ["PickCube-v1", "PushCube-v1"], max_keyframes=4)  # doctest: +SKIP
    >>> work.put({"id": 0, "task": "PushCube-v1", "seed": 2000000, "replay": [], "lead": 0})  # doctest: +SKIP
    >>> td = env.reset()  # doctest: +SKIP
    >>> td["study", "item"], td["task"]  # doctest: +SKIP
    (tensor([0]), 'PushCube-v1')
    >>> work.put(None)  # doctest: +SKIP
    >>> env.reset()["study", "item"]  # idle from now on  # doctest: +SKIP
    tensor([-1])
"""

from __future__ import annotations

import queue
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from uatorchrl.envs.keyframe_env import (
    ACTION_DIM,
    ManiSkillKeyframeEnv,
    _die_with_parent,
    freeze_worker_heap,
)
from uatorchrl.envs.tasks import get_task, keyframe_cut
from uatorchrl.profiling import CLOCK

__all__ = [
    "IDLE_ITEM",
    "ITEM_KEY",
    "LEAD_KEY",
    "STUDY_KEY",
    "ReplayError",
    "StudyEnv",
    "make_study_env",
    "report_error",
    "spec_signature",
    "worker_error_report",
]

STUDY_KEY = "study"
ITEM_KEY = (STUDY_KEY, "item")
"""``[1]`` int64: the work item an observation belongs to (:data:`IDLE_ITEM`: none)."""
LEAD_KEY = (STUDY_KEY, "lead")
"""``[1]`` int64: the index of the strategy whose action the policy executes."""
IDLE_ITEM = -1


def worker_error_report(err: BaseException, where: str) -> str:
    """One line naming an exception a worker raised: its type, message and the last frame of
    its traceback (``file:line in function``), and ``where`` it happened.

    Examples:
        >>> try:
        ...     {}["x"]
        ... except KeyError as e:
        ...     worker_error_report(e, "PickCube-v1 seed 7").split(" (at ")[0]
        "KeyError: 'x' [PickCube-v1 seed 7]"
    """
    import traceback

    tb = traceback.extract_tb(err.__traceback__)
    at = f" (at {tb[-1].filename}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return f"{type(err).__name__}: {err} [{where}]{at}"


def report_error(errors: Any, err: BaseException, where: str) -> None:
    """Put :func:`worker_error_report` of ``err`` on the ``errors`` queue (a manager's: the main
    process quotes it); a queue that is gone is ignored (the exception goes on regardless)."""
    if errors is None or isinstance(err, KeyboardInterrupt):
        return
    try:
        errors.put(worker_error_report(err, where))
    except Exception:  # noqa: BLE001 - the main process may be gone
        pass


class ReplayError(RuntimeError):
    """A work item's replayed prefix ended the episode: it was not a prefix of one."""


def spec_signature(spec: Composite) -> tuple[tuple[Any, ...], ...]:
    """Every leaf of a spec as ``(key, class, shape, dtype)``, sorted: what must match for
    frames of different tasks to stack (a string's example value does not matter).

    Examples:
        >>> from torchrl.data import NonTensor
        >>> a = Composite(x=Unbounded(shape=(3,)), name=NonTensor(shape=(), example_data="a"))
        >>> b = Composite(x=Unbounded(shape=(3,)), name=NonTensor(shape=(), example_data="b"))
        >>> spec_signature(a) == spec_signature(b)
        True
    """
    rows = []
    for key, leaf in spec.items(include_nested=True, leaves_only=True):
        key = (key,) if isinstance(key, str) else tuple(key)
        rows.append((key, type(leaf).__name__, tuple(leaf.shape), str(leaf.dtype)))
    return tuple(sorted(rows))


class StudyEnv(EnvBase):
    """The keyframe envs of several tasks, one episode per work item (see the module docstring).

    Args:
        work: a queue (``multiprocessing.Manager().Queue()``) of work items ``{"id", "task",
            "seed", "replay", "lead"}``; ``None`` stops the env.
        tasks: every task the items may name (the action spec spans their scene boxes; the
            first task's env is built at once, for the observation spec).
        max_keyframes: keyframes after which an episode is truncated (replayed ones count): one
            number for every task, or ``{task: number}`` (a task it does not name: its budget
            only); ``None``: each task's budget only.
        env_kwargs: extra :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` arguments,
            for every task (not ``episode_seeds`` or videos: the items name the seeds).
        poll_seconds: how long a reset waits for an item before it returns an idle episode.
        errors: a queue (a manager's) on which an exception escaping a reset or a step is
            reported (:func:`worker_error_report`) before it ends the worker, so the main
            process can quote it; ``None``: no report.

    Raises:
        ValueError: no tasks, ``env_kwargs`` with seeds or videos, an item of a task not in
            ``tasks``, a task whose observation spec differs from the first task's.
        KeyError: an unknown task name.
        ReplayError: a replay that ended its episode, or reached ``max_keyframes``.
    """

    batch_locked = True

    def __init__(
        self,
        work: Any,
        tasks: Sequence[str],
        *,
        max_keyframes: int | Mapping[str, int] | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        poll_seconds: float = 0.2,
        errors: Any = None,
    ) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.errors = errors
        self.tasks = list(dict.fromkeys(tasks))
        if not self.tasks:
            raise ValueError("StudyEnv needs at least one task")
        specs = [get_task(t) for t in self.tasks]  # unknown names raise here, before any build
        self.env_kwargs = dict(env_kwargs or {})
        bad = sorted(
            {"episode_seeds", "video_dir", "video_seeds", "video_every"} & set(self.env_kwargs)
        )
        if bad:
            raise ValueError(
                f"StudyEnv takes its seeds from the work items and films nothing: drop {bad} "
                "from env_kwargs"
            )
        self.max_keyframes = {t: keyframe_cut(max_keyframes, t) for t in self.tasks}
        self.poll_seconds = float(poll_seconds)
        self.work = work
        self.envs: dict[str, ManiSkillKeyframeEnv] = {}
        self._stopped = False
        self._current: ManiSkillKeyframeEnv | None = None
        self._item: dict[str, Any] | None = None
        first = self._env_for(self.tasks[0])
        self._signature = spec_signature(first.observation_spec)
        obs_spec = first.observation_spec.clone()
        obs_spec[STUDY_KEY] = Composite(
            item=Unbounded(shape=(1,), dtype=torch.int64),
            lead=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.observation_spec = obs_spec
        lo = torch.tensor([s.scene_bounds[:3] for s in specs], dtype=torch.float32).amin(0)
        hi = torch.tensor([s.scene_bounds[3:] for s in specs], dtype=torch.float32).amax(0)
        self.action_spec = Bounded(
            torch.cat([lo, -torch.ones(4), torch.zeros(2)]),
            torch.cat([hi, torch.ones(4), torch.ones(2)]),
            shape=(ACTION_DIM,),
            dtype=torch.float32,
        )
        self.reward_spec = first.reward_spec.clone()
        self.done_spec = first.done_spec.clone()
        self._idle = self._make_idle(first)

    # ------------------------------------------------------------------ the task envs
    def _env_for(self, task: str) -> ManiSkillKeyframeEnv:
        env = self.envs.get(task)
        if env is None:
            if task not in self.tasks:
                raise ValueError(
                    f"work item names task {task!r}, not one of this StudyEnv's {self.tasks}: "
                    "pass every task of the study to StudyEnv(tasks=...)"
                )
            with CLOCK.stage("env build"):
                env = ManiSkillKeyframeEnv(task, **self.env_kwargs)
            if self.envs and spec_signature(env.observation_spec) != self._signature:
                raise ValueError(
                    f"{task}'s observation spec differs from {self.tasks[0]}'s (another camera "
                    "set?): its frames cannot stack with the others'; evaluate it on its own"
                )
            self.envs[task] = env
        return env

    def _make_idle(self, env: ManiSkillKeyframeEnv) -> TensorDict:
        """A blank observation of ``env``'s shape: zero cloud, the task's own box and first
        phrasing (the policy's temperature lookup needs a known task), item :data:`IDLE_ITEM`."""
        idle = self.observation_spec.zero()
        idle.set("task", env.spec_task.env_id)
        idle.set("language_instruction", env.spec_task.instructions[0])
        idle.set(("observation", "scene_bounds"), env._bounds.clone())
        idle.set("episode_seed", torch.tensor([IDLE_ITEM]))
        idle.set(ITEM_KEY, torch.tensor([IDLE_ITEM]))
        idle.update(self.full_done_spec.zero())
        return idle

    def _take(self) -> dict[str, Any] | None:
        """The next work item, or ``None`` (stopped, or nothing within ``poll_seconds``)."""
        if self._stopped:
            return None
        try:
            item = self.work.get(timeout=self.poll_seconds)
        except queue.Empty:
            return None
        except (EOFError, OSError):  # the manager is gone: the main process has finished
            item = None
        if item is None:
            self._stopped = True
        return item

    # ------------------------------------------------------------------ reset / step
    def _where(self) -> str:
        item = self._item
        return "a worker" if item is None else f"{item['task']} seed {item['seed']}"

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        try:
            return self._reset_item()
        except Exception as err:
            report_error(self.errors, err, self._where())
            raise

    def _reset_item(self) -> TensorDictBase:
        CLOCK.dump()  # the episodes so far (a no-op unless the stage clock is on)
        with CLOCK.stage("wait for work"):
            item = self._take()
        self._item = item
        if item is None:
            self._current = None
            return self._idle.clone()
        env = self._env_for(item["task"])
        seed = int(item["seed"])
        CLOCK.count("episodes")
        with CLOCK.stage("reset"):
            out = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
        for k, action in enumerate(item["replay"]):
            CLOCK.count("replayed keyframes")
            with CLOCK.stage("replay"):
                nxt = env.step(TensorDict(action=torch.tensor(action, dtype=torch.float32)))
            nxt = nxt["next"]
            if bool(nxt["done"].any()):
                raise ReplayError(
                    f"work item {item['id']} ({item['task']}, seed {seed}): its replay ended "
                    f"the episode at keyframe {k} of {len(item['replay'])}; a replay must be "
                    "a prefix of an unfinished episode"
                )
            out = nxt.exclude("reward", *self.done_keys)
        cut = self.max_keyframes[item["task"]]
        if cut is not None and env._keyframe >= cut:
            raise ReplayError(
                f"work item {item['id']} replays {len(item['replay'])} keyframes, not fewer "
                f"than max_keyframes={cut} of {item['task']}"
            )
        self._current = env
        out.update(self.full_done_spec.zero())
        return self._tag(out)

    def _tag(self, td: TensorDictBase) -> TensorDictBase:
        item = self._item
        td.set(ITEM_KEY, torch.tensor([IDLE_ITEM if item is None else int(item["id"])]))
        td.set(LEAD_KEY, torch.tensor([0 if item is None else int(item["lead"])]))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return self._step_item(tensordict)
        except Exception as err:
            report_error(self.errors, err, self._where())
            raise

    def _step_item(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self._current
        if env is None:  # an idle episode: ends here, nothing simulated
            out = self._idle.clone()
            out.set("reward", torch.zeros(1))
            out.set("truncated", torch.ones(1, dtype=torch.bool))
            out.set("done", torch.ones(1, dtype=torch.bool))
            return out
        CLOCK.count("decided keyframes")
        with CLOCK.stage("step"):
            out = env._step(tensordict)
        cut = self.max_keyframes[env.spec_task.env_id]
        if cut is not None and env._keyframe >= cut and not bool(out["done"].any()):
            out.set("truncated", torch.ones(1, dtype=torch.bool))
            out.set("done", torch.ones(1, dtype=torch.bool))
        return self._tag(out)

    def _set_seed(self, seed: int | None) -> None:
        """Nothing to seed: every episode's seed comes with its work item."""

    def close(self, *, raise_if_closed: bool = True) -> None:
        CLOCK.dump()
        for env in getattr(self, "envs", {}).values():
            env.close()
        self.envs = {}
        super().close(raise_if_closed=raise_if_closed)


def make_study_env(work: Any, tasks: Sequence[str], **kwargs: Any) -> StudyEnv:
    """Picklable factory for collector workers: ``functools.partial(make_study_env, work,
    tasks, max_keyframes=10)``. One torch thread (as :func:`~uatorchrl.envs.keyframe_env.
    make_keyframe_env`), the worker ends with its parent, and its imports are frozen out of the
    garbage collector's walks (:func:`~uatorchrl.envs.keyframe_env.freeze_worker_heap`)."""
    torch.set_num_threads(1)
    _die_with_parent()
    freeze_worker_heap()
    return StudyEnv(work, tasks, **kwargs)
