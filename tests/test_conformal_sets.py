"""Conformal voxel sets (uatorchrl/calibration/conformal_sets.py) against a numpy transcription
of torchcp 1.2.1's split predictor, numpy's quantile (``inverted_cdf``: the k-th smallest), and a
synthetic calibrated classifier whose coverage is known.

torchcp itself is not installed: 1.2.1 requires torchvision, transformers, torch_geometric and
torchsort, and ``import torchcp`` (or ``torchcp.classification``) fails without them, which
would mean a second torch build. The functions transcribed below are
``torchcp/utils/common.py::calculate_conformal_value``, ``classification/score/lac.py`` (LAC,
``1 - softmax``) and ``classification/predictor/base.py::_generate_prediction_set``
(``scores <= q_hat``).
"""

from __future__ import annotations

import math
import warnings
from fractions import Fraction

import numpy as np
import pytest
import torch

from uatorchrl.calibration import conformal_sets
from uatorchrl.calibration.conformal_sets import (
    conformal_quantile,
    conformal_set,
    evaluate_conformal_sets,
    nonconformity_scores,
    set_size_cm3,
)

# ---------------------------------------------------------------------------------------------
# references
# ---------------------------------------------------------------------------------------------


def torchcp_conformal_value(scores: np.ndarray, alpha: float) -> float:
    """torchcp 1.2.1 calculate_conformal_value, in numpy (kthvalue = sorted[k - 1])."""
    n = scores.shape[0]
    if math.ceil((n + 1) * (1 - alpha)) / n > 1:
        return math.inf
    return float(np.sort(scores)[math.ceil((n + 1) * (1 - alpha)) - 1])


def lac_scores(logits: np.ndarray) -> np.ndarray:
    """torchcp's LAC: 1 - softmax over the classes (here the flattened grid), float64."""
    z = logits.reshape(logits.shape[0], -1).astype(np.float64)
    z = z - z.max(1, keepdims=True)
    p = np.exp(z) / np.exp(z).sum(1, keepdims=True)
    return 1.0 - p


def _dirichlet_heatmaps(rng: np.random.Generator, n: int, grid: int = 4, conc: float = 0.3):
    """Logits log(p), p ~ Dirichlet(conc), and an expert voxel drawn from p: a calibrated model."""
    p = rng.dirichlet(np.full(grid**3, conc), size=n)
    p = np.maximum(p, 1e-30)
    p /= p.sum(1, keepdims=True)
    u = rng.uniform(size=(n, 1))
    y = np.minimum((p.cumsum(1) < u).sum(1), grid**3 - 1)  # inverse-CDF draw from each row
    return torch.tensor(np.log(p), dtype=torch.float32).reshape(n, grid, grid, grid), torch.tensor(
        y
    )


# ---------------------------------------------------------------------------------------------
# scores, quantile, sets
# ---------------------------------------------------------------------------------------------


