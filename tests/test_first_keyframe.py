"""The first keyframe of finished rollouts, regenerated from their seeds in the real env: the same
observation the episode saw (its logged keyframe-0 signals and chosen voxel come back), the extra
signals added, an identical snapshot disagreeing by nothing, and a rerun adding no row."""

from __future__ import annotations

import json

import pytest
import torch
from _tiny_policy import tiny_policy_files

from uatorchrl.cli import run
from uatorchrl.evaluation.store import log_lines
from uatorchrl.studies.first_keyframe import FIRST_KEYFRAME_FILE, first_keyframe_signals

TASK = "PickCube-v1"


@pytest.mark.sim
def test_first_keyframes_come_back_with_the_extra_signals(tmp_path, pickcube_env):
    # pickcube_env: the session's env keeps the renderer warm for the envs built here
    ckpt, temps = tiny_policy_files(tmp_path)
    rollouts = tmp_path / "rollouts"
    args = [f"checkpoint={ckpt}", f"temperatures={temps}", "selector_file=null",
            f"tasks=[{TASK}]", "strategies=[greedy,ua-calibrated]", "episodes=2",
            "selector.tau=2", "collector.max_keyframes=2", "progress=false",
            f"out={rollouts}"]  # fmt: skip
    assert run("evaluate", args) == 0
    out = tmp_path / "first"
    path = first_keyframe_signals(ckpt, rollouts, "ua-calibrated", out, snapshots=[ckpt],
                                  tta_draws=2, privileged=True)  # fmt: skip
    rows = [json.loads(x) for x in log_lines(path)]
    assert sorted(r["seed"] for r in rows) == [2_000_000, 2_000_001]
    episodes = {json.loads(x)["seed"]: json.loads(x) for x in log_lines(rollouts / "episodes.jsonl")
                if json.loads(x)["strategy"] == "ua-calibrated"}  # fmt: skip
    for r in rows:
        assert r["matches_log"], r  # the episode's own first observation
        assert r["success"] == episodes[r["seed"]]["success"]
        for col in ("n_modes", "second_cm", "margin/gripper", "ensemble/js_translation",
                    "tta/spread_cm", "calibrated/max_prob"):  # fmt: skip
            assert col in r, col
        # the snapshot is the deployed checkpoint itself
        assert r["ensemble/argmax_spread_cm"] == 0.0 and r["ensemble/gripper_agreement"] == 1.0
    # privileged: the expert's first keyframe target against the chosen voxel's centre, by hand
    from uatorchrl.data.recorder import record_expert_episode

    for r in rows:
        ep = record_expert_episode(pickcube_env, r["seed"])
        target = ep.keyframes[0]["action"][:3].double()
        bounds = torch.tensor(pickcube_env.spec_task.scene_bounds, dtype=torch.float64)
        size = (bounds[3:] - bounds[:3]) / 8  # the tiny actor's 8 voxels
        centre = bounds[:3] + (torch.tensor(r["chosen_voxel"], dtype=torch.float64) + 0.5) * size
        want = float(100 * (centre - target).norm())
        assert r["privileged/expert_distance_cm"] == pytest.approx(want, rel=1e-6)
        assert r["privileged/expert_success"] == ep.success
    # resumed: nothing to add
    first_keyframe_signals(ckpt, rollouts, "ua-calibrated", out, snapshots=[ckpt], tta_draws=2)
    assert len(log_lines(out / FIRST_KEYFRAME_FILE)) == 2
    with pytest.raises(ValueError, match="is not the checkpoint"):
        first_keyframe_signals(temps, rollouts, "ua-calibrated", out)
    with pytest.raises(ValueError, match="has no ua-uncalibrated episodes"):
        first_keyframe_signals(ckpt, rollouts, "ua-uncalibrated", out)


def _synthetic_rows(n_per_task: int, seed: int) -> list[dict]:
    """Three tasks of base rates 0.2 / 0.5 / 0.8; within a task, success follows one signal
    (the ensemble's divergence), the heatmap's columns are noise."""
    import numpy as np

    from uatorchrl.studies.first_keyframe import FEATURE_SETS

    rng = np.random.default_rng(seed)
    rows = []
    for t, base in (("A", -1.4), ("B", 0.0), ("C", 1.4)):
        for i in range(n_per_task):
            js = rng.normal()
            row = {"task": t, "seed": i, **{f: float(rng.normal()) for f in FEATURE_SETS["all"]}}
            row["ensemble/js_translation"] = float(js)
            row["second_cm"] = None if i % 7 == 0 else row["second_cm"]  # undefined on some
            row["success"] = bool(rng.uniform() < 1 / (1 + np.exp(-(base - 2.0 * js))))
            rows.append(row)
    return rows


