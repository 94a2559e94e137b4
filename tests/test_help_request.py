"""Asking for help: the HelpRequest rule against a loop over keyframes, the keyframe env's hand-over,
the +abstain policies in lockstep/branching bookkeeping, the evaluation's abstain settings and
the report's counts by hand. The real episodes of an +abstain strategy are checked against the
base strategy's keyframe log in ``tests/test_branching.py``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from uatorchrl.calibration.selective import learn_then_test
from uatorchrl.errors import ConfigError
from uatorchrl.modules import SuccessModel, VoxelActor, VoxelActorConfig, save_success_model
from uatorchrl.modules.help_request import HELP_KEY, HelpRequest
from uatorchrl.modules.success_predictor import episode_risk
from uatorchrl.policy import STRATEGIES, base_strategy, make_policy

CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)


def _model(features=("max_prob",), coef=(10.0,), intercept=-5.0) -> SuccessModel:
    n = len(features)
    return SuccessModel(
        features=tuple(features), mean=[0.0] * n, scale=[1.0] * n, coef=list(coef),
        intercept=intercept,
    )  # fmt: skip


def _obs(batch: int = 2, keyframe=(0, 1)) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": torch.rand(batch, 64, 3, generator=g),
                    "rgb": torch.zeros(batch, 64, 3, dtype=torch.uint8),
                    "valid": torch.ones(batch, 64, dtype=torch.bool),
                },
                "proprio": torch.zeros(batch, 4),
                "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]] * batch),
            },
            "language_instruction": ["pick"] * batch,
            "task": ["PickCube-v1"] * batch,
            "keyframe": torch.tensor(keyframe).reshape(batch, 1),
        },
        batch_size=[batch],
    )


# ---------------------------------------------------------------------- the rule
@pytest.mark.parametrize("rule", ["first", "max"])
def test_help_request_matches_a_loop_over_episodes(rule):
    # per episode, the keyframe at which the certified rule hands over (None: accepted), by hand
    g = torch.Generator().manual_seed(1)
    risks = torch.rand(50, 6, generator=g)
    thr = 0.8
    module = HelpRequest(thr, rule=rule)
    for ep in risks:
        want = None
        for k, r in enumerate(ep.tolist()):
            if r > thr and (rule == "max" or k == 0):
                want = k
                break
        got = None
        for k, r in enumerate(ep):  # the module as a collector calls it: one keyframe at a time
            td = TensorDict({"risk": r.reshape(1), "keyframe": torch.tensor([[k]])}, [1])
            if bool(module(td)[HELP_KEY].item()):
                got = k
                break
        assert got == want
    # "max" accepts exactly the episodes whose largest risk is <= the threshold
    accepted = [
        all(not bool(module(TensorDict({"risk": r.reshape(1), "keyframe": torch.tensor([[k]])},
                                       [1]))[HELP_KEY]) for k, r in enumerate(ep))
        for ep in risks
    ]  # fmt: skip
    if rule == "max":
        assert accepted == [bool(ep.max() <= thr) for ep in risks]
    else:
        assert accepted == [bool(ep[0] <= thr) for ep in risks]


def test_help_request_errors_and_extremes():
    with pytest.raises(ValueError, match="NaN"):
        HelpRequest(math.nan)
    with pytest.raises(ValueError, match="rule must be one of"):
        HelpRequest(0.5, rule="mean")
    td = TensorDict({"risk": torch.tensor([0.0, 1.0]), "keyframe": torch.tensor([[0], [0]])}, [2])
    assert not HelpRequest(math.inf)(td.clone())[HELP_KEY].any()  # never asks
    assert HelpRequest(-1.0)(td.clone())[HELP_KEY].all()  # always asks
    assert HelpRequest(0.5)(td.clone())[HELP_KEY].shape == (2, 1)


def test_the_help_key_is_the_one_env_and_lockstep_read():
    from uatorchrl import lockstep
    from uatorchrl.envs import keyframe_env

    assert keyframe_env.HELP_KEY == lockstep.HELP_KEY == HELP_KEY


# ---------------------------------------------------------------------- the policy
def test_abstain_policies_act_as_their_base_until_they_ask():
    from uatorchrl.modules import TemperatureScaler

    assert {base_strategy(s) for s in STRATEGIES} == {"greedy", "ua-uncalibrated", "ua-calibrated"}
    actor = VoxelActor.from_config(CFG)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 2.0})
    obs = _obs()
    for base in ("greedy", "ua-calibrated"):
        plain = make_policy(actor, base, scaler=scaler)(obs.clone())
        never = make_policy(
            actor, base + "+abstain", scaler=scaler, success_model=_model(), help_threshold=2.0
        )(obs.clone())
        assert torch.equal(plain["action"], never["action"])
        assert not never[HELP_KEY].any()
        # risk = 1 - sigmoid(10 * max_prob - 5), by hand
        mp = plain["signals", "max_prob"].double()
        want = 1 - 1 / (1 + torch.exp(-(10 * mp - 5)))
        torch.testing.assert_close(never["risk"].double(), want, rtol=0, atol=1e-6)
        always = make_policy(
            actor, base + "+abstain", scaler=scaler, success_model=_model(), help_threshold=-1.0
        )(obs.clone())
        assert always[HELP_KEY].all()
        first = make_policy(
            actor, base + "+abstain", scaler=scaler, success_model=_model(), help_threshold=-1.0,
            help_rule="first",
        )(obs.clone())  # fmt: skip
        assert first[HELP_KEY].reshape(-1).tolist() == [True, False]  # keyframes 0 and 1


def test_abstain_policy_errors():
    actor = VoxelActor.from_config(CFG)
    with pytest.raises(ValueError, match="needs success_model"):
        make_policy(actor, "greedy+abstain")
    with pytest.raises(ValueError, match="needs success_model"):
        make_policy(actor, "greedy+abstain", success_model=_model())
    with pytest.raises(ValueError, match="reads calibrated signals"):
        make_policy(
            actor, "greedy+abstain", success_model=_model(("calibrated/max_prob",)),
            help_threshold=0.5,
        )  # fmt: skip
    with pytest.raises(ValueError, match="unknown strategy"):
        make_policy(actor, "greedy+abstain+abstain")


def test_a_help_request_is_a_different_action_for_lockstep_and_branching():
    from uatorchrl.evaluation.branching import _discrete
    from uatorchrl.evaluation.branching_policy import BranchingPolicy
    from uatorchrl.lockstep import LockstepPolicy, agrees

    actor = VoxelActor.from_config(CFG)
    policies = {
        "greedy": make_policy(actor, "greedy"),
        "greedy+abstain": make_policy(
            actor, "greedy+abstain", success_model=_model(), help_threshold=-1.0,
            help_rule="first",
        ),
    }  # fmt: skip
    out = LockstepPolicy(policies)(_obs())
    assert not out[HELP_KEY].any()  # greedy leads, never asks
    # same voxels, but the abstaining policy asks at keyframe 0: they part there only
    assert agrees(out, "greedy+abstain").tolist() == [False, True]
    obs = _obs()
    obs.set(("study", "lead"), torch.tensor([[1], [0]]))
    obs.set(("study", "item"), torch.tensor([[0], [1]]))
    out = BranchingPolicy(policies)(obs)
    assert out[HELP_KEY].reshape(-1).tolist() == [True, False]  # each executes its lead's
    assert "risk" in out["lockstep", "greedy+abstain"].keys()
    assert "risk" not in out.keys()  # only the strategies that have one keep it
    assert _discrete(out[0], "greedy") != _discrete(out[0], "greedy+abstain")
    assert _discrete(out[1], "greedy") == _discrete(out[1], "greedy+abstain")


# ---------------------------------------------------------------------- the env
@pytest.mark.sim
def test_the_keyframe_env_hands_over_without_acting(pickcube_env):
    env = pickcube_env
    td = env.reset(TensorDict(episode_seed=torch.tensor([2_000_000])))
    tcp = td["observation", "tcp_pose"].clone()
    up = tcp[:3] + torch.tensor([0.0, 0.0, 0.08])  # 8 cm straight up, the same orientation
    action = torch.cat([up, tcp[3:7], torch.tensor([1.0, 1.0])])  # open, no obstacles
    td.set("action", action)
    td.set(HELP_KEY, torch.tensor([True]))
    nxt = env.step(td)["next"]
    assert bool(nxt["done"]) and bool(nxt["terminated"]) and not bool(nxt["truncated"])
    assert not bool(nxt["success"]) and not bool(nxt["planning_failed"])
    torch.testing.assert_close(nxt["observation", "tcp_pose"], tcp, rtol=0, atol=1e-6)
    assert int(nxt["keyframe"]) == 0  # nothing was executed
    # without the request the same action moves the arm
    td = env.reset(TensorDict(episode_seed=torch.tensor([2_000_000])))
    td.set("action", action)
    td.set(HELP_KEY, torch.tensor([False]))
    nxt = env.step(td)["next"]
    assert not bool(nxt["done"]) and int(nxt["keyframe"]) == 1
    assert (nxt["observation", "tcp_pose"][:3] - tcp[:3]).norm() > 0.05


# ---------------------------------------------------------------------- evaluate settings
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from uatorchrl.checkpoint import export_policy

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    export_policy(VoxelActor.from_config(CFG), path, tasks=["PickCube-v1"])
    return path


def _report(tmp_path, selective, rule="max", features=("max_prob",)):
    out = tmp_path / "failure"
    out.mkdir(exist_ok=True)
    save_success_model(_model(features, coef=[1.0] * len(features)), out / "success_model.json")
    (out / "uncertainty.json").write_text(
        json.dumps({"selective": selective, "settings": {"selective_risk": rule}})
    )
    return out / "uncertainty.json"


def _cfg(checkpoint, tmp_path, *extra):
    from uatorchrl.config import EvaluateConfig, load_config
    from uatorchrl.modules import TemperatureScaler

    temps = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={"PickCube-v1": 2.0}).save(temps)
    base = [
        f"checkpoint={checkpoint}",
        f"temperatures={temps}",
        "selector_file=null",
        "episodes=2",
        "progress=false",
        f"out={tmp_path / 'ev'}",
        "strategies=[ua-calibrated,ua-calibrated+abstain]",
    ]
    return load_config(EvaluateConfig, None, base + list(extra))


def test_evaluate_reads_the_certified_threshold(tiny_checkpoint, tmp_path):
    from uatorchrl.evaluation.evaluate import resolve
    from uatorchrl.evaluation.store import fingerprint

    rep = _report(tmp_path, [
        {"epsilon": 0.1, "threshold": None, "valid": False, "reason": "too few episodes"},
        {"epsilon": 0.2, "threshold": 0.35, "valid": True},
    ], rule="first")  # fmt: skip
    run = resolve(_cfg(tiny_checkpoint, tmp_path, f"abstain.report={rep}"))
    assert run["abstain"]["threshold"] == 0.35 and run["abstain"]["rule"] == "first"
    assert run["abstain_source"]["epsilon"] == 0.2
    # the help request is part of the abstaining strategy's fingerprint, not of its base's
    other = resolve(
        _cfg(tiny_checkpoint, tmp_path, f"abstain.report={rep}", "abstain.threshold=0.5")
    )
    assert other["abstain"]["threshold"] == 0.5
    assert fingerprint(run, "ua-calibrated") == fingerprint(other, "ua-calibrated")
    assert fingerprint(run, "ua-calibrated+abstain") != fingerprint(other, "ua-calibrated+abstain")
    # a base-only run needs no abstain settings
    plain = resolve(_cfg(tiny_checkpoint, tmp_path, "strategies=[ua-calibrated]"))
    assert plain["abstain"] is None
    assert fingerprint(plain, "ua-calibrated") == fingerprint(run, "ua-calibrated")


def test_evaluate_abstain_errors(tiny_checkpoint, tmp_path):
    from uatorchrl.evaluation.evaluate import resolve

    rep = _report(tmp_path, [
        {"epsilon": 0.1, "threshold": None, "valid": False, "reason": "too few episodes"},
    ])  # fmt: skip
    cases = [
        ((), "need a risk threshold"),
        ((f"abstain.report={tmp_path / 'none.json'}",), "not a readable uncertainty.json"),
        ((f"abstain.report={rep}",), "no selective threshold at abstain.epsilon=0.2"),
        ((f"abstain.report={rep}", "abstain.epsilon=0.1"), "certified no threshold"),
        (("abstain.threshold=0.3",), "success model None not found"),
        ((f"abstain.report={rep}", "abstain.threshold=0.3", "abstain.rule=mean"), "abstain.rule"),
    ]
    for extra, match in cases:
        with pytest.raises(ConfigError, match=match):
            resolve(_cfg(tiny_checkpoint, tmp_path, *extra))
    # a model on calibrated signals needs temperatures that cover the tasks
    rep = _report(tmp_path, [{"epsilon": 0.2, "threshold": 0.3, "valid": True}],
                  features=("calibrated/max_prob",))  # fmt: skip
    with pytest.raises(ConfigError, match="reads calibrated signals"):
        resolve(_cfg(tiny_checkpoint, tmp_path, f"abstain.report={rep}",
                     "strategies=[greedy+abstain]", f"temperatures={tmp_path / 'x.json'}"))  # fmt: skip


# ---------------------------------------------------------------------- the report
def test_abstention_counts_by_hand(tmp_path):
    from uatorchrl.evaluation.report import summarise
    from uatorchrl.evaluation.store import fingerprint

    run = {
        "checkpoint_sha256": "ab", "split": "test", "max_keyframes": 10, "cameras": "default",
        "tau": 5.0, "distance": "euclidean", "selection": "exact", "search_size": None,
        "temperatures_sha256": "t", "signal_temperatures_sha256": "t",
        "abstain": {"model_sha256": "m", "threshold": 0.5, "rule": "max"},
        "tasks": ["A-v1", "B-v1"], "strategies": ["ua-calibrated", "ua-calibrated+abstain"],
        "seeds": [1, 2, 3, 4], "bootstrap": 100,
    }  # fmt: skip
    base = {  # task -> seed -> success of ua-calibrated
        "A-v1": {1: True, 2: False, 3: False, 4: True},
        "B-v1": {1: False, 2: False, 3: True, 4: True},
    }
    asked = {"A-v1": {2, 3, 4}, "B-v1": {1}}  # A: 2 avoided, 1 given up; B: 1 avoided
    rows = []
    for task, seeds in base.items():
        for seed, ok in seeds.items():
            for s in run["strategies"]:
                r = {"task": task, "strategy": s, "seed": seed, "keyframes": 2,
                     "planning_failures": 0, "fingerprint": fingerprint(run, s)}  # fmt: skip
                if s.endswith("+abstain") and seed in asked[task]:
                    r.update(success=False, asked_for_help=True, help_keyframe=1)
                else:
                    r["success"] = ok
                rows.append(r)
    res = summarise(run, rows, tmp_path)
    a = res["abstention"]["ua-calibrated+abstain"]
    assert a["base"] == "ua-calibrated"
    ta = a["per_task"]["A-v1"]
    assert (ta["asked"], ta["completed"], ta["completed_successes"]) == (3, 1, 1)
    assert (ta["failures_avoided"], ta["successes_given_up"], ta["accepted_mismatch"]) == (2, 1, 0)
    tb = a["per_task"]["B-v1"]
    assert tb["success_completed"] == pytest.approx(2 / 3)
    o = a["overall"]
    assert (o["episodes"], o["asked"], o["completed"], o["failures_avoided"]) == (8, 4, 4, 3)
    assert o["success_completed"] == 0.75 and o["help_rate"] == 0.5
    assert o["failure_rate_accepted"] == 0.25
    lo, hi = o["success_completed_ci95"]  # Wilson 95 % for 3 of 4, by hand
    z = 1.959964
    c = (0.75 + z * z / 8) / (1 + z * z / 4)
    h = z * math.sqrt(0.75 * 0.25 / 4 + z * z / 64) / (1 + z * z / 4)
    assert (lo, hi) == (pytest.approx(c - h, abs=1e-4), pytest.approx(c + h, abs=1e-4))
    assert "failures avoided" in (tmp_path / "results.md").read_text()
    # an accepted episode whose outcome differs from the base's is reported, not hidden
    rows[-1]["success"] = not rows[-1]["success"]
    res = summarise(run, rows, tmp_path)
    assert res["abstention"]["ua-calibrated+abstain"]["per_task"]["B-v1"]["accepted_mismatch"] == 1


def _keyframe_episodes(rng, n: int, lengths=(2, 3, 4, 5, 6)):
    """``n`` synthetic episodes in the keyframe log's shape: per keyframe a risk ``u ~ U(0, 1)``,
    and the episode fails with probability ``(max u) ** 3`` (a known failure process)."""
    k = rng.choice(lengths, size=n)
    groups = np.repeat(np.arange(n), k)
    keyframe = np.concatenate([np.arange(x) for x in k])
    risk = rng.uniform(size=groups.size)
    worst = episode_risk(risk, groups, keyframe, how="max")
    failed = rng.uniform(size=n) < worst**3
    return risk, groups, keyframe, failed


def _true_failure_rate(lam: float, lengths=(2, 3, 4, 5, 6)) -> float:
    """The failure rate among the episodes whose max risk is <= lam, by hand: for K keyframes
    max u has density K m^(K-1), so E[fail; max <= lam] = E[m^3; m <= lam] = K/(K+3) lam^(K+3)
    and P(max <= lam) = lam^K (each length equally likely)."""
    lam = min(max(lam, 0.0), 1.0)
    num = sum(k / (k + 3) * lam ** (k + 3) for k in lengths)
    den = sum(lam**k for k in lengths)
    return num / den if den > 0 else 0.0


def _accepted_by_the_module(threshold: float, rule: str, risk, groups, keyframe) -> np.ndarray:
    """Runs :class:`HelpRequest` keyframe by keyframe as the env does (an episode ends at its first
    request): which episodes play to their end without asking."""
    module = HelpRequest(threshold, rule=rule)
    asked = np.zeros(int(groups.max()) + 1, dtype=bool)
    for k in range(int(keyframe.max()) + 1):
        at = np.flatnonzero((keyframe == k) & ~asked[groups])
        if not at.size:
            continue
        td = TensorDict(
            {"risk": torch.as_tensor(risk[at]), "keyframe": torch.as_tensor(keyframe[at])[:, None]},
            batch_size=[at.size],
        )
        asked[groups[at[module(td)[HELP_KEY].reshape(-1).numpy()]]] = True
    return ~asked


def test_max_rule_keeps_its_guarantee_on_synthetic_keyframe_logs():
    # The studies' setting (selective_risk="max"): certify learn_then_test on the calib episodes'
    # max risk, deploy HelpRequest(rule="max"). Over many draws the deployed failure rate among
    # accepted episodes (by hand, for the known process) exceeds epsilon in at most ~delta of them.
    # Deploying the max certificate with the first-keyframe rule (a mutation of the module that
    # looks at keyframe 0 only) breaks it: the simulation sees violations when there are some.
    eps, delta, draws, n = 0.2, 0.1, 200, 300
    rng = np.random.default_rng(7)
    violations = first_rule_violations = certified = 0
    deployed = []
    for _ in range(draws):
        risk, groups, keyframe, failed = _keyframe_episodes(rng, n)
        res = learn_then_test(
            episode_risk(risk, groups, keyframe, how="max"), failed, epsilon=eps, delta=delta
        )
        certified += res.valid
        violations += _true_failure_rate(res.threshold) > eps
        if res.valid:  # deployed on fresh episodes, by the module, as the env runs it
            test = _keyframe_episodes(rng, 4000)
            first = _accepted_by_the_module(res.threshold, "first", *test[:3])
            first_rule_violations += test[3][first].mean() > eps
            accepted = _accepted_by_the_module(res.threshold, "max", *test[:3])
            deployed.append((test[3][accepted].mean(), _true_failure_rate(res.threshold)))
    tolerance = 3 * math.sqrt(delta * (1 - delta) / draws)
    assert violations / draws <= delta + tolerance
    assert certified / draws > 0.7  # not vacuous
    assert first_rule_violations / certified > 0.9
    # the hand formula is the deployed rate: mean over draws of 4,000-episode estimates
    measured, by_hand = np.mean(deployed, axis=0)
    assert abs(measured - by_hand) < 0.005


def test_the_max_rule_module_accepts_exactly_the_episodes_below_the_threshold():
    # The deployed module accepts what the certificate speaks of: episodes whose max risk (rule
    # "max") or first risk (rule "first") is <= the threshold, for thresholds at and between risks.
    rng = np.random.default_rng(8)
    risk, groups, keyframe, _ = _keyframe_episodes(rng, 500)
    for threshold in (0.3, float(np.sort(risk)[700]), 0.9):
        for rule, how in (("max", "max"), ("first", "first")):
            accepted = _accepted_by_the_module(threshold, rule, risk, groups, keyframe)
            expected = episode_risk(risk, groups, keyframe, how=how) <= threshold
            assert (accepted == expected).all()
