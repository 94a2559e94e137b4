"""LockstepPolicy against each policy run alone, and the evaluation's lockstep bookkeeping
(which strategies take the lead's episode, which seeds re-run) on hand-made episode results."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from uatorchrl.evaluation.evaluate import _lockstep
from uatorchrl.lockstep import LockstepPolicy, agrees
from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.policy import make_policy

CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)


def _obs(seed: int = 0, batch: int = 2) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": torch.rand(batch, 300, 3, generator=g),
                    "rgb": torch.randint(0, 255, (batch, 300, 3), generator=g, dtype=torch.uint8),
                    "valid": torch.ones(batch, 300, dtype=torch.bool),
                },
                "proprio": torch.zeros(batch, 4),
                "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]]).expand(batch, 6),
            },
            "language_instruction": ["pick the cube"] * batch,
            "task": ["PickCube-v1"] * batch,
        },
        batch_size=[batch],
    )


@pytest.fixture(scope="module")
def policies():
    torch.manual_seed(0)
    actor = VoxelActor.from_config(CFG)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 3.0})
    return {
        "greedy": make_policy(actor, "greedy", scaler=scaler),
        "ua-uncalibrated": make_policy(actor, "ua-uncalibrated", tau=2.0, scaler=scaler),
        "ua-calibrated": make_policy(actor, "ua-calibrated", tau=2.0, scaler=scaler),
    }


def test_each_strategy_gets_what_it_computes_alone(policies):
    out = LockstepPolicy(policies)(_obs())
    alone = {s: p(_obs()) for s, p in policies.items()}
    for key in ("action", ("action_index", "translation"), "neighbourhood_score"):
        assert torch.equal(out[key], alone["greedy"][key])
    for s in ("ua-uncalibrated", "ua-calibrated"):
        for key in (
            "action",
            ("action_index", "translation"),
            ("action_index", "rotation"),
            "neighbourhood_score",
            ("signals", "moved_voxels"),
            ("signals", "calibrated", "max_prob"),
        ):
            k = (key,) if isinstance(key, str) else key
            assert torch.equal(out[("lockstep", s, *k)], alone[s][key]), (s, key)
        # agrees: every head's index equals the lead's
        same = torch.ones(2, dtype=torch.bool)
        for h in ("translation", "rotation", "gripper", "collision"):
            a = alone[s]["action_index", h].reshape(2, -1)
            b = alone["greedy"]["action_index", h].reshape(2, -1)
            same &= (a == b).all(-1)
        assert torch.equal(agrees(out, s), same)


def test_construction_errors(policies):
    other = make_policy(VoxelActor.from_config(CFG), "greedy")
    with pytest.raises(ValueError, match="same actor"):
        LockstepPolicy({"greedy": policies["greedy"], "other": other})
    with pytest.raises(ValueError, match="lead"):
        LockstepPolicy(policies, lead="boltzmann")


class _Bar:
    def __init__(self):
        self.n = 0

    def update(self, n):
        self.n += n

    def write(self, text):
        pass


def test_lockstep_bookkeeping(policies):
    # hand-made results of three lockstep episodes: on seed 1 both ua strategies agreed, on
    # seed 2 only ua-uncalibrated, on seed 3 neither; greedy itself is pending on 1 and 2 only
    def info(agreed, s):
        return {"agreed": agreed, "keyframe_log": [{"keyframe": 0, "who": s}]}

    results = {
        seed: {
            "task": "PickCube-v1",
            "seed": seed,
            "success": seed == 2,
            "keyframes": 1,
            "digest": f"d{seed}",
            "keyframe_log": [{"keyframe": 0, "who": "greedy"}],
            "lockstep": {"ua-uncalibrated": info(u, "u"), "ua-calibrated": info(c, "c")},
        }
        for seed, u, c in ((1, True, True), (2, True, False), (3, False, False))
    }
    played, recorded, bar = [], [], _Bar()

    def play(task, strategy, policy, seeds, on_episode, progress=None):
        assert isinstance(policy, LockstepPolicy) and strategy == "greedy"
        played.append(list(seeds))
        for s in seeds:
            on_episode(dict(results[s]))

    def record(res, strategy):
        recorded.append((strategy, res["seed"], res.get("lockstep"), res["keyframe_log"], res))

    pending = {"greedy": [1, 2], "ua-uncalibrated": [1, 2, 3], "ua-calibrated": [1, 2, 3]}
    left = _lockstep("PickCube-v1", pending, policies.__getitem__, play, record, bar)
    assert played == [[1, 2, 3]]
    assert left == {"ua-uncalibrated": [3], "ua-calibrated": [2, 3]}
    got = {(s, seed): (prov, log[0]["who"]) for s, seed, prov, log, _ in recorded}
    assert got == {
        ("greedy", 1): (None, "greedy"),
        ("greedy", 2): (None, "greedy"),
        ("ua-uncalibrated", 1): ("greedy", "u"),
        ("ua-uncalibrated", 2): ("greedy", "u"),
        ("ua-calibrated", 1): ("greedy", "c"),
    }
    # a shared episode is the lead's: its outcome and digest are copied
    for *_, res in recorded:
        seed = res["seed"]
        assert res["digest"] == f"d{seed}" and res["success"] == (seed == 2)
    assert bar.n == len(recorded)


def test_agrees_compares_every_head():
    # the strategies here only move the translation, but a selector of another head would
    # execute another action: agreement is on all four discrete heads (hand-made outputs)
    heads = {"translation": [1, 2, 3], "rotation": [4, 5, 6], "gripper": [1], "collision": [0]}

    def index(**changed):
        return {h: torch.tensor([changed.get(h, v), v]) for h, v in heads.items()}

    for head, other in (("translation", [1, 2, 4]), ("rotation", [4, 5, 7]), ("gripper", [0]),
                        ("collision", [1])):  # fmt: skip
        td = TensorDict(
            {
                "action_index": index(),
                "lockstep": {"x": {"action_index": index(**{head: other})}},
            },
            batch_size=[2],
        )
        assert agrees(td, "x").tolist() == [False, True], head
