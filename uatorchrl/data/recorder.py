"""Expert keyframe demonstrations from ManiSkill's motion-planning solutions.

ManiSkill ships scripted motion-planning solutions (``mani_skill.examples.motionplanning``) that
drive a ``PandaArmMotionPlanningSolver`` with screw motions to target TCP poses and gripper
open/close calls. :func:`record_expert_episode` runs one of them inside a
:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` with the solver class replaced by a
recording subclass, and turns its calls into keyframes the env can replay:

* a move followed by a gripper change is one keyframe (pose, new gripper state);
* a move followed by another move is a keyframe with the gripper unchanged;
* a gripper change with no move before it is a keyframe at the current TCP pose;
* dry-run plans (feasibility checks) are not keyframes.

Each keyframe stores the observation *before* it, rendered by the env exactly as
:meth:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv.observe` returns it, and the expert's
action in the env's layout (``ignore_collisions = 1``: the solutions plan without obstacles).
"""

from __future__ import annotations

import contextlib
import importlib
import io
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.envs.planner_seed import planning_seed, seed_motion_planner


@dataclass
class ExpertEpisode:
    """One expert episode: keyframes (observation before + action) and whether it succeeded.

    ``variation`` is what the episode varied
    (:meth:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv.variation_info`; ``None``: nothing).
    """

    task: str
    seed: int
    success: bool
    keyframes: list[TensorDict] = field(default_factory=list)
    planner_failures: int = 0
    variation: dict | None = None

    def stack(self) -> TensorDict:
        """The keyframes as one ``[K]`` TensorDict (strings become ``NonTensorStack``)."""
        return torch.stack(self.keyframes, 0)


class _NoResetEnv:
    """The ManiSkill env with ``reset`` disabled: the keyframe env has already reset it (scene
    rebuilt, markers shown) and the solution's own ``env.reset(seed=...)`` must not undo that."""

    def __init__(self, env):
        self._env = env

    def reset(self, *args, **kwargs):
        return None, {}

    @property
    def unwrapped(self):
        return self._env

    def __getattr__(self, name):
        return getattr(self._env, name)


class _Recorder:
    def __init__(self, env: ManiSkillKeyframeEnv):
        self.env = env
        self.pending: tuple[TensorDict, torch.Tensor] | None = None
        self.keyframes: list[TensorDict] = []
        self.planner_failures = 0
        self.solver = None

    def _finalise(self, obs: TensorDict, pose: torch.Tensor, gripper_open: bool) -> None:
        action = torch.cat([pose, torch.tensor([float(gripper_open), 1.0])]).to(torch.float32)
        obs.set("action", action)
        self.keyframes.append(obs)
        self.env._keyframe = len(self.keyframes)

    def _gripper_open(self) -> bool:
        return self.solver.gripper_state > 0

    def on_move(self, pose) -> None:
        if self.pending is not None:
            self._finalise(*self.pending, self._gripper_open())
        # Solutions pass sapien.Pose or ManiSkill's batched Pose ([1, 3] / [1, 4]).
        p = torch.as_tensor(np.asarray(pose.p, dtype=np.float32)).reshape(-1)
        q = torch.as_tensor(np.asarray(pose.q, dtype=np.float32)).reshape(-1)
        target = torch.cat([p, q])
        self.pending = (self.env.observe(), target)

    def before_gripper(self) -> None:
        # A gripper change with no move before it is a keyframe at the current pose: observe
        # before the fingers move.
        if self.pending is None:
            self.pending = (self.env.observe(), self.env._tcp_pose())

    def on_gripper(self, opening: bool) -> None:
        obs, pose = self.pending
        self.pending = None
        self._finalise(obs, pose, opening)

    def finish(self) -> None:
        if self.pending is not None:
            self._finalise(*self.pending, self._gripper_open())
            self.pending = None


