"""The failure-prediction report (uatorchrl/studies/failure_report.py, ``uatorchrl failure``)
end to end on hand-made evaluation folders (no simulation), against independent computations:
scikit-learn's logistic regression and roc_auc_score on the same rows, learn_then_test called
directly, a numpy ECE, a numpy softmax and the Clopper-Pearson formula for the conformal sets."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest
import torch
from _logs import raw_lines
from scipy.stats import beta
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score, roc_curve
from sklearn.preprocessing import StandardScaler

from uatorchrl.calibration.selective import learn_then_test
from uatorchrl.cli import main
from uatorchrl.config import ConformalSetsConfig, FailureConfig, load_config
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    KEYFRAMES_FILE,
    EpisodeLog,
    fingerprint,
    write_run_file,
)
from uatorchrl.heads import HEADS
from uatorchrl.studies.failure_report import (
    ABLATIONS,
    DEFAULT_FEATURES,
    TranslationLogits,
    conformal_report,
    conformal_rows,
    failure_report,
    load_rollouts,
)

TASKS = ["PickCube-v1", "PushCube-v1"]
STRATEGY = "ua-calibrated"


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _folder(path, split: str, n_per_task: int, seed: int, checkpoint_sha256: str = "ab" * 32):
    """An evaluation folder as ``uatorchrl evaluate`` writes it: run.json, then per episode its
    keyframe block and its episode line; success depends on the episode's max probability."""
    base = {"calib": 1_000_000, "test": 2_000_000}[split]
    run = {
        "checkpoint_sha256": checkpoint_sha256,
        "temperatures_sha256": "cd" * 32,
        "signal_temperatures_sha256": "cd" * 32,
        "split": split,
        "max_keyframes": 10,
        "cameras": "default",
        "tau": 5.0,
        "distance": "euclidean",
        "selection": "exact",
        "search_size": None,
        "selector_extra": None,
        "tasks": TASKS,
        "strategies": ["greedy", STRATEGY],
        "seeds": list(range(base, base + n_per_task)),
    }
    write_run_file(path, run)
    rng = np.random.default_rng(seed)
    stale = {**run, "max_keyframes": 5}  # rows of an earlier run of other settings
    kf_rows, ep_rows = [], []
    for task in TASKS:
        for s in run["seeds"]:
            others = [
                ("greedy", fingerprint(run, "greedy")),
                (STRATEGY, fingerprint(stale, STRATEGY)),
            ]
            for strategy, fp in [(STRATEGY, fingerprint(run, STRATEGY))] + others * (s % 20 == 0):
                quality = rng.normal()
                success = bool(rng.uniform() < _sigmoid(4.0 * quality))
                if strategy == "greedy" or fp != fingerprint(run, STRATEGY):
                    success = False  # must never be read
                tag = {"task": task, "strategy": strategy, "seed": s, "fingerprint": fp}
                n_kf = int(rng.integers(2, 5))
                for k in range(n_kf):
                    mp = float(_sigmoid(quality + 0.3 * rng.normal()))
                    row = {**tag, "signal_temperatures_sha256": run["signal_temperatures_sha256"]}
                    row.update(
                        keyframe=k, max_prob=mp, entropy=float(4 - 2 * mp + 0.2 * rng.normal())
                    )
                    row["calibrated/max_prob"] = float(np.clip(mp + 0.05 * rng.normal(), 0, 1))
                    row["calibrated/entropy"] = row["entropy"] + 0.1
                    row["neighbourhood_score"] = float(rng.uniform())  # pure noise
                    for h in HEADS:
                        row[f"confidence/{h}"] = mp if h == "translation" else float(rng.uniform())
                        row[f"calibrated/confidence/{h}"] = row[f"confidence/{h}"]
                    kf_rows.append(row)
                ep_rows.append({**tag, "success": success, "keyframes": n_kf})
    # one block each (fast: one fsync); every keyframe line is in the file before its episode's
    for name, rows in ((KEYFRAMES_FILE, kf_rows), (EPISODES_FILE, ep_rows)):
        log = EpisodeLog(path / name)
        log.write_many(rows)
        log.close()
    return run


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("failure")
    _folder(root / "calib", "calib", 200, seed=1)
    _folder(root / "test", "test", 120, seed=2)
    return root


@pytest.fixture(scope="module")
def report(folders):
    """The command run end to end, and what it wrote."""
    out = folders / "out"
    args = [f"calib={folders / 'calib'}", f"test={folders / 'test'}", f"out={out}"]
    assert main(["failure", *args, "bootstrap=200", "epsilons=[0.2,0.3,0.4]"]) == 0
    return json.loads((out / "uncertainty.json").read_text()), out


