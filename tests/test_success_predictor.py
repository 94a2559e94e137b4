"""The success predictor (uatorchrl/modules/success_predictor.py) against independent
references: scikit-learn pipelines fitted directly, the logistic score equations, roc_auc_score
(with sample weights for the bootstrap), sklearn's calibration_curve, hand values, and the keys
UncertaintySignals really writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from sklearn.calibration import calibration_curve
from sklearn.isotonic import IsotonicRegression
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from uatorchrl.modules.signals import UncertaintySignals
from uatorchrl.modules.success_predictor import (
    SIGNAL_FEATURES,
    SuccessDataset,
    SuccessModel,
    SuccessPredictor,
    auroc,
    episode_risk,
    feature_set,
    fit_success_predictor,
    load_success_model,
    save_success_model,
    success_dataset,
    success_reliability,
)

FEATURES = (
    "max_prob",
    "calibrated/entropy",
    "confidence/rotation",
    "neighbourhood_score",
    "keyframe",
)


def _log(n_episodes: int = 80, seed: int = 0) -> tuple[list[dict], list[dict]]:
    """Synthetic keyframe and episode rows shaped like the evaluation's logs."""
    rng = np.random.default_rng(seed)
    episodes, keyframes = [], []
    for e in range(n_episodes):
        quality = rng.normal()
        success = bool(rng.uniform() < 1 / (1 + np.exp(-2 * quality)))
        ep = {
            "task": "PickCube-v1",
            "strategy": "greedy",
            "seed": 2_000_000 + e,
            "fingerprint": "ab",
        }
        episodes.append({**ep, "success": success, "keyframes": 0})
        n_kf = int(rng.integers(2, 5)) if success else int(rng.integers(3, 9))
        for k in range(n_kf):
            keyframes.append(
                {
                    **ep,
                    "signal_temperatures_sha256": "cd",
                    "keyframe": k,
                    "max_prob": float(1 / (1 + np.exp(-(quality + 0.5 * rng.normal())))),
                    "calibrated/entropy": float(3 - quality + 0.3 * rng.normal()),
                    "confidence/rotation": float(rng.uniform()),
                    "neighbourhood_score": float(rng.uniform()),
                    "calibrated/max_prob": None,  # as logged without a temperature file
                    "planning_failed": False,
                }
            )
        episodes[-1]["keyframes"] = n_kf
    return keyframes, episodes


def _sklearn_pipeline(X, y, w, C):
    pipe = make_pipeline(StandardScaler(), LogisticRegression(C=C, max_iter=1000))
    return pipe.fit(X, y, logisticregression__sample_weight=w)


# ---------------------------------------------------------------------------------------------
# features and rows
# ---------------------------------------------------------------------------------------------


def test_feature_sets_of_the_ablations():
    assert feature_set() == ("max_prob", "keyframe")
    assert feature_set("max_prob", calibrated=True) == ("calibrated/max_prob", "keyframe")
    assert feature_set("entropy", keyframe=False) == ("entropy",)
    assert feature_set("neighbourhood_score", calibrated=True) == (
        "neighbourhood_score",
        "keyframe",
    )
    assert feature_set("max_prob", heads=("translation", "rotation", "gripper", "collision")) == (
        "max_prob",
        "confidence/rotation",
        "confidence/gripper",
        "confidence/collision",
        "keyframe",
    )
    for signal in ("max_prob", "entropy", "neighbourhood_score"):
        for cal in (False, True):
            assert set(
                feature_set(signal, calibrated=cal, heads=("translation", "gripper"))
            ) <= set(SIGNAL_FEATURES)
    with pytest.raises(ValueError, match="unknown signal"):
        feature_set("variance")
    with pytest.raises(ValueError, match="must include 'translation'"):
        feature_set(heads=("gripper",))
    with pytest.raises(ValueError, match="unknown head"):
        feature_set(heads=("translation", "wrist"))


def test_signal_features_are_the_logged_column_names():
    # the keyframe log joins each ("signals", ...) key of UncertaintySignals with "/"
    logged = {"/".join(k[1:]) for k in UncertaintySignals().out_keys}
    assert logged | {"neighbourhood_score", "keyframe"} == set(SIGNAL_FEATURES)


