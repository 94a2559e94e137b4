"""Per-task selector settings: routing by the task in the tensordict, against each task's own
selector run alone on its rows (the independent reference), and the missing-task rules."""

from __future__ import annotations

import warnings

import pytest
import torch
from _observations import random_observation
from tensordict import TensorDict

from uatorchrl.modules import UncertaintyAwareSelector
from uatorchrl.modules.per_task_selector import PerTaskSelector

TABLE = {  # a hand-made profile: three tasks, three different neighbourhoods
    "PushCube-v1": {"method": "exact", "tau": 5.0, "distance": "euclidean"},
    "PickCube-v1": {"method": "greedy"},
    "StackCube-v1": {"method": "restricted", "tau": 2.0, "beta": 0.3},
}
OUT = [
    ("action_index", "translation"),
    ("action_index", "greedy_translation"),
    "neighbourhood_score",
    ("action_index", "rotation"),
    ("action_index", "gripper"),
    ("action_index", "collision"),
]


def _logits(tasks, seed: int = 0, v: int = 10) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    n = len(tasks)
    # two blobs per grid, so that a wide ball moves off the argmax
    trans = torch.randn(n, v, v, v, generator=g) * 0.5
    trans[:, 2, 2, 2] += 6.0
    trans[:, 6:9, 6:9, 6:9] += 4.5
    td = TensorDict(
        {
            "scaled_logits": {
                "translation": trans,
                "rotation": torch.randn(n, 3, 72, generator=g),
                "gripper": torch.randn(n, 2, generator=g),
                "collision": torch.randn(n, 2, generator=g),
            }
        },
        batch_size=[n],
    )
    td["task"] = list(tasks)
    return td


def test_each_row_gets_its_own_task_s_selector():
    tasks = ["PushCube-v1", "PickCube-v1", "StackCube-v1", "PushCube-v1", "StackCube-v1"]
    td = _logits(tasks)
    routed = PerTaskSelector.from_table(TABLE, grid_size=10)(td.clone())
    for i, task in enumerate(tasks):
        alone = UncertaintyAwareSelector(**TABLE[task], grid_size=10)(td[i : i + 1].clone())
        for key in OUT:
            assert torch.equal(routed.get(key)[i], alone.get(key)[0]), (task, key)
    # the table matters here: the tau-5 ball moves PushCube off its argmax, greedy never does
    moved = routed["action_index", "translation"] != routed["action_index", "greedy_translation"]
    assert moved[0].any() and not moved[1].any()


def test_one_task_for_the_whole_batch_and_a_nested_batch():
    td = _logits(["PushCube-v1"] * 4, seed=1)
    td["task"] = "PushCube-v1"  # one name for the batch
    sel = PerTaskSelector.from_table(TABLE, grid_size=10)
    out = sel(td.clone())
    ref = UncertaintyAwareSelector(**TABLE["PushCube-v1"], grid_size=10)(td.clone())
    assert torch.equal(out["action_index", "translation"], ref["action_index", "translation"])
    nested = _logits(["PushCube-v1", "PickCube-v1", "PickCube-v1", "StackCube-v1"], seed=2)
    flat_out = sel(nested.clone())
    nested = nested.reshape(2, 2)
    out = sel(nested)
    assert out["action_index", "translation"].shape == (2, 2, 3)
    assert torch.equal(
        out["action_index", "translation"].reshape(4, 3), flat_out["action_index", "translation"]
    )


