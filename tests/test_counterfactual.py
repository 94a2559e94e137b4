"""The counterfactual one-keyframe score: hand-computed on a scripted simulator (which replays
run, the dedupe, the log's resume), and in the real PickCube env, where the expert's own
translation spliced in reproduces the expert's success and a far one breaks it."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from uatorchrl.calibration.counterfactual import (
    candidate_translations,
    counterfactual_scores,
    spliced_actions,
)

TASK = "PickCube-v1"


def _demos(lengths: dict[int, int]) -> TensorDict:
    """Keyframes of demos ``{seed: K}``: action ``[9]`` = (seed, keyframe, 0, ...)."""
    rows = [(s, k) for s, n in lengths.items() for k in range(n)]
    action = torch.zeros(len(rows), 9)
    for i, (s, k) in enumerate(rows):
        action[i, 0], action[i, 1] = float(s), float(k)
    return TensorDict(
        {"episode_seed": torch.tensor([[s] for s, _ in rows]),
         "keyframe": torch.tensor([[k] for _, k in rows]), "action": action},
        batch_size=[len(rows)],
    )  # fmt: skip


class ScriptedWorld:
    """Success iff every keyframe's x equals its seed and |z| <= 0.01 (the expert's z is 0):
    a spliced translation succeeds when it keeps x and moves z by at most 1 cm. Seed 3's expert
    itself fails (its keyframe 1 has x = -1)."""

    def __init__(self):
        self.calls = []

    def __call__(self, seed, actions):
        self.calls.append((seed, actions.clone()))
        if seed == 3:
            return False
        return bool((actions[:, 0] == seed).all() and (actions[:, 2].abs() <= 0.01).all())


def _translations(keyframes, dz):
    """A candidate that keeps the expert's x, y and moves z by dz."""
    a = keyframes["action"]
    return [(float(a[i, 0]), float(a[i, 1]), dz) for i in range(a.shape[0])]


def test_scores_by_hand_and_shared_replays(tmp_path):
    kf = _demos({1: 2, 2: 3, 3: 2})
    kf["action"][5, 0] = -1.0  # seed 3, keyframe 0: its expert fails (left out)
    trans = {
        "greedy": _translations(kf, 0.0),  # the expert's translation: succeeds everywhere
        "near": _translations(kf, 0.005),  # within 1 cm: succeeds
        "far": _translations(kf, 0.05),  # fails
        "half": [
            (x, y, 0.0 if i % 2 == 0 else 0.05)
            for i, (x, y, _) in enumerate(_translations(kf, 0.0))
        ],  # fmt: skip
    }
    world = ScriptedWorld()
    log = tmp_path / "replays.jsonl"
    res = counterfactual_scores(TASK, kf, trans, world, log=log)
    # seeds 1 and 2 count: 5 keyframes; "half" moves keyframes 1 and 3 (seed 1 k1, seed 2 k1)
    assert {n: c["score"] for n, c in res["candidates"].items()} == {
        "greedy": 1.0, "near": 1.0, "far": 0.0, "half": 3 / 5}  # fmt: skip
    assert all(c["replays"] == 5 for c in res["candidates"].values())
    assert res["expert_replays_succeed"] == pytest.approx(2 / 3) and res["keyframes"] == 7
    # one replay per expert demo (3) and per distinct (seed, keyframe, translation): greedy and
    # "half" share theirs where they agree -> 5 (z 0) + 5 (near) + 5 (far) = 15
    assert res["replays"] == 15 and len(world.calls) == 3 + 15
    # each replay is the expert's episode with one translation changed
    for seed, acts in world.calls[3:]:
        n = int(kf["episode_seed"].reshape(-1).tolist().count(seed))
        assert acts.shape[0] == n and (acts[:, 0] == seed).all()
    # resumed from the log: nothing runs again, the same scores
    again = ScriptedWorld()
    assert counterfactual_scores(TASK, kf, trans, again, log=log) == res and not again.calls
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(lines) == 18 and {x["task"] for x in lines} == {TASK}