def test_first_keyframe_report_against_a_hand_refit():
    import numpy as np
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import log_loss, roc_auc_score, roc_curve
    from sklearn.preprocessing import StandardScaler

    from uatorchrl.studies.first_keyframe import FEATURE_SETS, first_keyframe_report

    calib, test = _synthetic_rows(120, 0), _synthetic_rows(200, 1)
    sets = {k: FEATURE_SETS[k] for k in ("heatmap", "heatmap+ensemble", "all")}
    doc = first_keyframe_report(calib, test, feature_sets=sets, Cs=(0.01, 1.0))
    by = {(r["name"], r["task_prior"]): r for r in doc["rows"]}
    assert len(by) == 7 and doc["calib_episodes"] == 360
    # the signal that carries success within a task is found; the noise is not
    assert by["heatmap+ensemble", False]["auroc_within_task"]["mean"] > 0.75
    assert abs(by["heatmap", False]["auroc_within_task"]["mean"] - 0.5) < 0.1
    assert by["heatmap", True]["auroc"] > by["heatmap", False]["auroc"] + 0.1  # the prior helps
    # by hand: the CV choice of C, the refit and its test numbers
    r = by["heatmap+ensemble", False]
    feats = list(FEATURE_SETS["heatmap+ensemble"])
    calib = sorted(calib, key=lambda x: (x["task"], x["seed"]))

    def matrix(rows, fill=None):
        x = np.array([[np.nan if q[f] is None else q[f] for f in feats] for q in rows], float)
        fill = np.nanmean(x, 0) if fill is None else fill
        return np.where(np.isnan(x), fill, x), fill

    xc, fill = matrix(calib)
    xt, _ = matrix(test, fill)
    yc = np.array([q["success"] for q in calib], int)
    folds = np.arange(len(calib)) % 5
    losses = []
    for c in (0.01, 1.0):
        p = np.zeros(len(calib))
        for i in range(5):
            s = StandardScaler().fit(xc[folds != i])
            m = LogisticRegression(C=c, max_iter=2000).fit(s.transform(xc[folds != i]),
                                                           yc[folds != i])  # fmt: skip
            p[folds == i] = m.predict_proba(s.transform(xc[folds == i]))[:, 1]
        losses.append(log_loss(yc, p))
    assert r["C"] == (0.01, 1.0)[int(np.argmin(losses))]
    assert r["cv_log_loss"] == pytest.approx(min(losses), rel=1e-6)
    s = StandardScaler().fit(xc)
    m = LogisticRegression(C=r["C"], max_iter=2000).fit(s.transform(xc), yc)
    risk = 1 - m.predict_proba(s.transform(xt))[:, 1]
    failed = np.array([not q["success"] for q in test])
    assert r["auroc"] == pytest.approx(roc_auc_score(failed, risk), abs=1e-9)
    tasks = np.array([q["task"] for q in test])
    for t in "ABC":
        want = roc_auc_score(failed[tasks == t], risk[tasks == t])
        assert r["auroc_within_task"]["per_task"][t] == pytest.approx(want, abs=1e-9)
    fpr, tpr, _ = roc_curve(failed, risk)
    assert r["tpr_at_fpr10"] == pytest.approx(tpr[fpr <= 0.1].max(), abs=1e-9)
    # each signal alone, no fit: its direction from calib, sklearn's AUROCs on test
    sig = {q["signal"]: q for q in doc["signals"]}
    assert set(sig) == {c for f in sets.values() for c in f}
    fc = np.array([not q["success"] for q in calib])
    for col, q in sig.items():
        vc = np.array([np.nan if x[col] is None else x[col] for x in calib], float)
        vt = np.array([np.nan if x[col] is None else x[col] for x in test], float)
        mc, mt = np.isfinite(vc), np.isfinite(vt)
        sign = 1.0 if roc_auc_score(fc[mc], vc[mc]) >= 0.5 else -1.0
        assert q["larger_means_failure"] is (sign > 0) and q["test_rows"] == int(mt.sum())
        assert q["auroc"] == pytest.approx(roc_auc_score(failed[mt], sign * vt[mt]), abs=1e-9)
        want = np.mean([roc_auc_score(failed[mt & (tasks == t)], sign * vt[mt & (tasks == t)])
                        for t in "ABC"])  # fmt: skip
        assert q["auroc_within_task_mean"] == pytest.approx(want, abs=1e-9)


