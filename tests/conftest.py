"""Shared test set-up: simulation fixtures and the ``sim`` marker.

Every test that builds a ManiSkill env (directly or through a fixture below) is marked ``sim``,
so ``pytest -m "not sim"`` runs the fast numerical suite alone (about a minute on 2 cores).
Tests that build an env inside their body carry ``@pytest.mark.sim`` themselves; tests that get
one through a fixture are marked here, from :data:`SIM_FIXTURES`.
"""

from __future__ import annotations

import os
from collections import Counter

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two pytest processes on the two cores: one torch thread each (and in the
    # command-line processes they start), not two each on two cores. Measured on the 2-core VM,
    # four sim-and-policy files under -n 2: 70-71 s against 83-86 s with torch's default.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

SIM_FIXTURES = frozenset(
    {
        "pickcube_env",
        "pickcube_demos",
        "env",
        "demo_root",
        "calib_demos",
        "maniskill_file",
        "imported",
        "cluster",
        "expert_actions",
    }
)
"""Fixture names that stand for a ManiSkill simulation (the tests that use them are ``sim``)."""


def pytest_configure(config):
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SIM_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.sim)
    # `make test` runs the suite in two pytest-xdist processes with `--dist loadfile`: a file is
    # the unit of work, handed to whichever process is free, in collection order. The files whose
    # tests start worker processes (``workers``) take 20-160 s each on 2 cores and the rest of the
    # suite is mostly single-threaded, so they go first, most such tests first: the other process
    # then works through the short files meanwhile instead of one process finishing alone.
    weight = Counter(_file(it) for it in items if it.get_closest_marker("workers"))
    items.sort(key=lambda it: -weight[_file(it)])  # stable: the order inside a file is kept


def _file(item) -> str:
    return item.nodeid.split("::", 1)[0]


@pytest.fixture(scope="session")
def pickcube_env():
    """One PickCube-v1 keyframe env for the whole session (an env costs ~5 s to build; the
    first in a process also starts Vulkan). Tests reset it with explicit episode seeds."""
    from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    env = ManiSkillKeyframeEnv("PickCube-v1")
    yield env
    env.close()


@pytest.fixture(scope="session")
def pickcube_demos(tmp_path_factory, pickcube_env):
    """2 real PickCube-v1 expert episodes of the calibration split, recorded once with the
    session's env: ``(root, summary)``. Shared by every test that needs real demos; a test that
    modifies demos copies the directory first."""
    from uatorchrl.data.demos import generate_demos

    root = tmp_path_factory.mktemp("pickcube_demos")
    summary = generate_demos(root, "PickCube-v1", "calib", 2, env=pickcube_env, progress=False)
    return root, summary