def test_a_missing_task_is_an_error_or_greedy_with_a_warning():
    td = _logits(["PushCube-v1", "LiftPegUpright-v1"], seed=3)
    with pytest.raises(KeyError, match="LiftPegUpright-v1.*has no selector settings"):
        PerTaskSelector.from_table(TABLE, grid_size=10)(td.clone())
    lenient = PerTaskSelector.from_table(TABLE, grid_size=10, missing="greedy")
    with pytest.warns(UserWarning, match="deploying it greedily"):
        out = lenient(td.clone())
    assert torch.equal(
        out["action_index", "translation"][1], out["action_index", "greedy_translation"][1]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per task
        lenient(td.clone())


def test_bad_tables_are_clear_errors():
    with pytest.raises(ValueError, match="at least one task"):
        PerTaskSelector({})
    with pytest.raises(ValueError, match="StackCube-v1's selector settings"):
        PerTaskSelector.from_table({"StackCube-v1": {"method": "exact", "tau": -1.0}})
    with pytest.raises(ValueError, match="missing must be"):
        PerTaskSelector.from_table(TABLE, missing="default")
    raw = UncertaintyAwareSelector(method="exact", logits_key="logits")
    scaled = UncertaintyAwareSelector(method="exact")
    with pytest.raises(ValueError, match="same logits_key"):
        PerTaskSelector({"PushCube-v1": raw, "PickCube-v1": scaled})


def test_make_policy_deploys_each_task_s_own_selector():
    from uatorchrl.modules import VoxelActor, VoxelActorConfig
    from uatorchrl.policy import make_policy

    torch.manual_seed(0)
    actor = VoxelActor.from_config(
        VoxelActorConfig(
            voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2
        )
    )
    tasks = ["PushCube-v1", "PickCube-v1", "StackCube-v1"]
    obs = random_observation(tasks, ["push", "pick", "stack"])
    policy = make_policy(actor, "ua-uncalibrated", per_task=TABLE)
    assert type(policy.module[2]).__name__ == "PerTaskSelector"
    out = policy(obs.clone())
    for i, task in enumerate(tasks):
        settings = dict(TABLE[task])
        alone = make_policy(actor, "ua-uncalibrated", selection=settings.pop("method"), **settings)
        ref = alone(obs[i : i + 1].clone())
        assert torch.equal(out["action"][i], ref["action"][0]), task
    # greedy ignores the table; a task outside it is an error unless missing_task="greedy"
    assert type(make_policy(actor, "greedy", per_task=TABLE).module[2]).__name__ == (
        "UncertaintyAwareSelector"
    )
    obs["task"] = ["PushCube-v1", "LiftPegUpright-v1", "PickCube-v1"]
    with pytest.raises(KeyError, match="no selector settings"):
        make_policy(actor, "ua-uncalibrated", per_task=TABLE)(obs.clone())
    with pytest.warns(UserWarning, match="greedily"):
        make_policy(actor, "ua-uncalibrated", per_task=TABLE, missing_task="greedy")(obs.clone())


def test_a_deployment_profile_round_trips_and_feeds_the_selector(tmp_path):
    from uatorchrl.deployment_profile import DeploymentProfile, TaskProfile, load_profile

    profile = DeploymentProfile(
        {
            task: TaskProfile(dict(s), evidence={"calib_pairs": 80, "p_mcnemar": 0.01 * (i + 1)})
            for i, (task, s) in enumerate(TABLE.items())
        }
    )
    path = profile.save(tmp_path / "profile.json")
    back = load_profile(path)
    assert back.to_dict() == profile.to_dict()
    assert back.selector_table() == TABLE
    assert back.tasks["PickCube-v1"].evidence == {"calib_pairs": 80, "p_mcnemar": 0.02}
    # the file's table routes exactly as the hand-made one
    td = _logits(list(TABLE), seed=4)
    a = PerTaskSelector.from_table(back.selector_table(), grid_size=10)(td.clone())
    b = PerTaskSelector.from_table(TABLE, grid_size=10)(td.clone())
    assert torch.equal(a["action_index", "translation"], b["action_index", "translation"])
    back.check_temperatures(per_head=False)
    with pytest.raises(ValueError, match="other temperatures"):
        back.check_temperatures(per_head=True)


def test_bad_profiles_name_the_file_and_the_task(tmp_path):
    import json

    from uatorchrl.deployment_profile import load_profile

    p = tmp_path / "p.json"
    p.write_text("not json")
    with pytest.raises(ValueError, match="is not a JSON deployment profile"):
        load_profile(p)
    p.write_text(json.dumps({"format": "uatorchrl-temperatures", "version": 1}))
    with pytest.raises(ValueError, match="is not a deployment profile"):
        load_profile(p)
    doc = {"format": "uatorchrl-deployment-profile", "version": 1}
    p.write_text(json.dumps({**doc, "tasks": {"PushCube-v1": {"method": "exact"}}}))
    with pytest.raises(ValueError, match="PushCube-v1's entry has no 'selector'"):
        load_profile(p)
    bad = {"PushCube-v1": {"selector": {"method": "exact", "tau": -1}}}
    p.write_text(json.dumps({**doc, "tasks": bad}))
    with pytest.raises(ValueError, match=r"p\.json: PushCube-v1: selector settings"):
        load_profile(p)
    mode = {"PushCube-v1": {"selector": {"method": "greedy"}, "temperature_mode": "none"}}
    p.write_text(json.dumps({**doc, "tasks": mode}))
    with pytest.raises(ValueError, match="temperature_mode must be one of"):
        load_profile(p)
    p.write_text(json.dumps({**doc, "version": 2, "tasks": {}}))
    with pytest.raises(ValueError, match="version 2"):
        load_profile(p)
