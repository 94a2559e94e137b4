"""ManiSkill's own trajectory format (``.h5`` + ``.json``) in and out of our demo layout.

ManiSkill writes demonstrations as an HDF5 file of low-level trajectories (``traj_<i>/actions``
``[T, A]``, ``env_states`` ``[T + 1, ...]``, ``success`` ...) plus a JSON file of the same base name
(``env_info``: env id and kwargs; ``episodes``: seed, reset kwargs, control mode, length), e.g.
from ``python -m mani_skill.examples.motionplanning.panda.run`` or the ``RecordEpisode`` wrapper;
``python -m mani_skill.trajectory.replay_trajectory`` replays them into other observation and
control modes.

* :func:`import_trajectories` turns each low-level episode into PerAct keyframes
  (:func:`extract_keyframes`), replays them through
  :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` from the episode's seed and keeps
  only the faithful episodes (the keyframe replay succeeds), written by
  :class:`~uatorchrl.data.demos.DemoWriter`, so :func:`~uatorchrl.data.demos.load_episodes` reads
  them like generated demos.
* :func:`export_trajectories` executes our keyframe demos again and records the low-level
  actions and env states the planner really sent, in ``RecordEpisode``'s layout.

Examples:
    >>> from uatorchrl.data.maniskill_trajectory import export_trajectories, import_trajectories
    >>> s = import_trajectories("demos/PickCube-v1/motionplanning/x.h5", "data/demos", "train")  # doctest: +SKIP
    >>> s.kept  # doctest: +SKIP
    [0, 1, 2]
    >>> export_trajectories("data/demos", "PickCube-v1", "train", "out/pick.h5")  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from uatorchrl.data.demos import DemoSummary, DemoWriter, load_episodes
from uatorchrl.data.recorder import ExpertEpisode, replay_episode
from uatorchrl.data.splits import split_of_seed
from uatorchrl.errors import UatorchrlError

CONTROL_MODE = "pd_joint_pos"
"""The only control mode imported: the one ManiSkill's motion planners record and the keyframe
env's planner drives (the gripper command is the last action entry)."""

REST_SPEED = 0.1
"""rad/s: the arm is at rest when no joint moves faster (PerAct's ``stopping_delta``)."""

MIN_MOTION = 0.01
"""rad: a rest or the end is a new keyframe only if some arm joint moved this much since the
previous keyframe (the gripper closing shakes the arm a little)."""

STATE_ATOL = 1e-4
"""Largest difference allowed between the recorded and the rebuilt initial scene state."""

KEYFRAME_KEYS = (
    "observation",
    "language_instruction",
    "task",
    "episode_seed",
    "keyframe",
    "action",
)
"""The entries of a stored keyframe, as :func:`~uatorchrl.data.recorder.record_expert_episode`
stores them."""

# env kwargs that do not change the simulated scene: the keyframe env renders its own cameras.
_NEUTRAL_KWARGS = {
    "obs_mode",
    "render_mode",
    "reward_mode",
    "sensor_configs",
    "human_render_camera_configs",
    "viewer_camera_configs",
    "shader_dir",
    "render_backend",
    "enable_shadow",
}
_RUN_COMMAND = (
    "python -m mani_skill.examples.motionplanning.panda.run -e <env-id> -n N -b cpu "
    "--only-count-success --record-dir DIR"
)


class ManiSkillTrajectoryError(UatorchrlError, ValueError):
    """A ManiSkill trajectory file that cannot be imported (or a bad export request)."""


class SceneMismatchError(ManiSkillTrajectoryError):
    """The keyframe env does not rebuild the recorded initial scene from the episode's seed."""


# ---------------------------------------------------------------------- keyframes
class Keyframe(NamedTuple):
    """One keyframe of a low-level trajectory.

    Attributes:
        step: index into the ``[T + 1]`` env states (the state the keyframe's pose is read from).
        gripper: the gripper command of the keyframe (ManiSkill's: > 0 open).
        reason: ``"gripper"`` (the command changes at ``step``), ``"rest"`` (the arm stops) or
            ``"end"`` (the last state).
    """

    step: int
    gripper: float
    reason: str


