"""Run a policy on given episode seeds through TorchRL collectors and return one result per episode.

:func:`run_episodes` splits the seeds round-robin over ``workers`` environments, each built
with :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv`'s ``episode_seeds`` (collectors
reset without arguments, so each worker's env consumes its own seed list), and iterates a
collector under deterministic exploration. Frames are folded into per-episode results as they
arrive and handed to ``on_episode`` (e.g. to append them to a results file, which is what makes
an evaluation resumable). A worker whose list is spent keeps running on seeds of the env's own
generator; those episodes are not reported.

Backends:

* ``"local"``: ``torchrl.collectors.Collector`` (one worker) or ``MultiSyncCollector`` (several
  worker processes on this machine).
* ``"ray"``: ``Collector(..., backend="ray", sync=True)``, i.e. torchrl's
  ``torchrl.collectors.distributed.RayCollector`` with one remote ``Collector`` actor per worker
  (each its own env and seed chunk), on the Ray cluster at ``ray_address`` or a local one.
  When :func:`run_episodes` calls ``ray.init`` it ships this package in the job's
  ``runtime_env`` (``py_modules``), so a node without it runs the driver's copy (a node with
  its own ``pip install -e .`` imports that one: keep it at the same commit); ManiSkill,
  torchrl and Vulkan must be installed on every node. ``total_frames`` is the most keyframes
  the seeds can take, so the loop ends even if episodes never do. A worker that raises or dies,
  or a lost node, raises :class:`EvaluationError` naming the seeds still without a result; the
  results already handed to ``on_episode`` stand.

Whatever the backend, a collector that stops with seeds missing raises :class:`EvaluationError`:
fewer results than seeds are never returned. Each env carries a
:class:`~uatorchrl.envs.worker_pid.WorkerPid` transform, so
every result names the process that played it (``"worker_pid"``): which worker (or Ray node's
actor) played which seed stays on record.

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
import hashlib
import os
import re
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.collectors.weight_update import WeightUpdaterBase
from torchrl.envs import EnvBase, TransformedEnv

from uatorchrl.envs.keyframe_env import make_keyframe_env
from uatorchrl.envs.worker_pid import WORKER_PID_KEY, WorkerPid
from uatorchrl.errors import ConfigError, UatorchrlError
from uatorchrl.lockstep import HELP_KEY, LOCKSTEP_KEY, agrees

__all__ = ["BACKENDS", "EpisodeFolder", "EvaluationError", "FrozenPolicy", "run_episodes"]

BACKENDS = ("local", "ray")
"""The values of ``run_episodes(backend=...)`` (the evaluation recipe's ``backend`` key)."""

_RAY_INSTALL = 'pip install -e ".[ray]"'


def _env_with_pid(task: str, **kwargs: Any) -> EnvBase:
    """A worker's env: the keyframe env with :class:`WorkerPid` (picklable as a partial)."""
    return TransformedEnv(make_keyframe_env(task, **kwargs), WorkerPid())


_CHANGED_KEYS = (("action_index", "translation"), ("action_index", "greedy_translation"))
_SIGNAL_PROBE = ("signals", "max_prob")
_DIGEST_KEYS = (
    "action",
    ("next", "observation", "tcp_pose"),
    ("next", "observation", "point_cloud", "xyz"),
    ("next", "observation", "point_cloud", "rgb"),
)
"""What an episode's ``digest`` hashes per keyframe: the executed action, the TCP pose it
reached and the rendered cloud after it -- equal digests mean bit-identical episodes."""


def _keyframe_rows(rows: TensorDictBase, prefix: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """One dict per frame of a ``[T]`` batch: the voxels, the selector's score, every
    ``("signals", ...)`` value (nested keys joined with ``/``) and the planning failure;
    ``prefix``: read a lockstep strategy's outputs (``("lockstep", strategy)``)."""
    n = rows.shape[0]
    cols: dict[str, list] = {
        "argmax_voxel": rows.get(prefix + _CHANGED_KEYS[1]).reshape(n, 3).tolist(),
        "chosen_voxel": rows.get(prefix + _CHANGED_KEYS[0]).reshape(n, 3).tolist(),
        "neighbourhood_score": rows.get(prefix + ("neighbourhood_score",)).reshape(n).tolist(),
        "planning_failed": [bool(x) for x in rows["next", "planning_failed"].reshape(n).tolist()],
    }
    if prefix + ("risk",) in rows.keys(include_nested=True):  # a help request's P(failure)
        cols["risk"] = rows.get(prefix + ("risk",)).reshape(n).float().tolist()
    sig = rows.get(prefix + ("signals",))
    for key in sig.keys(include_nested=True, leaves_only=True):
        name = "/".join((key,) if isinstance(key, str) else key)
        cols[name] = sig.get(key).reshape(n).float().tolist()
    out = []
    for i in range(n):
        # NaN (a signal without a scaler) becomes None: JSON has no NaN
        out.append({k: (None if v[i] != v[i] else v[i]) for k, v in cols.items()})
    return out


class FrozenPolicy(WeightUpdaterBase):
    """The weight updater of an evaluation's multi-process collectors: the policy never changes,
    so no weights are ever sent after the workers start (each gets the policy when it starts).

    Passing it keeps torchrl 0.14's default for a multi-process collector, a
    ``SharedMemWeightSyncScheme``, out of the workers. That scheme's ``__del__`` starts a queue
    feeder thread when the garbage collector finalises it; seen here (2026-12-16, a 2-worker
    ``MultiSyncCollector`` of the shipped checkpoint, ``py-spy dump`` of both workers after 14
    minutes at 0 % CPU): each worker blocked in ``Thread.start`` inside
    ``WeightSyncScheme.__del__`` -> ``SharedMemWeightSyncScheme.shutdown`` -> ``Queue.put``
    during its start-up, and the parent waited for them forever.
    """

    def _get_server_weights(self):
        return None

    def _sync_weights_with_worker(self, *, worker_id=None, server_weights=None) -> None:
        pass


class EvaluationError(UatorchrlError, RuntimeError):
    """An evaluation that cannot return a result for every seed: a worker that raised or died,
    a lost Ray node, a cluster too small for the workers, Ray not installed.

    The message names the task, the seeds without a result and the fix; ``task`` and
    ``missing`` (sorted seeds) carry the same for code.
    """

    def __init__(self, message: str, *, task: str | None = None, missing: Iterable[int] = ()):
        super().__init__(message)
        self.task = task
        self.missing = sorted(int(s) for s in missing)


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
        has_signals = has_changed and _SIGNAL_PROBE in keys and "neighbourhood_score" in keys
        has_digest = all(k in keys for k in _DIGEST_KEYS)
        has_pid = WORKER_PID_KEY in keys
        finished = []
        for w in range(batch.shape[0]):
            rows = batch[w]
            seeds = rows["episode_seed"].reshape(-1).tolist()
            pids = rows[WORKER_PID_KEY].reshape(-1).tolist() if has_pid else None
            done = rows["next", "done"].reshape(-1).tolist()
            success = rows["next", "success"].reshape(-1).tolist()
            truncated = rows["next", "truncated"].reshape(-1).tolist()
            failed = rows["next", "planning_failed"].reshape(-1).tolist()
            asked = (
                rows.get(HELP_KEY).reshape(len(seeds), -1).any(-1).tolist()
                if HELP_KEY in keys
                else [False] * len(seeds)
            )
            if has_changed:
                a = rows.get(_CHANGED_KEYS[0]).reshape(len(seeds), -1)
                b = rows.get(_CHANGED_KEYS[1]).reshape(len(seeds), -1)
                changed = (a != b).any(-1).tolist()
            else:
                changed = [False] * len(seeds)
            frames = _keyframe_rows(rows) if has_signals else None
            lockstep = {}
            if LOCKSTEP_KEY in rows.keys():
                for strategy in rows[LOCKSTEP_KEY].keys():
                    lockstep[strategy] = (
                        _keyframe_rows(rows, (LOCKSTEP_KEY, strategy)),
                        agrees(rows, strategy).reshape(-1).tolist(),
                    )
            for i, seed in enumerate(seeds):
                key = (w, int(seed))
                ep = self._open.setdefault(
                    key, {"keyframes": 0, "planning_failures": 0, "changed": 0}
                )
                if frames is not None:
                    ep.setdefault("keyframe_log", []).append(
                        {"keyframe": ep["keyframes"], **frames[i]}
                    )
                for strategy, (kfs, agree) in lockstep.items():
                    mine = ep.setdefault("lockstep", {}).setdefault(
                        strategy, {"agreed": True, "keyframe_log": []}
                    )
                    mine["agreed"] &= bool(agree[i])
                    mine["keyframe_log"].append({"keyframe": ep["keyframes"], **kfs[i]})
                if has_digest:
                    h = ep.setdefault("_digest", hashlib.sha256())
                    for k in _DIGEST_KEYS:
                        h.update(rows[i].get(k).contiguous().numpy().tobytes())
                if pids is not None:
                    ep.setdefault(WORKER_PID_KEY, int(pids[i]))
                ep["keyframes"] += 1
                ep["planning_failures"] += int(failed[i])
                ep["changed"] += int(changed[i])
                if done[i]:
                    del self._open[key]
                    h = ep.pop("_digest", None)
                    if h is not None:
                        ep["digest"] = h.hexdigest()[:16]
                    s = int(seed)
                    if s in self.wanted and s not in self.done:
                        self.done.add(s)
                        now = time.perf_counter()
                        res = {
                            "seed": s,
                            "success": bool(success[i]),
                            # a hand-over ends the episode (terminated), also when it falls
                            # on the collector's cut, which marks that frame truncated
                            "truncated": bool(truncated[i])
                            and not bool(success[i])
                            and not asked[i],
                            **ep,
                        }
                        if asked[i]:  # handed over at its last frame, nothing executed there
                            res["asked_for_help"] = True
                            res["help_keyframe"] = ep["keyframes"] - 1
                        res["elapsed_seconds"] = round(now - self._t0, 2)
                        finished.append(res)
        return finished


def _split(seeds: Sequence[int], workers: int) -> list[list[int]]:
    return [list(seeds[i::workers]) for i in range(workers)]


def _frame_bound(task: str, chunks: list[list[int]], max_keyframes: int | None, env_kwargs) -> int:
    """The most frames a synchronous collector over ``chunks`` needs: every worker steps once
    per batch, and each episode lasts at most the env's budget (or ``max_keyframes``)."""
    from uatorchrl.envs.tasks import get_task  # noqa: PLC0415

    budget = int(env_kwargs.get("keyframe_budget") or get_task(task).keyframe_budget)
    if max_keyframes is not None:
        budget = min(budget, int(max_keyframes))
    batches = max(len(c) for c in chunks) * budget + 1  # + 1: slack, never needed in theory
    return batches * len(chunks)


def _import_ray(task: str, seeds: Sequence[int]):
    try:
        import ray  # noqa: PLC0415
    except ImportError as err:
        raise _missing_error(
            task,
            set(seeds),
            f"backend='ray' needs Ray, which is not installed here: {_RAY_INSTALL} "
            "(or use backend='local')",
        ) from err
    return ray


def _connect_ray(
    ray, address: str | None, init_kwargs: dict[str, Any] | None, task: str, seeds: Sequence[int]
) -> None:
    """``ray.init`` unless this process is already connected (then that cluster is used).

    The job's ``runtime_env`` ships this package (``py_modules``) unless it names code of its
    own, so every node's workers import the driver's ``uatorchrl``."""
    if ray.is_initialized():
        return
    import uatorchrl  # noqa: PLC0415

    kwargs = dict(init_kwargs or {})
    if address is not None:
        kwargs["address"] = address
    runtime_env = dict(kwargs.get("runtime_env") or {})
    if "py_modules" not in runtime_env and "working_dir" not in runtime_env:
        runtime_env["py_modules"] = [str(Path(uatorchrl.__file__).resolve().parent)]
    kwargs["runtime_env"] = runtime_env
    try:
        ray.init(**kwargs)
    except Exception as err:  # ConnectionError, ValueError, RuntimeError, ...: ray's choice
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        # Ray >= 2.59 starts `ray start --head` clusters with token authentication, and a
        # driver that connects by address without RAY_AUTH_MODE=token is refused (the reason
        # only reaches the log: "Authentication token is missing or incorrect")
        auth = (
            ""
            if address is None or os.environ.get("RAY_AUTH_MODE") == "token"
            else "; if the cluster uses token authentication (Ray 2.59+ turns it on for `ray "
            "start --head`), export RAY_AUTH_MODE=token here and on every node, with the "
            "cluster's token in ~/.ray/auth_token or RAY_AUTH_TOKEN (`ray get-auth-token`)"
        )
        raise _missing_error(
            task,
            set(seeds),
            f"cannot connect to {where} ({type(err).__name__}: {err}); start the head with "
            "`ray start --head --port=6379` and pass ray_address='<head-ip>:6379', or "
            f"ray_address=None for a local instance{auth}",
        ) from err


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_EXC_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit)\b[^:]*:")


def _ray_reason(err: BaseException) -> str:
    """One line on why a Ray call failed: the remote exception where there is one (the last
    ``SomeError: ...`` line of Ray's message, after the remote traceback), else Ray's first
    line and the worker's address."""
    text = _ANSI.sub("", str(err))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()] or [repr(err)]
    remote = [ln for ln in lines[1:] if _EXC_LINE.match(ln)]
    if remote:
        line = remote[-1]
    else:
        line = " ".join([lines[0]] + [ln for ln in lines if ln.startswith(("ip:", "pid:"))])
    if len(line) > 300:
        line = line[:300] + "..."
    return f"{type(err).__name__}: {line}"


