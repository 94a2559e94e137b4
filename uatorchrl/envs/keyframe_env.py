"""A ManiSkill3 task as a TorchRL keyframe ("next best pose") environment.

PerAct-style policies act in keyframes: each action is a target gripper pose that a motion
planner reaches, then the gripper opens or closes. ManiSkill has no such interface and TorchRL
has no ManiSkill wrapper (pytorch/rl#2736); :class:`ManiSkillKeyframeEnv` provides both.

Per step (one keyframe), with mplib through ManiSkill's Panda motion-planning solver:

1. plan a screw motion to the target TCP pose, falling back to RRTConnect (its sampling seeded
   from the episode seed and keyframe index, :mod:`uatorchrl.envs.planner_seed`); with
   ``ignore_collisions = 0`` the planner sees the scene's point cloud (robot, floor, shown goal
   markers and the gripper's surroundings removed) as obstacles;
2. execute the plan, then open or close the gripper (6 low-level steps, as the solutions do);
3. render the merged world-frame point cloud of the cameras (only here: low-level steps run in
   ManiSkill's ``state`` observation mode, ~3 ms instead of ~300 ms each).

Variations (``variation=``, :mod:`uatorchrl.envs.variations`; off by default): distractor objects
built into the scene, cameras shifted per episode, depth noise and dropped points; each drawn
from the episode seed. Depth noise and a stale calibration change the cloud the planner's
obstacles come from too.

A planning failure is a failed keyframe: the arm and gripper stay, ``planning_failed`` is set,
the keyframe counts against the budget; nothing raises. The episode ends at success
(``terminated``) or after the task's keyframe budget (``truncated``), or when the policy asks for
help: an input ``"asked_for_help"`` that is true (:class:`~uatorchrl.modules.help_request.
HelpRequest` writes it) ends the episode there (``terminated``, success as it stands) without
executing the action.

Action (``"action"``, float32 ``[9]``): ``x, y, z`` (world frame, metres; clipped to the task's
scene bounds), quaternion ``qw, qx, qy, qz`` (normalised; with ``strict_quaternion=True`` a norm
off 1 by more than 1e-2 is an error instead), ``gripper_open`` (> 0.5: open),
``ignore_collisions`` (> 0.5: plan without obstacles). NaN/inf or a zero quaternion is an error.

Observation: ``("observation", "point_cloud", "xyz" | "rgb" | "valid")`` — a fixed-size merged
cloud of all cameras (``[N, 3]`` float32, ``[N, 3]`` uint8, ``[N]`` bool; invalid points, i.e.
no hit or the floor, are zero), ``("observation", "proprio")`` — PerAct's low-dim state
``[gripper_open, finger_joint_1, finger_joint_2, time]`` with ``time = (1 - t / (budget - 1)) * 2 - 1``,
``("observation", "tcp_pose")`` ``[7]``, ``("observation", "scene_bounds")`` ``[6]`` (the
task's voxel-grid box, so a multi-task voxelizer needs no task lookup), ``"language_instruction"`` and ``"task"`` (strings),
``"episode_seed"``, ``"keyframe"``; the step adds ``"success"`` and ``"planning_failed"``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from uatorchrl.envs.planner_seed import planning_seed, seed_motion_planner
from uatorchrl.envs.tasks import DEFAULT_SCENE_BOUNDS, TaskSpec, get_task
from uatorchrl.envs.variations import (
    DISTRACTOR_PREFIX,
    SALTS,
    CameraShift,
    Distractor,
    DistractorSpec,
    Variation,
    apply_depth_noise,
    distractor_area,
    draw_camera_offset,
    draw_distractors,
    place_distractors,
    pose_matrix,
    resolve_variation,
    shifted_pose,
    variation_rng,
)
from uatorchrl.profiling import CLOCK

ACTION_DIM = 9
LABEL_TASK, LABEL_DISTRACTOR = 1, 2
"""Values of ``("observation", "point_cloud", "label")`` (only with distractors): a point of the
task's own objects, of a distractor (0: robot, table, floor, invalid)."""
HELP_KEY = "asked_for_help"
"""An optional input of :meth:`ManiSkillKeyframeEnv.step` (``[1]`` bool): hand the episode over
instead of executing the action (:data:`uatorchrl.modules.help_request.HELP_KEY`)."""
_GROUND = "ground"
_TABLE = "table-workspace"  # ManiSkill's TableSceneBuilder
_TABLE_HEIGHT = 0.9196429  # the table top is z = 0, the floor z = -_TABLE_HEIGHT


@dataclass(frozen=True)
class CameraSpec:
    """A static camera looking at a point of the scene.

    Args:
        name: unique camera id.
        eye: camera position (world frame, metres).
        target: the point it looks at.
        width, height: resolution in pixels.
        fov: vertical field of view in radians.
    """

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    width: int = 128
    height: int = 128
    fov: float = 1.0


DEFAULT_CAMERAS: tuple[CameraSpec, ...] = (
    CameraSpec("front_left", eye=(0.45, 0.45, 0.55), target=(-0.05, 0.0, 0.05)),
    CameraSpec("front_right", eye=(0.45, -0.45, 0.55), target=(-0.05, 0.0, 0.05)),
)
"""Two cameras in front of the table, left and right of the robot's reach, above it."""


_HARMLESS_LOGS = ("No initial pose set for",)
"""ManiSkill 3.0.1 warns this for every object of every reset (the task's ``_load_scene`` builds
actors before ``_initialize_episode`` places them); harmless here, and it buries progress bars."""


class _DropHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_HARMLESS_LOGS)


def _quiet_maniskill() -> None:
    """Silence ManiSkill's known-harmless messages (once per process); real warnings stay."""
    from mani_skill import logger

    if not any(isinstance(f, _DropHarmless) for f in logger.filters):
        logger.addFilter(_DropHarmless())
    # sapien 3.0.3 deprecates ``component.pose``; ManiSkill's mesh utilities still call it
    warnings.filterwarnings("ignore", message="component.pose can be ambiguous")


