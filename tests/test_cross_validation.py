"""Calibration variants (:mod:`uatorchrl.calibration.cross_validation`, and their use in
``calibrate`` and ``sweep``) against references that are not their code.

References: NLL / ECE written out by hand on tiny inputs; a brute-force transcription of k-fold
cross-validation over episodes (an explicit loop over ``seeds[i::k]``, ``T`` by
``scipy.optimize.minimize_scalar`` over ``log T`` of an NLL computed with ``torch.log_softmax``,
separability read directly off ``argmax == target``); a keyframe bootstrap looped in numpy; and
synthetic caches run through ``calibrate`` / ``sweep`` with ``calibration_set`` and
``load_actor`` monkeypatched (as in ``tests/test_sweep_reference.py``).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar
from tensordict import TensorDict

from uatorchrl.calibration import calibrate as calibrate_mod
from uatorchrl.calibration import sweep as sweep_mod
from uatorchrl.calibration.cross_validation import (
    bootstrap_ece,
    bootstrap_nll,
    cross_validate,
    cross_validated_nll,
    episode_folds,
    fit_head_temperatures,
    is_separable,
)
from uatorchrl.config import CalibrateConfig, SweepConfig, load_config
from uatorchrl.errors import ConfigError
from uatorchrl.heads import flat_translation_index
from uatorchrl.metrics import expected_calibration_error
from uatorchrl.modules.temperature import TemperatureScaler

torch.set_num_threads(1)

HEADS = ("translation", "rotation", "gripper", "collision")
SUB = {"translation": 1, "rotation": 3, "gripper": 1, "collision": 1}


# ---------------------------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------------------------
def rows_of(head: str, z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical rows ``[M, C]`` and labels ``[M]``, reshaped by hand."""
    n = z.shape[0]
    if head == "translation":
        return z.reshape(n, -1), y.reshape(-1)
    return z.reshape(-1, z.shape[-1]), y.reshape(-1)


def ref_nll(z: torch.Tensor, y: torch.Tensor, head: str, t: float) -> float:
    """Mean over samples of the head's CE (rotation: the sum over its 3 axes) at ``T = t``."""
    rows, yy = rows_of(head, z.double(), y)
    lp = torch.log_softmax(rows / t, dim=-1).gather(1, yy[:, None]).squeeze(1)
    return float(-lp.reshape(-1, SUB[head]).sum(1).mean())


def ref_fit(logits: dict, target: dict, heads) -> float:
    """argmin_T of the summed-over-heads NLL, by bounded Brent search over log T."""
    res = minimize_scalar(
        lambda u: sum(ref_nll(logits[h], target[h], h, math.exp(u)) for h in heads),
        bounds=(-7.0, 7.0),
        method="bounded",
        options={"xatol": 1e-10},
    )
    return math.exp(res.x)


def all_correct(z: torch.Tensor, y: torch.Tensor, head: str) -> bool:
    rows, yy = rows_of(head, z, y)
    return bool((rows.argmax(-1) == yy).all())


def ref_cv(logits: dict, target: dict, ep: list[int], k: int, mode: str) -> dict[str, float]:
    """Brute-force k-fold CV over episodes; ``mode`` "t1", "shared" or "per_head" (separable
    heads, i.e. all-correct on the training folds, get the fold's shared T)."""
    heads = [h for h in HEADS if h in logits]
    ep_a = np.asarray(ep)
    seeds = sorted(set(ep))
    total = dict.fromkeys(heads, 0.0)
    for i in range(k):
        fold = seeds[i::k]
        test = torch.from_numpy(np.isin(ep_a, fold))
        train = ~test
        tr_l = {h: logits[h][train] for h in heads}
        tr_t = {h: target[h][train] for h in heads}
        if mode == "t1":
            temps = dict.fromkeys(heads, 1.0)
        else:
            shared = ref_fit(tr_l, tr_t, heads)
            temps = dict.fromkeys(heads, shared)
            if mode == "per_head":
                for h in heads:
                    if not all_correct(tr_l[h], tr_t[h], h):
                        temps[h] = ref_fit(tr_l, tr_t, [h])
        for h in heads:
            nll = ref_nll(logits[h][test], target[h][test], h, temps[h])
            total[h] += nll * int(test.sum())
    n = len(ep)
    out = {h: v / n for h, v in total.items()}
    out["joint"] = sum(out.values())
    return out