def _missing_error(task: str, missing: set[int], why: str, finished: int = 0) -> EvaluationError:
    seeds = sorted(missing)
    shown = ", ".join(map(str, seeds[:20])) + (", ..." if len(seeds) > 20 else "")
    done = f" ({finished} finished episode(s) went to on_episode)" if finished else ""
    return EvaluationError(
        f"evaluation of {task} failed: {why}; {len(seeds)} seed(s) have no result: "
        f"[{shown}]{done}. Fix the cause and run the missing seeds again (the evaluation "
        "recipe resumes from its episodes.jsonl)",
        task=task,
        missing=seeds,
    )


class _WorkerCollector(Collector):
    """The Ray actors' ``Collector``: a one-line ``repr`` (Ray prefixes each log line of an
    actor with it; ``Collector``'s is a dozen lines) and always true. Ray tests the instance's
    truth when an ``__init__`` fails, which calls ``Collector.__len__``; that raises for an
    endless or half-built collector and turns the real error into "an unexpected internal
    error" of the worker."""

    def __repr__(self) -> str:
        return f"uatorchrl-worker-{getattr(self, 'worker_idx', None)}"

    def __bool__(self) -> bool:
        return True


def _ray_collector(
    fns: list[Callable],
    policy: Callable,
    kw: dict[str, Any],
    *,
    task: str,
    seeds: Sequence[int],
    ray_address: str | None,
    ray_init_kwargs: dict[str, Any] | None,
    num_cpus_per_worker: float,
):
    ray = _import_ray(task, seeds)
    _connect_ray(ray, ray_address, ray_init_kwargs, task, seeds)
    workers = len(fns)
    need = workers * float(num_cpus_per_worker)
    have = float(ray.cluster_resources().get("CPU", 0.0))
    if need > have:
        raise _missing_error(
            task,
            set(seeds),
            f"{workers} worker(s) x {num_cpus_per_worker} CPU need {need:g} CPUs but the Ray "
            f"cluster has {have:g} (they would wait forever): lower workers or "
            "num_cpus_per_worker, or add nodes (`ray start --address=<head>:6379`)",
        )
    # Ray sets OMP_NUM_THREADS to an actor's num_cpus; the env factory sets torch's threads to
    # one (torch's threads compete with the software renderer).
    remote = {"num_cpus": float(num_cpus_per_worker)}
    remote.update(kw.pop("remote_configs", None) or {})
    try:
        return Collector(
            fns,
            policy,
            backend="ray",
            sync=True,  # one frame per worker per batch, stacked [W, 1] like MultiSyncCollector
            backend_options={
                "remote_configs": remote,
                "collector_class": kw.pop("collector_class", None) or _WorkerCollector,
            },
            **kw,
        )
    except ray.exceptions.RayError as err:
        raise _missing_error(
            task, set(seeds), f"a Ray worker could not start ({_ray_reason(err)})"
        ) from err