def _recording_solver_class(recorder: _Recorder):
    from mani_skill.examples.motionplanning.panda.motionplanner import (
        PandaArmMotionPlanningSolver,
    )

    class RecordingSolver(PandaArmMotionPlanningSolver):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            recorder.solver = self
            recorder.env._planner = self  # observe() reads the gripper state from the planner

        def move_to_pose_with_screw(self, pose, dry_run=False, refine_steps=0):
            if not dry_run:
                recorder.on_move(pose)
            res = super().move_to_pose_with_screw(pose, dry_run=dry_run, refine_steps=refine_steps)
            if not dry_run and isinstance(res, int) and res == -1:
                recorder.planner_failures += 1
            return res

        def move_to_pose_with_RRTConnect(self, pose, dry_run=False, refine_steps=0):
            if not dry_run:
                recorder.on_move(pose)
            res = super().move_to_pose_with_RRTConnect(
                pose, dry_run=dry_run, refine_steps=refine_steps
            )
            if not dry_run and isinstance(res, int) and res == -1:
                recorder.planner_failures += 1
            return res

        def follow_path(self, result, refine_steps=0):
            # mplib can return a successful plan of zero waypoints (the goal within its
            # resolution of the arm); ManiSkill's follow_path would step zero times and raise
            # UnboundLocalError (or index the empty path, with refine steps). Nothing to run:
            # the arm is there, as the keyframe env counts it
            if len(result["position"]) == 0:
                return "reached"
            return super().follow_path(result, refine_steps=refine_steps)

        def open_gripper(self, t=6, gripper_state=None):
            recorder.before_gripper()
            out = super().open_gripper(t, gripper_state)
            recorder.on_gripper(True)
            return out

        def close_gripper(self, t=6, gripper_state=None):
            recorder.before_gripper()
            out = super().close_gripper(t, gripper_state)
            recorder.on_gripper(False)
            return out

    return RecordingSolver


def load_solution(spec: str):
    """Import ``"module.path:function"`` (a task's motion-planning solution)."""
    module_name, _, func = spec.partition(":")
    module = importlib.import_module(module_name)
    return module, getattr(module, func)


def record_expert_episode(env: ManiSkillKeyframeEnv, seed: int) -> ExpertEpisode:
    """Run the task's motion-planning solution on episode ``seed`` and record its keyframes.

    The env is reset with ``seed`` first, so the recorded observations are the ones the env
    produces for that episode, and replaying the actions from the same seed starts from the
    same scene.

    Examples:
        >>> from uatorchrl.envs import ManiSkillKeyframeEnv  # doctest: +SKIP
        >>> env = ManiSkillKeyframeEnv("PickCube-v1")  # doctest: +SKIP
        >>> ep = record_expert_episode(env, seed=0)  # doctest: +SKIP
        >>> ep.success, len(ep.keyframes)  # doctest: +SKIP
        (True, 3)
    """
    env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    module, solve = load_solution(env.spec_task.solution)
    recorder = _Recorder(env)
    original = module.PandaArmMotionPlanningSolver
    module.PandaArmMotionPlanningSolver = _recording_solver_class(recorder)
    # the expert's RRTConnect and IK restarts sample: seeded, a seed records the same episode
    seed_motion_planner(planning_seed(seed, 0))
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            solve(_NoResetEnv(env.unwrapped), seed=seed, debug=False, vis=False)
    finally:
        module.PandaArmMotionPlanningSolver = original
    recorder.finish()
    success = env.success()
    return ExpertEpisode(
        task=env.spec_task.env_id,
        seed=seed,
        success=success,
        keyframes=recorder.keyframes,
        planner_failures=recorder.planner_failures,
        variation=env.variation_info(),
    )


def replay_episode(env: ManiSkillKeyframeEnv, seed: int, actions: torch.Tensor) -> TensorDict:
    """Replay recorded keyframe actions ``[K, 9]`` through the env from episode ``seed``.

    Returns the rollout (``[K]``), whose last ``("next", "success")`` says whether it worked.
    """
    td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    steps = []
    for action in actions:
        td = td.set("action", action)
        td = env.step(td)
        steps.append(td.clone())
        if bool(td["next", "done"]):
            break
        td = step_mdp(td)
    return torch.stack(steps, 0)