def draw(z: torch.Tensor, t0: float, g: torch.Generator) -> torch.Tensor:
    """Labels drawn from softmax(rows / t0) (rows: the last dim)."""
    p = torch.softmax(z.double().reshape(-1, z.shape[-1]) / t0, dim=-1)
    return torch.multinomial(p, 1, generator=g).reshape(z.shape[:-1])


def synthetic(episodes: int, per_episode: int, seed: int = 0, v: int = 4, r: int = 6):
    """A four-head cache with correlated keyframes within an episode (a shared per-episode
    logit offset) and labels drawn at a different temperature per head; ids 100, 101, ..."""
    g = torch.Generator().manual_seed(seed)
    n = episodes * per_episode
    e_idx = torch.arange(n) // per_episode
    off = torch.randn(episodes, v, v, v, generator=g)
    tz = 2.5 * torch.randn(n, v, v, v, generator=g) + 2.0 * off[e_idx]
    ty = draw(tz.reshape(n, -1), 2.0, g)
    rz = 2.0 * torch.randn(n, 3, r, generator=g)
    gz = 3.0 * torch.randn(n, 2, generator=g)
    cz = 3.0 * torch.randn(n, 2, generator=g)
    # float64: the library's metrics then run in float64 too, so references agree to ~1e-12
    logits = {"translation": tz, "rotation": rz, "gripper": gz, "collision": cz}
    logits = {h: v.double() for h, v in logits.items()}
    target = {
        "translation": ty,
        "rotation": draw(rz, 0.7, g),
        "gripper": draw(gz, 1.5, g),
        "collision": draw(cz, 3.0, g),
    }
    return logits, target, (e_idx + 100).tolist()


# ---------------------------------------------------------------------------------------------
# Hand-computed values
# ---------------------------------------------------------------------------------------------
def test_cv_nll_by_hand_unequal_episodes() -> None:
    """Constant logits [1, 0]: the fitted T gives p(0) = sigmoid(1/T) = the training folds'
    fraction q of label 0. Episodes 0: [0,0,1], 1: [0,0,0,1], 2: [0,1]; folds=3 (one episode
    each). Held out 0: q = 4/6; held out 1: q = 3/5; held out 2: q = 5/7. The mean is over the
    9 keyframes (not over the 3 unequal folds)."""
    y = torch.tensor([0, 0, 1, 0, 0, 0, 1, 0, 1])
    ep = [0, 0, 0, 1, 1, 1, 1, 2, 2]
    z = torch.tensor([[1.0, 0.0]] * 9, dtype=torch.float64)
    total = (
        2 * math.log(6 / 4)
        + math.log(6 / 2)
        + 3 * math.log(5 / 3)
        + math.log(5 / 2)
        + math.log(7 / 5)
        + math.log(7 / 2)
    )
    t1 = (6 * -math.log(1 / (1 + math.exp(-1))) + 3 * -math.log(1 / (1 + math.exp(1)))) / 9
    for per_head in (False, True):
        cv = cross_validated_nll({"collision": z}, {"collision": y}, ep, 3, per_head=per_head)
        assert cv["collision"] == pytest.approx(total / 9, rel=1e-7)
        assert cv["joint"] == pytest.approx(total / 9, rel=1e-7)
        assert cv["collision_t1"] == pytest.approx(t1, rel=1e-9)
        assert cv["folds"] == 3.0
    # the per-fold temperatures: sigmoid(1 / T) = q
    temps = cross_validate({"collision": z}, {"collision": y}, ep, 3)["temperatures"]["shared"]
    want = [1 / math.log(q / (1 - q)) for q in (4 / 6, 3 / 5, 5 / 7)]
    assert temps == pytest.approx(want, rel=1e-6)


def test_episode_folds_by_hand_and_errors() -> None:
    masks = episode_folds(torch.tensor([9, 4, 4, 7, 9, 2]), folds=2)  # sorted ids 2, 4, 7, 9
    assert [m.tolist() for m in masks] == [
        [False, False, False, True, False, True],  # 2, 7
        [True, True, True, False, True, False],  # 4, 9
    ]
    assert len(episode_folds([0, 1, 2], folds=5)) == 3  # one fold per episode
    with pytest.raises(ValueError, match="folds must be an integer >= 2"):
        episode_folds([0, 1], folds=1)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        episode_folds([3, 3, 3], folds=2)
    with pytest.raises(ValueError, match="one episode id per keyframe"):
        cross_validated_nll(
            {"gripper": torch.zeros(3, 2)}, {"gripper": torch.zeros(3).long()}, [0, 1]
        )