def test_scores_match_numpy_softmax_and_index_forms(monkeypatch):
    monkeypatch.setattr(conformal_sets, "_CHUNK_VOXELS", 3 * 5 * 6 * 7)  # 3 heatmaps a chunk
    g = torch.Generator().manual_seed(0)
    logits = 3 * torch.randn(20, 5, 6, 7, generator=g)
    flat = torch.randint(0, 5 * 6 * 7, (20,), generator=g)
    index = torch.stack((flat // 42, (flat // 7) % 6, flat % 7), -1)
    ref = lac_scores(logits.numpy())[np.arange(20), flat.numpy()]
    s = nonconformity_scores(logits, flat)
    assert s.dtype == torch.float64
    np.testing.assert_allclose(s.numpy(), ref, rtol=1e-6, atol=1e-7)
    assert torch.equal(s, nonconformity_scores(logits, index))
    np.testing.assert_allclose(
        nonconformity_scores(logits, flat, temperature=2.5).numpy(),
        nonconformity_scores(logits / 2.5, flat).numpy(),
        rtol=1e-6,
    )


def _float_rank_is_high(n: int, eps: float) -> bool:
    """Whether torchcp's float (n + 1)(1 - eps) lands just above an integer (its k is one high)."""
    exact = (n + 1) * (1 - Fraction(repr(eps)))
    return exact.denominator == 1 and (n + 1) * (1 - eps) > exact


def test_quantile_matches_torchcp_transcription_and_numpy():
    rng = np.random.default_rng(0)
    compared = edge = 0
    for n in (1, 2, 5, 9, 10, 19, 20, 49, 99, 100, 250):
        scores = rng.uniform(size=n)
        for eps in (0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cal = conformal_quantile(scores, eps)
            assert cal.k == math.ceil((n + 1) * (1 - Fraction(repr(eps))))
            ref = torchcp_conformal_value(scores, eps)
            if _float_rank_is_high(n, eps):
                edge += 1  # torchcp asks for one more score: its q_hat is the next one up
                assert cal.finite and ref >= cal.qhat
                assert ref == (np.sort(scores)[cal.k] if cal.k < n else math.inf)
                continue
            compared += 1
            assert cal.qhat == ref
            assert cal.finite == math.isfinite(ref)
            if cal.finite:
                assert cal.qhat == np.quantile(scores, cal.k / n, method="inverted_cdf")
                assert cal.level == cal.k / n
    assert compared > 60 and edge >= 1


def test_float_edge_case_uses_exact_rank():
    scores = np.arange(1, 10) / 10  # n = 9
    cal = conformal_quantile(scores, 0.7)  # (9 + 1) * 0.3 = 3 exactly
    assert cal.k == 3 and cal.qhat == 0.3


def test_too_few_scores_give_the_full_grid_and_warn():
    with pytest.warns(UserWarning, match="too few for epsilon=0.1.*full grid"):
        cal = conformal_quantile([0.2, 0.4, 0.6], 0.1)  # ceil(4 * 0.9) = 4 > 3
    assert cal.qhat == math.inf and not cal.finite and cal.k == 4 and cal.to_dict()["qhat"] is None
    mask = conformal_set(torch.randn(2, 3, 3, 3), cal.qhat)
    assert mask.shape == (2, 3, 3, 3) and bool(mask.all())


def test_set_matches_torchcp_prediction_set(monkeypatch):
    monkeypatch.setattr(conformal_sets, "_CHUNK_VOXELS", 7 * 64)  # 7 heatmaps a chunk
    rng = np.random.default_rng(1)
    logits, y = _dirichlet_heatmaps(rng, 30)
    qhat = conformal_quantile(nonconformity_scores(logits, y), 0.2).qhat
    ref = lac_scores(logits.numpy()) <= qhat
    got = conformal_set(logits, qhat).reshape(30, -1).numpy()
    # float32 probabilities vs float64: only voxels within rounding of the threshold may differ
    near = np.abs(lac_scores(logits.numpy()) - qhat) < 1e-6
    assert (got == ref)[~near].all() and (got != ref).sum() <= near.sum()
    # batch dims are kept
    assert conformal_set(logits.reshape(5, 6, 4, 4, 4), qhat).shape == (5, 6, 4, 4, 4)


def test_coverage_of_a_calibrated_classifier():
    # labels drawn from the model's own probabilities: exchangeable, continuous scores, so the
    # coverage of one calibration draw is Beta(k, n + 1 - k), mean k / (n + 1)
    rng = np.random.default_rng(2)
    n, n_test, eps, draws = 200, 1000, 0.1, 20
    coverages, sizes = [], []
    for _ in range(draws):
        cal_logits, cal_y = _dirichlet_heatmaps(rng, n)
        cal = conformal_quantile(nonconformity_scores(cal_logits, cal_y), eps)
        test_logits, test_y = _dirichlet_heatmaps(rng, n_test)
        ev = evaluate_conformal_sets(test_logits, test_y, cal.qhat)
        # torchcp's coverage_rate / average_size on the same sets
        sets = lac_scores(test_logits.numpy()) <= cal.qhat
        assert ev.coverage == pytest.approx(
            sets[np.arange(n_test), test_y.numpy()].mean(), abs=2e-3
        )
        assert ev.mean_size_voxels == pytest.approx(sets.sum(1).mean(), rel=1e-2)
        coverages.append(ev.coverage)
        sizes.append(ev.mean_size_voxels)
    k = math.ceil((n + 1) * (1 - eps))
    expected = k / (n + 1)
    var_one = expected * (1 - expected) / (n + 2) + expected * (1 - expected) / n_test
    tolerance = 3 * math.sqrt(var_one / draws)
    assert abs(np.mean(coverages) - expected) <= tolerance
    assert np.mean(coverages) >= 1 - eps - tolerance
    assert 1 < np.mean(sizes) < 64  # informative: neither one voxel nor the full grid


def test_sizes_in_voxels_and_cm3():
    logits = torch.full((3, 4, 4, 4), -10.0)
    logits[0, 0, 0, 0] = 10.0  # one peaked voxel
    logits[1, :2, 0, 0] = 10.0  # two
    logits[2] = 0.0  # uniform: every score is 63/64
    target = torch.tensor([0, 16, 5])
    ev = evaluate_conformal_sets(
        logits,
        target,
        0.6,
        bounds=torch.tensor([0.0, 0.0, 0.0, 0.4, 0.8, 0.2], dtype=torch.float64),
    )
    assert ev.size_voxels.tolist() == [1, 2, 0]
    assert ev.covered.tolist() == [True, True, False] and ev.coverage == pytest.approx(2 / 3)
    # voxel edges 10 x 20 x 5 cm = 1000 cm^3
    assert ev.size_cm3.tolist() == pytest.approx([1000.0, 2000.0, 0.0])
    assert ev.mean_size_cm3 == pytest.approx(1000.0) and ev.median_size_voxels == 1.0
    per_row = torch.tensor(
        [[0.0, 0, 0, 0.4, 0.4, 0.4], [0.0, 0, 0, 0.8, 0.8, 0.8]], dtype=torch.float64
    )
    assert set_size_cm3(torch.tensor([1, 1]), per_row, (4, 4, 4)).tolist() == pytest.approx(
        [1000.0, 8000.0]
    )
    assert evaluate_conformal_sets(logits, target, 0.6).size_cm3 is None


def test_errors():
    with pytest.raises(ValueError, match=r"\[N, V, V, V\]"):
        nonconformity_scores(torch.zeros(4, 4, 4), torch.tensor([0]))
    with pytest.raises(ValueError, match="NaN"):
        nonconformity_scores(torch.full((1, 2, 2, 2), float("nan")), torch.tensor([0]))
    with pytest.raises(ValueError, match="out of range"):
        nonconformity_scores(torch.zeros(1, 2, 2, 2), torch.tensor([8]))
    with pytest.raises(ValueError, match="temperature must be"):
        nonconformity_scores(torch.zeros(1, 2, 2, 2), torch.tensor([0]), temperature=0.0)
    with pytest.raises(ValueError, match="epsilon must be"):
        conformal_quantile([0.1], 1.0)
    with pytest.raises(ValueError, match="no calibration scores"):
        conformal_quantile([], 0.1)
    with pytest.raises(ValueError, match="qhat must be"):
        conformal_set(torch.zeros(2, 2, 2), float("nan"))


def test_a_score_exactly_at_the_quantile_is_inside_the_set():
    # The set is every voxel with score <= qhat, coverage counts score <= qhat: a calibration
    # keyframe whose score *is* the quantile is covered, and its expert voxel is in its set.
    logits = torch.zeros(3, 4, 4, 4)
    target = torch.tensor([[0, 0, 0], [1, 1, 1], [2, 2, 2]])
    for i, height in enumerate((2.0, 3.0, 1.0)):
        logits[i, i, i, i] = height
    scores = nonconformity_scores(logits, target)
    cal = conformal_quantile(scores, epsilon=0.3)  # ceil(4 * 0.7) = 3: the largest of 3
    assert cal.k == 3 and cal.qhat == float(scores.max()) == float(scores[2])
    mask = conformal_set(logits, cal.qhat)
    assert all(bool(mask[i, i, i, i]) for i in range(3))
    assert evaluate_conformal_sets(logits, target, cal.qhat).coverage == 1.0
    # one float step below, the keyframe at the quantile leaves (and its voxel its set)
    below = math.nextafter(cal.qhat, 0.0)
    assert evaluate_conformal_sets(logits, target, below).coverage == pytest.approx(2 / 3)
    assert not bool(conformal_set(logits, below)[2, 2, 2, 2])