def test_dataset_rows_labels_and_groups():
    kf, eps = _log(5)
    data = success_dataset(kf, eps, FEATURES)
    assert data.X.shape == (len(kf), len(FEATURES)) and data.features == FEATURES
    for i, r in enumerate(kf):
        assert data.X[i].tolist() == [r[f] for f in FEATURES]
        e = data.groups[i]
        assert data.episodes[e] == (r["task"], r["strategy"], r["seed"], r["fingerprint"])
        assert data.success[i] == int(eps[e]["success"]) == data.episode_success[e]
        assert data.keyframe[i] == r["keyframe"]
    assert (data.failed == (data.success == 0)).all()


def test_dataset_errors_name_the_problem():
    kf, eps = _log(3)
    with pytest.raises(ValueError, match="no value for feature 'calibrated/max_prob'.*temperature"):
        success_dataset(kf, eps, ("calibrated/max_prob",))
    with pytest.raises(ValueError, match="not among the episodes given"):
        success_dataset(kf, eps[:1], ("max_prob",))
    with pytest.raises(ValueError, match="has no 'success'"):
        success_dataset(
            kf, [{k: v for k, v in e.items() if k != "success"} for e in eps], ("max_prob",)
        )
    with pytest.raises(ValueError, match="features is empty"):
        success_dataset(kf, eps, ())
    with pytest.raises(ValueError, match="no keyframe rows"):
        success_dataset([], eps, ("max_prob",))


# ---------------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------------


def test_fit_matches_sklearn_pipeline_and_weights():
    kf, eps = _log(80)
    data = success_dataset(kf, eps, FEATURES)
    counts = np.bincount(data.groups)
    for weighting, w in (
        ("keyframe", np.ones(len(kf))),
        ("episode", len(kf) / (counts.size * counts[data.groups])),
    ):
        model = fit_success_predictor(data, C=0.5, weighting=weighting)
        ref = _sklearn_pipeline(data.X, data.success, w, 0.5)
        np.testing.assert_allclose(
            model.success_probability(data.X), ref.predict_proba(data.X)[:, 1], rtol=1e-10
        )
        assert model.info["weighting"] == weighting and model.info["n_episodes"] == 80


def test_unpenalised_fit_solves_the_score_equations():
    # the MLE of a weighted logistic regression: sum_i w_i (y_i - p_i) [1, x_i] = 0
    kf, eps = _log(80, seed=1)
    data = success_dataset(kf, eps, ("max_prob", "calibrated/entropy"))
    model = fit_success_predictor(data, C=math.inf, weighting="episode")
    counts = np.bincount(data.groups)
    w = 1.0 / counts[data.groups]
    resid = w * (data.success - model.success_probability(data.X))
    design = np.column_stack([np.ones(len(kf)), data.X])
    gradient = design.T @ resid / w.sum()
    assert np.abs(gradient).max() < 1e-4


def test_episode_weighting_equals_one_row_per_episode():
    # a feature constant within each episode: weighting each episode's rows 1/len is the same
    # likelihood as one row per episode (up to a constant factor, irrelevant without a penalty)
    rng = np.random.default_rng(4)
    groups = np.repeat(np.arange(60), rng.integers(1, 9, size=60))
    x_ep = rng.normal(size=60)
    y_ep = (rng.uniform(size=60) < 1 / (1 + np.exp(-1.5 * x_ep))).astype(np.int64)

    def dataset(x, y, g):
        return SuccessDataset(
            x[:, None], y, g, np.zeros_like(g), ("max_prob",), list(range(60)), y_ep
        )

    grid = np.linspace(-3, 3, 13)[:, None]
    short = fit_success_predictor(
        dataset(x_ep, y_ep, np.arange(60)), C=math.inf, weighting="keyframe"
    ).success_probability(grid)
    rows = dataset(x_ep[groups], y_ep[groups], groups)
    long = fit_success_predictor(rows, C=math.inf, weighting="episode").success_probability(grid)
    # lbfgs stops at scikit-learn's gradient tolerance (1e-4): agreement to ~2e-4
    np.testing.assert_allclose(long, short, atol=1e-3)
    # weighting each row the same is a different fit: long episodes count more
    per_row = fit_success_predictor(rows, C=math.inf, weighting="keyframe").success_probability(
        grid
    )
    assert np.abs(per_row - short).max() > 0.03


