"""Registry of ManiSkill3 tabletop tasks for the keyframe ("next best pose") environment.

Every task here needs no asset download and has an official ManiSkill motion-planning solution
(``mani_skill.examples.motionplanning.panda.solutions``; registry ``MP_SOLUTIONS`` in
``mani_skill/examples/motionplanning/panda/run.py``). A :class:`TaskSpec` holds what the keyframe
environment needs that ManiSkill does not provide: language instructions, the scene box a voxel
grid is laid over, the keyframe budget, the expert and the goal markers to show to the cameras.

How the values were measured (mani_skill 3.0.1, CPU sim, ``control_mode="pd_joint_pos"``,
``obs_mode="none"``, seeds 0-19, every ``reset`` with ``options=dict(reconfigure=True)`` so each
seed is reproducible):

* ``scene_bounds``: the solution was run with ``PandaArmMotionPlanningSolver`` replaced, in the
  solution module's namespace, by a subclass logging every executed (non ``dry_run``)
  ``move_to_pose_with_screw`` / ``move_to_pose_with_RRTConnect`` target ``pose.p``, plus the world
  AABBs of all task actors at reset and at the end. Each box contains all of them plus 5 cm
  (z from -0.05: the table top is z = 0). Boxes are cubes (one voxel size on every axis); the
  shared :data:`DEFAULT_SCENE_BOUNDS` is used where it fits.
* ``expert_success``: ``info["success"]`` of the last low-level step; ``expert_keyframes``: mean
  executed planner calls (moves + ``open_gripper``/``close_gripper`` calls; dry runs excluded).
* ``show_to_cameras``: from each task's ``_load_scene`` and a CPU point-cloud render
  (``obs_mode="pointcloud", render_backend="cpu"``): only PickCube hides a marker
  (``goal_site``); every other goal (targets, bin, receptacle, box with hole) is visible.

Showing a hidden marker (verified by rendering). ``BaseEnv._get_obs_sensor_data`` calls
``hide_visual()`` on every object in ``env.unwrapped._hidden_objects`` before each render, and a
reconfigure (first reset, ``reset(options=dict(reconfigure=True))``, every reset of
PegInsertionSide) rebuilds the actors and the list. Two recipes work:

1. after every reset that may have reconfigured::

       u = env.unwrapped
       for obj in list(u._hidden_objects):
           if obj.name in spec.show_to_cameras:
               u._hidden_objects.remove(obj)
               obj.show_visual()   # needed: the actor is already hidden (hidden=True)

   ``show_visual()`` alone is undone by the next observation; ``remove`` alone leaves it hidden.
   It stays visible over steps and resets without reconfigure.
2. in a task subclass, once for all reconfigures::

       def _after_reconfigure(self, options):
           base._after_reconfigure(self, options)
           self._hidden_objects = [o for o in self._hidden_objects if o.name not in shown]

Cameras. ``gym.make(..., sensor_configs=...)`` can only edit existing cameras, not add any; a
subclass can replace them: ``cls = mani_skill.utils.registration.REGISTERED_ENVS[env_id].cls``,
``type(name, (cls,), {"_default_sensor_configs": property(lambda self: [CameraConfig(...), ...])})``,
instantiated with the same kwargs as ``gym.make`` (no TimeLimit wrapper then; or register it with
``register_env(new_id, max_episode_steps=...)(subclass)`` and ``gym.make(new_id)``). The cameras'
points are concatenated, in ``env.unwrapped._sensors`` order, into one ``pointcloud`` obs. Tasks
using ``panda_wristcam`` (StackCube, PlugCharger, StackPyramid, PegInsertionSide) add the robot's
``hand_camera``; pop it from ``self._sensors`` in an overridden ``_setup_sensors`` to drop it.

Examples:
    >>> from uatorchrl.envs.tasks import get_task, task_names
    >>> spec = get_task("PickCube-v1")
    >>> spec.show_to_cameras
    ('goal_site',)
    >>> lo, hi = spec.scene_bounds[:3], spec.scene_bounds[3:]
    >>> all(a < b for a, b in zip(lo, hi)), len(task_names()) >= 8
    (True, True)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

_SOLUTIONS = "mani_skill.examples.motionplanning.panda.solutions"

_Bounds = tuple[float, float, float, float, float, float]

DEFAULT_SCENE_BOUNDS: _Bounds = (-0.35, -0.35, -0.05, 0.35, 0.35, 0.65)
"""Shared scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` (world frame, metres): a 0.7 m cube
over the table centre, from 5 cm below the table top (z = 0)."""

DEFAULT_KEYFRAME_BUDGET = 25
"""PerAct's episode length in keyframes; at least twice every expert's longest episode here
(StackPyramid: 12 planner calls)."""


@dataclass(frozen=True)
class TaskSpec:
    """One ManiSkill3 task as the keyframe environment sees it.

    Args:
        env_id: ManiSkill3 environment id, e.g. ``"PickCube-v1"``.
        instructions: at least two natural-language phrasings of the task (RLBench style); the
            colours and object names are those the task really renders.
        scene_bounds: ``(xmin, ymin, zmin, xmax, ymax, zmax)`` of the box the voxel grid covers
            (world frame, metres).
        keyframe_budget: the episode ends (truncated) after this many keyframes.
        solution: ``"module.path:function"`` of ManiSkill's motion-planning solution,
            ``solve(env, seed=None, debug=False, vis=False)``.
        show_to_cameras: names of actors the task hides from its cameras although success
            depends on them (goal markers); the environment must show them.
        expert_success: fraction of seeds 0-19 the solution solves (documentation only).
        expert_keyframes: mean number of planner calls (moves + gripper open/close calls) of the
            solution over seeds 0-19.
        notes: anything else worth knowing about the task.
    """

    env_id: str
    instructions: tuple[str, ...]
    scene_bounds: tuple[float, float, float, float, float, float]
    keyframe_budget: int
    solution: str
    show_to_cameras: tuple[str, ...] = ()
    expert_success: float | None = None
    expert_keyframes: float | None = None
    notes: str = ""
    refine_steps: int = 0
    """Extra low-level steps holding the last waypoint of each plan. The solutions use 0 except
    PlugCharger's pre-insertion move (5); replaying PlaceSphere's expert succeeds 9/9 with 0 and
    3/9 with 5, PlugCharger's 8/12 with 5 and 4/12 with 0."""
    gripper_closed: float = -1.0
    """The gripper command "closed" means for this task (the Panda solver's CLOSED is -1;
    LiftPegUpright's expert closes to -0.6 so the peg can pivot in the grasp when turned)."""


_SPECS: tuple[TaskSpec, ...] = (
    TaskSpec(
        env_id="PickCube-v1",
        # pick_cube.py: cube color [1, 0, 0, 1] (red); goal_site sphere color [0, 1, 0, 1] (green).
        instructions=(
            "pick up the red cube and move it to the green target",
            "grasp the red block and bring it to the green sphere",
            "lift the red cube to the green goal position",
        ),
        # measured, seeds 0-19 + 5 cm: x [-0.17, 0.17], y [-0.18, 0.17], z <= 0.39 (goal_site up to z 0.34).
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        # 2x the expert's 4 calls would do; PerAct's 25 kept for a uniform suite.
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.pick_cube:solve",
        # pick_cube.py _load_scene: self._hidden_objects.append(self.goal_site); render-verified.
        show_to_cameras=("goal_site",),
        # measured: 20/20, 3 moves + 1 gripper call, 0.50 s/episode.
        expert_success=1.0,
        expert_keyframes=4.0,
        notes=(
            "goal_site (green sphere, radius 0.025, no collision) floats in the air and is hidden "
            "from the cameras by the task: without showing it the goal is invisible. Success also "
            "needs the robot static (qvel <= 0.2)."
        ),
    ),
    TaskSpec(
        env_id="PushCube-v1",
        # push_cube.py: cube color (12, 42, 160) (blue); goal_region is a red/white target disc.
        instructions=(
            "push the blue cube onto the red and white target",
            "slide the blue block forward until it is on the target",
            "push the blue cube away from the robot onto the red target",
        ),
        # measured + 5 cm: x [-0.20, 0.34], y [-0.17, 0.14]; the target disc (radius 0.1) reaches
        # x 0.40, so the box is shifted to +x: x [-0.30, 0.45] (0.75 m cube).
        scene_bounds=(-0.30, -0.375, -0.05, 0.45, 0.375, 0.70),
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.push_cube:solve",
        # goal_region is not hidden (the append is commented out in push_cube.py); render-verified.
        show_to_cameras=(),
        # measured: 19/20 (seed 9: screw plan failed), 2 moves + 1 gripper call, 0.30 s/episode.
        expert_success=0.95,
        expert_keyframes=3.0,
        notes="The target disc is 1e-5 m thick at z = 1e-3 and renders (~100 points per camera).",
    ),
    TaskSpec(
        env_id="PullCube-v1",
        # pull_cube.py: cube color (12, 42, 160) (blue); goal_region red/white target behind it.
        instructions=(
            "pull the blue cube back onto the red and white target",
            "drag the blue block towards the robot onto the target",
            "pull the blue cube onto the red target",
        ),
        # measured + 5 cm: x [-0.35, 0.19], y [-0.17, 0.14]; the disc reaches x -0.40, so the box
        # is shifted to -x: x [-0.45, 0.30] (0.75 m cube).
        scene_bounds=(-0.45, -0.375, -0.05, 0.30, 0.375, 0.70),
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.pull_cube:solve",
        # pull_cube.py hides nothing; render-verified.
        show_to_cameras=(),
        # measured: 20/20, 2 moves + 1 gripper call, 0.36 s/episode.
        expert_success=1.0,
        expert_keyframes=3.0,
        notes="The goal is the red/white disc on the robot's side of the cube.",
    ),
    TaskSpec(
        env_id="StackCube-v1",
        # stack_cube.py: cubeA color [1, 0, 0, 1] (red) goes onto cubeB color [0, 1, 0, 1] (green).
        instructions=(
            "stack the red cube on top of the green cube",
            "put the red block on the green block",
            "place the red cube onto the green one",
        ),
        # measured + 5 cm: x [-0.26, 0.25], y [-0.34, 0.21], z <= 0.17 (cube centres can reach |y| 0.30).
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.stack_cube:solve",
        # stack_cube.py hides nothing; render-verified.
        show_to_cameras=(),
        # measured: 20/20, 4 moves + 2 gripper calls (+1 dry run), 0.51 s/episode.
        expert_success=1.0,
        expert_keyframes=6.0,
        notes="Robot panda_wristcam: the default sensors include its hand_camera.",
    ),
    TaskSpec(
        env_id="LiftPegUpright-v1",
        # lift_peg_upright.py: build_twocolor_peg halves (176, 14, 14) (red) and (12, 42, 160) (blue).
        instructions=(
            "lift the peg and stand it upright on the table",
            "stand the red and blue peg up on its end",
            "pick up the lying peg and place it upright",
        ),
        # measured + 5 cm: x [-0.27, 0.26], y [-0.18, 0.14], z <= 0.40.
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.lift_peg_upright:solve",
        # lift_peg_upright.py hides nothing (no goal marker exists); render-verified.
        show_to_cameras=(),
        # measured: 19/20 (seed 19: screw plan failed), 4.95 moves + 1.95 gripper calls, 0.84 s/episode.
        expert_success=0.95,
        expert_keyframes=6.9,
        notes=(
            "No goal marker: success is the peg upright (|euler z| within 0.08 rad of pi/2) and "
            "resting on the table (z within 5 mm of its half length). The solution opens the "
            "gripper after planner.close()."
        ),
        # lift_peg_upright.py: close_gripper(gripper_state=-0.6); a full close (-1) holds the peg
        # rigidly and replaying its keyframes then fails 19/19 (recipes/check_faithfulness.py).
        gripper_closed=-0.6,
    ),
    TaskSpec(
        env_id="PlaceSphere-v1",
        # place_sphere.py: sphere color (12, 42, 160) (blue); bin has the default (light grey) material.
        instructions=(
            "place the blue ball into the bin",
            "put the blue sphere in the small grey container",
            "pick up the blue ball and drop it in the bin",
        ),
        # measured + 5 cm: x [-0.17, 0.17], y [-0.17, 0.14], z <= 0.17.
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.place_sphere:solve",
        # place_sphere.py hides nothing; the bin is the goal and renders; render-verified.
        show_to_cameras=(),
        # measured: 9/20, 4 moves + 2 gripper calls (+1 dry run), 0.55 s/episode.
        expert_success=0.45,
        expert_keyframes=6.0,
        notes=(
            "Weak expert (45 %; 8/20 with resets that do not reconfigure): success needs the "
            "released sphere within 5 mm (xy) of the bin centre and static; no planning fails."
        ),
    ),
    TaskSpec(
        env_id="PlugCharger-v1",
        # plug_charger.py: charger and receptacle base colour [1, 1, 1, 1] (white), hole visuals #DBB539 (gold).
        instructions=(
            "plug the charger into the socket",
            "insert the white charger into the receptacle on the table",
            "pick up the charger and push its prongs into the socket",
        ),
        # measured + 5 cm: x [-0.19, 0.16], y [-0.26, 0.25], z <= 0.25.
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.plug_charger:solve",
        # plug_charger.py hides nothing; the receptacle renders; render-verified.
        show_to_cameras=(),
        # measured: 12/20, 5 moves + 1 gripper call, 0.53 s/episode.
        expert_success=0.6,
        expert_keyframes=6.0,
        notes=(
            "Weak expert (60 %): success needs the charger within 5 mm and 0.2 rad of the goal "
            "pose. The receptacle is kinematic, centred at z = 0.1. The solution moves to the "
            "pre-insert pose twice (the second with 5 refine steps). Robot panda_wristcam."
        ),
        refine_steps=5,  # as the solution's pre-insertion move; see TaskSpec.refine_steps
    ),
    TaskSpec(
        env_id="PullCubeTool-v1",
        # pull_cube_tool.py: L-shaped tool colour [1, 0, 0, 1] (red); cube (12, 42, 160) (blue).
        instructions=(
            "use the red hook to pull the blue cube towards the robot",
            "grab the red L-shaped tool and drag the blue cube closer",
            "pick up the red tool and use it to pull the blue block back",
        ),
        # measured + 5 cm: x [-0.42, 0.39], y [-0.38, 0.08], z <= 0.43: needs a larger box
        # (0.85 m cube).
        scene_bounds=(-0.45, -0.45, -0.05, 0.40, 0.40, 0.80),
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.pull_cube_tool:solve",
        # pull_cube_tool.py hides nothing (no goal marker exists); render-verified.
        show_to_cameras=(),
        # measured: 16/20 (seeds 8, 11, 13, 16: screw plan failed), 5.9 moves + 1 gripper call, 1.11 s/episode.
        expert_success=0.8,
        expert_keyframes=6.9,
        notes=(
            "No goal marker: success is the cube within 0.6 m (xy) of the robot base (x < -0.015 "
            "at y = 0), a threshold a vision policy cannot see."
        ),
    ),
    TaskSpec(
        env_id="StackPyramid-v1",
        # stack_pyramid.py: cubeA [1, 0, 0, 1] (red), cubeB [0, 1, 0, 1] (green), cubeC [0, 0, 1, 1] (blue).
        instructions=(
            "stack the blue cube on top of the red and green cubes",
            "put the red cube next to the green cube and the blue cube on top of both",
            "build a pyramid: red and green cubes side by side, the blue cube on top",
        ),
        # measured + 5 cm: x [-0.18, 0.20], y [-0.28, 0.26], z <= 0.21.
        scene_bounds=DEFAULT_SCENE_BOUNDS,
        # the expert's longest episode is 12 calls: 25 >= 2x.
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.stack_pyramid:solve",
        # stack_pyramid.py hides nothing; render-verified.
        show_to_cameras=(),
        # measured: 17/20, 6.7 moves + 4.7 gripper calls (+1 dry run), 1.17 s/episode.
        expert_success=0.85,
        expert_keyframes=11.4,
        notes=(
            "Success: red next to green (xy within 0.061 m) and blue on top of both. The expert "
            "moves the red cube only when it is > 7 cm from the green one (6 or 12 calls); it "
            "closes the gripper before the first reach and pushes the red cube with closed "
            "fingers (its second close is a no-op). Robot panda_wristcam."
        ),
    ),
    TaskSpec(
        env_id="PegInsertionSide-v1",
        # peg_insertion_side.py: peg head #EC7357 (orange), tail #EDF6F9 (white), box #FFD289 (light orange).
        instructions=(
            "insert the orange end of the peg into the hole in the box",
            "pick up the orange and white peg and push it sideways into the box's hole",
            "put the peg into the hole of the box, orange end first",
        ),
        # measured + 5 cm: x [-0.26, 0.21], y [-0.44, 0.61], z <= 0.30 (the box sits at y 0.2-0.4):
        # a 1.1 m cube (11 mm voxels at 100^3).
        scene_bounds=(-0.55, -0.45, -0.05, 0.55, 0.65, 1.05),
        keyframe_budget=DEFAULT_KEYFRAME_BUDGET,
        solution=f"{_SOLUTIONS}.peg_insertion_side:solve",
        # peg_insertion_side.py hides nothing; the box renders; render-verified.
        show_to_cameras=(),
        # measured: 13/20, 7 moves + 1 gripper call, 1.38 s/episode.
        expert_success=0.65,
        expert_keyframes=8.0,
        notes=(
            "Weak expert (65 %): 3 mm clearance. reconfiguration_freq=1: peg and box sizes are "
            "re-sampled and the scene rebuilt at every reset. The box colour is close to the "
            "table's wood colour. Robot panda_wristcam."
        ),
    ),
)

TASKS: dict[str, TaskSpec] = {spec.env_id: spec for spec in _SPECS}
"""All registered tasks, keyed by ManiSkill env id."""


def task_names() -> tuple[str, ...]:
    """The registered task names (ManiSkill env ids), in registry order.

    Returns:
        The keys of :data:`TASKS`.
    """
    return tuple(TASKS)


def resolve_tasks(tasks) -> list[str]:
    """``["all"]`` -> every registered task; otherwise the names, checked against the registry.

    Raises:
        ConfigError: an unknown name (the message lists the known ones).

    Examples:
        >>> resolve_tasks(["PickCube-v1"])
        ['PickCube-v1']
        >>> len(resolve_tasks(["all"])) == len(task_names())
        True
    """
    from uatorchrl.errors import ConfigError

    known = list(TASKS)
    if list(tasks) == ["all"]:
        return known
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        raise ConfigError(f"unknown task(s) {bad}; the tasks are {known} (or tasks=[all])")
    return list(tasks)


def keyframe_cut(max_keyframes: int | Mapping[str, int] | None, task: str) -> int | None:
    """The keyframes after which an evaluation cuts ``task``'s episodes (``None``: its budget).

    ``max_keyframes`` is one number for every task, or ``{task: number}`` (a task it does not
    name runs to its budget). Cutting does not change the env: its budget (and the proprio
    time feature computed from it, which the policy was trained with) stays the task's.

    Raises:
        ValueError: a cut below 1.

    Examples:
        >>> keyframe_cut(10, "PickCube-v1"), keyframe_cut({"PickCube-v1": 6}, "PushCube-v1")
        (10, None)
    """
    cut = max_keyframes.get(task) if isinstance(max_keyframes, Mapping) else max_keyframes
    if cut is not None and int(cut) < 1:
        raise ValueError(f"max_keyframes must be >= 1 or None, got {cut!r} for {task}")
    return None if cut is None else int(cut)


def keyframe_cuts(
    max_keyframes: int | None, per_task: Mapping[str, int] | None, tasks: Sequence[str]
) -> dict[str, int | None]:
    """Each task's cut: ``per_task`` where it names the task, else ``max_keyframes``
    (``None``: the task's budget).

    Examples:
        >>> keyframe_cuts(10, {"PickCube-v1": 6}, ["PickCube-v1", "StackCube-v1"])
        {'PickCube-v1': 6, 'StackCube-v1': 10}
    """
    per_task = per_task or {}
    return {t: per_task.get(t, max_keyframes) for t in tasks}


def demo_cuts(manifest: Mapping) -> dict[str, int]:
    """The studies' per-task cuts: twice each task's longest kept train demo, in keyframes
    (``manifest``: a demo manifest's content, ``{"tasks": {task: {"splits": {"train": {"kept":
    {seed: {"keyframes": n, ...}}}}}}}``), as ``scripts/run_study.sh`` computes them.

    Examples:
        >>> kept = {"0": {"keyframes": 3}, "1": {"keyframes": 4}}
        >>> demo_cuts({"tasks": {"StackCube-v1": {"splits": {"train": {"kept": kept}}}}})
        {'StackCube-v1': 8}
    """
    return {
        t: 2 * max(e["keyframes"] for e in v["splits"]["train"]["kept"].values())
        for t, v in sorted(manifest["tasks"].items())
    }


def check_keyframe_cuts(cuts: Mapping[str, int], key: str = "max_keyframes_per_task") -> dict:
    """``{task: cut}`` as a config gives it, checked: known tasks, cuts >= 1.

    Raises:
        ConfigError: an unknown task or a cut below 1 (the message names ``key``).
    """
    from uatorchrl.errors import ConfigError

    bad = {t: c for t, c in cuts.items() if t not in TASKS or int(c) < 1}
    if bad:
        raise ConfigError(
            f"{key}: {bad} are not registered tasks with cuts >= 1; the tasks are {list(TASKS)}"
        )
    return {t: int(c) for t, c in cuts.items()}


def get_task(name: str) -> TaskSpec:
    """Look a task up by its ManiSkill env id.

    Args:
        name: a ManiSkill env id, e.g. ``"PickCube-v1"``.

    Returns:
        The task's :class:`TaskSpec`.

    Raises:
        KeyError: ``name`` is not registered; the message lists the known tasks.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}") from None