def _ltt_by_hand(risk, failed, eps, delta, min_accepted):
    """Fixed-sequence testing over the distinct risks, strict to loose, transcribed from Learn
    then Test: the loosest threshold before the first null not rejected (None: nothing)."""
    import numpy as np
    from scipy.stats import binom

    best = None
    for lam in np.unique(risk):
        acc = risk <= lam
        m, k = int(acc.sum()), int(failed[acc].sum())
        if m < min_accepted or (1 - eps) ** m > delta:
            continue  # not in the sequence
        if binom.cdf(k, m, eps) > delta:
            break
        best = float(lam)
    return best


def test_early_help_is_certified_on_held_out_calib_rows_and_holds_on_test():
    import numpy as np
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    from uatorchrl.calibration.selective import default_min_accepted
    from uatorchrl.studies.failure_report import _ltt_holdout
    from uatorchrl.studies.first_keyframe import FEATURE_SETS, early_help_report

    calib, test = _synthetic_rows(200, 2), _synthetic_rows(1000, 3)
    sets = {"heatmap+ensemble": FEATURE_SETS["heatmap+ensemble"]}
    doc = early_help_report(calib, test, feature_sets=sets, epsilons=(0.1, 0.2), Cs=(1.0,))
    assert doc["calib_fit_episodes"] == doc["calib_ltt_episodes"] == 300
    by = {(r["name"], r["epsilon"]): r for r in doc["rows"]}
    assert set(by) == {("heatmap+ensemble", 0.1), ("heatmap+ensemble", 0.2),
                       ("task prior", 0.1), ("task prior", 0.2)}  # fmt: skip
    # by hand: fit on the rows not held out, certify on the held-out ones
    calib = sorted(calib, key=lambda x: (x["task"], x["seed"]))
    held = _ltt_holdout(calib, 0.5, 0)
    fit = [q for q, h in zip(calib, held) if not h]
    ltt = [q for q, h in zip(calib, held) if h]
    feats = list(FEATURE_SETS["heatmap+ensemble"])
    prior = {t: (sum(q["success"] for q in fit if q["task"] == t) + 1)
             / (sum(q["task"] == t for q in fit) + 2) for t in "ABC"}  # fmt: skip

    def x(rows):
        return np.array([[q[f] for f in feats] + [prior[q["task"]]] for q in rows], float)

    s = StandardScaler().fit(x(fit))
    m = LogisticRegression(C=1.0, max_iter=2000).fit(s.transform(x(fit)),
                                                     [q["success"] for q in fit])  # fmt: skip
    risk_l = 1 - m.predict_proba(s.transform(x(ltt)))[:, 1]
    risk_t = 1 - m.predict_proba(s.transform(x(test)))[:, 1]
    failed_l = np.array([not q["success"] for q in ltt])
    failed_t = np.array([not q["success"] for q in test])
    for eps in (0.1, 0.2):
        r = by["heatmap+ensemble", eps]
        want = _ltt_by_hand(risk_l, failed_l, eps, 0.1, default_min_accepted(eps, 0.1))
        assert r["valid"] and r["threshold"] == pytest.approx(want, rel=1e-9)
        acc = risk_t <= want
        assert r["test_n_accepted"] == acc.sum() and r["test_n_failed"] == failed_t[acc].sum()
        # the guarantee on 3,000 new episodes (the within-task signal makes it reachable)
        assert r["test_failure_rate_accepted"] <= eps + 0.03 and r["test_accepted_share"] > 0.05
        assert r["help_keyframe_median"] == 0.0
    # the prior alone accepts by task: task C (base rate 0.8) first, task A never
    r = by["task prior", 0.2]
    assert r["test_accepted_by_task"]["A"] == 0.0
    assert r["test_accepted_by_task"]["C"] >= r["test_accepted_by_task"]["B"]


def test_early_help_certifies_nothing_where_nothing_predicts_and_failure_is_common():
    import numpy as np

    from uatorchrl.studies.first_keyframe import early_help_report

    rng = np.random.default_rng(4)
    rows = [{"task": t, "seed": i, "success": bool(rng.uniform() < 0.4),
             "calibrated/max_prob": float(rng.normal())} for t in "AB" for i in range(100)]  # fmt: skip
    doc = early_help_report(rows, rows, feature_sets={"max": ["calibrated/max_prob"]},
                            epsilons=(0.1,))  # fmt: skip
    for r in doc["rows"]:
        assert not r["valid"] and r["threshold"] is None
        assert r["test_n_accepted"] == 0 and r["test_failure_rate_accepted"] is None