def test_keyframe_weighting_shrinks_the_first_keyframe_bias():
    # successful episodes are short (2-4 keyframes), failing ones long (3-8), as in the study:
    # weighing episodes equally gives a success's rows more weight than a failure's, which
    # raises P(success) at the first keyframe above the success rate; rows weighed equally
    # (the default) less than half as much (here 0.16 and 0.07; a model linear in the keyframe
    # index cannot remove it all; the ten-task study: 0.655 and 0.467 against 0.367)
    kf, eps = _log(3000, seed=5)
    data = success_dataset(kf, eps, ("max_prob", "keyframe"))
    first = data.keyframe == 0
    rate = data.success[first].mean()  # one first-keyframe row per episode
    bias = {}
    for w in ("keyframe", "episode"):
        p = fit_success_predictor(data, weighting=w).success_probability(data.X[first])
        bias[w] = p.mean() - rate
    assert fit_success_predictor(data).info["weighting"] == "keyframe"
    assert bias["episode"] > 0.05 and abs(bias["keyframe"]) < bias["episode"] / 2, bias


def test_isotonic_matches_sklearn():
    kf, eps = _log(80, seed=2)
    data = success_dataset(kf, eps, FEATURES)
    model = fit_success_predictor(data, C=1.0, isotonic=True, folds=4, weighting="keyframe")
    # the documented procedure, with sklearn: out-of-fold probabilities over episode folds,
    # then IsotonicRegression on them, applied to the full-data pipeline's probabilities
    w = np.ones(len(kf))
    oof = np.empty(len(kf))
    for train, test in GroupKFold(n_splits=4).split(data.X, data.success, data.groups):
        pipe = _sklearn_pipeline(data.X[train], data.success[train], w[train], 1.0)
        oof[test] = pipe.predict_proba(data.X[test])[:, 1]
    iso = IsotonicRegression(y_min=0, y_max=1, out_of_bounds="clip").fit(oof, data.success)
    full = _sklearn_pipeline(data.X, data.success, w, 1.0).predict_proba(data.X)[:, 1]
    probe = np.concatenate([full, [-1.0, 0.0, 1.0, 2.0]])  # also outside the knots
    ours = np.interp(probe, model.isotonic_x, model.isotonic_y)
    np.testing.assert_allclose(ours, iso.predict(probe), atol=1e-12)
    np.testing.assert_allclose(model.success_probability(data.X), iso.predict(full), atol=1e-9)
    assert model.info["folds"] == 4 and model.info["isotonic"]


def test_fit_errors():
    kf, eps = _log(10)
    data = success_dataset(kf, [{**e, "success": True} for e in eps], ("max_prob",))
    with pytest.raises(ValueError, match="every calibration episode succeeded"):
        fit_success_predictor(data)
    data = success_dataset(kf, eps, ("max_prob",))
    with pytest.raises(ValueError, match="C must be a number > 0"):
        fit_success_predictor(data, C=0)
    with pytest.raises(ValueError, match="unknown weighting"):
        fit_success_predictor(data, weighting="row")
    with pytest.raises(ValueError, match="folds must be an integer >= 2"):
        fit_success_predictor(data, isotonic=True, folds=1)


# ---------------------------------------------------------------------------------------------
# file format
# ---------------------------------------------------------------------------------------------