def extract_keyframes(
    gripper: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    *,
    rest_speed: float = REST_SPEED,
    min_motion: float = MIN_MOTION,
    initial_gripper: float = 1.0,
) -> list[Keyframe]:
    """PerAct's keyframes of a low-level trajectory: gripper changes, arm rests, and the end.

    The rule is PerAct's keypoint discovery, read from ManiSkill's data: a keyframe where the
    gripper command changes (its pose is the state before the fingers move), where the arm comes
    to rest (joint speed a local minimum below ``rest_speed``: between two screw motions the
    planner slows to zero and restarts), and at the last state. Rests and the end count only
    after an arm motion of at least ``min_motion`` since the previous keyframe, and a rest
    directly followed by a gripper change merges into that change (one keyframe: reach the pose,
    then open/close, as :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` steps).

    Rests are read from the joint velocities of the env states, not from the action deltas:
    each new plan starts at the measured joint position, which lags the previous plan's last
    target, so the commanded targets jump at plan boundaries while the real velocity is smooth
    and passes through zero there.

    Args:
        gripper: ``[T]`` gripper command of each action (last action entry).
        qpos: ``[T + 1, n]`` arm joint positions of each state.
        qvel: ``[T + 1, n]`` arm joint velocities of each state.
        rest_speed: rad/s; the arm is at rest below it (PerAct: 0.1).
        min_motion: rad; the arm motion that makes a rest or the end a new keyframe.
        initial_gripper: the gripper command before the first action (the Panda solver starts
            open, 1).

    Returns:
        The keyframes in order; the last one is at ``T`` unless the arm did not move after the
        previous keyframe.

    Examples:
        >>> import numpy as np
        >>> speed = np.r_[0, 1, 2, 1, 0, 1, 2, 1, 0.5][:, None]  # two motions, 8 steps
        >>> qpos = np.cumsum(speed, axis=0) * 0.05
        >>> [k.step for k in extract_keyframes(np.ones(8), qpos, speed)]
        [4, 8]
    """
    g = np.asarray(gripper, dtype=np.float64).reshape(-1)
    qpos = np.asarray(qpos, dtype=np.float64).reshape(len(g) + 1, -1)
    speed = np.abs(np.asarray(qvel, dtype=np.float64)).reshape(len(g) + 1, -1).max(axis=1)
    T = len(g)
    if T == 0:
        return []
    before = np.concatenate([[initial_gripper], g[:-1]])  # command in force at each state
    candidates: list[Keyframe] = []
    for t in range(T + 1):
        if t < T and (g[t] > 0) != (before[t] > 0):
            candidates.append(Keyframe(t, float(g[t]), "gripper"))
        elif t == T:
            candidates.append(Keyframe(T, float(g[-1]), "end"))
        elif (
            t > 0
            and speed[t] < rest_speed
            and speed[t] <= speed[t - 1]
            and speed[t] <= speed[t + 1]
        ):
            candidates.append(Keyframe(t, float(before[t]), "rest"))
    out: list[Keyframe] = []
    for k in candidates:
        ref = qpos[out[-1].step] if out else qpos[0]
        moved = float(np.abs(qpos[k.step] - ref).max()) > min_motion
        if moved:
            out.append(k)
        elif k.reason == "gripper":
            if out and out[-1].reason == "rest":
                out[-1] = k  # reach, then open/close: one keyframe
            else:
                out.append(k)  # a gripper change without a move before it (or two in a row)
        # a rest or end without motion since the last keyframe adds nothing
    return out


# ---------------------------------------------------------------------- file reading
def _paths(traj_path: str | os.PathLike) -> tuple[Path, Path]:
    h5 = Path(traj_path)
    if h5.suffix != ".h5":
        raise ManiSkillTrajectoryError(
            f"{h5} is not a ManiSkill trajectory: pass the .h5 file (its .json lies next to it)"
        )
    js = h5.with_suffix(".json")
    if not h5.is_file():
        raise ManiSkillTrajectoryError(
            f"ManiSkill trajectory {h5} does not exist: record one with `{_RUN_COMMAND}`"
        )
    if not js.is_file():
        raise ManiSkillTrajectoryError(
            f"{js} is missing: ManiSkill keeps env id, env kwargs and episode seeds in the .json "
            f"next to {h5.name}; copy it from where the .h5 was recorded (RecordEpisode writes both)"
        )
    return h5, js