def test_input_errors():
    kf = _demos({1: 3})
    with pytest.raises(ValueError, match="2 translations for 3 keyframes"):
        counterfactual_scores(TASK, kf, {"a": [(0, 0, 0)] * 2}, ScriptedWorld())
    with pytest.raises(ValueError, match="lacks keyframes"):
        counterfactual_scores(TASK, kf[[0, 2]], {"a": [(0, 0, 0)] * 2}, ScriptedWorld())


def test_spliced_actions_change_one_translation_only():
    expert = torch.randn(4, 9)
    out = spliced_actions(expert, 2, (1.0, 2.0, 3.0))
    assert out[2, :3].tolist() == [1.0, 2.0, 3.0] and torch.equal(out[2, 3:], expert[2, 3:])
    assert torch.equal(out[[0, 1, 3]], expert[[0, 1, 3]]) and not torch.equal(out, expert)


@pytest.mark.sim
def test_in_the_real_env_the_expert_translation_succeeds_and_a_far_one_fails(
    pickcube_env, pickcube_demos
):
    from uatorchrl.data.demos import first_episodes, load_demos
    from uatorchrl.data.recorder import replay_episode

    root, _ = pickcube_demos
    kf, _ = first_episodes(load_demos(root, TASK, "calib", contiguous=True), 1)
    kf = kf.to_tensordict()
    a = kf["action"]
    own = [tuple(a[i, :3].tolist()) for i in range(a.shape[0])]
    # 10 cm above the expert at every keyframe: the grasp closes on air
    high = [(x, y, z + 0.10) for x, y, z in own]

    def play(seed, actions):
        return bool(replay_episode(pickcube_env, seed, actions)["next", "success"][-1])

    res = counterfactual_scores(TASK, kf, {"expert": own, "high": high}, play)
    assert res["expert_replays_succeed"] == 1.0  # the demos were kept because they replay
    assert res["candidates"]["expert"]["score"] == 1.0
    assert res["candidates"]["high"]["score"] < 1.0


def test_candidate_translations_are_each_policy_s_executed_translation(pickcube_demos):
    from uatorchrl.data.demos import load_demos
    from uatorchrl.modules import VoxelActor, VoxelActorConfig
    from uatorchrl.policy import make_policy

    root, _ = pickcube_demos
    kf = load_demos(root, TASK, "calib", contiguous=True)
    torch.manual_seed(0)
    actor = VoxelActor.from_config(VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4,
                                                    latent_dim=16, depth=1, heads=2))  # fmt: skip
    policies = {"greedy": make_policy(actor, "greedy"),
                "ball": make_policy(actor, "ua-uncalibrated", tau=3.0)}  # fmt: skip
    got = candidate_translations(policies, kf)
    for name, policy in policies.items():  # each alone, keyframe by keyframe
        want = [tuple(round(v, 5) for v in policy(kf[i : i + 1].exclude("action"))["action"]
                      .reshape(-1)[:3].tolist()) for i in range(kf.shape[0])]  # fmt: skip
        assert got[name] == want, name


@pytest.mark.sim
@pytest.mark.workers
def test_the_check_runs_a_task_in_a_worker_and_resumes(pickcube_demos, tmp_path):
    from _tiny_policy import tiny_policy_files

    from uatorchrl.studies.counterfactual_check import counterfactual_check

    root, _ = pickcube_demos
    ckpt, temps = tiny_policy_files(tmp_path)
    out = tmp_path / "cf"
    kw = dict(episodes=1, candidates=["exact-5"], workers=1)
    doc = counterfactual_check(ckpt, temps, root, [TASK], out, **kw)
    res = doc["tasks"][TASK]
    assert doc["candidates"] == ["greedy", "exact-5"] and len(res["seeds"]) == 1
    assert res["expert_replays_succeed"] == 1.0
    for c in res["candidates"].values():
        assert 0.0 <= c["score"] <= 1.0 and c["replays"] == res["keyframes"]
    log = out / f"replays_{TASK}.jsonl"
    n = len(log.read_text().splitlines())
    assert n == 1 + res["replays"]
    assert json.loads((out / "counterfactual.json").read_text()) == json.loads(json.dumps(doc))
    # a second run (in this process) reads every replay from the log
    again = counterfactual_check(ckpt, temps, root, [TASK], out, **{**kw, "workers": 0})
    assert again["tasks"][TASK]["candidates"] == res["candidates"]
    assert len(log.read_text().splitlines()) == n