_RENDERERS: dict[str, Any] = {}
"""One SAPIEN render system per render device, held for the life of the process."""


def _keep_renderer(device: Any) -> None:
    """Hold a render system on ``device`` for the rest of the process.

    SAPIEN computes its BRDF lookup table once per render context, and the context lives only
    while a render system on its device does: without one, every env built after the last was
    closed computed the table again. With the CPU renderer (Mesa lavapipe) that was most of an
    env's cost: measured on a 2-core x86-64 VM, PickCube-v1 built, reset and closed three times
    in a row took 13.1, 11.3 and 11.7 CPU-seconds, and 14.3, 1.4 and 1.4 with one render system
    held. Since :func:`_skip_brdf_lut` spares scenes without an environment map the table, the
    held system matters only for scenes with one (``benchmarks/env_rebuild.py``: 3.6, 2.3, 1.4
    held against 3.7, 2.1, 1.2 not held, the same pictures).
    """
    if device is None:
        return
    key = str(device)
    if key not in _RENDERERS:
        import sapien  # noqa: PLC0415

        _RENDERERS[key] = sapien.render.RenderSystem(device)


_STANDIN_BRDF_LUT = True
"""Give cameras of scenes without an environment map a 1x1 BRDF table (see :func:`_skip_brdf_lut`)."""
_BRDF_LUTS: dict[str, Any] = {}


def _environment_is_black(task_env) -> bool:
    """Whether no sub-scene of ``task_env`` has an environment map (SAPIEN's default: black)."""
    return all(sub.render_system.get_cubemap() is None for sub in task_env.scene.sub_scenes)


def _skip_brdf_lut(task_env) -> None:
    """Spare each process SAPIEN's BRDF lookup table where no pixel can read it.

    SAPIEN's camera shaders read a BRDF table only to weight the environment map's specular
    light (``minimal/gbuffer.frag``: ``envColor * (F * lut.x + lut.y)``); SAPIEN computes the
    table (512 x 512 texels, 1,024 samples each) on the render device at a process's first
    picture unless the camera supplies its own ``"BRDFLUT"`` texture. On the CPU renderer
    (Mesa lavapipe) that is most of a worker's start-up: on a 2-core x86-64 VM PushCube-v1's
    keyframe env took 10.7 CPU-seconds to build with SAPIEN's table and 1.3 with a supplied one.
    Without an environment map the map is black, every product with the table is zero and the
    pictures are bit-identical whatever the table holds (checked with a random one, values
    0-5, and against SAPIEN's own in ``tests/test_keyframe_env.py``), so those cameras get a
    1 x 1 table of zeros. A scene with an environment map keeps SAPIEN's table.
    """
    if not (_STANDIN_BRDF_LUT and _environment_is_black(task_env)):
        return
    import numpy as np  # noqa: PLC0415
    import sapien  # noqa: PLC0415

    # one texture per render device: it lives on the device it was first uploaded to
    key = str(task_env.scene.sub_scenes[0].render_system.device)
    if key not in _BRDF_LUTS:
        _BRDF_LUTS[key] = sapien.render.RenderTexture(
            np.zeros((1, 1, 2), np.float32), 2, "R32G32Sfloat"
        )
    for sensor in (*task_env._sensors.values(), *task_env._human_render_cameras.values()):
        camera = getattr(sensor, "camera", None)
        for component in getattr(camera, "_render_cameras", ()):
            component.set_texture("BRDFLUT", _BRDF_LUTS[key])


def _keyframe_task_class(
    env_id: str,
    cameras: Sequence[CameraSpec],
    scene_bounds: Sequence[float] = DEFAULT_SCENE_BOUNDS,
):
    """The ManiSkill task class with its sensors replaced by ``cameras``, and variation hooks.

    ManiSkill's ``sensor_configs`` argument only edits existing cameras, so extra cameras need a
    subclass overriding ``_default_sensor_configs``; agent-mounted cameras are dropped.

    The subclass also applies the instance's ``_uat_variation`` (a
    :class:`~uatorchrl.envs.variations.Variation` or ``None``, set by the keyframe env) at every
    reconfigure: ``_load_scene`` builds the distractors after the task's own actors,
    ``_initialize_episode`` places them once the task has placed its objects, and the sensor
    configs shift the cameras. With ``None`` each hook does exactly what the task does.
    """
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        raise KeyError(f"ManiSkill has no task {env_id!r}")
    base = REGISTERED_ENVS[env_id].cls

    def sensor_configs(self):
        poses = [sapien_utils.look_at(c.eye, c.target) for c in cameras]
        shift = _variation_part(self, "camera_shift")
        if shift is not None:
            poses = _shift_cameras(self, cameras, poses, shift)
        return [
            CameraConfig(c.name, pose, c.width, c.height, c.fov, 0.01, 100)
            for c, pose in zip(cameras, poses)
        ]

    def setup_sensors(self, options):
        # Robots with a wrist camera (panda_wristcam) add their own sensor; drop it so every
        # task renders exactly ``cameras`` and observations have one size across the suite.
        base._setup_sensors(self, options)
        for uid in list(self._agent_sensor_configs):
            self._sensors.pop(uid, None)
            self._sensor_configs.pop(uid, None)
        self.scene.sensors = self._sensors
        _skip_brdf_lut(self)

    def load_scene(self, options):
        base._load_scene(self, options)
        self._uat_distractors, self._uat_distractor_info = [], []
        spec = _variation_part(self, "distractors")
        if spec is not None:
            _build_distractors(self, spec)

    def initialize_episode(self, env_idx, options):
        base._initialize_episode(self, env_idx, options)
        if getattr(self, "_uat_distractors", None):
            _place_distractors(self, _variation_part(self, "distractors"), scene_bounds)

    def get_info(self):
        # inside a keyframe's path (ManiSkillKeyframeEnv._quiet_steps) nothing reads the
        # per-step evaluation (grasp checks, contact forces): the env asks success() after it
        if self._uat_quiet:
            return dict(elapsed_steps=self.elapsed_steps)
        return base.get_info(self)

    return type(
        f"{base.__name__}Keyframe",
        (base,),
        {
            "_default_sensor_configs": property(sensor_configs),
            "_setup_sensors": setup_sensors,
            "_load_scene": load_scene,
            "_initialize_episode": initialize_episode,
            "get_info": get_info,
            "_uat_variation": None,
            "_uat_quiet": False,
        },
    )