def _episode_table(folder, model_features, predict):
    """Per episode of the run's ua-calibrated rows (read from the raw files): failed, risk at
    keyframe 0, max risk."""
    run = json.loads((folder / "run.json").read_text())
    fp = run["fingerprints"][STRATEGY]
    success = {}
    for line in raw_lines(folder / EPISODES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp:
            success[(r["task"], r["seed"])] = r["success"]
    first, worst = {}, {}
    for line in raw_lines(folder / KEYFRAMES_FILE):
        r = json.loads(line)
        key = (r["task"], r["seed"])
        if r["strategy"] != STRATEGY or r["fingerprint"] != fp:
            continue
        risk = 1.0 - predict(np.array([[r[f] for f in model_features]]))[0]
        worst[key] = max(worst.get(key, -1.0), risk)
        if r["keyframe"] == 0:
            first[key] = risk
    keys = sorted(success)
    return (
        keys,
        np.array([not success[k] for k in keys]),
        np.array([first[k] for k in keys]),
        np.array([worst[k] for k in keys]),
    )


def test_schema_and_counts(report):
    doc, out = report
    for key in ("auroc_first_keyframe", "auroc_episode"):
        assert set(doc[key]) >= {"value", "ci95"} and len(doc[key]["ci95"]) == 2
        lo, hi = doc[key]["ci95"]
        assert lo <= doc[key]["value"] <= hi
    assert isinstance(doc["success_ece"], float) and doc["conformal_sets"] == []
    assert [r["epsilon"] for r in doc["selective"]] == [0.2, 0.3, 0.4]
    for r in doc["selective"]:
        assert set(r) >= {
            "epsilon",
            "delta",
            "threshold",
            "test_failure_rate_accepted",
            "test_accepted_share",
        }
    c = doc["counts"]  # only this run's ua-calibrated rows: greedy and stale rows are ignored
    assert c["calib_episodes"] == 400 and c["test_episodes"] == 240
    assert c["calib_fit_episodes"] == c["calib_ltt_episodes"] == 200 and not c["ltt_in_sample"]
    assert 0.3 < c["test_failure_rate"] < 0.7
    assert doc["model"]["features"] == list(DEFAULT_FEATURES)
    for name in ("uncertainty.md", "success_model.json", "reliability_success.png"):
        assert (out / name).stat().st_size > 0
    for r in doc["selective"]:
        assert (out / r["figure"]).read_bytes()[:4] == b"\x89PNG"
    md = (out / "uncertainty.md").read_text()
    assert "AUROC, first keyframe" in md and "## Ablation" in md and "## Selective" in md


def _fit_rows(calib, doc, feats):
    """From the raw files of a calib folder: per episode of this run's strategy, its success,
    and the (keyframe, features) rows of the episodes the predictor was fitted on (those not in
    the report's Learn-then-Test hold-out)."""
    ltt = {tuple(e) for e in doc["ltt_episodes"]}
    fp = json.loads((calib / "run.json").read_text())["fingerprints"][STRATEGY]
    ok, rows = {}, {}
    for line in raw_lines(calib / EPISODES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp:
            ok[(r["task"], r["seed"])] = r["success"]
    for line in raw_lines(calib / KEYFRAMES_FILE):
        r = json.loads(line)
        key = (r["task"], r["seed"])
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp and key not in ltt:
            rows.setdefault(key, []).append((r["keyframe"], [r[f] for f in feats]))
    return ok, rows


def _independent_predict(folders, doc, out):
    """The success model refitted independently (StandardScaler + LogisticRegression, each
    keyframe row weighing the same: the default weighting): ``(features, predict)``."""
    feats = json.loads((out / "success_model.json").read_text())["features"]
    X, y = [], []
    ok, rows = _fit_rows(folders / "calib", doc, feats)
    for key, frames in rows.items():
        for _, x in frames:
            X.append(x)
            y.append(int(ok[key]))
    X, y = np.array(X), np.array(y)
    scaler = StandardScaler().fit(X)
    clf = LogisticRegression(C=1.0, max_iter=1000).fit(scaler.transform(X), y)
    return feats, lambda x: clf.predict_proba(scaler.transform(x))[:, 1]


def test_model_and_aurocs_match_sklearn(report, folders):
    doc, out = report
    model = json.loads((out / "success_model.json").read_text())
    feats = model["features"]
    # refit independently: StandardScaler + LogisticRegression, each keyframe row weighing the
    # same (the default weighting)
    X, y, groups = [], [], []
    ok, rows = _fit_rows(folders / "calib", doc, feats)
    for key, frames in rows.items():
        for _, x in frames:
            X.append(x)
            y.append(int(ok[key]))
            groups.append(key)
    X, y = np.array(X), np.array(y)
    assert doc["settings"]["weighting"] == "keyframe"
    scaler = StandardScaler().fit(X)
    clf = LogisticRegression(C=1.0, max_iter=1000).fit(scaler.transform(X), y)

    def predict(x):
        return clf.predict_proba(scaler.transform(x))[:, 1]

    keys, failed, first, worst = _episode_table(folders / "test", feats, predict)
    assert len(keys) == 240
    assert doc["auroc_first_keyframe"]["value"] == pytest.approx(
        roc_auc_score(failed, first), abs=1e-6
    )
    assert doc["auroc_episode"]["value"] == pytest.approx(roc_auc_score(failed, worst), abs=1e-6)
    assert doc["auroc_episode"]["value"] > 0.75  # success is driven by max_prob
    # at every keyframe k, among the episodes that reached it: the risk at k
    test = folders / "test"
    fp_test = json.loads((test / "run.json").read_text())["fingerprints"][STRATEGY]
    failed_of = dict(zip(keys, failed))
    at: dict[int, list[tuple[float, bool]]] = {}
    for line in raw_lines(test / KEYFRAMES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp_test:
            risk = 1.0 - predict(np.array([[r[f] for f in feats]]))[0]
            at.setdefault(r["keyframe"], []).append((risk, failed_of[(r["task"], r["seed"])]))
    by_k = {e["keyframe"]: e for e in doc["auroc_by_keyframe"]}
    assert sorted(by_k) == sorted(at) == [0, 1, 2, 3]
    for k, pairs in at.items():
        risk_k, failed_k = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        assert (by_k[k]["n"], by_k[k]["n_failed"]) == (len(pairs), int(failed_k.sum()))
        assert by_k[k]["value"] == pytest.approx(roc_auc_score(failed_k, risk_k), abs=1e-6)
    assert by_k[0]["value"] == doc["auroc_first_keyframe"]["value"]
    within = []
    for task in TASKS:  # per task, at the first keyframe
        m = np.array([k[0] == task for k in keys])
        within.append(roc_auc_score(failed[m], first[m]))
        assert doc["per_task"][task]["auroc_first_keyframe"]["value"] == pytest.approx(
            within[-1], abs=1e-6
        )
    assert doc["auroc_first_keyframe_within_task"]["mean"] == pytest.approx(np.mean(within))
    # TPR at FPR 10 %: sklearn's ROC points, the best TPR among those with FPR <= 0.1
    for name, risk in (("first_keyframe", first), ("episode", worst)):
        fpr, tpr, _ = roc_curve(failed, risk)
        assert doc["tpr_at_fpr10"][name] == pytest.approx(tpr[fpr <= 0.1].max(), abs=1e-6)
    # ECE of P(success) at the first keyframe, 10 equal-width right-closed bins
    p, ok_ = 1.0 - first, ~failed
    edges = np.linspace(0.0, 1.0, 11)
    b = np.clip(np.searchsorted(edges, p, side="left") - 1, 0, 9)
    ece = sum(abs(ok_[b == i].mean() - p[b == i].mean()) * (b == i).mean() for i in set(b))
    assert doc["success_ece"] == pytest.approx(ece, abs=1e-4)


def test_ablation_grid(report):
    doc, _ = report
    rows = doc["ablation"]
    assert [r["name"] for r in rows[:5]] == [
        "default", "keyframe index only", "default without the keyframe index",
        "task prior only", "default + task prior",
    ]  # fmt: skip
    assert len(rows) == 5 + len(ABLATIONS) + 1 == 17
    assert len({tuple(r["features"]) for r in rows[5:-1]}) == len(ABLATIONS)
    # last, the default features fitted with the other weighting, and every row's ECE
    assert rows[-1]["name"] == "default, the other weighting (episode)"
    assert rows[-1]["weighting"] == "episode" and rows[-1]["features"] == rows[0]["features"]
    assert {r["weighting"] for r in rows[:-1]} == {"keyframe"} == {doc["settings"]["weighting"]}
    assert rows[0]["success_ece"] == doc["success_ece"]
    assert rows[-1]["auroc_first_keyframe"] != rows[0]["auroc_first_keyframe"]
    by = {r["name"]: r for r in rows}
    assert by["keyframe index only"]["features"] == ["keyframe"]
    assert by["default without the keyframe index"]["features"] == [
        f for f in DEFAULT_FEATURES if f != "keyframe"
    ]
    # the clock alone: one risk for every first keyframe (AUROC exactly 1/2), and here, where
    # an episode's length does not depend on its outcome, no better than chance over it either
    clock = by["keyframe index only"]
    assert clock["auroc_first_keyframe"]["value"] == 0.5
    assert abs(clock["auroc_episode"]["value"] - 0.5) < 0.1
    assert clock["auroc_still_running"] == 0.5
    assert by["task prior only"]["features"] == ["task_prior"]
    assert by["default + task prior"]["features"] == [*DEFAULT_FEATURES, "task_prior"]
    signal = by["max_prob, raw, translation"]["auroc_episode"]["value"]
    noise = by["neighbourhood_score, raw, translation"]["auroc_episode"]["value"]
    assert signal > 0.75 and abs(noise - 0.5) < 0.15 and signal > noise + 0.15
    for r in rows:
        assert "skipped" not in r and r["auroc_first_keyframe"]["ci95"] is not None


def test_task_prior_is_the_fit_episodes_success_rate(report, folders):
    """The task prior of the ablation: (k + 1) / (n + 2) per task over the calib episodes the
    predictor is fitted on (not the held-out ones); one value per task, so alone it ranks the
    test episodes by their task: its AUROC is that of the rate itself (or its mirror, by the
    sign the fit gives it)."""
    doc, _ = report
    calib = folders / "calib"
    fp = json.loads((calib / "run.json").read_text())["fingerprints"][STRATEGY]
    ltt = {tuple(e) for e in doc["ltt_episodes"]}
    ok: dict[str, list[bool]] = {}
    for line in raw_lines(calib / EPISODES_FILE):
        r = json.loads(line)
        if (
            r["strategy"] == STRATEGY
            and r["fingerprint"] == fp
            and (r["task"], r["seed"]) not in ltt
        ):
            ok.setdefault(r["task"], []).append(r["success"])
    prior = {t: (sum(v) + 1) / (len(v) + 2) for t, v in ok.items()}
    assert sorted(len(v) for v in ok.values()) == [100, 100]
    test = folders / "test"
    fp = json.loads((test / "run.json").read_text())["fingerprints"][STRATEGY]
    failed, score = [], []
    for line in raw_lines(test / EPISODES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp:
            failed.append(not r["success"])
            score.append(-prior[r["task"]])
    auc = roc_auc_score(failed, score)
    row = next(r for r in doc["ablation"] if r["name"] == "task prior only")
    assert min(abs(row["auroc_first_keyframe"]["value"] - a) for a in (auc, 1 - auc)) < 1e-9


def _check_thresholds_against_direct_calls(doc, out, folders, risk: str) -> None:
    """Every selective row of ``doc`` is Learn then Test on the held-out calib episodes' ``risk``
    ("first": at keyframe 0, "max": over the episode) and its test numbers accept the test
    episodes whose risk is below it (both risks recomputed from the raw files)."""
    from uatorchrl.modules.success_predictor import load_success_model

    model = load_success_model(out / "success_model.json")
    ltt = {tuple(e) for e in doc["ltt_episodes"]}
    pick = 2 if risk == "first" else 3
    calib = _episode_table(folders / "calib", model.features, model.success_probability)
    keys, failed, r = calib[0], calib[1], calib[pick]
    held = np.array([k in ltt for k in keys])
    test = _episode_table(folders / "test", model.features, model.success_probability)
    t_failed, t_r = test[1], test[pick]
    for row in doc["selective"]:
        res = learn_then_test(r[held], failed[held], row["epsilon"], 0.1)
        thr = res.threshold if math.isfinite(res.threshold) else None
        assert row["threshold"] == pytest.approx(thr, rel=1e-12) and row["valid"] == res.valid
        acc = t_r <= (res.threshold if thr is not None else -np.inf)
        assert row["test_accepted_share"] == pytest.approx(acc.mean())
        if acc.any():
            assert row["test_failure_rate_accepted"] == pytest.approx(t_failed[acc].mean())
    assert any(r["valid"] for r in doc["selective"])  # something is certified at 0.4


def test_learn_then_test_threshold_matches_a_direct_call(report, folders):
    doc, out = report
    _check_thresholds_against_direct_calls(doc, out, folders, "first")


def test_split_checks_and_cli_errors(folders, tmp_path, capsys):
    calib, test = folders / "calib", folders / "test"
    with pytest.raises(ConfigError, match=r"split='test'.*fitted on calib rollouts.*calib=<dir>"):
        failure_report(test, test, tmp_path)
    with pytest.raises(ConfigError, match=r"split='calib'.*judged on test rollouts.*test=<dir>"):
        failure_report(calib, calib, tmp_path)
    with pytest.raises(ConfigError, match="weighting must be 'keyframe' or 'episode'"):
        failure_report(calib, test, tmp_path, weighting="row")
    with pytest.raises(ConfigError, match="no run.json"):
        load_rollouts(tmp_path, "calib", STRATEGY)
    with pytest.raises(ConfigError, match="holds no 'ua-uncalibrated' episodes"):
        load_rollouts(calib, "calib", "ua-uncalibrated")
    assert main(["failure", f"calib={test}", f"test={calib}", f"out={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "split='test'" in err and err.count("\n") == 1
    # a test folder of another checkpoint is refused
    other = tmp_path / "other"
    _folder(other, "test", 5, seed=3, checkpoint_sha256="ff" * 32)
    with pytest.raises(ConfigError, match=r"differ in \['checkpoint_sha256'\]"):
        failure_report(calib, other, tmp_path)


def test_config_defaults_are_the_functions_defaults():
    cfg = load_config(FailureConfig)
    params = inspect.signature(failure_report).parameters
    for name in ("strategy", "epsilons", "delta", "bootstrap", "bins", "C", "isotonic"):
        default = params[name].default
        assert getattr(cfg, name) == (list(default) if isinstance(default, tuple) else default)
    for name in ("ltt_holdout", "selective_risk", "bound", "min_accepted", "seed", "features",
                 "weighting"):  # fmt: skip
        assert getattr(cfg, name) == params[name].default
    c, params = ConformalSetsConfig(), inspect.signature(conformal_report).parameters
    assert c.epsilons == list(params["epsilons"].default)
    for name in ("calib_episodes", "test_episodes", "calibrated", "batch"):
        assert getattr(c, name) == params[name].default


def _logits(n: int, seed: int) -> TranslationLogits:
    g = torch.Generator().manual_seed(seed)
    logits = 2.0 * torch.randn(n, 4, 4, 4, generator=g)
    target = torch.multinomial(torch.softmax(logits.reshape(n, -1) / 2.0, -1), 1, generator=g)
    bounds = torch.tensor([0.0, 0.0, 0.0, 0.4, 0.4, 0.4]).expand(n, 6)  # 10 cm voxels
    return TranslationLogits(logits, target[:, 0], bounds, torch.arange(n) // 4)


def test_conformal_rows_against_a_hand_computation():
    cal, test = _logits(60, 0), _logits(50, 1)
    rows = conformal_rows("T", cal, test, [0.1, 0.2], temperature=2.0)

    def probs(d):
        z = d.logits.reshape(d.logits.shape[0], -1).double().numpy() / 2.0
        e = np.exp(z - z.max(1, keepdims=True))
        return e / e.sum(1, keepdims=True)

    p_cal, p_test = probs(cal), probs(test)
    s_cal = 1.0 - p_cal[np.arange(60), cal.target.numpy()]
    s_test = 1.0 - p_test[np.arange(50), test.target.numpy()]
    for row, eps in zip(rows, (0.1, 0.2)):
        k = math.ceil(61 * (1 - eps) - 1e-9)  # 55 and 49
        qhat = np.sort(s_cal)[k - 1]
        covered = int((s_test <= qhat).sum())
        size = (1.0 - p_test <= qhat).sum(1)
        assert (row["k"], row["n"], row["n_calib"], row["covered"]) == (k, 50, 60, covered)
        assert row["qhat"] == pytest.approx(qhat, abs=1e-6)
        assert row["coverage"] == covered / 50
        assert row["mean_set_voxels"] == pytest.approx(size.mean())
        assert row["mean_set_cm3"] == pytest.approx(1000.0 * size.mean())
        lo = beta.ppf(0.025, covered, 50 - covered + 1) if covered else 0.0
        hi = beta.ppf(0.975, covered + 1, 50 - covered) if covered < 50 else 1.0
        assert row["coverage_ci95"] == pytest.approx([lo, hi])
        assert row["target_in_ci95"] == (lo <= 1 - eps <= hi)
        assert (row["n_calib_episodes"], row["n_test_episodes"]) == (15, 13)


def test_conformal_report_with_an_injected_source_fills_the_report(folders, tmp_path):
    data = {
        ("A", "calib"): _logits(40, 2),
        ("A", "test"): _logits(30, 3),
        ("B", "calib"): _logits(40, 4),
        ("B", "test"): _logits(30, 5),
    }
    seen = []

    def source(task, split, root, episodes):
        seen.append((task, split, root, episodes))
        return data[task, split]

    temps = {"A": 2.0, "B": {h: 1.5 for h in HEADS}}
    rows, inputs = conformal_report(
        None, temps, "cal_root", "test_root", ["A", "B"], (0.2,), source=source
    )
    assert seen == [
        ("A", "calib", "cal_root", 25),
        ("A", "test", "test_root", None),
        ("B", "calib", "cal_root", 25),
        ("B", "test", "test_root", None),
    ]
    assert (
        rows[0]
        == conformal_rows("A", data["A", "calib"], data["A", "test"], [0.2], temperature=2.0)[0]
    )
    assert rows[1]["temperature"] == 1.5 and rows[1]["task"] == "B"
    with pytest.raises(ConfigError, match="no temperature for B"):
        conformal_report(None, {"A": 2.0}, "c", "t", ["A", "B"], source=source)
    doc = failure_report(
        folders / "calib",
        folders / "test",
        tmp_path,
        bootstrap=0,
        epsilons=(0.3,),
        figures=False,
        conformal_sets=rows,
        conformal_inputs=inputs,
    )
    assert [(r["task"], r["epsilon"]) for r in doc["conformal_sets"]] == [("A", 0.2), ("B", 0.2)]
    assert set(doc["conformal_sets"][0]) >= {"task", "epsilon", "coverage", "n", "mean_set_voxels"}
    assert doc["auroc_episode"]["ci95"] is None  # bootstrap=0: no interval
    assert "## Conformal voxel sets" in (tmp_path / "uncertainty.md").read_text()


def test_certifying_before_the_test_rollouts_gives_the_same_model_and_thresholds(report, folders):
    # `uatorchrl failure test=null` (before any test episode: what a +abstain strategy deploys)
    # must certify what the full report later certifies: no test rollout may move a threshold
    doc, out = report
    early = folders / "early"
    args = [f"calib={folders / 'calib'}", "test=null", f"out={early}", "epsilons=[0.2,0.3,0.4]"]
    assert main(["failure", *args, "bootstrap=200"]) == 0
    first = json.loads((early / "uncertainty.json").read_text())
    assert (early / "success_model.json").read_bytes() == (out / "success_model.json").read_bytes()
    assert first["inputs"]["test"] is None and first["auroc_first_keyframe"] is None
    assert first["ltt_episodes"] == doc["ltt_episodes"]
    for a, b in zip(first["selective"], doc["selective"], strict=True):
        assert (a["epsilon"], a["threshold"], a["valid"]) == (
            b["epsilon"],
            b["threshold"],
            b["valid"],
        )
        assert a["calib_accepted_share"] == b["calib_accepted_share"]
        assert a["test_accepted_share"] is None
    assert first["settings"] == doc["settings"]
    assert "calibration only" in (early / "uncertainty.md").read_text()


def test_max_risk_threshold_matches_a_direct_call_on_the_max_risk(report, folders, tmp_path):
    # selective_risk="max" (stop at the first keyframe whose risk passes the threshold), the
    # setting the studies ran: its thresholds are Learn then Test on each held-out calib
    # episode's *maximum* risk, and its test numbers accept an episode whose maximum is below it
    doc_first, _ = report
    out = tmp_path / "max"
    args = [f"calib={folders / 'calib'}", f"test={folders / 'test'}", f"out={out}"]
    assert main(["failure", *args, "bootstrap=0", "epsilons=[0.2,0.3,0.4]",
                 "selective_risk=max"]) == 0  # fmt: skip
    doc = json.loads((out / "uncertainty.json").read_text())
    _check_thresholds_against_direct_calls(doc, out, folders, "max")
    # where help comes: per test episode, the first keyframe whose risk passes the threshold
    feats, predict = _independent_predict(folders, doc, out)
    test = folders / "test"
    fp = json.loads((test / "run.json").read_text())["fingerprints"][STRATEGY]
    seqs: dict = {}
    for line in raw_lines(test / KEYFRAMES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp:
            risk = 1.0 - predict(np.array([[r[f] for f in feats]]))[0]
            seqs.setdefault((r["task"], r["seed"]), []).append((r["keyframe"], risk))
    failed = {}
    for line in raw_lines(test / EPISODES_FILE):
        r = json.loads(line)
        if r["strategy"] == STRATEGY and r["fingerprint"] == fp:
            failed[(r["task"], r["seed"])] = not r["success"]
    checked = 0
    for row in doc["selective"]:
        if not row["valid"]:
            assert row["test_help_keyframe_median"] is None
            continue
        thr = row["threshold"]
        at = {k: next((kf for kf, x in sorted(v) if x > thr + 1e-9), None) for k, v in seqs.items()}
        handed = [k for k, a in at.items() if a is not None]
        assert row["test_help_keyframe_median"] == pytest.approx(
            float(np.median([at[k] for k in handed]))
        )
        lost = [k for k in handed if failed[k]]
        assert row["test_help_early_share_of_failures"] == pytest.approx(
            np.mean([at[k] <= 1 for k in lost])
        )
        assert doc["help_keyframe"][f"{row['epsilon']:g}"] == row["test_help_keyframe_median"]
        checked += 1
    assert checked
    # and they are not the first-keyframe ones
    assert [r["threshold"] for r in doc["selective"]] != [
        r["threshold"] for r in doc_first["selective"]
    ]


def test_cross_validated_fit_choice_matches_a_hand_loop(folders, tmp_path):
    # cv_folds=5: C and weighting chosen from the grid by pooled out-of-fold first-keyframe log
    # loss over the calib fit episodes. Reference: scikit-learn fitted fold by fold here, with
    # the folds written out by hand (sorted (task, seed), fold j % 5) and the episode weights
    # N / (E * rows of the episode); a numpy ECE. No test folder is read (test=null).
    out = tmp_path / "cv"
    argv = [f"calib={folders / 'calib'}", "test=null", f"out={out}", "cv_folds=5",
            "cv_C=[0.01,1.0]", "bootstrap=0"]  # fmt: skip
    assert main(["failure", *argv]) == 0
    doc = json.loads((out / "uncertainty.json").read_text())
    feats = list(doc["model"]["features"])
    ok, rows = _fit_rows(folders / "calib", doc, feats)
    keys = sorted(rows)
    fold = {k: j % 5 for j, k in enumerate(keys)}
    expected = []
    for C in (0.01, 1.0):
        for weighting in ("keyframe", "episode"):
            p_first, success = [], []
            for f in range(5):
                train = [k for k in keys if fold[k] != f]
                X = np.array([x for k in train for _, x in rows[k]])
                y = np.array([int(ok[k]) for k in train for _ in rows[k]])
                n_rows = np.array([len(rows[k]) for k in train for _ in rows[k]])
                w = np.ones(len(y)) if weighting == "keyframe" else len(y) / (len(train) * n_rows)
                scaler = StandardScaler().fit(X)
                clf = LogisticRegression(C=C, max_iter=1000)
                clf.fit(scaler.transform(X), y, sample_weight=w)
                for k in (k for k in keys if fold[k] == f):
                    x0 = min(rows[k])[1]  # the first keyframe's features
                    p_first.append(clf.predict_proba(scaler.transform([x0]))[0, 1])
                    success.append(bool(ok[k]))
            p, s = np.array(p_first), np.array(success)
            loss = -np.mean(np.where(s, np.log(p), np.log1p(-p)))
            bins = np.clip(np.ceil(p * 10).astype(int) - 1, 0, 9)  # right-closed, equal width
            ece = sum(abs(p[bins == b].mean() - s[bins == b].mean()) * (bins == b).mean()
                      for b in range(10) if (bins == b).any())  # fmt: skip
            expected.append((C, weighting, loss, ece))
    got = doc["fit_choice"]["candidates"]
    assert [(r["C"], r["weighting"]) for r in got] == [(c, w) for c, w, _, _ in expected]
    for r, (_, _, loss, ece) in zip(got, expected):
        assert r["log_loss_first"] == pytest.approx(loss, abs=1e-6)
        assert r["ece_first"] == pytest.approx(ece, abs=1e-6)
        assert r["episodes"] == len(keys)
    best = min(range(len(expected)), key=lambda i: expected[i][2])
    chosen = {"C": expected[best][0], "weighting": expected[best][1]}
    assert doc["fit_choice"]["chosen"] == chosen
    # the deployed model is the chosen setting refitted on every fit episode
    assert (
        doc["settings"]["C"] == chosen["C"] and doc["settings"]["weighting"] == chosen["weighting"]
    )
    assert (doc["model"]["C"], doc["model"]["weighting"]) == (chosen["C"], chosen["weighting"])
    # the heavy penalty is worse out of fold on this signal-driven data
    assert expected[best][0] == 1.0


def test_cross_validation_errors(folders, tmp_path, capsys):
    base = [f"calib={folders / 'calib'}", "test=null", f"out={tmp_path / 'x'}", "bootstrap=0"]
    for bad, names in (("cv_folds=1", "cv_folds must be 0"), ("cv_folds=5 cv_C=[0]", "cv_C must be"),
                       ("cv_folds=5 cv_weightings=[row]", "cv_weightings"),
                       ("cv_folds=100000", "needs at least 100000 fit episodes")):  # fmt: skip
        capsys.readouterr()
        assert main(["failure", *base, *bad.split()]) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and names in err[0], (bad, err)


def _first_keyframe_rows(folder, split: str, seed: int, drop: int = 0) -> list[dict]:
    """Regenerated-first-keyframe rows of a folder's episodes: every signal column noise but
    the privileged distance, which is 10 cm on a failure and 2 cm on a success (plus noise)."""
    from uatorchrl.studies.first_keyframe import FEATURE_SETS, FIRST_KEYFRAME_FILE

    cols = sorted({c for f in FEATURE_SETS.values() for c in f})
    rng = np.random.default_rng(seed)
    rows = []
    for e in load_rollouts(folder / split, split, STRATEGY).episodes[drop:]:
        r = {"task": e["task"], "seed": e["seed"], "strategy": STRATEGY,
             "success": e["success"], "matches_log": True}  # fmt: skip
        r.update({c: float(rng.normal()) for c in cols})
        r["privileged/expert_distance_cm"] = (2.0 if e["success"] else 10.0) + rng.normal()
        rows.append(r)
    (folder / "fk" / split).mkdir(parents=True, exist_ok=True)
    log = EpisodeLog(folder / "fk" / split / FIRST_KEYFRAME_FILE)
    log.write_many(rows)
    log.close()
    return rows


def test_first_keyframe_part_in_the_report(folders, tmp_path, monkeypatch):
    import functools

    from uatorchrl.studies import first_keyframe as fk_mod

    # one C and two folds: the wiring is under test here (the fits: tests/test_first_keyframe.py)
    for name in ("first_keyframe_report", "early_help_report"):
        fn = getattr(fk_mod, name)
        monkeypatch.setattr(fk_mod, name, functools.partial(fn, Cs=(1.0,), folds=2))
    calib = _first_keyframe_rows(folders, "calib", 5)
    test = _first_keyframe_rows(folders, "test", 6)
    out = tmp_path / "out"
    args = [f"calib={folders / 'calib'}", f"test={folders / 'test'}", f"out={out}",
            "bootstrap=0", f"first_keyframe={folders / 'fk'}"]  # fmt: skip
    assert main(["failure", *args]) == 0
    doc = json.loads((out / "uncertainty.json").read_text())
    fk = doc["first_keyframe"]
    assert (fk["calib_episodes"], fk["test_episodes"]) == (len(calib), len(test)) == (400, 240)
    eh = fk["early_help"]
    assert eh["calib_fit_episodes"] + eh["calib_ltt_episodes"] == 400
    assert eh["test_episodes"] == 240 and {r["epsilon"] for r in eh["rows"]} == {0.1, 0.2, 0.3}
    priv = doc["auroc_first_keyframe_privileged"]
    want_priv = next(r for r in fk["rows"] if r["name"] == "privileged" and r["task_prior"])
    assert priv["pooled"] == want_priv["auroc"] and "task_prior" in priv["features"]
    # by hand: the expert's distance alone ranks the test failures (sklearn), as the row does
    failed = [not r["success"] for r in test]
    alone = roc_auc_score(failed, [r["privileged/expert_distance_cm"] for r in test])
    assert alone > 0.95 and priv["pooled"] == pytest.approx(alone, abs=0.03)
    heat = next(r for r in fk["rows"] if r["name"] == "heatmap" and not r["task_prior"])
    assert heat["auroc"] < priv["pooled"] - 0.2  # noise signals: far below the reference
    md = (out / "uncertainty.md").read_text()
    assert "## Before the first move" in md and "| privileged | yes |" in md

    # rows that are not these episodes', or not their observation, or missing: one clear error
    bad = tmp_path / "bad"
    for split, rows in (("calib", calib), ("test", test[1:])):
        (bad / split).mkdir(parents=True)
        log = EpisodeLog(bad / split / "first_keyframe.jsonl")
        log.write_many(rows)
        log.close()
    with pytest.raises(ConfigError, match="covers 239 of the 240 test episodes"):
        failure_report(folders / "calib", folders / "test", tmp_path / "o2", bootstrap=0,
                       figures=False, first_keyframe=bad)  # fmt: skip
    log = EpisodeLog(bad / "test" / "first_keyframe.jsonl")
    log.write_many([{**test[0], "matches_log": False}])
    log.close()
    with pytest.raises(ConfigError, match="did not see their episode's observation"):
        failure_report(folders / "calib", folders / "test", tmp_path / "o2", bootstrap=0,
                       figures=False, first_keyframe=bad)  # fmt: skip
    with pytest.raises(ConfigError, match="no rows in"):
        failure_report(folders / "calib", folders / "test", tmp_path / "o2", bootstrap=0,
                       figures=False, first_keyframe=tmp_path / "nowhere")  # fmt: skip
    with pytest.raises(ConfigError, match="needs test rollouts"):
        failure_report(folders / "calib", None, tmp_path / "o2", first_keyframe=folders / "fk")