def test_json_round_trip(tmp_path):
    kf, eps = _log(60)
    data = success_dataset(kf, eps, FEATURES)
    model = fit_success_predictor(data, isotonic=True)
    path = save_success_model(model, tmp_path / "sub" / "success.json")
    doc = json.loads(path.read_text())
    assert doc["features"] == list(FEATURES)
    assert set(doc) == {"format", "version", "features", "scaler", "logistic", "isotonic", "info"}
    loaded = load_success_model(path)
    np.testing.assert_array_equal(
        loaded.success_probability(data.X), model.success_probability(data.X)
    )
    assert loaded.info == model.info


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="fit one with fit_success_predictor"):
        load_success_model(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_success_model(bad)
    bad.write_text(json.dumps({"format": "uatorchrl-temperatures", "version": 1}))
    with pytest.raises(ValueError, match="not a success-predictor file"):
        load_success_model(bad)
    m = SuccessModel(("max_prob",), [0.0], [1.0], [1.0], 0.0).to_dict()
    bad.write_text(json.dumps({**m, "version": 99}))
    with pytest.raises(ValueError, match="version 99"):
        load_success_model(bad)
    bad.write_text(json.dumps({**m, "logistic": {"coef": [1.0, 2.0], "intercept": 0.0}}))
    with pytest.raises(ValueError, match="malformed.*coef must hold 1"):
        load_success_model(bad)


# ---------------------------------------------------------------------------------------------
# the module
# ---------------------------------------------------------------------------------------------


def test_module_scores_signals_as_sklearn_does():
    kf, eps = _log(80)
    data = success_dataset(kf, eps, FEATURES)
    model = fit_success_predictor(data, C=0.5, weighting="keyframe")
    ref = _sklearn_pipeline(data.X, data.success, np.ones(len(kf)), 0.5)
    X = torch.tensor(data.X[:6])
    td = TensorDict(
        {
            "signals": {
                "max_prob": X[:, 0].float(),
                "calibrated": {"entropy": X[:, 1].float()},
                "confidence": {"rotation": X[:, 2].float()},
            },
            "neighbourhood_score": X[:, 3].float(),
            "step_count": X[:, 4:5].long(),  # what torchrl's StepCounter writes: [B, 1]
        },
        batch_size=[6],
    )
    module = SuccessPredictor(model)
    assert module.in_keys == [
        ("signals", "max_prob"),
        ("signals", "calibrated", "entropy"),
        ("signals", "confidence", "rotation"),
        "neighbourhood_score",
        "step_count",
    ]
    out = module(td)
    expected = ref.predict_proba(X.float().double().numpy())[:, 1]
    np.testing.assert_allclose(out["success_probability"].numpy(), expected, rtol=1e-5)
    np.testing.assert_allclose(out["risk"].numpy(), 1 - expected, rtol=1e-5, atol=1e-6)
    assert out["risk"].shape == (6,) and out["risk"].dtype == torch.float32
    one = module(td[2])  # unbatched
    assert one["risk"].shape == () and float(one["risk"]) == pytest.approx(float(out["risk"][2]))


def test_module_after_uncertainty_signals():
    g = torch.Generator().manual_seed(0)
    v = 5
    logits = {
        "translation": 2 * torch.randn(4, v, v, v, generator=g),
        "rotation": torch.randn(4, 3, 8, generator=g),
        "gripper": torch.randn(4, 2, generator=g),
        "collision": torch.randn(4, 2, generator=g),
    }
    td = TensorDict(
        {
            "logits": logits,
            "scaled_logits": {k: x / 2.0 for k, x in logits.items()},
            "action_index": {
                "translation": torch.randint(0, v, (4, 3), generator=g),
                "greedy_translation": torch.randint(0, v, (4, 3), generator=g),
            },
            "observation": {"scene_bounds": torch.tensor([[0.0, 0, 0, 0.5, 0.5, 0.5]] * 4)},
            "step_count": torch.tensor([[0], [1], [2], [3]]),
        },
        batch_size=[4],
    )
    features = feature_set(
        "entropy", calibrated=True, heads=("translation", "rotation", "gripper", "collision")
    )
    model = SuccessModel(
        features,
        np.zeros(len(features)),
        np.ones(len(features)),
        np.arange(len(features)) / 10,
        0.3,
    )
    out = TensorDictSequential(UncertaintySignals(), SuccessPredictor(model))(td)
    X = np.column_stack(
        [
            out["signals", "calibrated", "entropy"].double().numpy(),
            *(
                out["signals", "calibrated", "confidence", h].double().numpy()
                for h in ("rotation", "gripper", "collision")
            ),
            np.arange(4.0),
        ]
    )
    z = 0.3 + X @ (np.arange(len(features)) / 10)
    np.testing.assert_allclose(out["success_probability"].numpy(), 1 / (1 + np.exp(-z)), rtol=1e-5)


def test_module_refuses_nan_features():
    model = SuccessModel(("calibrated/max_prob",), [0.0], [1.0], [1.0], 0.0)
    td = TensorDict({("signals", "calibrated", "max_prob"): torch.tensor([0.3, float("nan")])}, [2])
    with pytest.raises(ValueError, match="NaN.*TemperatureScaler"):
        SuccessPredictor(model)(td)
    with pytest.raises(ValueError, match="keys names features"):
        SuccessPredictor(model, keys={"entropy": "x"})
    with pytest.raises(ValueError, match="model must be a SuccessModel"):
        SuccessPredictor({"coef": [1.0]})


# ---------------------------------------------------------------------------------------------
# judging it
# ---------------------------------------------------------------------------------------------


def test_auroc_matches_roc_auc_score_with_ties_and_directions():
    rng = np.random.default_rng(5)
    score = np.round(rng.uniform(size=300), 1)  # many ties
    y = rng.uniform(size=300) < score
    res = auroc(score, y, n_boot=0)
    assert res.auroc == pytest.approx(roc_auc_score(y, score), abs=1e-12)
    assert math.isnan(res.lo) and res.n_episodes == 300
    assert auroc(1 - score, ~y, n_boot=0).auroc == pytest.approx(res.auroc, abs=1e-12)


def test_auroc_bootstrap_is_the_episode_bootstrap_of_roc_auc_score():
    rng = np.random.default_rng(6)
    groups = np.repeat(np.array([f"ep{i}" for i in range(40)]), rng.integers(1, 6, size=40))
    score = rng.normal(size=groups.size)
    y = rng.uniform(size=groups.size) < 1 / (1 + np.exp(-score))
    res = auroc(score, y, groups, n_boot=150, seed=7)
    # the same draws, scored by sklearn with per-row weights = how often its episode was drawn
    ids, ep = np.unique(groups, return_inverse=True)
    draws = np.random.default_rng(7).integers(0, ids.size, size=(150, ids.size))
    ref = []
    for d in draws:
        w = np.bincount(d, minlength=ids.size)[ep].astype(float)
        if y[w > 0].all() or not y[w > 0].any():
            continue
        ref.append(roc_auc_score(y, score, sample_weight=w))
    lo, hi = np.percentile(ref, [2.5, 97.5])
    assert (res.lo, res.hi) == pytest.approx((lo, hi), abs=1e-12)
    assert res.n_undefined == 150 - len(ref) and res.n_episodes == 40
    assert res.lo < res.auroc < res.hi


def test_auroc_errors():
    with pytest.raises(ValueError, match="one class only"):
        auroc([0.1, 0.2], [1, 1])
    with pytest.raises(ValueError, match="one episode id per row"):
        auroc([0.1, 0.2], [0, 1], groups=[0])
    with pytest.raises(ValueError, match="NaN"):
        auroc([0.1, float("nan")], [0, 1])


def test_success_reliability_matches_calibration_curve():
    rng = np.random.default_rng(8)
    p = rng.uniform(size=500)
    y = rng.uniform(size=500) < p**2  # miscalibrated on purpose
    stats = success_reliability(p, y, n_bins=10)
    prob_true, prob_pred = calibration_curve(y, p, n_bins=10, strategy="uniform")
    counts = np.histogram(p, bins=np.linspace(0, 1, 11))[0]
    ece = float((counts[counts > 0] / 500 * np.abs(prob_true - prob_pred)).sum())
    assert stats.ece == pytest.approx(ece, abs=1e-12) and stats.ece > 0.1
    np.testing.assert_allclose(stats.accuracy.numpy()[counts > 0], prob_true, atol=1e-12)


def test_episode_risk_aggregates():
    risk = [0.2, 0.6, 0.1, 0.3, 0.9, 0.4]
    groups = [0, 0, 0, 2, 2, 2]
    frames = [2, 0, 1, 1, 2, 0]
    assert episode_risk(risk, groups).tolist()[0::2] == [0.6, 0.9]
    assert math.isnan(episode_risk(risk, groups)[1])  # an episode without rows
    assert episode_risk(risk, groups, frames, how="first")[0::2].tolist() == [0.6, 0.4]
    assert episode_risk(risk, groups, frames, how="last")[0::2].tolist() == [0.2, 0.9]
    assert episode_risk(risk, groups, how="mean")[0::2].tolist() == pytest.approx([0.3, 1.6 / 3])
    with pytest.raises(ValueError, match="unknown how"):
        episode_risk(risk, groups, how="median")