# ---------------------------------------------------------------------- variation hooks
def _variation_part(task_env, part: str):
    """One part of the task env's current variation (``None``: off)."""
    variation = getattr(task_env, "_uat_variation", None)
    return None if variation is None else getattr(variation, part)


def _task_episode_seed(task_env) -> int:
    return int(task_env._episode_seed[0])


def _shift_cameras(task_env, cameras, poses, shift: CameraShift):
    """The cameras' poses moved per episode (drawn from the episode seed); records them."""
    from mani_skill.utils.structs.pose import Pose

    rng = variation_rng(_task_episode_seed(task_env), SALTS["camera_shift"])
    out, info = [], {}
    for c, pose in zip(cameras, poses):
        p0 = pose.p.reshape(-1).double().numpy()
        q0 = pose.q.reshape(-1).double().numpy()
        translation, axis, angle = draw_camera_offset(shift, rng)
        p, q = shifted_pose(p0, q0, translation, axis, angle)
        out.append(
            Pose.create_from_pq(
                p=torch.tensor(p, dtype=torch.float32), q=torch.tensor(q, dtype=torch.float32)
            )
        )
        info[c.name] = {
            "translation_m": translation.tolist(),
            "translation_cm": float(np.linalg.norm(translation) * 100),
            "rotation_axis": axis.tolist(),
            "rotation_deg": math.degrees(angle),
            "nominal_pose": [*p0.tolist(), *q0.tolist()],
            "pose": [*p.tolist(), *q.tolist()],
            "calibrated": shift.calibrated,
        }
    task_env._uat_camera_info = info
    return out


def _build_distractors(task_env, spec: DistractorSpec) -> None:
    """Build the episode's distractors (drawn from its seed) as dynamic actors, parked."""
    import sapien
    from mani_skill.utils.building import actors

    rng = variation_rng(_task_episode_seed(task_env), SALTS["distractors"])
    for i, d in enumerate(draw_distractors(spec, rng)):
        name = f"{DISTRACTOR_PREFIX}{i}"
        colour = [*d.rgb, 1.0]
        parked = sapien.Pose(p=_parking(i, d))
        if d.kind == "sphere":
            actor = actors.build_sphere(
                task_env.scene, d.size_m / 2, colour, name, initial_pose=parked
            )
        else:
            actor = actors.build_box(
                task_env.scene, list(d.half_extents), colour, name, initial_pose=parked
            )
        task_env._uat_distractors.append((d, actor))


def _parking(i: int, d: Distractor) -> list[float]:
    """Where a distractor with no free pose waits: on the floor, behind the cameras."""
    return [3.0 + 0.3 * i, 3.0, -_TABLE_HEIGHT + d.half_extents[2]]


