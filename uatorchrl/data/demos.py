"""Expert demonstrations on disk: generation (resumable), manifest, loading.

Layout under a root directory (default ``data/demos``)::

    root/
        manifest.json                 # index: seeds kept/skipped, timings, versions, cameras, ...
        <task>/<split>/<seed:08d>/    # one successful expert episode, a memory-mapped TensorDict
            meta.json, *.memmap, ...  # tensordict's memmap format (strings included)
            episode.json              # seed, keyframes, timing, versions of this episode

Each episode directory holds the ``[K]`` keyframes of one successful expert episode
(:func:`~uatorchrl.data.recorder.record_expert_episode`): the observation before each keyframe
exactly as :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` returns it,
``"language_instruction"`` and ``"task"`` (strings, stored by tensordict as non-tensor data),
``"episode_seed"`` and ``"keyframe"`` (``[K, 1]`` int64) and ``"action"`` (``[K, 9]`` float32).

Writing is crash-safe and resumable: an episode is written to a hidden temporary directory and
renamed into place (``os.rename`` is atomic), so a directory ``<seed:08d>`` is always a finished
episode; the manifest is rewritten atomically after every episode. Re-running an interrupted
generation skips the finished seeds and the seeds whose expert failed, and removes stale
temporary directories. The episode directories are the source of truth; the manifest is an
index rebuilt from them where they disagree. One writer per ``(root, task, split)`` at a time
(the manifest itself is locked, so different tasks or splits may be written concurrently).

Examples:
    >>> from uatorchrl.data.demos import generate_demos, load_demos
    >>> summary = generate_demos("data/demos", "PickCube-v1", "calib", 25)  # doctest: +SKIP
    >>> demos = load_demos("data/demos", "PickCube-v1", "calib")  # doctest: +SKIP
    >>> demos["action"].shape  # doctest: +SKIP
    torch.Size([75, 9])
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fcntl
import importlib.metadata
import json
import os
import re
import shutil
import time
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase

from uatorchrl.data.recorder import ExpertEpisode, record_expert_episode, replay_episode
from uatorchrl.data.splits import SPLIT_SEED_BASE, check_split, split_seeds
from uatorchrl.errors import ConfigError, UatorchrlError

FORMAT_VERSION = 1
"""Version of the on-disk layout; :func:`load_episodes` refuses other versions."""

MANIFEST = "manifest.json"
EPISODE_META = "episode.json"
VERSIONED_PACKAGES = ("torch", "torchrl", "tensordict", "mani_skill", "sapien", "mplib", "numpy")
"""Packages whose versions the manifest records (and a resumed generation must match)."""

_EPISODE_DIR = re.compile(r"^\d{8}$")
_TMP_DIR = re.compile(r"^\.tmp-(\d{8})-(\d+)$")


def generate_command(root: str | os.PathLike, task: str, split: str) -> str:
    """The shell command that generates (or resumes) the demonstrations of ``task``/``split``."""
    return f"uatorchrl demos tasks=[{task}] split={split} out={root} episodes=N"


class DemoGenerationError(UatorchrlError, RuntimeError):
    """Fewer successful expert episodes than asked for within the attempt limit."""


class DemoDataError(UatorchrlError, ValueError):
    """Demonstrations on disk that cannot be used or extended as asked: another format version,
    or a split recorded with another env, task spec, schema or package versions."""


class DemosNotFoundError(UatorchrlError, FileNotFoundError):
    """No demonstrations where they were looked for (the message names the command that makes
    them)."""


# ---------------------------------------------------------------------- helpers
def package_versions() -> dict[str, str | None]:
    """Installed versions of :data:`VERSIONED_PACKAGES` (``None`` where not installed)."""
    out: dict[str, str | None] = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON data (dataclasses as dicts, tuples as lists, others as ``repr``)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if isinstance(obj, (os.PathLike, torch.device, torch.dtype)):
        return str(obj)
    return repr(obj)


def _spec_schema(spec) -> dict[str, list]:
    """``{"a/b": [shape, dtype]}`` of the leaves of a Composite spec."""
    out = {}
    for key in spec.keys(True, True):
        leaf = spec[key]
        name = "/".join(key) if isinstance(key, tuple) else key
        out[name] = [list(leaf.shape), str(getattr(leaf, "dtype", None))]
    return dict(sorted(out.items()))


def episode_schema(td: TensorDictBase) -> dict[str, list]:
    """``{"a/b": [shape per keyframe, dtype]}`` of the entries of a ``[K]`` episode
    (``"str"`` for strings): what every episode of a split must share."""
    out = {}
    for key in td.keys(True, True, is_leaf=_is_leaf):
        value = td.get(key)
        name = "/".join(key) if isinstance(key, tuple) else key
        if isinstance(value, torch.Tensor):
            out[name] = [list(value.shape[td.batch_dims :]), str(value.dtype)]
        else:
            out[name] = [[], "str"]
    return dict(sorted(out.items()))


def _is_leaf(cls: type) -> bool:
    from tensordict import is_tensor_collection
    from tensordict.tensorclass import NonTensorData, NonTensorStack

    return issubclass(cls, (NonTensorData, NonTensorStack)) or not is_tensor_collection(cls)


def env_config(env) -> dict[str, Any]:
    """What of a :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` shapes its demos:
    cameras (name, eye, target, resolution, fov), points per observation, budget, phrasing,
    planner settings, render backend, observation spec (keys, shapes, dtypes)."""
    return _jsonable(
        {
            "env_id": env.spec_task.env_id,
            "cameras": list(env.cameras),
            "n_points": int(env.n_points),
            "keyframe_budget": int(env.keyframe_budget),
            "instruction": env.instruction_index,
            "refine_steps": int(env.refine_steps),
            "render_backend": env.render_backend,
            "strict_quaternion": bool(env.strict_quaternion),
            "action_dim": int(env.action_spec.shape[-1]),
            "observation_spec": _spec_schema(env.observation_spec),
            # only when set, so the manifests of nominal splits made before variations existed
            # still match
            **(
                {"variation": env.variation.to_dict()}
                if getattr(env, "variation", None) is not None
                else {}
            ),
        }
    )


DATA_SPEC_FIELDS = (
    "env_id",
    "instructions",
    "scene_bounds",
    "keyframe_budget",
    "solution",
    "show_to_cameras",
)
"""The :class:`~uatorchrl.envs.tasks.TaskSpec` fields that shape the recorded data (a resumed
split must match them; documentation fields such as ``notes`` may change)."""


def _diff(recorded: Mapping[str, Any], current: Mapping[str, Any]) -> dict[str, tuple]:
    """``{key: (recorded, current)}`` where two flat-ish dicts differ."""
    return {
        k: (recorded.get(k), current.get(k))
        for k in sorted(set(recorded) | set(current))
        if recorded.get(k) != current.get(k)
    }


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def load_manifest(root: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a demo root.

    Raises:
        FileNotFoundError: no ``manifest.json`` under ``root``.
        ValueError: the manifest was written by another :data:`FORMAT_VERSION`.
    """
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DemosNotFoundError(
            f"no demonstrations at {Path(root)}: {path} does not exist; generate them with "
            f"`{generate_command(root, '<task>', '<split>')}`"
        )
    with open(path) as f:
        manifest = json.load(f)
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise DemoDataError(
            f"{path} has demo format version {version}, this uatorchrl reads version "
            f"{FORMAT_VERSION}: regenerate the demonstrations into a new --out directory"
        )
    return manifest


def _empty_manifest() -> dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "created": _now(), "updated": _now(), "tasks": {}}


@contextlib.contextmanager
def _locked_manifest(root: Path) -> Iterator[dict[str, Any]]:
    """Read-modify-write the manifest under an exclusive lock; written atomically on exit."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".manifest.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            path = root / MANIFEST
            manifest = load_manifest(root) if path.is_file() else _empty_manifest()
            yield manifest
            manifest["updated"] = _now()
            _write_json_atomic(path, manifest)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _summarise(entry: dict[str, Any]) -> None:
    kept, skipped = entry["kept"].values(), entry["skipped"].values()
    record = [e["record_s"] for e in [*kept, *skipped] if e.get("record_s") is not None]
    kept_record = [e["record_s"] for e in kept if e.get("record_s") is not None]
    n_kept = len(entry["kept"])
    entry["summary"] = {
        "kept": n_kept,
        "skipped": len(entry["skipped"]),
        # seeds drawn so far: how many the task needed for its kept episodes
        "seeds_tried": n_kept + len(entry["skipped"]),
        "replay_failed": sum(
            1 for e in skipped if str(e.get("reason", "")).startswith("replay failed")
        ),
        "keyframes_per_episode": (sum(e["keyframes"] for e in kept) / n_kept if n_kept else None),
        "seconds_per_attempt": sum(record) / len(record) if record else None,
        "seconds_per_kept_episode": (sum(record) / len(kept_record) if kept_record else None),
        "bytes_per_episode": (sum(e.get("bytes", 0) for e in kept) / n_kept if n_kept else None),
    }


def manifest_table(manifest: Mapping[str, Any]) -> str:
    """The demonstrations of a manifest as a markdown table: per task and split, the episodes
    kept, the seeds drawn to get them, expert failures, replay failures, keyframes per episode
    and recording seconds per kept episode.

    Examples:
        >>> m = {"tasks": {"PickCube-v1": {"splits": {"train": {"summary": {
        ...     "kept": 80, "seeds_tried": 81, "replay_failed": 0, "skipped": 1,
        ...     "keyframes_per_episode": 3.0, "seconds_per_kept_episode": 1.7}}}}}}
        >>> print(manifest_table(m).splitlines()[-1])
        | PickCube-v1 | train | 80 | 81 | 1 | 0 | 3.0 | 1.7 |
    """
    lines = [
        "| task | split | episodes kept | seeds drawn | expert failed | replay failed | "
        "keyframes / episode | record s / kept episode |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for task, entry in manifest["tasks"].items():
        for split, e in entry["splits"].items():
            s = e["summary"]
            replay = s.get("replay_failed", 0)
            kpe, spe = s.get("keyframes_per_episode"), s.get("seconds_per_kept_episode")
            lines.append(
                f"| {task} | {split} | {s['kept']} | {s.get('seeds_tried', s['kept'] + s['skipped'])}"
                f" | {s['skipped'] - replay} | {replay} | "
                f"{'' if kpe is None else f'{kpe:.1f}'} | {'' if spe is None else f'{spe:.1f}'} |"
            )
    return "\n".join(lines)


# ---------------------------------------------------------------------- writer
class DemoWriter:
    """Writes the successful expert episodes of one task and split under ``root``.

    Args:
        root: the demo root directory.
        task: a task name (see :func:`uatorchrl.envs.tasks.task_names`); the directory name.
        split: ``"train"``, ``"calib"`` or ``"test"``.
        env_kwargs: keyword arguments of the
            :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` :meth:`make_env` builds.

    Examples:
        >>> writer = DemoWriter("data/demos", "PickCube-v1", "train")  # doctest: +SKIP
        >>> env = writer.make_env()  # doctest: +SKIP
        >>> writer.check_env(env)  # doctest: +SKIP
        >>> writer.write_episode(record_expert_episode(env, 0), record_s=1.0)  # doctest: +SKIP
        PosixPath('data/demos/PickCube-v1/train/00000000')
    """

    def __init__(
        self,
        root: str | os.PathLike,
        task: str,
        split: str,
        env_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        self.root = Path(root)
        self.task = str(task)
        self.split = check_split(split)
        self.env_kwargs = dict(env_kwargs or {})
        self.dir = self.root / self.task / self.split

    def make_env(self):
        """A fresh keyframe env for this task, built with ``env_kwargs``."""
        from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

        return ManiSkillKeyframeEnv(self.task, **self.env_kwargs)

    def episode_dir(self, seed: int) -> Path:
        """Where the episode of ``seed`` lives (``root/<task>/<split>/<seed:08d>``)."""
        return self.dir / f"{int(seed):08d}"

    def finished_seeds(self) -> list[int]:
        """Seeds whose episode directory exists (finished: directories appear by rename)."""
        return _episode_seeds(self.dir)

    def clean_partial(self) -> list[Path]:
        """Remove temporary directories left by interrupted writers (dead processes); returns them."""
        removed = []
        if not self.dir.is_dir():
            return removed
        for path in self.dir.iterdir():
            if not path.name.startswith(".tmp"):
                continue
            m = _TMP_DIR.match(path.name)
            if m and int(m.group(2)) != os.getpid() and _pid_alive(int(m.group(2))):
                continue  # another live writer's episode in progress
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
        return removed

    # ------------------------------------------------------------------ manifest
    def _entry(self, manifest: dict[str, Any]) -> dict[str, Any]:
        task = manifest["tasks"].setdefault(self.task, {"task_spec": None, "splits": {}})
        return task["splits"].setdefault(
            self.split,
            {
                "seed_base": SPLIT_SEED_BASE[self.split],
                "env": None,
                "env_kwargs": None,
                "versions": None,
                "schema": None,
                "kept": {},
                "skipped": {},
            },
        )

    def reconcile(self) -> dict[str, Any]:
        """Bring the manifest in line with the episode directories on disk; returns the split's
        entry (``kept``/``skipped`` seeds with keyframes and timings, env, versions).

        Episodes on disk but not in the manifest (a run interrupted between the rename and the
        manifest update) are added from their ``episode.json``; seeds listed but gone from disk
        are dropped (they will be recorded again).
        """
        with _locked_manifest(self.root) as manifest:
            entry = self._entry(manifest)
            on_disk = set(self.finished_seeds())
            for key in list(entry["kept"]):
                if int(key) not in on_disk:
                    del entry["kept"][key]
            if not entry["kept"]:
                entry["schema"] = None
            for seed in sorted(on_disk):
                if str(seed) not in entry["kept"]:
                    entry["kept"][str(seed)] = self._entry_from_disk(seed)
                entry["skipped"].pop(str(seed), None)
            if entry.get("schema") is None and on_disk:
                first = TensorDict.load_memmap(self.episode_dir(min(on_disk)))
                entry["schema"] = episode_schema(first)
            _summarise(entry)
            return json.loads(json.dumps(entry))

    def _entry_from_disk(self, seed: int) -> dict[str, Any]:
        path = self.episode_dir(seed)
        meta_path = path / EPISODE_META
        if meta_path.is_file():
            with open(meta_path) as f:
                meta = json.load(f)
        else:  # written by hand or by another tool: count the keyframes
            meta = {"keyframes": int(TensorDict.load_memmap(path).shape[0]), "record_s": None}
        return {
            k: meta.get(k)
            for k in (
                "keyframes",
                "record_s",
                "write_s",
                "planner_failures",
                "instruction",
                "bytes",
            )
        }

    def check_env(self, env, *, allow_version_mismatch: bool = False) -> None:
        """Record the env configuration, task spec and package versions of this split in the
        manifest, or check them against those of the episodes already there.

        Raises:
            ValueError: the env is for another task, or the split already holds episodes made
                with another camera/env configuration, task spec or (unless
                ``allow_version_mismatch``) other package versions.
        """
        from uatorchrl.envs.tasks import get_task

        if env.spec_task.env_id != get_task(self.task).env_id:
            raise ValueError(f"the env runs task {env.spec_task.env_id!r}, not {self.task!r}")
        spec = _jsonable(env.spec_task)
        config, versions = env_config(env), package_versions()
        with _locked_manifest(self.root) as manifest:
            task_entry = manifest["tasks"].setdefault(self.task, {"task_spec": None, "splits": {}})
            entry = self._entry(manifest)
            has_data = bool(entry["kept"]) or bool(entry["skipped"])
            problems = []
            if has_data and entry["env"] is not None and entry["env"] != config:
                problems.append(f"env/camera configuration {_diff(entry['env'], config)}")
            if (
                has_data
                and not allow_version_mismatch
                and entry["versions"] is not None
                and entry["versions"] != versions
            ):
                problems.append(f"package versions {_diff(entry['versions'], versions)}")
            other_splits = any(
                s["kept"] for name, s in task_entry["splits"].items() if name != self.split
            )
            old_spec = task_entry["task_spec"]
            if (has_data or other_splits) and old_spec is not None:
                changed = {k: v for k, v in _diff(old_spec, spec).items() if k in DATA_SPEC_FIELDS}
                if changed:
                    problems.append(f"task spec {changed}")
            if problems:
                raise DemoDataError(
                    f"cannot add episodes to {self.dir}: it holds episodes made differently ("
                    + "; ".join(problems)
                    + "). Generate into another --out directory or delete "
                    f"{self.dir} to start over."
                )
            task_entry["task_spec"] = spec
            entry["env"], entry["versions"] = config, versions
            entry["env_kwargs"] = _jsonable(self.env_kwargs)

    # ------------------------------------------------------------------ episodes
    def write_episode(
        self,
        episode: ExpertEpisode,
        record_s: float | None = None,
        replay_s: float | None = None,
    ) -> Path:
        """Write a successful episode atomically and list it in the manifest; returns its path.

        ``replay_s`` is the time of the replay that verified the episode (``None``: the episode
        was not replayed).

        ``episode_seed`` and ``keyframe`` of each keyframe are set from the episode (``[K, 1]``).

        Raises:
            ValueError: the episode failed or has no keyframes.
            FileExistsError: the seed's directory exists already.
        """
        if not episode.success or not episode.keyframes:
            raise ValueError(
                f"only successful episodes with keyframes are stored: seed {episode.seed} has "
                f"success={episode.success}, {len(episode.keyframes)} keyframes"
            )
        seed, final = int(episode.seed), self.episode_dir(episode.seed)
        if final.exists():
            raise FileExistsError(f"{final} exists already")
        t0 = time.perf_counter()
        td = episode.stack()
        k = td.shape[0]
        td.set("episode_seed", torch.full((k, 1), seed, dtype=torch.int64))
        td.set("keyframe", torch.arange(k, dtype=torch.int64).unsqueeze(-1))
        schema = episode_schema(td)
        with _locked_manifest(self.root) as manifest:
            expected = self._entry(manifest).get("schema")
        if expected is not None and expected != schema:
            diff = sorted(
                k for k in set(expected) | set(schema) if expected.get(k) != schema.get(k)
            )
            raise DemoDataError(
                f"episode {seed} of {self.dir} has other entries than the split's episodes "
                f"(differing: {diff}; the env or recorder changed?). Generate into another "
                f"--out directory or delete {self.dir} to start over."
            )
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".tmp-{seed:08d}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        instruction = td[0]["language_instruction"]
        meta = {
            "format_version": FORMAT_VERSION,
            "task": self.task,
            "env_id": episode.task,
            "split": self.split,
            "seed": seed,
            "keyframes": k,
            "record_s": record_s,
            "replay_s": replay_s,
            "replayed": replay_s is not None,
            "planner_failures": int(episode.planner_failures),
            "instruction": instruction,
            "versions": package_versions(),
            "written": _now(),
        }
        if getattr(episode, "variation", None):
            meta["variation"] = episode.variation  # what this episode's scene got (poses, ...)
        try:
            td.memmap(tmp)
            meta["write_s"] = time.perf_counter() - t0
            meta["bytes"] = _dir_bytes(tmp)
            _write_json_atomic(tmp / EPISODE_META, meta)
            try:
                os.rename(tmp, final)
            except OSError as err:
                raise FileExistsError(f"{final} appeared while writing it: {err}") from err
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        with _locked_manifest(self.root) as manifest:
            entry = self._entry(manifest)
            entry["kept"][str(seed)] = {
                key: meta[key]
                for key in (
                    "keyframes",
                    "record_s",
                    "replay_s",
                    "replayed",
                    "write_s",
                    "planner_failures",
                    "instruction",
                    "bytes",
                )
            }
            entry["skipped"].pop(str(seed), None)
            if entry.get("schema") is None:
                entry["schema"] = schema
            _summarise(entry)
        return final

    def skip_episode(self, seed: int, reason: str, record_s: float | None = None) -> None:
        """List ``seed`` as skipped (its expert failed) in the manifest, so a resume skips it."""
        with _locked_manifest(self.root) as manifest:
            entry = self._entry(manifest)
            entry["skipped"][str(int(seed))] = {"reason": reason, "record_s": record_s}
            _summarise(entry)


# ---------------------------------------------------------------------- generation
@dataclasses.dataclass
class DemoSummary:
    """What :func:`generate_demos` did for one task and split.

    Attributes:
        kept: the seeds of the split's episodes (old and new), in order.
        recorded: the seeds recorded in this call (a subset of ``kept``).
        skipped: seeds whose expert failed (this call or before), in order.
        attempted: seeds examined from the start offset (kept + skipped).
        record_seconds: simulation time of each expert episode run in this call.
        keyframes: keyframes of each kept episode.
    """

    task: str
    split: str
    path: Path
    kept: list[int]
    recorded: list[int]
    skipped: list[int]
    attempted: int
    record_seconds: list[float]
    keyframes: list[int]

    @property
    def seconds_per_episode(self) -> float | None:
        """Mean simulation time per expert episode run in this call (failed ones included)."""
        return sum(self.record_seconds) / len(self.record_seconds) if self.record_seconds else None

    @property
    def keyframes_per_episode(self) -> float | None:
        """Mean keyframes per kept episode."""
        return sum(self.keyframes) / len(self.keyframes) if self.keyframes else None

    def __str__(self) -> str:
        sps = self.seconds_per_episode
        kpe = self.keyframes_per_episode
        return (
            f"{self.task}/{self.split}: kept {len(self.kept)}/{self.attempted} attempted "
            f"({len(self.recorded)} new, {len(self.skipped)} skipped"
            + (
                f": seeds {self.skipped[:10]}{'...' if len(self.skipped) > 10 else ''}"
                if self.skipped
                else ""
            )
            + "), "
            + (f"{sps:.2f} s/episode, " if sps is not None else "nothing recorded, ")
            + (f"{kpe:.1f} keyframes/episode" if kpe is not None else "no episodes")
        )


def default_max_attempts(episodes: int) -> int:
    """Seeds examined before giving up: ``4 * episodes + 10`` (the weakest expert, on
    PegInsertionSide-v1, succeeds on about 40% of seeds)."""
    return 4 * int(episodes) + 10


def generate_demos(
    root: str | os.PathLike,
    task: str,
    split: str,
    episodes: int,
    *,
    env=None,
    env_kwargs: Mapping[str, Any] | None = None,
    start: int = 0,
    max_attempts: int | None = None,
    allow_version_mismatch: bool = False,
    verify_replay: bool = True,
    progress: bool = True,
    known_failures: Mapping[int, str] | None = None,
) -> DemoSummary:
    """Record ``episodes`` successful expert episodes of ``task`` into ``root/<task>/<split>/``.

    The episodes are the first ``episodes`` seeds of the split, from offset ``start``, whose
    expert succeeds; failed experts are skipped (their seeds listed in the manifest). Finished
    and skipped seeds of an earlier run are not run again, so re-running the same call after an
    interruption continues where it stopped, and asking for more episodes adds only the missing
    ones.

    Args:
        root: the demo root directory.
        task: a task name (see :func:`uatorchrl.envs.tasks.task_names`).
        split: ``"train"``, ``"calib"`` or ``"test"``.
        episodes: successful episodes wanted.
        env: a :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` of ``task`` to reuse;
            by default one is built from ``env_kwargs`` when the first episode needs recording,
            and closed at the end.
        env_kwargs: keyword arguments for that env (ignored when ``env`` is given).
        start: offset of the first seed inside the split.
        max_attempts: seeds examined from ``start`` before giving up (default
            :func:`default_max_attempts`).
        allow_version_mismatch: add episodes to a split recorded with other package versions.
        verify_replay: keep an expert success only if its keyframe actions, replayed through
            the keyframe env from the same seed, also succeed (the policy acts through that env;
            on PegInsertionSide-v1 and PlugCharger-v1 about 1 in 4 expert successes does not
            replay). Failed replays are listed as skipped with the reason ``"replay failed"``.
        progress: show a tqdm progress bar.
        known_failures: seed -> reason for seeds an earlier generation of the same split
            skipped (:func:`reference_failures` reads them from its manifest). They are not run
            again but listed as skipped with that reason (tagged ``[not re-run]``), so
            regenerating a dataset costs only its kept seeds; a seed that succeeded before and
            fails now is skipped as usual and the next seeds fill in.

    Returns:
        A :class:`DemoSummary` (kept/attempted seeds, s/episode, keyframes/episode).

    Raises:
        DemoGenerationError: fewer than ``episodes`` successes within ``max_attempts`` seeds
            (the successes found are kept on disk).
        ValueError: unknown split, or the split holds episodes made differently (see
            :meth:`DemoWriter.check_env`).

    Examples:
        >>> s = generate_demos("data/demos", "PickCube-v1", "train", 2)  # doctest: +SKIP
        >>> print(s)  # doctest: +SKIP
        PickCube-v1/train: kept 2/2 attempted (2 new, 0 skipped), 1.90 s/episode, 3.0 keyframes/episode
    """
    from tqdm.auto import tqdm

    if episodes < 0:
        raise ConfigError(f"episodes must be >= 0, got {episodes}")
    writer = DemoWriter(root, task, split, env_kwargs)
    max_attempts = default_max_attempts(episodes) if max_attempts is None else int(max_attempts)
    writer.clean_partial()
    entry = writer.reconcile()
    done = {int(s): v for s, v in entry["kept"].items()}
    skipped_before = {int(s) for s in entry["skipped"]}
    own_env, checked = env is None, False
    kept, recorded, skipped, record_seconds, keyframes = [], [], [], [], []
    attempted = 0
    bar = tqdm(total=episodes, desc=f"{task}/{split}", disable=not progress, unit="ep")
    try:
        for seed in split_seeds(split, start):
            if len(kept) >= episodes or attempted >= max_attempts:
                break
            attempted += 1
            if seed in done:
                kept.append(seed)
                keyframes.append(int(done[seed]["keyframes"]))
                bar.update(1)
                continue
            if seed in skipped_before:
                skipped.append(seed)
                continue
            if known_failures and seed in known_failures:
                writer.skip_episode(seed, f"{known_failures[seed]} [not re-run]", record_s=0.0)
                skipped.append(seed)
                continue
            if env is None:
                env = writer.make_env()
            if not checked:
                writer.check_env(env, allow_version_mismatch=allow_version_mismatch)
                checked = True
            t0 = time.perf_counter()
            try:
                episode = record_expert_episode(env, seed)
            except Exception as err:
                raise RuntimeError(f"recording {task} seed {seed} raised: {err!r}") from err
            dt = time.perf_counter() - t0
            record_seconds.append(dt)
            replay_s, replayed_ok = None, True
            if verify_replay and episode.success and episode.keyframes:
                t1 = time.perf_counter()
                actions = torch.stack([k["action"] for k in episode.keyframes])
                try:
                    rollout = replay_episode(env, seed, actions)
                except Exception as err:
                    raise RuntimeError(f"replaying {task} seed {seed} raised: {err!r}") from err
                replay_s = time.perf_counter() - t1
                replayed_ok = bool(rollout[-1]["next", "success"])
            if episode.success and episode.keyframes and replayed_ok:
                writer.write_episode(episode, record_s=dt, replay_s=replay_s)
                kept.append(seed)
                recorded.append(seed)
                keyframes.append(len(episode.keyframes))
                bar.update(1)
            else:
                if episode.success and episode.keyframes:
                    reason = "replay failed"
                else:
                    reason = (
                        "expert failed" if episode.keyframes else "expert produced no keyframes"
                    )
                reason += f" ({episode.planner_failures} planner failures)"
                writer.skip_episode(seed, reason, record_s=dt)
                skipped.append(seed)
            bar.set_postfix(attempted=attempted, skipped=len(skipped))
    finally:
        bar.close()
        if own_env and env is not None:
            env.close()
    summary = DemoSummary(
        task,
        writer.split,
        writer.dir,
        kept,
        recorded,
        skipped,
        attempted,
        record_seconds,
        keyframes,
    )
    if len(kept) < episodes:
        raise DemoGenerationError(
            f"{task}/{split}: only {len(kept)} of {episodes} expert episodes succeeded within "
            f"{attempted} seeds (max_attempts={max_attempts}; failed seeds {skipped[:20]}); the "
            f"successes are kept in {writer.dir}. Raise max_attempts (--max-attempts) to draw "
            "more seeds."
        )
    return summary


def reference_failures(manifest: str | os.PathLike | Mapping[str, Any], task: str, split: str):
    """The seeds an earlier generation skipped, ``{seed: reason}``, from its ``manifest.json``
    (a path or the loaded dict); ``{}`` when it has no such task or split.

    A reason already tagged ``[not re-run]`` keeps a single tag.

    Examples:
        >>> m = {"tasks": {"T": {"splits": {"train": {"skipped": {
        ...     "4": {"reason": "expert failed (0 planner failures)"}}}}}}}
        >>> reference_failures(m, "T", "train")
        {4: 'expert failed (0 planner failures)'}
        >>> reference_failures(m, "T", "calib")
        {}
    """
    if not isinstance(manifest, Mapping):
        path = Path(manifest)
        if not path.is_file():
            raise ConfigError(f"reference manifest {path} not found; give a demos manifest.json")
        manifest = json.loads(path.read_text())
    entry = manifest.get("tasks", {}).get(task, {}).get("splits", {}).get(split, {})
    out = {}
    for seed, info in entry.get("skipped", {}).items():
        reason = str(info.get("reason", "skipped")).replace(" [not re-run]", "")
        out[int(seed)] = reason
    return out


# ---------------------------------------------------------------------- loading
def _episode_seeds(split_dir: Path) -> list[int]:
    if not split_dir.is_dir():
        return []
    return sorted(
        int(p.name) for p in split_dir.iterdir() if _EPISODE_DIR.match(p.name) and p.is_dir()
    )


def load_episodes(
    root: str | os.PathLike, task: str, split: str, *, check_versions: bool = True
) -> list[TensorDictBase]:
    """The episodes of ``task``/``split``: one memory-mapped ``[K]`` TensorDict each, by seed.

    Args:
        root: the demo root directory.
        task: a task name.
        split: ``"train"``, ``"calib"`` or ``"test"``.
        check_versions: warn if the episodes were recorded with other package versions.

    Raises:
        ValueError: unknown split, or a manifest of another format version.
        FileNotFoundError: no manifest, no such split directory, or episodes the manifest lists
            are missing (the message names the command that generates them).

    Examples:
        >>> eps = load_episodes("data/demos", "PickCube-v1", "calib")  # doctest: +SKIP
        >>> eps[0]["action"].shape  # doctest: +SKIP
        torch.Size([3, 9])
    """
    check_split(split)
    root = Path(root)
    split_dir = root / task / split
    hint = f"generate them with `{generate_command(root, task, split)}`"
    if not (root / MANIFEST).is_file():
        raise DemosNotFoundError(
            f"no demonstrations at {root} ({root / MANIFEST} does not exist; wanted {split_dir}): "
            + hint
        )
    manifest = load_manifest(root)
    entry = manifest["tasks"].get(task, {}).get("splits", {}).get(split)
    seeds = _episode_seeds(split_dir)
    if not seeds:
        raise DemosNotFoundError(f"no {task} {split} demonstrations in {split_dir}: {hint}")
    if entry is None:
        raise DemosNotFoundError(
            f"{root / MANIFEST} does not list {task}/{split} though {split_dir} exists: re-run "
            f"`{generate_command(root, task, split)}` to repair the manifest"
        )
    listed = {int(s) for s in entry["kept"]}
    missing = sorted(listed - set(seeds))
    if missing:
        raise DemosNotFoundError(
            f"{root / MANIFEST} lists {task}/{split} episodes missing from {split_dir}: seeds "
            f"{missing[:10]}{'...' if len(missing) > 10 else ''}; re-run "
            f"`{generate_command(root, task, split)}` to record them again"
        )
    unlisted = sorted(set(seeds) - listed)
    if unlisted:
        warnings.warn(
            f"{split_dir} holds episodes the manifest does not list (seeds {unlisted[:10]}; an "
            f"interrupted run?): loading them; `{generate_command(root, task, split)}` repairs it",
            stacklevel=2,
        )
    if check_versions and entry.get("versions") is not None:
        installed = package_versions()
        diff = {
            k: (v, installed.get(k)) for k, v in entry["versions"].items() if installed.get(k) != v
        }
        if diff:
            warnings.warn(
                f"{task}/{split} demonstrations were recorded with other package versions "
                f"(recorded, installed): {diff}; replays may differ",
                stacklevel=2,
            )
    episodes = [TensorDict.load_memmap(split_dir / f"{s:08d}") for s in seeds]
    schema = entry.get("schema") or episode_schema(episodes[0])
    odd = [s for s, ep in zip(seeds, episodes) if episode_schema(ep) != schema]
    if odd:
        raise DemoDataError(
            f"{task}/{split} episodes {odd[:10]} in {split_dir} have other entries than the "
            f"split's ({schema}); they were made by another version of the env or recorder: "
            "delete them and re-run "
            f"`{generate_command(root, task, split)}`"
        )
    return episodes


def load_demos(
    root: str | os.PathLike,
    task: str,
    split: str,
    *,
    contiguous: bool = False,
    check_versions: bool = True,
) -> TensorDictBase:
    """All keyframes of ``task``/``split``, concatenated over the episodes: ``[N]``.

    Each keyframe carries its ``"episode_seed"`` and ``"keyframe"`` index (``[N, 1]``).

    Args:
        root, task, split, check_versions: as for :func:`load_episodes`.
        contiguous: read everything into one in-memory TensorDict (``torch.cat``) instead of a
            lazy stack of memory-mapped keyframes (nothing is read until indexed; ``demos[i]``
            is one memory-mapped keyframe, ``demos[idx]`` a batch).

    Raises:
        See :func:`load_episodes`.

    Examples:
        >>> demos = load_demos("data/demos", "PickCube-v1", "calib")  # doctest: +SKIP
        >>> demos[0]["observation", "point_cloud", "xyz"].shape  # doctest: +SKIP
        torch.Size([32768, 3])
    """
    episodes = load_episodes(root, task, split, check_versions=check_versions)
    if contiguous:
        return torch.cat(episodes, 0)
    return LazyStackedTensorDict.lazy_stack(
        [ep[i] for ep in episodes for i in range(ep.shape[0])], 0
    )


def first_episodes(keyframes: TensorDictBase, n: int) -> tuple[TensorDictBase, list[int]]:
    """The keyframes of the ``n`` lowest-seed episodes of a :func:`load_demos` result, and those
    seeds (e.g. the paper's 25 calibration demonstrations out of a larger calib split).

    Raises:
        ValueError: ``n < 1``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    seeds = [int(s) for s in keyframes["episode_seed"].flatten().tolist()]
    chosen = sorted(set(seeds))[:n]
    keep = set(chosen)
    rows = [keyframes[i] for i, s in enumerate(seeds) if s in keep]
    return LazyStackedTensorDict.lazy_stack(rows, 0), chosen