def _read_json(path: Path) -> dict[str, Any]:
    try:
        with open(path) as f:
            data = json.load(f)
        data["env_info"]["env_id"]
        data["episodes"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ManiSkillTrajectoryError(
            f"{path} is not ManiSkill trajectory metadata ({err!r}): it needs 'env_info' "
            "(env_id, env_kwargs) and 'episodes' as RecordEpisode writes them"
        ) from err
    return data


def _check_env_kwargs(env_id: str, kwargs: Mapping[str, Any], robot_uids: Any = None) -> None:
    """Raise unless the recorded env kwargs build the scene the keyframe env builds (the robot
    is checked once the env, hence its robot, is known)."""
    problems = []
    if kwargs.get("control_mode", CONTROL_MODE) != CONTROL_MODE:
        problems.append(
            f"control_mode={kwargs['control_mode']!r} (needs {CONTROL_MODE!r}: replay the file "
            f"with `-c {CONTROL_MODE}` is not possible, record it in {CONTROL_MODE})"
        )
    backend = kwargs.get("sim_backend", "cpu")
    if backend not in ("cpu", "physx_cpu", "auto"):
        problems.append(
            f"sim_backend={backend!r} (GPU simulation draws other initial scenes from the same "
            "seed: record with -b cpu)"
        )
    if int(kwargs.get("num_envs", 1)) != 1:
        problems.append(f"num_envs={kwargs['num_envs']} (record with one env per process)")
    if (
        robot_uids is not None
        and "robot_uids" in kwargs
        and _as_tuple(kwargs["robot_uids"]) != _as_tuple(robot_uids)
    ):
        problems.append(f"robot_uids={kwargs['robot_uids']!r} (the task's robot is {robot_uids!r})")
    must = {"control_mode", "sim_backend", "num_envs", "robot_uids"}
    other = {k: v for k, v in kwargs.items() if k not in _NEUTRAL_KWARGS | must}
    if other:
        problems.append(
            f"{other} (the keyframe env builds the task with its default kwargs: record without "
            "them)"
        )
    if problems:
        raise ManiSkillTrajectoryError(
            f"cannot import these {env_id} trajectories: their env kwargs do not match the "
            "keyframe env: " + "; ".join(problems)
        )


def _as_tuple(x: Any) -> tuple:
    return tuple(x) if isinstance(x, (list, tuple)) else (x,)


def _episode_seed(ep: Mapping[str, Any]) -> int:
    """The seed ManiSkill reset the episode with (ManiSkill's own sanity check, stricter)."""
    seed = ep.get("episode_seed")
    reset_seed = (ep.get("reset_kwargs") or {}).get("seed")
    if isinstance(reset_seed, list):
        reset_seed = reset_seed[0] if len(reset_seed) == 1 else None
    if seed is None:
        seed = reset_seed
    if seed is None or (reset_seed is not None and int(reset_seed) != int(seed)):
        raise ManiSkillTrajectoryError(
            f"episode {ep.get('episode_id')} has no unambiguous seed (episode_seed={seed}, "
            f"reset_kwargs seed={reset_seed}): only episodes reset with one seed can be rebuilt"
        )
    return int(seed)


def _h5_tree(group) -> dict[str, Any]:
    """An h5py group as nested dicts of numpy arrays."""
    import h5py

    return {
        k: _h5_tree(v) if isinstance(v, h5py.Group) else np.asarray(v) for k, v in group.items()
    }


def _state_at(states: Mapping[str, Any], t: int) -> dict[str, Any]:
    """State ``t`` of a ``{..: [T + 1, D]}`` tree as ``set_state_dict`` takes it (``[1, D]``)."""
    return {
        k: _state_at(v, t) if isinstance(v, Mapping) else torch.from_numpy(v[t : t + 1])
        for k, v in states.items()
    }


def _state_diff(recorded: Mapping[str, Any], current: Mapping[str, Any], prefix="") -> list[str]:
    """Where two state trees differ (missing entries, or values off by more than STATE_ATOL)."""
    out = []
    for k in sorted(set(recorded) | set(current)):
        name = f"{prefix}{k}"
        if k not in recorded or k not in current:
            out.append(f"{name} only in the {'file' if k in recorded else 'keyframe env'}")
        elif isinstance(recorded[k], Mapping):
            out += _state_diff(recorded[k], current[k], name + "/")
        else:
            a = np.asarray(recorded[k], dtype=np.float64).reshape(-1)
            b = torch.as_tensor(current[k]).double().reshape(-1).cpu().numpy()
            diff = float(np.abs(a - b).max()) if a.shape == b.shape else float("inf")
            if diff > STATE_ATOL:
                out.append(f"{name} differs by {diff:.3g}")
    return out


def _replayed_states(env, seed: int, actions: np.ndarray) -> dict[str, Any]:
    """Env states of the low-level actions replayed from the episode's seed (files recorded
    with ``record_env_state=False``): the CPU simulation is deterministic."""
    from mani_skill.trajectory.utils import list_of_dicts_to_dict

    base = env.unwrapped
    env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    states = [_np_state(base.get_state_dict())]
    for a in actions:
        base.step(torch.as_tensor(a, dtype=torch.float32)[None])
        states.append(_np_state(base.get_state_dict()))
    return list_of_dicts_to_dict(states)


def _np_state(state: Mapping[str, Any]) -> dict[str, Any]:
    return {
        k: _np_state(v) if isinstance(v, Mapping) else v[0].cpu().numpy() for k, v in state.items()
    }


# ---------------------------------------------------------------------- import
@dataclasses.dataclass
class ImportSummary(DemoSummary):
    """What :func:`import_trajectories` did: a :class:`~uatorchrl.data.demos.DemoSummary`
    (``record_seconds``: keyframe extraction + replay per imported episode) plus the source file
    and why each skipped seed was skipped."""

    source: Path
    reasons: dict[int, str]


def import_trajectories(
    traj_path: str | os.PathLike,
    root: str | os.PathLike,
    split: str,
    *,
    task: str | None = None,
    max_episodes: int | None = None,
    env=None,
    env_kwargs: Mapping[str, Any] | None = None,
    check_split_seeds: bool = True,
    allow_version_mismatch: bool = False,
    progress: bool = True,
) -> ImportSummary:
    """Import ManiSkill (motion-planning) trajectories as keyframe demos into ``root/<task>/<split>``.

    Each episode's keyframes (:func:`extract_keyframes`; poses are the TCP poses of the recorded
    env states, so no physics is re-run) are replayed through the keyframe env from the
    episode's own seed; only episodes whose replay succeeds are kept, with the observations of
    that replay. Skipped episodes are listed in the manifest with the reason. Seeds already
    kept or skipped in the split are not done again, so an interrupted import resumes.

    Args:
        traj_path: the ``.h5`` file; its ``.json`` must lie next to it.
        root: the demo root directory.
        split: ``"train"``, ``"calib"`` or ``"test"``.
        task: the task name; default the file's env id (they must agree).
        max_episodes: examine only the file's first ``max_episodes`` episodes.
        env: a :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` of the task to reuse;
            by default one is built from ``env_kwargs`` and closed at the end.
        env_kwargs: keyword arguments for that env (ignored when ``env`` is given).
        check_split_seeds: refuse seeds outside the split's seed range (ManiSkill's runner
            records seeds 0, 1, ...: train seeds), which would put training scenes into
            calibration or test data.
        allow_version_mismatch: add episodes to a split recorded with other package versions.
        progress: show a tqdm progress bar.

    Returns:
        An :class:`ImportSummary`.

    Raises:
        ManiSkillTrajectoryError: missing ``.json``, another env id than ``task``, env kwargs
            the keyframe env cannot match (control mode, GPU backend, robot, task kwargs), or
            seeds outside the split.
        SceneMismatchError: the keyframe env builds another initial scene from an episode's seed.

    Examples:
        >>> s = import_trajectories("pick.h5", "data/demos", "train")  # doctest: +SKIP
        >>> print(s)  # doctest: +SKIP
        PickCube-v1/train: kept 3/3 attempted (3 new, 0 skipped), 4.10 s/episode, 3.0 keyframes/episode
    """
    import h5py
    from tqdm.auto import tqdm

    from uatorchrl.envs.tasks import TASKS

    h5_path, json_path = _paths(traj_path)
    meta = _read_json(json_path)
    env_id = meta["env_info"]["env_id"]
    task = env_id if task is None else task
    if env_id not in TASKS:
        raise ManiSkillTrajectoryError(
            f"{json_path} holds {env_id!r} trajectories, a task uatorchrl does not register "
            f"(known: {', '.join(TASKS)}): record one of those"
        )
    if TASKS.get(task) is None or TASKS[task].env_id != env_id:
        raise ManiSkillTrajectoryError(
            f"{json_path} holds {env_id!r} trajectories, not {task!r}: pass task={env_id!r} "
            f"(or import a {task} file)"
        )
    episodes = list(meta["episodes"])[: None if max_episodes is None else int(max_episodes)]
    for ep in episodes:
        mode = ep.get("control_mode", CONTROL_MODE)
        if mode != CONTROL_MODE:
            raise ManiSkillTrajectoryError(
                f"episode {ep.get('episode_id')} of {json_path} is in control mode {mode!r}: "
                f"import {CONTROL_MODE} trajectories (as ManiSkill's motion planners record)"
            )
    _check_env_kwargs(env_id, meta["env_info"].get("env_kwargs") or {})  # before building an env
    seeds = [_episode_seed(ep) for ep in episodes]
    if check_split_seeds:
        foreign = [s for s in seeds if _split_or_none(s) != split]
        if foreign:
            raise ManiSkillTrajectoryError(
                f"seeds {foreign[:10]} of {json_path} are not {split} seeds (their scenes may be "
                f"in another split): import them into split {_split_or_none(foreign[0])!r}, or "
                "pass check_split_seeds=False"
            )
    writer = DemoWriter(root, task, split, env_kwargs)
    writer.clean_partial()
    entry = writer.reconcile()
    done = {int(s): v for s, v in entry["kept"].items()}
    skipped_before = {int(s): v.get("reason", "") for s, v in entry["skipped"].items()}
    own_env, checked = env is None, False
    kept, recorded, skipped, seconds, keyframes = [], [], [], [], []
    reasons: dict[int, str] = {}
    bar = tqdm(total=len(episodes), desc=f"import {task}/{split}", disable=not progress, unit="ep")
    try:
        with h5py.File(h5_path, "r") as h5:
            for ep, seed in zip(episodes, seeds):
                bar.update(1)
                if seed in done:
                    kept.append(seed)
                    keyframes.append(int(done[seed]["keyframes"]))
                    continue
                if seed in skipped_before:
                    skipped.append(seed)
                    reasons[seed] = skipped_before[seed]
                    continue
                traj = h5.get(f"traj_{ep['episode_id']}")
                if traj is None or "actions" not in traj:
                    raise ManiSkillTrajectoryError(
                        f"{h5_path} has no traj_{ep['episode_id']}/actions though {json_path} "
                        "lists it: the .h5 and .json are from different recordings"
                    )
                if env is None:
                    env = writer.make_env()
                if not checked:
                    _check_env_kwargs(
                        env_id, meta["env_info"].get("env_kwargs") or {}, env.unwrapped.robot_uids
                    )
                    writer.check_env(env, allow_version_mismatch=allow_version_mismatch)
                    checked = True
                reason = None
                if ep.get("success") is False:
                    reason = "ManiSkill episode failed"
                t0 = time.perf_counter()
                episode = None
                if reason is None:
                    episode, reason = _import_episode(env, seed, traj, h5_path)
                dt = time.perf_counter() - t0
                if episode is not None:
                    writer.write_episode(episode, record_s=dt, replay_s=dt)
                    kept.append(seed)
                    recorded.append(seed)
                    keyframes.append(len(episode.keyframes))
                    seconds.append(dt)
                else:
                    writer.skip_episode(seed, reason, record_s=dt)
                    skipped.append(seed)
                    reasons[seed] = reason
                bar.set_postfix(kept=len(kept), skipped=len(skipped))
    finally:
        bar.close()
        if own_env and env is not None:
            env.close()
    return ImportSummary(
        task,
        writer.split,
        writer.dir,
        kept,
        recorded,
        skipped,
        len(kept) + len(skipped),
        seconds,
        keyframes,
        source=h5_path,
        reasons=reasons,
    )


def _split_or_none(seed: int) -> str | None:
    try:
        return split_of_seed(seed)
    except ValueError:
        return None


def _import_episode(env, seed: int, traj, h5_path: Path) -> tuple[ExpertEpisode | None, str]:
    """One file episode as a faithful keyframe episode, or ``(None, reason)``."""
    base = env.unwrapped
    actions = np.asarray(traj["actions"], dtype=np.float32)
    if "env_states" in traj:
        states = _h5_tree(traj["env_states"])
    else:  # recorded with record_env_state=False
        states = _replayed_states(env, seed, actions)
    # The seed must rebuild the recorded scene in the keyframe env (same objects, same poses).
    env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    diff = _state_diff(_state_at(states, 0), base.get_state_dict())
    if diff:
        raise SceneMismatchError(
            f"{h5_path} episode seed {seed}: the keyframe env's reset(seed={seed}, "
            f"reconfigure=True) builds another initial scene than the file ({'; '.join(diff[:5])})."
            " Record with the CPU sim (-b cpu) and the task's default env kwargs; episodes "
            "recorded without reconfiguring may differ on tasks that randomise their scene build"
        )
    robot = base.agent.robot.name
    art = states["articulations"][robot]
    n_arm = actions.shape[1] - 1  # Panda pd_joint_pos: arm joint targets, then the gripper
    dof = (art.shape[1] - 13) // 2  # root pose (7) + root velocity (6) + qpos + qvel
    qpos, qvel = art[:, 13 : 13 + n_arm], art[:, 13 + dof : 13 + dof + n_arm]
    kfs = extract_keyframes(actions[:, -1], qpos, qvel)
    if not kfs:
        return None, "no keyframes (empty trajectory)"
    rows = []
    for k in kfs:
        base.set_state_dict(_state_at(states, k.step))
        if k.reason == "end":
            # The solver returns as soon as it has sent its last target, so the arm still lags
            # it at the last state (~1 cm on PickCube): take the pose of the commanded joints.
            q = base.agent.robot.get_qpos().clone()
            q[0, :n_arm] = torch.from_numpy(actions[-1, :n_arm]).to(q)
            base.agent.robot.set_qpos(q)
        pose = base.agent.tcp.pose.raw_pose[0].to(torch.float32).cpu()
        # ignore_collisions = 1: the expert planned without obstacles, as record_expert_episode.
        rows.append(torch.cat([pose, torch.tensor([float(k.gripper > 0), 1.0])]))
    rollout = replay_episode(env, seed, torch.stack(rows))
    if not bool(rollout[-1]["next", "success"]):
        n_fail = int(rollout["next", "planning_failed"].sum())
        return None, f"replay failed ({len(kfs)} keyframes, {n_fail} planner failures)"
    steps = [rollout[i].select(*KEYFRAME_KEYS) for i in range(rollout.shape[0])]
    n_fail = int(rollout["next", "planning_failed"].sum())
    return (
        ExpertEpisode(
            task=env.spec_task.env_id,
            seed=seed,
            success=True,
            keyframes=steps,
            planner_failures=n_fail,
        ),
        "",
    )


# ---------------------------------------------------------------------- export
@dataclasses.dataclass
class ExportSummary:
    """What :func:`export_trajectories` wrote.

    Attributes:
        path: the ``.h5`` file (the ``.json`` is ``path.with_suffix(".json")``).
        exported: seeds written, in order (``traj_<i>`` is the i-th).
        skipped: ``{seed: reason}`` of episodes whose re-execution did not succeed.
        steps: low-level steps of each exported episode.
        seconds: execution time of each exported episode.
    """

    path: Path
    exported: list[int]
    skipped: dict[int, str]
    steps: list[int]
    seconds: list[float]

    @property
    def json_path(self) -> Path:
        return self.path.with_suffix(".json")


class _Trace:
    """Low-level steps of the ManiSkill env under a keyframe env, in RecordEpisode's terms."""

    def __init__(self) -> None:
        self.states: list[dict] = []
        self.actions: list[np.ndarray] = []
        self.success: list[bool] = []
        self.fail: list[bool] = []
        self.terminated: list[bool] = []


@contextlib.contextmanager
def _tracing(env) -> Iterator[_Trace]:
    """Record every reset and low-level step of the ManiSkill env the keyframe env's planner
    drives (its ``env.step``), with the env state after each, as RecordEpisode would."""
    base = env.unwrapped
    trace = _Trace()
    reset, step = base.reset, base.step

    def traced_reset(*args, **kwargs):
        out = reset(*args, **kwargs)
        trace.__init__()  # a reset starts a new trajectory
        trace.states.append(_np_state(base.get_state_dict()))
        return out

    def traced_step(action):
        obs, rew, terminated, truncated, info = step(action)
        trace.actions.append(np.asarray(torch.as_tensor(action).cpu(), np.float32).reshape(-1))
        trace.states.append(_np_state(base.get_state_dict()))
        trace.terminated.append(bool(torch.as_tensor(terminated).reshape(-1)[0]))
        if "success" in info:
            trace.success.append(bool(torch.as_tensor(info["success"]).reshape(-1)[0]))
        if "fail" in info:
            trace.fail.append(bool(torch.as_tensor(info["fail"]).reshape(-1)[0]))
        return obs, rew, terminated, truncated, info

    base.reset, base.step = traced_reset, traced_step  # instance attributes shadow the methods
    # a trajectory file records every step's success and fail flags: evaluate each step
    quiet, env.quiet_paths = getattr(env, "quiet_paths", False), False
    try:
        yield trace
    finally:
        del base.reset, base.step
        env.quiet_paths = quiet


def _write_tree(group, key: str, tree: Mapping[str, Any]) -> None:
    sub = group.create_group(key, track_order=True)
    for k, v in tree.items():
        if isinstance(v, Mapping):
            _write_tree(sub, k, v)
        else:
            sub.create_dataset(k, data=v, dtype=v.dtype)


def export_trajectories(
    root: str | os.PathLike,
    task: str,
    split: str,
    out_path: str | os.PathLike,
    *,
    seeds: Sequence[int] | None = None,
    env=None,
    env_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> ExportSummary:
    """Write demos of ``root/<task>/<split>`` as a ManiSkill ``.h5`` + ``.json`` trajectory file.

    Each episode's keyframe actions are executed again through the keyframe env from its seed,
    and every low-level ``pd_joint_pos`` action the motion planner sends is recorded with the
    env state after it, in ``RecordEpisode``'s layout (``traj_<i>``: ``actions``, ``terminated``,
    ``truncated``, ``success``, ``env_states``, an empty ``obs``; ``obs_mode="none"``,
    ``reset_kwargs`` with ``reconfigure=True`` as the keyframe env resets). ManiSkill's
    ``replay_trajectory`` replays the file by actions or by ``--use-env-states`` into other
    observation and control modes. Episodes whose re-execution does not succeed are left out
    (listed in the summary).

    Args:
        root: the demo root directory.
        task: a task name.
        split: ``"train"``, ``"calib"`` or ``"test"``.
        out_path: the ``.h5`` file to write (replaced if it exists); the ``.json`` goes next to it.
        seeds: export only these episode seeds (default all of the split).
        env: a keyframe env of ``task`` to reuse (built from ``env_kwargs`` otherwise).
        env_kwargs: keyword arguments for that env: use those the demos were made with (the
            manifest's ``env_kwargs``) so that the planner executes them alike.
        progress: show a tqdm progress bar.

    Returns:
        An :class:`ExportSummary`.

    Raises:
        ManiSkillTrajectoryError: ``out_path`` does not end in ``.h5``, or unknown ``seeds``.
        FileNotFoundError: no such demos (see :func:`~uatorchrl.data.demos.load_episodes`).

    Examples:
        >>> s = export_trajectories("data/demos", "PickCube-v1", "train", "pick.h5")  # doctest: +SKIP
        >>> # python -m mani_skill.trajectory.replay_trajectory --traj-path pick.h5 --use-env-states
    """
    import gymnasium as gym
    import h5py
    from mani_skill import get_commit_info
    from mani_skill.trajectory.utils import list_of_dicts_to_dict
    from tqdm.auto import tqdm

    out = Path(out_path)
    if out.suffix != ".h5":
        raise ManiSkillTrajectoryError(
            f"ManiSkill trajectory files end in .h5, got {out}: pass e.g. {out.with_suffix('.h5')}"
        )
    episodes = load_episodes(root, task, split)
    by_seed = {int(ep["episode_seed"][0, 0]): ep for ep in episodes}
    if seeds is not None:
        missing = sorted(set(int(s) for s in seeds) - set(by_seed))
        if missing:
            raise ManiSkillTrajectoryError(
                f"seeds {missing[:10]} are not demos of {task}/{split} in {root}: pick from "
                f"{sorted(by_seed)[:10]}..."
            )
        by_seed = {int(s): by_seed[int(s)] for s in seeds}
    own_env = env is None
    if env is None:
        from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

        env = ManiSkillKeyframeEnv(task, **dict(env_kwargs or {}))
    env_id = env.spec_task.env_id
    if episodes[0][0]["task"] != env_id:
        raise ManiSkillTrajectoryError(
            f"the env runs {env_id!r} but the demos are {episodes[0]['task'][0]!r}: pass an env "
            f"of that task (or none)"
        )
    max_steps = gym.spec(env_id).max_episode_steps
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_h5 = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    summary = ExportSummary(out, [], {}, [], [])
    json_episodes = []
    bar = tqdm(total=len(by_seed), desc=f"export {task}/{split}", disable=not progress, unit="ep")
    try:
        with h5py.File(tmp_h5, "w") as h5:
            for seed, ep in by_seed.items():
                bar.update(1)
                t0 = time.perf_counter()
                with _tracing(env) as trace:
                    actions = torch.tensor(np.asarray(ep["action"]), dtype=torch.float32)
                    rollout = replay_episode(env, seed, actions)
                dt = time.perf_counter() - t0
                if not bool(rollout[-1]["next", "success"]) or not trace.success[-1:] == [True]:
                    summary.skipped[seed] = "re-execution did not succeed"
                    continue
                i, n = len(summary.exported), len(trace.actions)
                group = h5.create_group(f"traj_{i}", track_order=True)
                group.create_group("obs", track_order=True)  # obs_mode "none", as RecordEpisode
                group.create_dataset("actions", data=np.stack(trace.actions), dtype=np.float32)
                group.create_dataset("terminated", data=np.array(trace.terminated), dtype=bool)
                # RecordEpisode sees gym's TimeLimit: truncated from max_episode_steps on.
                trunc = np.arange(1, n + 1) >= (max_steps or n + 1)
                group.create_dataset("truncated", data=trunc, dtype=bool)
                group.create_dataset("success", data=np.array(trace.success), dtype=bool)
                if trace.fail:
                    group.create_dataset("fail", data=np.array(trace.fail), dtype=bool)
                _write_tree(group, "env_states", list_of_dicts_to_dict(trace.states))
                info = {
                    "episode_id": i,
                    "episode_seed": seed,
                    "control_mode": env.unwrapped.control_mode,
                    "elapsed_steps": n,
                    "reset_kwargs": {"options": {"reconfigure": True}, "seed": seed},
                    "success": True,
                }
                if trace.fail:
                    info["fail"] = trace.fail[-1]
                json_episodes.append(info)
                summary.exported.append(seed)
                summary.steps.append(n)
                summary.seconds.append(dt)
        meta = {
            "env_info": {
                "env_id": env_id,
                "env_kwargs": {
                    "obs_mode": "none",
                    "control_mode": env.unwrapped.control_mode,
                    "sim_backend": "physx_cpu",
                },
                "max_episode_steps": max_steps,
            },
            "commit_info": get_commit_info(),
            "episodes": json_episodes,
            "source_type": "motionplanning",
            "source_desc": (
                f"uatorchrl keyframe demonstrations {task}/{split} executed by "
                "ManiSkillKeyframeEnv's motion planner (mplib screw/RRTConnect)"
            ),
        }
        tmp_json = out.with_name(f".{out.stem}.json.tmp-{os.getpid()}")
        with open(tmp_json, "w") as f:
            json.dump(meta, f, indent=2)
        os.replace(tmp_h5, out)
        os.replace(tmp_json, summary.json_path)
    finally:
        bar.close()
        if tmp_h5.exists():
            tmp_h5.unlink()
        if own_env:
            env.close()
    return summary