def test_bootstrap_ece_by_hand() -> None:
    """Episode A: two keyframes at conf sigmoid(2) (one right, one wrong); episode B: one at
    conf 0.5 (tie, argmax 0), wrong. 15 bins: sigmoid(2) = 0.881 in (13/15, 14/15], 0.5 in
    (7/15, 8/15]. Resamples: AA -> |0.5 - 0.881|, BB -> 0.5, AB -> the full sample. With 2
    episodes the 2.5 / 97.5 % percentiles are the smallest and largest of these (each of AA and
    BB has probability 1/4)."""
    s = 1 / (1 + math.exp(-2))
    z = torch.tensor([[2.0, 0.0], [2.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([0, 1, 1])
    full = 2 / 3 * abs(0.5 - s) + 1 / 3 * 0.5
    ece, lo, hi = bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", [5, 5, 8])
    assert ece == pytest.approx(full, abs=1e-12)
    assert lo == pytest.approx(min(abs(0.5 - s), 0.5, full), abs=1e-12)
    assert hi == pytest.approx(max(abs(0.5 - s), 0.5, full), abs=1e-12)
    # one episode: the interval is the point
    assert bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", [1, 1, 1]) == pytest.approx(
        (full, full, full), abs=1e-12
    )
    # temperature= divides first: T = 2 -> conf sigmoid(1)
    s1 = 1 / (1 + math.exp(-1))
    got = bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", [1, 1, 1], temperature=2.0)
    assert got[0] == pytest.approx(2 / 3 * abs(0.5 - s1) + 1 / 3 * 0.5, abs=1e-12)
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", [1, 1, 1], n_boot=0)


@pytest.mark.parametrize("heads", ["translation", HEADS])
def test_bootstrap_nll_matches_a_loop_over_resamples(heads) -> None:
    """Each resample rebuilt by hand (the drawn episodes' keyframes concatenated, duplicates
    kept) and its NLL computed with ``log_softmax`` (:func:`ref_nll`); per-head temperatures;
    episodes of unequal length, ids not contiguous."""
    logits, target, ep = synthetic(7, 3, seed=4)
    keep = [i for i in range(len(ep)) if not (ep[i] % 3 == 0 and i % 3 == 1)]
    logits = {h: v[keep] for h, v in logits.items()}
    target = {h: v[keep] for h, v in target.items()}
    ep = np.array([ep[i] for i in keep])
    temps = {"translation": 1.7, "rotation": 0.6, "gripper": 2.0, "collision": 1.2}
    hs = [heads] if isinstance(heads, str) else list(heads)
    n_boot = 50
    ids = np.unique(ep)
    draws = np.random.default_rng(3).integers(0, len(ids), size=(n_boot, len(ids)))
    means = []
    for d in draws:
        idx = torch.tensor(np.concatenate([np.flatnonzero(ep == ids[j]) for j in d]))
        means.append(sum(ref_nll(logits[h][idx], target[h][idx], h, temps[h]) for h in hs))
    want = sum(ref_nll(logits[h], target[h], h, temps[h]) for h in hs)
    got = bootstrap_nll(logits, target, heads, ep, n_boot=n_boot, seed=3, temperature=temps)
    assert got[0] == pytest.approx(want, rel=1e-9)
    assert got[1] == pytest.approx(np.percentile(means, 2.5), rel=1e-9)
    assert got[2] == pytest.approx(np.percentile(means, 97.5), rel=1e-9)
    assert got[1] < want < got[2]
    # a scalar temperature applies to every head
    one = bootstrap_nll(logits, target, heads, ep, n_boot=5, temperature=2.0)
    assert one[0] == pytest.approx(sum(ref_nll(logits[h], target[h], h, 2.0) for h in hs))
    with pytest.raises(ValueError, match="temperature"):
        bootstrap_nll(logits, target, heads, ep, temperature=0.0)
    with pytest.raises(ValueError, match="no logits"):
        bootstrap_nll(logits, target, "nonsense", ep)


def test_is_separable_truth_table() -> None:
    assert is_separable(1e-4, converged=False, accuracy=1.0)
    assert is_separable(1e-4, converged=False, accuracy=0.99)  # NLL still decreasing at bound
    assert is_separable(1e-4, converged=True, accuracy=1.0)
    assert not is_separable(1e-4, converged=True, accuracy=0.99)  # a true optimum at the bound
    assert not is_separable(0.01, converged=False, accuracy=1.0)  # not at the bound
    # constant rows: every argmax "correct" by tie-break but f' = 0, T stays at 1
    z = torch.zeros(4, 2)
    ht = fit_head_temperatures({"gripper": z}, {"gripper": torch.zeros(4, dtype=torch.long)})
    assert ht.own["gripper"] == pytest.approx(1.0) and not ht.separable["gripper"]


# ---------------------------------------------------------------------------------------------
# Cross-validated NLL against the brute-force transcription
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("per_head", [False, True])
def test_cv_nll_matches_brute_force(per_head: bool) -> None:
    """Unequal episodes (2 or 3 keyframes), ids not contiguous in the keyframe order, 4 folds
    over 10 episodes (sizes 3, 3, 2, 2)."""
    logits, target, ep = synthetic(10, 3, seed=1)
    keep = [i for i in range(len(ep)) if not (ep[i] % 2 and i % 3 == 2)]
    perm = torch.randperm(len(keep), generator=torch.Generator().manual_seed(3))
    idx = torch.tensor(keep)[perm]
    logits = {h: v[idx] for h, v in logits.items()}
    target = {h: v[idx] for h, v in target.items()}
    ep = [ep[i] for i in idx.tolist()]
    mode = "per_head" if per_head else "shared"
    got = cross_validated_nll(logits, target, ep, folds=4, per_head=per_head)
    want = ref_cv(logits, target, ep, 4, mode)
    t1 = ref_cv(logits, target, ep, 4, "t1")
    for h in [*HEADS, "joint"]:
        assert got[h] == pytest.approx(want[h], rel=1e-6), h
        assert got[f"{h}_t1"] == pytest.approx(t1[h], rel=1e-9), h
    assert got["joint"] < got["joint_t1"]  # labels drawn at T != 1: fitting helps held out
    if per_head:
        assert all(got[f"separable_{h}"] == 0.0 for h in HEADS)
        shared = ref_cv(logits, target, ep, 4, "shared")
        assert got["joint"] < shared["joint"]  # heads drawn at different T0


def test_separable_head_gets_the_shared_temperature() -> None:
    """Gripper correct on every keyframe but one (episode 103). The fold holding out 103 trains
    on a separable gripper: its own T runs to 1e-4 and would cost ~margin / 1e-4 nats on the
    held-out error; the treatment gives it that fold's shared T. Other folds see the error and
    fit a finite own T."""
    logits, target, ep = synthetic(8, 3, seed=2)
    gz = logits["gripper"]
    y = gz.argmax(-1)
    bad = ep.index(103)
    y[bad] = 1 - y[bad]
    target["gripper"] = y

    full = fit_head_temperatures(logits, target)
    assert not full.separable["gripper"]  # the full set holds the error
    without = {h: v[torch.tensor(ep) != 103] for h, v in logits.items()}
    without_t = {h: v[torch.tensor(ep) != 103] for h, v in target.items()}
    ht = fit_head_temperatures(without, without_t)
    assert ht.separable == {
        "translation": False,
        "rotation": False,
        "gripper": True,
        "collision": False,
    }
    assert ht.own["gripper"] == pytest.approx(1e-4) and ht.accuracy["gripper"] == 1.0
    assert (
        ht.treated["gripper"]
        == ht.shared
        == pytest.approx(ref_fit(without, without_t, HEADS), rel=1e-6)
    )
    for h in ("translation", "rotation", "collision"):
        assert (
            ht.treated[h] == ht.own[h] == pytest.approx(ref_fit(without, without_t, [h]), rel=1e-6)
        )

    got = cross_validated_nll(logits, target, ep, folds=4, per_head=True)
    want = ref_cv(logits, target, ep, 4, "per_head")
    assert got["separable_gripper"] == 1.0 and got["separable_translation"] == 0.0
    for h in [*HEADS, "joint"]:
        assert got[h] == pytest.approx(want[h], rel=1e-6), h
    # without the treatment the held-out error alone would cost margin / 1e-4 / N nats
    margin = float(gz[bad].max() - gz[bad].min())
    assert margin / 1e-4 / len(ep) > 100 * got["gripper"]


# ---------------------------------------------------------------------------------------------
# Episode bootstrap
# ---------------------------------------------------------------------------------------------
def test_bootstrap_one_keyframe_per_episode_is_a_keyframe_bootstrap() -> None:
    logits, target, _ = synthetic(40, 1, seed=4)
    z, y = logits["translation"], target["translation"]
    ep = list(range(40))
    got = bootstrap_ece(logits, target, "translation", ep, n_boot=300, seed=7, n_bins=10)
    p = torch.softmax(z.double().reshape(40, -1), -1)
    conf = p.max(-1).values.numpy()
    correct = (p.argmax(-1) == y).numpy()
    rng = np.random.default_rng(7)
    draws = rng.integers(0, 40, size=(300, 40))
    eces = [
        expected_calibration_error(torch.from_numpy(conf[d]), torch.from_numpy(correct[d]), 10)
        for d in draws
    ]
    full = expected_calibration_error(torch.from_numpy(conf), torch.from_numpy(correct), 10)
    lo, hi = np.percentile(eces, [2.5, 97.5])
    assert got == pytest.approx((full, lo, hi), abs=1e-12)


def test_bootstrap_resamples_whole_episodes() -> None:
    """Episodes of 5 identical copies of one keyframe carry no more information than one
    keyframe each: an episode bootstrap gives exactly the same interval (the counts scale out of
    every bin); resampling keyframes would make it ~sqrt(5) narrower."""
    logits, target, _ = synthetic(30, 1, seed=5)
    one = bootstrap_ece(logits, target, "rotation", list(range(30)), n_boot=500, seed=1)
    rep = torch.arange(30).repeat_interleave(5)
    five = bootstrap_ece(
        {h: v[rep] for h, v in logits.items()},
        {h: v[rep] for h, v in target.items()},
        "rotation",
        rep.tolist(),
        n_boot=500,
        seed=1,
    )
    assert five == pytest.approx(one, abs=1e-12)
    assert one[2] - one[1] > 0.05


def test_bootstrap_contains_the_estimate_shrinks_and_is_deterministic() -> None:
    """An overconfident head (labels drawn at T0 = 2): the interval holds the full-sample ECE,
    and narrows with 16x the episodes (about 4x)."""
    widths = []
    for n_ep in (10, 160):
        logits, target, ep = synthetic(n_ep, 4, seed=6)
        ece, lo, hi = bootstrap_ece(logits, target, "translation", ep, n_boot=1000, seed=0)
        assert lo <= ece <= hi
        widths.append(hi - lo)
        again = bootstrap_ece(logits, target, "translation", ep, n_boot=1000, seed=0)
        assert again == (ece, lo, hi)
        other = bootstrap_ece(logits, target, "translation", ep, n_boot=1000, seed=1)
        assert other[0] == ece and other[1:] != (lo, hi)
    assert widths[1] < 0.5 * widths[0]


# ---------------------------------------------------------------------------------------------
# calibrate() on a synthetic cache
# ---------------------------------------------------------------------------------------------
def install_calibrate(monkeypatch: pytest.MonkeyPatch, tasks: dict[str, tuple]) -> None:
    def fake_calibration_set(actor, root, task, split, episodes, batch=8):
        logits, target, ep = tasks[task]
        n = len(ep)
        kf = TensorDict({"episode_seed": torch.tensor(ep).reshape(-1, 1)}, batch_size=[n])
        cache = SimpleNamespace(logits=logits, target=target)
        return kf, sorted(set(ep)), cache

    monkeypatch.setattr(calibrate_mod, "load_actor", lambda path: (None, {"tasks": list(tasks)}))
    monkeypatch.setattr(calibrate_mod, "calibration_set", fake_calibration_set)


def separable_gripper_task(seed: int = 8):
    logits, target, ep = synthetic(6, 3, seed=seed)
    target["gripper"] = logits["gripper"].argmax(-1)  # every gripper prediction right
    return logits, target, ep


@pytest.mark.parametrize("per_head", [False, True])
def test_calibrate_writes_the_new_columns(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, per_head: bool
) -> None:
    logits, target, ep = separable_gripper_task()
    install_calibrate(monkeypatch, {"A": (logits, target, ep)})
    out = tmp_path / "cal"
    cfg = load_config(
        CalibrateConfig,
        overrides=[f"out={out}", "episodes=6", "folds=3", "bootstrap=300", f"per_head={per_head}"],
    )
    result = calibrate_mod.calibrate(cfg)
    rows = json.loads((out / "calibration.json").read_text())
    assert rows == json.loads(json.dumps(result["rows"], default=str))
    by_head = {r["head"]: r for r in rows}
    assert list(by_head) == [*HEADS, "joint"]

    shared = ref_fit(logits, target, HEADS)
    want = {m: ref_cv(logits, target, ep, 3, m) for m in ("t1", "shared", "per_head")}
    for h, r in by_head.items():
        assert {"task", "head", "nll_before", "nll_after", "temperature"} <= set(r)
        assert r["cv_folds"] == 3
        for m in ("t1", "shared", "per_head"):
            assert r[f"cv_nll_{m}"] == pytest.approx(want[m][h], rel=1e-6), (h, m)
        assert r["cv_nll_t1"] == pytest.approx(r["nll_before"], rel=1e-9)  # each kf held out once
        assert r["separable"] is (None if h == "joint" else h == "gripper")
    # translation: the ECE before / after with its episode-bootstrap interval
    tr = by_head["translation"]
    t_tr = shared if not per_head else ref_fit(logits, target, ["translation"])
    assert tr["temperature"] == pytest.approx(t_tr, rel=1e-6)
    for when, t in (("before", 1.0), ("after", tr["temperature"])):
        ece, lo, hi = bootstrap_ece(logits, target, "translation", ep, 300, seed=0, temperature=t)
        assert (tr[f"ece_{when}"], tr[f"ece_{when}_lo"], tr[f"ece_{when}_hi"]) == pytest.approx(
            (ece, lo, hi), abs=1e-9
        )
    assert all(by_head[h][f"ece_{w}_lo"] is None for h in HEADS[1:] for w in ("before", "after"))
    # the NLL's interval (translation and joint): the same episode resamples, by a loop
    t_after = {h: by_head[h]["temperature"] for h in HEADS}
    ids = np.unique(ep)
    draws = np.random.default_rng(0).integers(0, len(ids), size=(300, len(ids)))
    for h, hs in (("translation", ["translation"]), ("joint", list(HEADS))):
        for when, t in (("before", dict.fromkeys(HEADS, 1.0)), ("after", t_after)):
            means = []
            for d in draws:
                idx = torch.tensor(
                    np.concatenate([np.flatnonzero(np.array(ep) == ids[j]) for j in d])
                )
                means.append(sum(ref_nll(logits[k][idx], target[k][idx], k, t[k]) for k in hs))
            lo, hi = np.percentile(means, [2.5, 97.5])
            r = by_head[h]
            assert (r[f"nll_{when}_lo"], r[f"nll_{when}_hi"]) == pytest.approx((lo, hi), rel=1e-7)
            assert r[f"nll_{when}_lo"] <= r[f"nll_{when}"] <= r[f"nll_{when}_hi"]
    assert all(by_head[h][f"nll_{w}_lo"] is None for h in HEADS[1:] for w in ("before", "after"))

    # the separable gripper: per-head mode gives it the shared T, and says so
    md = (out / "calibration.md").read_text()
    assert "| task | head |" in md and "| CV NLL T=1 | CV NLL shared | CV NLL per-head |" in md
    grip_line = next(line for line in md.splitlines() if line.startswith("| A | gripper |"))
    assert grip_line.split("|")[4].strip().endswith("*")
    scaler = TemperatureScaler.load(out / "temperatures.json")
    temps = scaler.temperature("A")
    if per_head:
        assert by_head["gripper"]["temperature"] == pytest.approx(shared, rel=1e-6)
        assert temps["gripper"] == pytest.approx(shared, rel=1e-6)
        for h in ("rotation", "collision"):
            assert temps[h] == pytest.approx(ref_fit(logits, target, [h]), rel=1e-6)
        assert "per-head mode uses the task's shared T" in md
        assert by_head["joint"]["nll_after"] < by_head["joint"]["nll_before"]
    else:
        assert temps == pytest.approx(shared, rel=1e-6)
        assert "informational here" in md
    assert scaler.fits["A"]["n_samples"] == len(ep)
    with open(out / "calibration.csv") as f:
        assert [r["head"] for r in csv.DictReader(f)] == [*HEADS, "joint"]


def test_calibrate_reports_other_temperatures_on_the_same_demos(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # e.g. the nominal temperatures on demos recorded under a variation: NLL and ECE by hand
    logits, target, ep = synthetic(6, 3, seed=10)
    install_calibrate(monkeypatch, {"A": (logits, target, ep)})
    nominal = tmp_path / "nominal.json"
    TemperatureScaler(temperatures={"A": 2.0}).save(nominal)
    out = tmp_path / "cal"
    over = [f"out={out}", "folds=0", "bootstrap=200", f"compare_temperatures={nominal}"]
    calibrate_mod.calibrate(load_config(CalibrateConfig, overrides=over))
    rows = {r["head"]: r for r in json.loads((out / "calibration.json").read_text())}
    for h in HEADS:
        z = logits[h] / 2.0
        flat = z.reshape(z.shape[0], -1) if h == "translation" else z
        tgt = target[h].reshape(-1) if h == "translation" else target[h]
        if h == "rotation":  # three independent axes: the NLL sums them
            nll = -torch.log_softmax(z, -1).gather(-1, tgt[..., None]).squeeze(-1).sum(-1).mean()
        else:
            nll = -torch.log_softmax(flat, -1).gather(-1, tgt.reshape(-1, 1)).mean()
        assert rows[h]["temperature_compared"] == 2.0
        assert rows[h]["nll_compared"] == pytest.approx(float(nll), rel=1e-9), h
    ece, lo, hi = bootstrap_ece(logits, target, "translation", ep, 200, seed=0, temperature=2.0)
    tr = rows["translation"]
    assert (tr["ece_compared"], tr["ece_compared_lo"], tr["ece_compared_hi"]) == pytest.approx(
        (ece, lo, hi), abs=1e-9
    )
    assert "Compared with" in (out / "calibration.md").read_text()
    with pytest.raises(ConfigError, match="has no temperature for \\['A'\\]"):
        TemperatureScaler(temperatures={"B": 1.0}).save(nominal)
        calibrate_mod.calibrate(load_config(CalibrateConfig, overrides=over))


def test_calibrate_folds_and_bootstrap_off(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    install_calibrate(monkeypatch, {"A": separable_gripper_task(9)})
    out = tmp_path / "cal"
    over = [f"out={out}", "folds=0", "bootstrap=0"]
    calibrate_mod.calibrate(load_config(CalibrateConfig, overrides=over))
    rows = json.loads((out / "calibration.json").read_text())
    for r in rows:
        assert (
            r["cv_folds"] is r["cv_nll_shared"] is r["ece_before_lo"] is r["ece_after_hi"] is None
        )
    assert "| — | — | — | — | — |" in (out / "calibration.md").read_text()
    for bad, msg in (("folds=1", "folds must be 0"), ("bootstrap=-1", "bootstrap must be")):
        with pytest.raises(ConfigError, match=msg):
            calibrate_mod.calibrate(load_config(CalibrateConfig, overrides=[f"out={out}", bad]))


# ---------------------------------------------------------------------------------------------
# sweep(temperature_modes=[shared, per_head])
# ---------------------------------------------------------------------------------------------
V = 8
GRID = (V, V, V)
CENTRE, SPIKE = (2, 2, 2), (6, 6, 6)
S = math.log(100.0)  # the spike's logit
BG = -8.0


def near_heatmap() -> torch.Tensor:
    """A 27-voxel cube at logit 0 around the expert's voxel (CENTRE) and one spike of logit
    ln 100 far away (SPIKE, 5.2 voxels from the cube). Exact tau 2 (the 27-cube): the spike wins
    iff 100 ** (1 / T) > 27 (+ background ~1e-3), i.e. iff T < ln 100 / ln 27 = 1.397."""
    z = torch.full(GRID, BG)
    for d in itertools.product((-1, 0, 1), repeat=3):
        z[tuple(c + o for c, o in zip(CENTRE, d))] = 0.0
    z[SPIKE] = S
    return z


def per_head_wins_task(n_episodes: int = 4, per_episode: int = 2):
    """Every keyframe the same: translation as :func:`near_heatmap`, the expert at CENTRE; the
    other heads always right (rotation 72 bins, target logit 4; gripper/collision margin 2).
    Translation's own T is ~1.87 (the cube wins: a hit); the three always-right heads pull the
    shared T down to ~0.80 (the spike wins: a miss). Every fold trains on identical keyframes,
    so both temperatures are the same in every fold."""
    n = n_episodes * per_episode
    rot = torch.zeros(n, 3, 72)
    rot[:, :, 5] = 4.0
    g = torch.tensor([[1.0, -1.0]]).expand(n, 2).clone()
    logits = {
        "translation": near_heatmap().expand(n, *GRID).clone(),
        "rotation": rot,
        "gripper": g,
        "collision": g.clone(),
    }
    target = {
        "translation": flat_translation_index(torch.tensor([CENTRE] * n), GRID),
        "rotation": torch.full((n, 3), 5),
        "gripper": torch.zeros(n, dtype=torch.long),
        "collision": torch.zeros(n, dtype=torch.long),
    }
    ep = (torch.arange(n) // per_episode + 20).tolist()
    return logits, target, ep


def install_sweep(monkeypatch: pytest.MonkeyPatch, logits, target, ep) -> None:
    def fake_calibration_set(actor, root, task, split, episodes, batch=8):
        kf = {"episode_seed": torch.tensor(ep).reshape(-1, 1)}
        return kf, sorted(set(ep)), SimpleNamespace(logits=logits, target=target)

    monkeypatch.setattr(sweep_mod, "load_actor", lambda path: (None, {"tasks": ["T"]}))
    monkeypatch.setattr(sweep_mod, "calibration_set", fake_calibration_set)


def test_sweep_chooses_per_head_when_it_wins(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """hits out of 8:        shared T (0.80)   per-head T (1.87)
    greedy (argmax: SPIKE)          0                 0
    exact tau 1.0 (one voxel)       0                 0
    exact tau 2.0 (27-cube)         0                 8   <- chosen, per_head
    """
    logits, target, ep = per_head_wins_task()
    shared, own = ref_fit(logits, target, HEADS), ref_fit(logits, target, ["translation"])
    assert shared < S / math.log(27) < own  # the premise of the construction
    install_sweep(monkeypatch, logits, target, ep)
    cfg = load_config(
        SweepConfig,
        overrides=[
            f"out={tmp_path / 'selector.json'}",
            "taus=[1.0,2.0]",
            "folds=2",
            "temperature_modes=[shared,per_head]",
        ],
    )
    result = sweep_mod.sweep(cfg)
    got = {
        (r["method"], r["tau"], r["temperature_mode"]): r["hit_rate"] for r in result["candidates"]
    }
    assert got == {
        ("greedy", None, None): 0.0,
        ("exact", 1.0, "shared"): 0.0,
        ("exact", 1.0, "per_head"): 0.0,
        ("exact", 2.0, "shared"): 0.0,
        ("exact", 2.0, "per_head"): 1.0,
    }
    assert result["chosen"] == {
        "tau": 2.0,
        "distance": "euclidean",
        "selection": "exact",
        "temperature_mode": "per_head",
    }
    assert result["temperature_modes"] == ["shared", "per_head"]
    assert json.loads((tmp_path / "selector.json").read_text()) == result

    # the default (shared only) keeps the old rows and chosen, without a temperature_mode
    cfg = load_config(
        SweepConfig, overrides=[f"out={tmp_path / 's.json'}", "taus=[1.0,2.0]", "folds=2"]
    )
    plain = sweep_mod.sweep(cfg)
    assert all("temperature_mode" not in r for r in plain["candidates"])
    assert "temperature_modes" not in plain and plain["best_hit_rate"] == 0.0
    assert plain["chosen"] == {"tau": 1.0, "distance": "euclidean", "selection": "exact"}


def test_sweep_per_head_separable_translation_uses_the_shared_t() -> None:
    """Translation separable on the training keyframes (every expert voxel the argmax): its own
    T runs to 1e-4, so per_head mode uses the shared T, pinned by the gripper's errors."""
    logits, target, _ = synthetic(4, 2, seed=10)
    target["translation"] = logits["translation"].reshape(8, -1).argmax(-1)
    train = torch.ones(8, dtype=torch.bool)
    temps = sweep_mod._fold_temperatures(
        SimpleNamespace(logits=logits, target=target), train, ["per_head"]
    )
    assert temps["per_head"] == pytest.approx(ref_fit(logits, target, HEADS), rel=1e-6)


def test_sweep_temperature_modes_errors(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    install_sweep(monkeypatch, *per_head_wins_task())
    out = f"out={tmp_path / 'x.json'}"
    with pytest.raises(ConfigError, match="temperature_modes must be"):
        sweep_mod.sweep(load_config(SweepConfig, overrides=[out, "temperature_modes=[own]"]))
    with pytest.raises(ConfigError, match="needs calibrated=true"):
        sweep_mod.sweep(
            load_config(
                SweepConfig,
                overrides=[out, "calibrated=false", "temperature_modes=[shared,per_head]"],
            )
        )
