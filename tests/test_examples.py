"""The examples run as written: examples/bring_your_own_policy.py calibrates and deploys a policy
module that is not ours (its own grid, an untrained conv net) in real ManiSkill episodes."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from uatorchrl.policy import POLICY_CONTRACT, make_policy

ROOT = Path(__file__).resolve().parents[1]


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.sim
def test_bring_your_own_policy_runs(pickcube_demos, tmp_path, capsys):
    root = tmp_path / "demos"
    shutil.copytree(pickcube_demos[0], root)  # the session's 2 calib demos: none recorded here
    byo = _example("bring_your_own_policy")
    success = byo.main(["--demo-root", str(root), "--episodes", "1", "--max-keyframes", "1"])
    assert set(success) == {"greedy", "ua-calibrated"} and all(
        len(v) == 1 for v in success.values()
    )
    out = capsys.readouterr().out
    assert "PickCube-v1: T = " in out and "calib demos" in out
    # its module meets the contract, and the deployed policy wraps it without a voxelizer
    model = byo.OccupancyPolicy()
    policy = make_policy(model, "ua-uncalibrated")
    assert [type(m).__name__ for m in policy.module][:2] == [
        "OccupancyPolicy",
        "UncertaintyAwareSelector",
    ]
    assert policy.shared_stages == 1


def test_a_module_outside_the_contract_is_refused():
    partial = TensorDictModule(
        torch.nn.Identity(), in_keys=["x"], out_keys=[("logits", "translation")]
    )
    with pytest.raises(ValueError, match="not \\[\\('logits', 'rotation'\\)"):
        make_policy(partial, "greedy", voxels=8, rotation_bins=72)
    whole = TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=list(POLICY_CONTRACT))
    with pytest.raises(ValueError, match="voxels=<V> and rotation_bins=<R>"):
        make_policy(whole, "greedy")
    assert make_policy(whole, "greedy", voxels=8, rotation_bins=72).shared_stages == 1
    with pytest.raises(TypeError, match="wrap your model in tensordict.nn.TensorDictModule"):
        make_policy(torch.nn.Identity(), "greedy")