def _check_arguments(
    seeds: list[int], workers: int, backend: str, collector_kwargs: dict[str, Any] | None
) -> tuple[str, dict[str, Any]]:
    """:func:`run_episodes`' arguments, checked: returns the backend (a legacy
    ``collector_kwargs["backend"]`` read as it) and the other collector arguments."""
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds must be distinct")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    extra = dict(collector_kwargs or {})
    if "backend" in extra:
        legacy = extra.pop("backend")
        if backend not in ("local", legacy):
            raise ConfigError(f"backend={backend!r} and collector_kwargs backend={legacy!r} differ")
        backend = legacy
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}: use one of {', '.join(BACKENDS)}")
    return backend, extra


def _make_collector(
    task: str,
    policy: Callable,
    seeds: list[int],
    workers: int,
    max_keyframes: int | None,
    env_kwargs: dict[str, Any],
    backend: str,
    extra: dict[str, Any],
    **ray_kwargs: Any,
):
    """The collector that plays ``seeds`` (round-robin over ``workers`` envs): ``Collector``
    for one local worker, ``MultiSyncCollector`` for more, ``Collector(backend="ray")`` on
    Ray. Returns it, whether its batches carry a worker dimension, and its ``total_frames``."""
    from tensordict.nn import InteractionType  # noqa: PLC0415

    chunks = _split(seeds, workers)
    fns = [
        functools.partial(_env_with_pid, task, episode_seeds=chunk, **env_kwargs)
        for chunk in chunks
    ]
    kw: dict[str, Any] = {
        "frames_per_batch": workers,
        "total_frames": -1,
        "exploration_type": InteractionType.DETERMINISTIC,
        **extra,
    }
    if max_keyframes is not None:
        kw["max_frames_per_traj"] = int(max_keyframes)
    if backend == "ray":
        # RayCollector's loop runs while collected_frames < total_frames: -1 yields nothing.
        if kw["total_frames"] is None or kw["total_frames"] < 0:
            kw["total_frames"] = _frame_bound(task, chunks, max_keyframes, env_kwargs)
        collector = _ray_collector(fns, policy, kw, task=task, seeds=seeds, **ray_kwargs)
        # RayCollector(sync=True) stacks the workers' [1] batches: [W, 1]
        return collector, True, kw["total_frames"]
    # torchrl 0.14 asks every policy for an InitTracker (0.15 would append one); these envs
    # need none: keep the env as built, and the warning out of every evaluation's output
    kw.setdefault("auto_register_policy_transforms", False)
    if workers == 1:
        return Collector(fns[0], policy, **kw), False, kw["total_frames"]
    kw.setdefault("weight_updater", FrozenPolicy())
    return MultiSyncCollector(fns, policy, cat_results="stack", **kw), True, kw["total_frames"]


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
    backend: str = "local",
    ray_address: str | None = None,
    ray_init_kwargs: dict[str, Any] | None = None,
    num_cpus_per_worker: float = 1.0,
    collector_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run ``policy`` on ``task`` for every seed in ``seeds``; one result dict per seed.

    Args:
        task: a keyframe task name.
        policy: a TensorDict module writing ``"action"`` (e.g. :func:`uatorchrl.policy.make_policy`).
            With ``backend="ray"`` it is pickled into every worker: its classes must be
            importable there (this package's are shipped).
        seeds: the episode seeds (distinct).
        workers: collector workers: environments stepping in parallel, each on its own share
            of ``seeds`` (round-robin).
        max_keyframes: keyframes after which the collector truncates an episode (its
            ``max_frames_per_traj``); ``None``: the task's budget. The env keeps its own budget,
            so the proprio's time feature is the one the policy was trained with.
        env_kwargs: extra :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` arguments.
        on_episode: called with each result as soon as its episode ends.
        progress: an object with ``update(n)`` (a tqdm bar), advanced per finished episode.
        backend: ``"local"`` (``Collector`` for one worker, ``MultiSyncCollector`` for more:
            processes on this machine) or ``"ray"`` (``Collector(backend="ray")``: one Ray actor
            per worker, see the module docstring).
        ray_address: ``backend="ray"`` only: the address of a running cluster
            (``"<head-ip>:6379"``, ``"auto"``, ``"ray://..."``); ``None``: start a local
            instance. Ignored when this process is already connected (``ray.is_initialized()``):
            that cluster is used.
        ray_init_kwargs: extra ``ray.init`` arguments when it is called (e.g. ``num_cpus``,
            a job ``runtime_env``).
        num_cpus_per_worker: CPUs each Ray worker reserves (its env simulates and renders on
            them); the cluster must have ``workers * num_cpus_per_worker``.
        collector_kwargs: extra collector arguments (for Ray, e.g. ``remote_configs`` with
            more actor options, merged over ``num_cpus``). A ``"backend"`` key, as older
            configs had, is read as ``backend``.

    Returns:
        Results ``{"task", "seed", "success", "truncated", "keyframes", "planning_failures",
        "changed", "elapsed_seconds", "worker_pid"}`` (``elapsed_seconds``: since the collector
        started; ``worker_pid``: the process that played the episode) in
        the order episodes finished; one per seed. A policy that writes ``("signals", ...)``
        (:func:`uatorchrl.policy.make_policy` does) adds ``"keyframe_log"``: per keyframe, the
        argmax and chosen voxels, the neighbourhood score, every signal and the planning failure.
        Envs that return the keyframe env's observation add ``"digest"``: a hash of every
        executed action, reached TCP pose and rendered cloud (equal digests: bit-identical
        episodes). A :class:`~uatorchrl.lockstep.LockstepPolicy` adds ``"lockstep"``: per other
        strategy, ``{"agreed": chose the lead's action at every keyframe, "keyframe_log"}``.
        An episode the policy handed over (``"asked_for_help"``,
        :class:`~uatorchrl.modules.help_request.HelpRequest`) adds ``"asked_for_help": True``
        and ``"help_keyframe"`` (the keyframe it asked at: its last frame, nothing executed).

    Raises:
        ValueError: repeated seeds or ``workers < 1``; :class:`~uatorchrl.errors.ConfigError`
            (a ``ValueError``) for an unknown backend.
        EvaluationError: a Ray worker that failed or was lost, a cluster without the CPUs,
            Ray not installed, or a collector that stopped before every seed had a result.
    """
    seeds = [int(s) for s in seeds]
    backend, extra = _check_arguments(seeds, workers, backend, collector_kwargs)
    if not seeds:
        return []
    collector, worker_dim, total_frames = _make_collector(
        task, policy, seeds, min(workers, len(seeds)), max_keyframes, dict(env_kwargs or {}),
        backend, extra, ray_address=ray_address, ray_init_kwargs=ray_init_kwargs,
        num_cpus_per_worker=num_cpus_per_worker,
    )  # fmt: skip
    folder = EpisodeFolder(seeds)
    results: list[dict[str, Any]] = []
    try:
        with warnings.catch_warnings():
            # The policy travels to the Ray actors with its weights; no sync is needed.
            warnings.filterwarnings("ignore", message="RayCollector iteration started before")
            for batch in _guard(collector, backend, task, folder):
                for res in folder.add(batch, worker_dim=worker_dim):
                    res = {"task": task, **res}
                    results.append(res)
                    if on_episode is not None:
                        on_episode(res)
                    if progress is not None:
                        progress.update(1)
                if not folder.remaining:
                    break
    finally:
        try:
            collector.shutdown()
        except Exception as err:  # a dead actor must not hide the error that killed it
            warnings.warn(f"collector shutdown failed: {err}", RuntimeWarning, stacklevel=2)
    if folder.remaining:
        raise _missing_error(
            task,
            folder.remaining,
            f"the collector stopped after {total_frames} frames (total_frames) "
            "with episodes unfinished: raise total_frames in collector_kwargs or leave it unset",
            finished=len(folder.done),
        )
    return results


def _guard(collector, backend: str, task: str, folder: EpisodeFolder):
    """Iterate ``collector``; a Ray failure becomes an :class:`EvaluationError`."""
    if backend != "ray":
        yield from collector
        return
    import ray  # noqa: PLC0415

    it = iter(collector)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except ray.exceptions.RayError as err:
            raise _missing_error(
                task,
                folder.remaining,
                f"a Ray worker failed or was lost ({_ray_reason(err)})",
                finished=len(folder.done),
            ) from err
        yield batch
