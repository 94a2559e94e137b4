"""ManiSkillKeyframeEnv on real ManiSkill3 simulation with CPU rendering."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from uatorchrl.data.recorder import record_expert_episode, replay_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv, make_keyframe_env

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    torch.set_num_threads(1)
    e = ManiSkillKeyframeEnv("PickCube-v1", seed=0)
    yield e
    e.close()


def _reset(env, seed):
    return env.reset(TensorDict(episode_seed=torch.tensor([seed])))


def _stay(td, gripper_open=1.0, ignore_collisions=1.0):
    """An action that keeps the TCP where it is."""
    return torch.cat(
        [td["observation", "tcp_pose"], torch.tensor([gripper_open, ignore_collisions])]
    )


def test_check_env_specs(env):
    check_env_specs(env, seed=0)


def test_observation_content(env):
    td = _reset(env, 3)
    pc = td["observation", "point_cloud"]
    n = sum(c.width * c.height for c in env.cameras)
    assert pc["xyz"].shape == (n, 3) and pc["rgb"].dtype == torch.uint8
    valid = pc["valid"]
    assert 0.5 * n < int(valid.sum()) < n  # the floor and misses are dropped
    assert torch.all(pc["xyz"][~valid] == 0)
    # world frame: the table top is z = 0, nothing valid far below it (the ground is dropped)
    assert float(pc["xyz"][valid][:, 2].min()) > -0.1
    gripper_open, f1, f2, time = td["observation", "proprio"].tolist()
    assert gripper_open == 1.0 and time == 1.0 and f1 > 0.03 and f2 > 0.03
    assert td["task"] == "PickCube-v1"
    assert td["language_instruction"] in env.spec_task.instructions
    assert int(td["episode_seed"]) == 3


def test_goal_marker_is_visible(env):
    """PickCube hides its goal from cameras; the env shows it (success depends on it)."""
    _reset(env, 5)
    _, seg, valid = env._last_cloud
    names = {i: getattr(a, "name", "") for i, a in env.unwrapped.segmentation_id_map.items()}
    seen = {names.get(int(i)) for i in torch.unique(seg[valid])}
    assert "goal_site" in seen and "cube" in seen and "ground" not in seen


def test_seeded_reset_reproduces_the_episode(env):
    a = _reset(env, 11)
    _reset(env, 12)
    b = _reset(env, 11)
    other = ManiSkillKeyframeEnv("PickCube-v1")
    c = _reset(other, 11)
    other.close()
    for x in (b, c):
        assert torch.equal(
            a["observation", "point_cloud", "xyz"], x["observation", "point_cloud", "xyz"]
        )
        assert torch.equal(a["observation", "tcp_pose"], x["observation", "tcp_pose"])
    assert not torch.equal(
        a["observation", "point_cloud", "xyz"], _reset(env, 12)["observation", "point_cloud", "xyz"]
    )


def test_pictures_without_sapien_s_brdf_table_are_sapien_s(env, monkeypatch):
    # The stand-in table is read only against a black environment map: the pictures must be
    # the ones SAPIEN's own table gives (computed here at the first camera that lacks one).
    from uatorchrl.envs import keyframe_env as ke

    monkeypatch.setattr(ke, "_STANDIN_BRDF_LUT", False)
    sapiens = ManiSkillKeyframeEnv("PickCube-v1", seed=0)
    try:
        for seed in (3, 11):
            mine, theirs = _reset(env, seed), _reset(sapiens, seed)
            for key in ("rgb", "xyz", "valid"):
                assert torch.equal(
                    mine["observation", "point_cloud", key],
                    theirs["observation", "point_cloud", key],
                )
            assert mine["observation", "point_cloud", "rgb"].float().std() > 0.05
    finally:
        sapiens.close()


def test_a_scene_with_an_environment_map_keeps_sapien_s_brdf_table(env, tmp_path):
    import imageio.v3 as iio
    import numpy as np
    import sapien

    from uatorchrl.envs.keyframe_env import _environment_is_black

    task = env.unwrapped
    assert _environment_is_black(task)
    faces = []
    for i in range(6):
        faces.append(str(tmp_path / f"face{i}.png"))
        iio.imwrite(faces[-1], np.full((4, 4, 3), 200, np.uint8))
    render_system = task.scene.sub_scenes[0].render_system
    render_system.set_cubemap(sapien.render.RenderCubemap(*faces))
    try:
        assert not _environment_is_black(task)
    finally:
        render_system.set_cubemap(None)
    assert _environment_is_black(task)


def test_set_seed_draws_reproducible_episode_seeds(env):
    env.set_seed(7)
    s1 = [int(env.reset()["episode_seed"]) for _ in range(2)]
    env.set_seed(7)
    s2 = [int(env.reset()["episode_seed"]) for _ in range(2)]
    assert s1 == s2 and s1[0] != s1[1]


@pytest.mark.parametrize(
    "task, seed",
    [
        ("PickCube-v1", 0),
        ("PickCube-v1", 1),
        ("PushCube-v1", 0),
        ("PushCube-v1", 1),
        ("LiftPegUpright-v1", 0),  # closes to the task's -0.6, not -1 (TaskSpec.gripper_closed)
    ],
)
def test_expert_replay_succeeds(env, task, seed):
    e = env if task == "PickCube-v1" else ManiSkillKeyframeEnv(task)
    try:
        ep = record_expert_episode(e, seed)
        assert ep.success, f"the {task} expert failed on seed {seed}"
        actions = torch.stack([k["action"] for k in ep.keyframes])
        rollout = replay_episode(e, seed, actions)
        assert bool(rollout[-1]["next", "success"])
        assert not rollout["next", "planning_failed"].any()
        # the reward is the success flag; ManiSkill's own is never computed (a dense reward at
        # every simulation step of a path costs up to 1.6x per keyframe: benchmarks/keyframe_step.py)
        assert e._env.unwrapped.reward_mode == "none"
        assert torch.equal(rollout["next", "reward"], rollout["next", "success"].float())
        # the recorded observation before keyframe 0 is what reset returns
        first = _reset(e, seed)
        assert torch.equal(
            ep.keyframes[0]["observation", "tcp_pose"], first["observation", "tcp_pose"]
        )
    finally:
        if e is not env:
            e.close()


def test_planning_failure_is_a_failed_keyframe(env):
    td = _reset(env, 0)
    before = td["observation", "tcp_pose"].clone()
    # inside the table with collision-aware planning: no plan exists
    action = torch.tensor([0.05, 0.0, -0.04, *before[3:].tolist(), 1.0, 0.0])
    out = env.step(td.set("action", action))["next"]
    assert bool(out["planning_failed"]) and not bool(out["success"])
    assert torch.allclose(out["observation", "tcp_pose"], before, atol=1e-3)
    assert int(out["keyframe"]) == 1 and not bool(out["done"])


def _untimeable(*args, **kwargs):
    # what mplib 0.1.1's Planner.TOPP raises for a path without a feasible timing
    raise RuntimeError("Fail to parameterize path")


def test_a_plan_of_zero_waypoints_is_reached_without_running_it(env, monkeypatch):
    """mplib can report Success with an empty path when the goal is within its resolution of
    the arm; ManiSkill's follow_path would then raise UnboundLocalError in the worker (it steps
    zero times). The keyframe counts as reached, nothing is executed, RRTConnect is not tried."""
    import numpy as np

    td = _reset(env, 0)
    before = td["observation", "tcp_pose"].clone()
    planner = env._planner
    calls = []

    follow = planner.follow_path  # ManiSkill's own: it raises on an empty path

    def screw(pose, dry_run=False, refine_steps=0):  # as ManiSkill's, with mplib's empty plan
        calls.append(("screw", dry_run))
        plan = {"status": "Success", "position": np.zeros((0, 7)), "velocity": np.zeros((0, 7))}
        return plan if dry_run else planner.follow_path(plan, refine_steps=refine_steps)

    def follow_path(*args, **kwargs):
        calls.append("follow_path")
        return follow(*args, **kwargs)

    def rrt(*args, **kwargs):
        calls.append("rrt")
        raise AssertionError("not to be called")

    monkeypatch.setattr(planner, "move_to_pose_with_screw", screw)
    monkeypatch.setattr(planner, "move_to_pose_with_RRTConnect", rrt)
    monkeypatch.setattr(planner, "follow_path", follow_path)
    action = _stay(td)
    action[:3] += torch.tensor([0.0, 0.0, 0.002])  # 2 mm: past the env's own "already there"
    out = env.step(td.set("action", action))["next"]
    assert calls == [("screw", True)]
    assert not bool(out["planning_failed"]) and int(out["keyframe"]) == 1
    assert float((out["observation", "tcp_pose"][:3] - before[:3]).norm()) < 1e-3  # not moved


@pytest.mark.parametrize("rrt_too", [False, True])
def test_an_untimeable_plan_is_a_planning_failure_not_a_crash(env, monkeypatch, rrt_too):
    """A screw plan mplib cannot time falls back to RRTConnect like a screw plan that fails;
    when that cannot be timed either, the keyframe is a failed one (nothing moved)."""
    td = _reset(env, 0)
    before = td["observation", "tcp_pose"].clone()
    planner = env._planner
    calls = []
    rrt = planner.move_to_pose_with_RRTConnect

    def screw(*args, **kwargs):
        calls.append("screw")
        _untimeable()

    def fallback(*args, **kwargs):
        calls.append("rrt")
        return _untimeable() if rrt_too else rrt(*args, **kwargs)

    monkeypatch.setattr(planner, "move_to_pose_with_screw", screw)
    monkeypatch.setattr(planner, "move_to_pose_with_RRTConnect", fallback)
    action = _stay(td)
    action[:3] += torch.tensor([0.0, 0.0, 0.05])  # 5 cm up: free space
    out = env.step(td.set("action", action))["next"]
    assert calls == ["screw", "rrt"]
    assert bool(out["planning_failed"]) == rrt_too
    moved = (out["observation", "tcp_pose"][:3] - before[:3]).norm()
    if rrt_too:
        assert float(moved) < 1e-3  # nothing executed
    else:
        assert abs(float(moved) - 0.05) < 5e-3  # RRTConnect took it there
    assert int(out["keyframe"]) == 1


def test_other_planner_errors_propagate(env, monkeypatch):
    td = _reset(env, 0)

    def broken(*args, **kwargs):
        raise RuntimeError("something else")

    monkeypatch.setattr(env._planner, "move_to_pose_with_screw", broken)
    action = _stay(td)
    action[:3] += torch.tensor([0.0, 0.0, 0.05])
    with pytest.raises(RuntimeError, match="something else"):
        env.step(td.set("action", action))


def test_budget_truncates(env):
    short = ManiSkillKeyframeEnv("PickCube-v1", keyframe_budget=2)
    td = _reset(short, 0)
    for k in range(2):
        td = short.step(td.set("action", _stay(td)))
        assert bool(td["next", "done"]) == (k == 1)
        assert bool(td["next", "truncated"]) == (k == 1)
        td = td["next"]
    assert td["observation", "proprio"][-1] == -1.0  # time runs from 1 to -1 over the budget
    short.close()


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.full((9,), float("nan")), "NaN"),
        (torch.tensor([0.0, 0.0, 0.1, 0, 0, 0, 0, 1, 1]), "quaternion"),
        (torch.zeros(7), "9 numbers"),
    ],
)
def test_bad_actions(env, action, match):
    td = _reset(env, 0)
    with pytest.raises(ValueError, match=match):
        if action.shape == (9,):
            env.step(td.set("action", action))
        else:
            env.check_action(action)


def test_non_unit_quaternion_is_normalised_or_rejected(env):
    p, q, _, _ = env.check_action(torch.tensor([0.0, 0.0, 0.1, 0.0, 2.0, 0.0, 0.0, 1, 1]))
    assert q.tolist() == [0.0, 1.0, 0.0, 0.0]
    strict = ManiSkillKeyframeEnv.__new__(ManiSkillKeyframeEnv)
    strict.strict_quaternion, strict.workspace_low, strict.workspace_high = (
        True,
        env.workspace_low,
        env.workspace_high,
    )
    with pytest.raises(ValueError, match="must be unit"):
        strict.check_action(torch.tensor([0.0, 0.0, 0.1, 0.0, 2.0, 0.0, 0.0, 1, 1]))
    # positions outside the scene box are clipped to it
    p, _, _, _ = env.check_action(torch.tensor([9.0, -9.0, 0.1, 0, 1, 0, 0, 1, 1]))
    assert p[0] == float(env.workspace_high[0]) and p[1] == float(env.workspace_low[1])


def test_errors_at_construction():
    with pytest.raises(KeyError, match="PickCube-v1"):
        ManiSkillKeyframeEnv("NoSuchTask-v9")
    with pytest.raises(ValueError, match="at least one camera"):
        ManiSkillKeyframeEnv("PickCube-v1", cameras=())


@pytest.mark.workers
def test_parallel_env_runs_one_episode():
    penv = ParallelEnv(2, functools.partial(make_keyframe_env, "PickCube-v1", keyframe_budget=2))
    try:
        stay = TensorDictModule(
            lambda tcp: torch.cat([tcp, torch.ones(*tcp.shape[:-1], 2)], -1),
            in_keys=[("observation", "tcp_pose")],
            out_keys=["action"],
        )
        penv.set_seed(0)
        rollout = penv.rollout(5, stay, break_when_any_done=True)
        assert rollout.batch_size[0] == 2 and rollout.shape[1] == 2
        assert rollout["next", "done"][:, -1].all()
        seeds = rollout["episode_seed"][:, 0, 0]
        assert seeds[0] != seeds[1]
    finally:
        penv.close()


def _frozen_in_a_worker(_) -> tuple[int, int, int]:
    import gc

    from uatorchrl.envs.keyframe_env import freeze_worker_heap

    before = len(gc.get_objects())
    freeze_worker_heap()
    return before, gc.get_freeze_count(), len(gc.get_objects())


def test_worker_heap_is_frozen_in_workers_only():
    # The main process (here: the test process) keeps its garbage collector as it is ...
    import gc
    import multiprocessing

    from uatorchrl.envs.keyframe_env import freeze_worker_heap

    assert multiprocessing.parent_process() is None
    freeze_worker_heap()
    assert gc.get_freeze_count() == 0
    # ... a worker moves its imports (ManiSkill's task modules included) out of the collector's
    # walks, so the gc.collect() of every scene rebuild walks a few thousand objects
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        before, frozen, after = pool.map(_frozen_in_a_worker, [0])[0]
    assert frozen > before  # ManiSkill's modules were imported, then frozen
    assert after < 0.05 * frozen