def _xy_box(actor) -> tuple[float, float, float, float] | None:
    """The world-frame xy bounding box of an actor's visual (else collision) meshes."""
    import sapien.physx as physx
    from mani_skill.utils.geometry.trimesh_utils import (
        get_actor_visual_meshes,
        get_component_meshes,
    )

    pts = []
    for entity in actor._objs:
        meshes = get_actor_visual_meshes(entity)
        if not meshes:
            for comp in entity.components:
                if isinstance(comp, physx.PhysxRigidBaseComponent):
                    meshes += get_component_meshes(comp)
        m = entity.pose.to_transformation_matrix()
        pts += [np.asarray(mesh.vertices) @ m[:3, :3].T + m[:3, 3] for mesh in meshes]
    if not pts:
        return None
    xy = np.concatenate(pts)[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def _place_distractors(task_env, spec: DistractorSpec, scene_bounds: Sequence[float]) -> None:
    """Place the built distractors at free poses on the table (see
    :func:`~uatorchrl.envs.variations.place_distractors`); park those with none."""
    import sapien

    keepout = []
    for name, actor in task_env.scene.actors.items():
        if name in (_GROUND, _TABLE) or name.startswith(DISTRACTOR_PREFIX):
            continue
        box = _xy_box(actor)
        if box is not None:
            keepout.append(box)
    robot_xy = task_env.agent.robot.pose.p.reshape(-1)[:2].double().numpy()
    rng = variation_rng(_task_episode_seed(task_env), SALTS["placement"])
    draws = [d for d, _ in task_env._uat_distractors]
    area = distractor_area(spec, scene_bounds)
    poses = place_distractors(draws, spec, area, keepout, robot_xy, rng)
    info = []
    for i, ((d, actor), pose) in enumerate(zip(task_env._uat_distractors, poses)):
        if pose is None:
            p, q = _parking(i, d), [1.0, 0.0, 0.0, 0.0]
        else:
            x, y, yaw = pose
            p = [x, y, d.half_extents[2]]
            q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        actor.set_pose(sapien.Pose(p=p, q=q))
        info.append(
            {
                "name": actor.name,
                "kind": d.kind,
                "size_m": d.size_m,
                "colour": d.colour if isinstance(d.colour, str) else list(d.colour),
                "half_extents": list(d.half_extents),
                "placed": pose is not None,
                "pose": [*map(float, p), *q],
            }
        )
    task_env._uat_distractor_info = info
    task_env._uat_keepout = keepout


# mplib 0.1.1's time parameterisation (TOPP-RA, in ``Planner.TOPP``) raises this when a planned
# path admits no feasible timing; it is raised before a single step is executed. Seen on the
# ten-task study's screen (a StackPyramid-v1 / PegInsertionSide-v1 screw plan, 2026-12-20), where
# it killed a collector worker instead of counting as the failed keyframe it is.
_TOPP_FAILURE = "Fail to parameterize path"


def _plan_and_run(
    move: Callable[..., Any], follow: Callable[..., Any], pose: Any, refine_steps: int
) -> Any:
    """Plan with ``move(pose, dry_run=True)`` and run the plan with ``follow(plan,
    refine_steps=...)``: what ``move(pose, refine_steps=...)`` does, with two plans it cannot run
    handled. A path that cannot be timed returns ``-1`` (the motion planner's "no plan"), like
    any other planning failure; other errors propagate. A successful plan of zero waypoints (the
    goal within the planner's resolution of where the arm is) runs nothing and counts as
    reached: ManiSkill's ``follow_path`` would step the env zero times and fail on returning the
    step it never took (``UnboundLocalError``; seen on the fifth study's StackPyramid-v1 seed
    2,000,435, 2026-12-24), or, with refine steps, index the empty path."""
    try:
        plan = move(pose, dry_run=True)
    except RuntimeError as err:
        if _TOPP_FAILURE not in str(err):
            raise
        return -1
    if isinstance(plan, int):  # -1: no plan
        return plan
    if len(plan["position"]) == 0:
        return "reached"
    return follow(plan, refine_steps=refine_steps)


class ManiSkillKeyframeEnv(EnvBase):
    """A ManiSkill3 tabletop task where each step is one keyframe reached by a motion planner.

    Args:
        task: a registered task name (see :func:`uatorchrl.envs.tasks.task_names`) or a
            :class:`~uatorchrl.envs.tasks.TaskSpec`.
        cameras: the cameras whose point clouds are merged (default :data:`DEFAULT_CAMERAS`).
        keyframe_budget: keyframes per episode; default the task's.
        instruction: which of the task's phrasings to use (index), or ``None`` (default) for
            phrasing ``episode_seed % n`` -- varied across episodes, fixed per seed.
        refine_steps: extra low-level steps holding the last waypoint of a plan; default the
            task's (``TaskSpec.refine_steps``: what its expert's keyframes replay best with).
        render_backend: ``"cpu"`` (software Vulkan) or ``"gpu"``.
        strict_quaternion: raise on a non-unit quaternion instead of normalising it.
        seed: seed of the episode-seed generator (see :meth:`set_seed`).
        episode_seeds: seeds for the next resets, in order (a reset that names its seed does
            not consume one). Collectors reset without arguments, so this is how an evaluation
            gives each collector worker its own list of held-out seeds; once the list is spent,
            seeds come from the generator again.
        video_dir: write an mp4 of each episode whose seed is in ``video_seeds`` to
            ``<video_dir>/<task>_<seed:08d>.mp4``, from ManiSkill's 512x512 render camera
            (a frame every ``video_every`` low-level steps and at each keyframe; ~0.2 s per
            frame with CPU rendering, so only the episodes asked for are filmed).
        video_seeds: the episode seeds to film.
        video_every: low-level steps per video frame.
        variation: what to vary per episode (:mod:`uatorchrl.envs.variations`): ``None``
            (default: nothing, the nominal env bit for bit), a preset name
            (``"distractors"``, ``"camera_shift"``, ``"stale_calibration"``, ``"depth_noise"``,
            joined by ``"+"``), ``{"preset": name, "magnitude": m}`` or a
            :class:`~uatorchrl.envs.variations.Variation`. Drawn from the episode seed, so a
            seed reproduces its varied episode; :meth:`variation_info` says what an episode
            got; :meth:`set_variation` changes it from the next reset.

    An episode's seed can be given per reset as ``env.reset(TensorDict(episode_seed=...))``;
    otherwise it is the next of ``episode_seeds``, or drawn from the generator seeded by
    :meth:`set_seed`. The same episode seed
    reproduces the same initial scene exactly (the scene is rebuilt at every reset).

    Examples:
        >>> env = ManiSkillKeyframeEnv("PickCube-v1")  # doctest: +SKIP
        >>> td = env.reset()  # doctest: +SKIP
        >>> td["observation", "point_cloud", "xyz"].shape  # doctest: +SKIP
        torch.Size([32768, 3])
    """

    batch_locked = True

    def __init__(
        self,
        task: str | TaskSpec,
        *,
        cameras: Sequence[CameraSpec] = DEFAULT_CAMERAS,
        keyframe_budget: int | None = None,
        instruction: int | None = None,
        refine_steps: int | None = None,
        render_backend: str = "cpu",
        strict_quaternion: bool = False,
        seed: int | None = None,
        episode_seeds: Sequence[int] | None = None,
        video_dir: str | None = None,
        video_seeds: Sequence[int] = (),
        video_every: int = 4,
        variation: Variation | str | dict | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.spec_task = get_task(task) if isinstance(task, str) else task
        if not cameras:
            raise ValueError("at least one camera is needed for a point-cloud observation")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        self.cameras = tuple(cameras)
        self.keyframe_budget = int(keyframe_budget or self.spec_task.keyframe_budget)
        if self.keyframe_budget < 1:
            raise ValueError(f"keyframe_budget must be >= 1, got {keyframe_budget}")
        if instruction is not None and not 0 <= instruction < len(self.spec_task.instructions):
            raise ValueError(
                f"instruction index {instruction} out of range: {self.spec_task.env_id} has "
                f"{len(self.spec_task.instructions)} phrasings"
            )
        self.instruction_index = instruction
        self.refine_steps = int(
            self.spec_task.refine_steps if refine_steps is None else refine_steps
        )
        self.render_backend = render_backend
        self.strict_quaternion = bool(strict_quaternion)
        self.n_points = sum(c.width * c.height for c in self.cameras)
        lo = torch.tensor(self.spec_task.scene_bounds[:3], dtype=torch.float32)
        hi = torch.tensor(self.spec_task.scene_bounds[3:], dtype=torch.float32)
        self.workspace_low, self.workspace_high = lo, hi
        self._bounds = torch.cat([lo, hi])

        self.variation = resolve_variation(variation)  # checked before the (slow) scene build
        _quiet_maniskill()
        cls = _keyframe_task_class(self.spec_task.env_id, self.cameras, self.spec_task.scene_bounds)
        self._env = cls(
            obs_mode="pointcloud",
            control_mode="pd_joint_pos",
            # this env's reward is its own success flag; ManiSkill's (normalized_dense for most
            # tasks) would be computed at every simulation step of a followed path and dropped
            # (benchmarks/keyframe_step.py: the same states, faster keyframe steps)
            reward_mode="none",
            render_mode=None,
            sim_backend="cpu",
            render_backend=render_backend,
            num_envs=1,
        )
        _keep_renderer(getattr(self._env.unwrapped, "_render_device", None))
        # follow keyframe paths without per-step observations and task evaluation; False: every
        # simulation step is evaluated as ManiSkill's own step would (what a trace records)
        self.quiet_paths = True
        self._active: Variation | None = None  # the variation of the current episode
        self._camera_poses: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._planner = None
        self._keyframe = 0
        self._episode_seed = 0
        self._instruction = self.spec_task.instructions[instruction or 0]
        self._rng = np.random.default_rng(seed)
        self._seed_queue = [int(x) for x in (episode_seeds or ())][::-1]  # pop() from the end
        self._video = _VideoRecorder(self, video_dir, video_seeds, video_every)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _labels_points(self) -> bool:
        """Whether the cloud carries per-point labels (``"label"``): only with distractors."""
        return self.variation is not None and self.variation.distractors is not None

    def _make_specs(self) -> None:
        n = self.n_points
        cloud = {
            "xyz": Unbounded(shape=(n, 3), dtype=torch.float32),
            "rgb": Unbounded(shape=(n, 3), dtype=torch.uint8),
            "valid": Categorical(2, shape=(n,), dtype=torch.bool),
        }
        if self._labels_points():
            cloud["label"] = Categorical(3, shape=(n,), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(
                point_cloud=Composite(**cloud),
                proprio=Unbounded(shape=(4,), dtype=torch.float32),
                tcp_pose=Unbounded(shape=(7,), dtype=torch.float32),
                scene_bounds=Unbounded(shape=(6,), dtype=torch.float32),
            ),
            language_instruction=NonTensor(shape=(), example_data=self._instruction),
            task=NonTensor(shape=(), example_data=self.spec_task.env_id),
            episode_seed=Unbounded(shape=(1,), dtype=torch.int64),
            keyframe=Unbounded(shape=(1,), dtype=torch.int64),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            planning_failed=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        low = torch.cat([self.workspace_low, -torch.ones(4), torch.zeros(2)])
        high = torch.cat([self.workspace_high, torch.ones(4), torch.ones(2)])
        self.action_spec = Bounded(low, high, shape=(ACTION_DIM,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ ManiSkill plumbing
    @property
    def unwrapped(self):
        """The ManiSkill environment underneath (one CPU-simulated scene)."""
        return self._env

    @contextlib.contextmanager
    def _quiet_steps(self):
        """Follow a keyframe's path without what nobody reads at each simulation step: no
        observation (``obs_mode="none"``) and no task evaluation (``get_info``); the physics is
        the same (``benchmarks/keyframe_step.py`` checks the simulator state bit for bit)."""
        if not self.quiet_paths:  # e.g. a trace of every simulation step (ManiSkill export)
            yield
            return
        env = self._env
        mode, env._obs_mode, env._uat_quiet = env._obs_mode, "none", True
        try:
            yield
        finally:
            env._obs_mode, env._uat_quiet = mode, False

    @contextlib.contextmanager
    def _rendering(self):
        """Render sensors only inside this block; low-level steps stay in state mode (fast)."""
        env = self._env
        env._obs_mode = "pointcloud"
        try:
            yield env
        finally:
            env._obs_mode = "state"

    def _show_markers(self) -> None:
        """Un-hide the goal markers the task hides from cameras but success depends on."""
        shown = set(self.spec_task.show_to_cameras)
        if not shown:
            return
        env = self._env
        for obj in list(env._hidden_objects):
            if obj.name in shown:
                env._hidden_objects.remove(obj)
                obj.show_visual()

    def _make_planner(self):
        from mani_skill.examples.motionplanning.panda.motionplanner import (
            PandaArmMotionPlanningSolver,
        )

        with contextlib.redirect_stdout(io.StringIO()):
            planner = PandaArmMotionPlanningSolver(
                self._env,
                debug=False,
                vis=False,
                base_pose=self._env.agent.robot.pose,
                visualize_target_grasp_pose=False,
                print_env_info=False,
            )
        if CLOCK.enabled:  # the stage clock tells a plan from its execution
            follow = planner.follow_path

            def timed_follow(*args, **kwargs):
                with CLOCK.stage("execute"):
                    return follow(*args, **kwargs)

            planner.follow_path = timed_follow
        return planner

    def _tcp_pose(self) -> torch.Tensor:
        return self._env.agent.tcp.pose.raw_pose[0].to(torch.float32).cpu()

    def observe(self) -> TensorDict:
        """Render the current keyframe observation (the same one :meth:`step` returns)."""
        with CLOCK.stage("render"):
            return self._observe()

    def _observe(self) -> TensorDict:
        with self._rendering() as env:
            obs = env.get_obs()
        pc = obs["pointcloud"]
        xyzw = pc["xyzw"][0].cpu()
        seg = pc["segmentation"][0, :, 0].cpu()
        valid = xyzw[:, 3] > 0.5
        for gid in self._ground_ids:
            valid &= seg != gid
        points = xyzw[:, :3]
        if self._cloud_varies():
            points, valid = self._vary_cloud(points, valid)
        xyz = torch.where(valid[:, None], points, torch.zeros(()))
        rgb = torch.where(valid[:, None], pc["rgb"][0].cpu(), torch.zeros((), dtype=torch.uint8))
        self._last_cloud = (points, seg, valid)
        cloud = {"xyz": xyz.contiguous(), "rgb": rgb.contiguous(), "valid": valid}
        if self._labels_points():
            cloud["label"] = self._point_labels(seg, valid)
        qpos = self._env.agent.robot.get_qpos()[0].cpu()
        t = self._keyframe
        # PerAct's time feature, 1 at the first keyframe, -1 at the last one the policy acts on
        # (and after it, once the budget is spent).
        time = max(-1.0, (1.0 - t / max(self.keyframe_budget - 1, 1)) * 2.0 - 1.0)
        gripper_open = float(self._planner.gripper_state > 0)
        proprio = torch.tensor(
            [gripper_open, float(qpos[-2]), float(qpos[-1]), time], dtype=torch.float32
        )
        return TensorDict(
            {
                "observation": {
                    "point_cloud": cloud,
                    "proprio": proprio,
                    "tcp_pose": self._tcp_pose(),
                    "scene_bounds": self._bounds.clone(),
                },
                "language_instruction": self._instruction,
                "task": self.spec_task.env_id,
                "episode_seed": torch.tensor([self._episode_seed], dtype=torch.int64),
                "keyframe": torch.tensor([t], dtype=torch.int64),
            },
            batch_size=[],
        )

    def _point_labels(self, seg: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``[N]`` uint8: :data:`LABEL_DISTRACTOR` for a distractor's points,
        :data:`LABEL_TASK` for the task's own objects (and shown goal markers), 0 for the robot,
        the table, the floor and invalid points."""
        out = torch.zeros(seg.shape, dtype=torch.uint8)
        for i, actor in self._env.segmentation_id_map.items():
            name = getattr(actor, "name", "")
            if name.startswith(DISTRACTOR_PREFIX):
                out[seg == i] = LABEL_DISTRACTOR
            elif name not in (_GROUND, _TABLE) and not name.startswith("panda_") and i != 0:
                out[seg == i] = LABEL_TASK
        out[~valid] = 0
        return out

    # ------------------------------------------------------------------ variations
    def set_variation(self, variation: Variation | str | dict | None) -> None:
        """Vary the episodes from the next reset on (the current one keeps its variation; the
        scene is rebuilt at every reset); ``None`` turns variations off (the nominal env, bit for
        bit). Takes what ``variation=`` takes."""
        self.variation = resolve_variation(variation)
        self._make_specs()  # distractors add the cloud's per-point labels

    def variation_info(self) -> dict | None:
        """What the current episode varies, as JSON-able data (``None``: nothing, or no reset
        yet).

        ``"variation"``: the spec (:meth:`~uatorchrl.envs.variations.Variation.to_dict`);
        ``"episode_seed"``; with distractors, ``"distractors"``: per object its name, kind,
        size, colour, ``placed`` (``False``: no free pose, parked off the table) and pose
        ``[x, y, z, qw, qx, qy, qz]`` at reset; with a camera shift, ``"cameras"``: per camera
        the translation (m and cm), rotation (axis, degrees) and the nominal and true poses.
        """
        v = self._active
        if v is None:
            return None
        info: dict = {"variation": v.to_dict(), "episode_seed": self._episode_seed}
        if v.distractors is not None:
            info["distractors"] = [dict(d) for d in getattr(self._env, "_uat_distractor_info", [])]
        if v.camera_shift is not None:
            info["cameras"] = {
                k: dict(v) for k, v in getattr(self._env, "_uat_camera_info", {}).items()
            }
        return info

    def _cloud_varies(self) -> bool:
        v = self._active
        return v is not None and (
            v.depth_noise is not None
            or (v.camera_shift is not None and not v.camera_shift.calibrated)
        )

    def _vary_cloud(self, xyz: torch.Tensor, valid: torch.Tensor):
        """Depth noise along each camera's rays, then (stale calibration) each camera's points
        expressed with its nominal pose instead of its true one (world frame, float32)."""
        v = self._active
        pts = xyz.numpy().astype(np.float64)
        keep = valid.numpy().copy()
        sizes = [c.width * c.height for c in self.cameras]
        if v.depth_noise is not None:
            origins = np.repeat(np.stack([p for p, _ in self._camera_poses]), sizes, axis=0)
            rng = variation_rng(self._episode_seed, SALTS["depth_noise"], self._keyframe)
            pts, keep = apply_depth_noise(pts, keep, origins, v.depth_noise, rng)
        if v.camera_shift is not None and not v.camera_shift.calibrated:
            start = 0
            for c, n, (p, q) in zip(self.cameras, sizes, self._camera_poses):
                nominal = self._env._uat_camera_info[c.name]["nominal_pose"]
                m = pose_matrix(nominal[:3], nominal[3:]) @ np.linalg.inv(pose_matrix(p, q))
                pts[start : start + n] = pts[start : start + n] @ m[:3, :3].T + m[:3, 3]
                start += n
        return torch.from_numpy(pts.astype(np.float32)), torch.from_numpy(keep)

    def _read_camera_poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The cameras' true world poses ``(p, q wxyz)``, in :attr:`cameras` order."""
        out = []
        for c in self.cameras:
            raw = self._env._sensors[c.name].camera.get_global_pose().raw_pose.reshape(-1)
            raw = raw.double().cpu().numpy()
            out.append((raw[:3], raw[3:]))
        return out

    def success(self) -> bool:
        """Whether the task is solved in the current state."""
        return bool(self._env.evaluate()["success"].reshape(-1)[0])

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed = None
        if tensordict is not None and "episode_seed" in tensordict.keys():
            seed = int(tensordict.get("episode_seed").reshape(-1)[0])
        if seed is None and self._seed_queue:
            seed = self._seed_queue.pop()
        if seed is None:
            seed = int(self._rng.integers(0, 2**31 - 1))
        self._video.finish()  # an episode cut short by a collector ends at the next reset
        self._episode_seed = seed
        # the task's hooks read the variation while the scene is rebuilt (and only then)
        self._env._uat_variation = self._active = self.variation
        with self._rendering(), CLOCK.stage("scene rebuild"):
            # Rebuilding the scene at every reset makes a seed reproduce its episode exactly. A
            # reused scene starts from the same state, but its episodes drift once an earlier
            # one ran in it (benchmarks/scene_reuse.py: greedy episodes differed on 2 of 8
            # StackCube seeds and 7 of 8 PullCubeTool seeds, ManiSkill 3.0.1).
            self._env.reset(seed=seed, options=dict(reconfigure=True))
        self._show_markers()
        # The scene (and its segmentation ids) is rebuilt at every reset: look them up once here.
        self._ground_ids = [
            i for i, a in self._env.segmentation_id_map.items() if getattr(a, "name", "") == _GROUND
        ]
        with CLOCK.stage("planner"):
            self._planner = self._make_planner()
        self._keyframe = 0
        self._camera_poses = self._read_camera_poses() if self._cloud_varies() else None
        phrasings = self.spec_task.instructions
        idx = (
            self.instruction_index if self.instruction_index is not None else seed % len(phrasings)
        )
        self._instruction = phrasings[idx]
        self._video.start(seed)
        out = self.observe()
        out.set("success", torch.tensor([self.success()]))
        out.set("planning_failed", torch.zeros(1, dtype=torch.bool))
        out.update(self.full_done_spec.zero())
        return out

    def check_action(self, action: torch.Tensor) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """Validate one action; returns ``(position, quaternion wxyz, gripper_open, ignore_collisions)``.

        Raises:
            ValueError: wrong shape, NaN/inf, a zero quaternion, or (``strict_quaternion``) one
                whose norm is not within 1e-2 of 1.
        """
        a = torch.as_tensor(action, dtype=torch.float64).reshape(-1)
        if a.numel() != ACTION_DIM:
            raise ValueError(
                f"a keyframe action has {ACTION_DIM} numbers (xyz, quaternion wxyz, gripper_open, "
                f"ignore_collisions), got shape {tuple(torch.as_tensor(action).shape)}"
            )
        if not torch.isfinite(a).all():
            raise ValueError(f"keyframe action contains NaN/inf: {a.tolist()}")
        q = a[3:7]
        norm = float(q.norm())
        if norm < 1e-6 or (self.strict_quaternion and abs(norm - 1.0) > 1e-2):
            raise ValueError(
                f"keyframe quaternion must be unit (wxyz), got norm {norm:.4f}: {q.tolist()}; "
                "normalise it (the decoder's euler->quaternion does)"
            )
        # Positions outside the scene box are clipped to it (documented, the voxel grid's extent).
        p = a[:3].clamp(self.workspace_low.double(), self.workspace_high.double())
        return p.numpy(), (q / norm).numpy(), bool(a[7] > 0.5), bool(a[8] > 0.5)

    def _collision_points(self) -> np.ndarray:
        """Scene obstacles for collision-aware planning: the last rendered cloud without the robot,
        the floor and the shown goal markers, and without points within 6 cm of the TCP (what the
        gripper holds or is about to grasp)."""
        xyz, seg, valid = self._last_cloud
        skip = set()
        for i, actor in self._env.segmentation_id_map.items():
            name = getattr(actor, "name", "")
            if (
                name in self.spec_task.show_to_cameras
                or name == _GROUND
                or name.startswith("panda_")
            ):
                skip.add(i)
        keep = valid.clone()
        for i in skip:
            keep &= seg != i
        pts = xyz[keep]
        tcp = self._tcp_pose()[:3]
        pts = pts[(pts - tcp).norm(dim=-1) > 0.06]
        return pts.numpy().astype(np.float64)

    def _move(self, p: np.ndarray, q: np.ndarray, ignore_collisions: bool) -> bool:
        import sapien

        planner = self._planner
        current = self._tcp_pose().double().numpy()
        angle = 2 * math.acos(min(1.0, abs(float(np.dot(current[3:], q)))))
        if np.linalg.norm(current[:3] - p) < 1e-3 and angle < math.radians(0.5):
            return True  # already there: a gripper-only keyframe
        planner.clear_collisions()
        if not ignore_collisions:
            pts = self._collision_points()
            if len(pts):
                planner.add_collision_pts(pts)
                planner.use_point_cloud = True
        pose = sapien.Pose(p=p.astype(np.float32), q=q.astype(np.float32))
        # RRTConnect and mplib's IK restarts sample: seeded per keyframe, an episode reproduces
        # whatever ran before it in this process
        seed_motion_planner(planning_seed(self._episode_seed, self._keyframe))
        with contextlib.redirect_stdout(io.StringIO()):  # the solver prints planner statuses
            with CLOCK.stage("screw"):
                res = _plan_and_run(
                    planner.move_to_pose_with_screw, planner.follow_path, pose, self.refine_steps
                )
            if isinstance(res, int) and res == -1:
                with CLOCK.stage("RRTConnect"):
                    res = _plan_and_run(
                        planner.move_to_pose_with_RRTConnect,
                        planner.follow_path,
                        pose,
                        self.refine_steps,
                    )
        return not (isinstance(res, int) and res == -1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        ask = tensordict.get(HELP_KEY, None)
        if ask is not None and bool(ask.any()):
            return self._hand_over()
        p, q, gripper_open, ignore_collisions = self.check_action(tensordict.get("action"))
        with self._quiet_steps(), CLOCK.stage("plan + execute"):
            reached = self._move(p, q, ignore_collisions)
            if reached:
                planner = self._planner
                if (planner.gripper_state > 0) != gripper_open:
                    with contextlib.redirect_stdout(io.StringIO()), CLOCK.stage("gripper"):
                        if gripper_open:
                            planner.open_gripper()
                        else:
                            planner.close_gripper(gripper_state=self.spec_task.gripper_closed)
        self._keyframe += 1
        with CLOCK.stage("success check"):
            success = self.success()
        out = self.observe()
        truncated = self._keyframe >= self.keyframe_budget and not success
        out.set("success", torch.tensor([success]))
        out.set("planning_failed", torch.tensor([not reached]))
        out.set("reward", torch.tensor([float(success)], dtype=torch.float32))
        out.set("terminated", torch.tensor([success]))
        out.set("truncated", torch.tensor([truncated]))
        out.set("done", torch.tensor([success or truncated]))
        self._video.frame()
        if success or truncated:
            self._video.finish()
        return out

    def _hand_over(self) -> TensorDictBase:
        """The policy asked for help: the episode ends here, nothing is executed (the scene, the
        keyframe counter and the success flag stay as they are)."""
        success = self.success()
        out = self.observe()
        out.set("success", torch.tensor([success]))
        out.set("planning_failed", torch.zeros(1, dtype=torch.bool))
        out.set("reward", torch.tensor([float(success)], dtype=torch.float32))
        out.set("terminated", torch.ones(1, dtype=torch.bool))
        out.set("truncated", torch.zeros(1, dtype=torch.bool))
        out.set("done", torch.ones(1, dtype=torch.bool))
        self._video.finish()
        return out

    def close(self, *, raise_if_closed: bool = True) -> None:
        env = getattr(self, "_env", None)
        video = getattr(self, "_video", None)
        if video is not None:
            video.finish()
        if env is not None:
            env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)


class _VideoRecorder:
    """Films chosen episodes of a keyframe env from ManiSkill's render camera into mp4 files.

    The motion planner steps the ManiSkill env directly, so the recorder wraps that env's
    ``step`` (once, at construction) to take a frame every ``every`` low-level steps.
    """

    def __init__(self, env, video_dir, seeds, every: int) -> None:
        self.env, self.every = env, max(1, int(every))
        self.dir = None if video_dir is None else Path(video_dir)
        self.seeds = {int(s) for s in seeds}
        self.frames: list[np.ndarray] | None = None
        self.seed = None
        self._steps = 0
        if self.dir is not None and self.seeds:
            inner = env._env.step

            def step(*args, **kwargs):
                out = inner(*args, **kwargs)
                self._steps += 1
                if self.frames is not None and self._steps % self.every == 0:
                    self.frame()
                return out

            env._env.step = step

    def start(self, seed: int) -> None:
        self.frames = [] if self.dir is not None and int(seed) in self.seeds else None
        self.seed, self._steps = int(seed), 0
        self.frame()

    def frame(self) -> None:
        if self.frames is not None:
            img = self.env._env.render_rgb_array()
            self.frames.append(np.asarray(img.reshape(img.shape[-3:]).cpu(), dtype=np.uint8))

    def finish(self) -> None:
        if not self.frames:
            self.frames = None
            return
        import imageio.v2 as imageio

        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / f"{self.env.spec_task.env_id}_{self.seed:08d}.mp4"
        tmp = path.with_name(f".{path.name}.tmp.mp4")
        imageio.mimsave(tmp, self.frames, fps=10, macro_block_size=1)
        os.replace(tmp, path)
        self.frames = None


def make_keyframe_env(task: str, **kwargs) -> ManiSkillKeyframeEnv:
    """Picklable factory for ``ParallelEnv`` / multi-process collectors:
    ``functools.partial(make_keyframe_env, "PickCube-v1")``. Sets torch to one thread first:
    torch's threads compete with the software renderer on small machines (measured on 2 cores:
    the renderer's point clouds slow down several-fold beside 2 busy torch threads)."""
    torch.set_num_threads(1)
    _die_with_parent()
    freeze_worker_heap()
    return ManiSkillKeyframeEnv(task, **kwargs)


def freeze_worker_heap(*, main_too: bool = False) -> None:
    """In a worker process: take everything imported so far out of the cyclic garbage
    collector's reach (``gc.freeze``), ManiSkill's task modules and motion planner included.

    ManiSkill rebuilds the scene at every reset and calls ``gc.collect()`` there; a full
    collection walks every object of the process (~527,000 once torch, torchrl and ManiSkill
    are imported): 239 ms of a 442 ms reset in a worker with the study's 8 task envs on the
    2-core CPU. Frozen, the same collection walks the ~11,000 objects made since (3.7 ms; the
    reset 244 ms, ``benchmarks/worker_reset.py``) and frees the same garbage: the old scenes are
    made after the freeze. A no-op in the main process unless ``main_too``
    (freezing there would keep a user's own garbage cycles alive), and once frozen.
    """
    import gc
    import multiprocessing

    if gc.get_freeze_count() or (multiprocessing.parent_process() is None and not main_too):
        return
    import mani_skill.envs  # noqa: F401  (registers every task: their modules, frozen too)
    from mani_skill.examples.motionplanning.panda import motionplanner  # noqa: F401

    gc.collect()
    gc.freeze()


def _die_with_parent() -> None:
    """In a worker process (a collector's, a manager's server): ask Linux to SIGKILL this
    process when its parent dies.

    A ``kill -9`` of an evaluation otherwise leaves its collector workers running on (two lived
    ~45 s at 85 % CPU here); with SIGTERM, busy workers still took over 10 s (torchrl's worker
    loop finishes its step first); SIGKILL ends them at once, and with them the last holders of
    multiprocessing's resource-tracker pipe, so the tracker ends too. A no-op where ``prctl``
    does not exist, and in the main process (it only matters in processes whose parent can
    vanish).
    """
    import multiprocessing

    if multiprocessing.parent_process() is None or not os.path.exists("/proc/self"):
        return
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
