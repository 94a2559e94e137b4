"""Modules that moved keep their old import names for a while: each still reaches the new
module's objects (its ``__all__`` and the rest), with a ``DeprecationWarning`` naming the new
place."""

from __future__ import annotations

import importlib
import sys

import pytest

MOVED = [
    ("uatorchrl.trainer", "uatorchrl.training.trainer", "validate"),
    ("uatorchrl.learning_curve", "uatorchrl.training.learning_curve", "read_scalars"),
    ("uatorchrl.evaluation.study_report", "uatorchrl.studies.study_report", "load_arm"),
    ("uatorchrl.evaluation.failure_report", "uatorchrl.studies.failure_report", "_fit"),
    ("uatorchrl.evaluation.move_directions", "uatorchrl.studies.move_directions", None),
    ("uatorchrl.evaluation.proxy_check", "uatorchrl.studies.proxy_check", "sweep_row"),
    ("uatorchrl.calibration.metrics", "uatorchrl.metrics", "_nll"),
    ("uatorchrl.calibration.temperature_fit", "uatorchrl.modules.temperature_fit", "_solve"),
]


@pytest.mark.parametrize("old, new, private", MOVED, ids=[m[0] for m in MOVED])
def test_an_old_module_name_warns_and_reaches_the_new_module(old, new, private):
    target = importlib.import_module(new)
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"moved to {new}"):
        mod = importlib.import_module(old)
    assert list(mod.__all__) == list(target.__all__)
    assert all(getattr(mod, n) is getattr(target, n) for n in target.__all__)
    if private:  # not only the exported names
        assert getattr(mod, private) is getattr(target, private)


def test_branching_policy_moved_with_a_deprecation_warning():
    from uatorchrl.evaluation.branching_policy import BranchingPolicy

    with pytest.warns(DeprecationWarning, match="uatorchrl.evaluation.branching_policy"):
        from uatorchrl.lockstep import BranchingPolicy as old
    assert old is BranchingPolicy
    import uatorchrl.lockstep as lockstep

    with pytest.raises(AttributeError):
        lockstep.NoSuchThing  # noqa: B018
