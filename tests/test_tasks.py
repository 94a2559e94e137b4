"""The task registry: well-formed specs, importable experts, clear lookup errors (no simulation)."""

from __future__ import annotations

import importlib

import pytest

from uatorchrl.envs.tasks import DEFAULT_SCENE_BOUNDS, TASKS, TaskSpec, get_task, task_names


@pytest.fixture(params=sorted(TASKS))
def spec(request) -> TaskSpec:
    return TASKS[request.param]


def test_at_least_eight_tasks_keyed_by_env_id():
    assert len(TASKS) >= 8
    assert task_names() == tuple(TASKS)
    for name, spec in TASKS.items():
        assert spec.env_id == name
        assert get_task(name) is spec


def test_instructions(spec):
    assert len(spec.instructions) >= 2
    assert all(isinstance(s, str) and s.strip() for s in spec.instructions)
    assert len(set(spec.instructions)) == len(spec.instructions)


def test_scene_bounds_well_formed(spec):
    b = spec.scene_bounds
    assert len(b) == 6 and all(isinstance(v, float) for v in b)
    lo, hi = b[:3], b[3:]
    assert all(a < c for a, c in zip(lo, hi))
    # zmin slightly below the table top (z = 0), far above the ground (z ~ -0.92)
    assert -0.2 < lo[2] < 0.0
    # cube-ish: one voxel size fits every axis
    sides = [c - a for a, c in zip(lo, hi)]
    assert max(sides) / min(sides) < 1.01


def test_default_bounds_used_and_cubic():
    assert sum(s.scene_bounds == DEFAULT_SCENE_BOUNDS for s in TASKS.values()) >= 5


def test_budget_and_expert_stats(spec):
    assert isinstance(spec.keyframe_budget, int) and spec.keyframe_budget > 0
    if spec.expert_keyframes is not None:
        assert spec.keyframe_budget >= 2 * spec.expert_keyframes
    if spec.expert_success is not None:
        assert 0.0 <= spec.expert_success <= 1.0


def test_show_to_cameras_are_names(spec):
    assert isinstance(spec.show_to_cameras, tuple)
    assert all(isinstance(n, str) and n for n in spec.show_to_cameras)


def test_pick_cube_shows_its_goal():
    assert get_task("PickCube-v1").show_to_cameras == ("goal_site",)


def test_solution_importable(spec):
    module, _, func = spec.solution.partition(":")
    assert module and func
    solve = getattr(importlib.import_module(module), func)
    assert callable(solve)


def test_spec_is_frozen():
    with pytest.raises(AttributeError):
        get_task("PickCube-v1").keyframe_budget = 3  # type: ignore[misc]


def test_unknown_task_message_lists_known_tasks():
    with pytest.raises(KeyError) as err:
        get_task("NoSuchTask-v0")
    msg = str(err.value)
    assert "NoSuchTask-v0" in msg
    for name in task_names():
        assert name in msg
