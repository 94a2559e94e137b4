"""Tests of uatorchrl.metrics and .reliability against independent references.

References: hand-computed values (worked out in comments), torchmetrics 1.9.0's calibration
error, torch.nn.functional.cross_entropy, dense softmax formulas and a pure-Python binning loop.
"""

from __future__ import annotations

import math

import matplotlib.image
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torchmetrics.functional.classification import (
    binary_calibration_error,
    multiclass_calibration_error,
)

import uatorchrl.metrics as metrics_module
from uatorchrl.calibration import (
    BinStats,
    brier_score,
    calibration_bins,
    calibration_report,
    expected_calibration_error,
    head_confidence_correct,
    joint_confidence_correct,
    maximum_calibration_error,
    negative_log_likelihood,
    plot_reliability_diagram,
)

FAST = settings(max_examples=60, deadline=None)


def _log(p) -> torch.Tensor:
    """Logits whose softmax is exactly ``p`` (up to rounding): log-probabilities."""
    return torch.tensor(p, dtype=torch.float64).log()


def _python_bins(conf: list[float], correct: list[bool], n_bins: int):
    """Pure-Python reference of right-closed bins: bin i holds (i/n, (i+1)/n], 0 -> bin 0."""
    edges = [i / n_bins for i in range(n_bins + 1)]
    members: list[list[int]] = [[] for _ in range(n_bins)]
    for j, c in enumerate(conf):
        b = 0
        while b < n_bins - 1 and c > edges[b + 1]:
            b += 1
        members[b].append(j)
    ece, mce = 0.0, 0.0
    for idx in members:
        if idx:
            acc = sum(correct[j] for j in idx) / len(idx)
            mean = sum(conf[j] for j in idx) / len(idx)
            ece += len(idx) / len(conf) * abs(acc - mean)
            mce = max(mce, abs(acc - mean))
    return [len(m) for m in members], ece, mce


# ---------------------------------------------------------------------------------------------
# Bins, ECE, MCE: hand-computed
# ---------------------------------------------------------------------------------------------

# n_bins = 5, bins (0, .2], (.2, .4], (.4, .6], (.6, .8], (.8, 1]:
#   conf  0.0 F -> bin 0 (0 joins the first bin)      conf 0.1  T -> bin 0
#   conf  0.4 T -> bin 1 (on the edge: right-closed)  conf 0.45 F -> bin 2
#   conf  0.8 T -> bin 3 (on the edge)                conf 1.0  T -> bin 4 (1.0 in the last bin)
#   conf  0.9 F -> bin 4
# count      [2,    1,   1,    1,   2   ]
# mean conf  [0.05, 0.4, 0.45, 0.8, 0.95]
# accuracy   [0.5,  1.0, 0.0,  1.0, 0.5 ]
# gap        [0.45, 0.6, 0.45, 0.2, 0.45]
# ECE = (2*.45 + .6 + .45 + .2 + 2*.45) / 7 = 3.05 / 7;  MCE = 0.6
HAND_CONF = [0.0, 0.1, 0.4, 0.45, 0.8, 1.0, 0.9]
HAND_CORRECT = [False, True, True, False, True, True, False]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_bins_hand_computed(dtype):
    stats = calibration_bins(
        torch.tensor(HAND_CONF, dtype=dtype), torch.tensor(HAND_CORRECT), n_bins=5
    )
    assert isinstance(stats, BinStats)
    assert stats.edges.dtype == torch.float64 and stats.edges.tolist() == pytest.approx(
        [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], abs=0
    )
    assert stats.count.dtype == torch.int64
    assert stats.count.tolist() == [2, 1, 1, 1, 2]
    assert stats.mean_confidence.dtype == torch.float64
    assert stats.mean_confidence.tolist() == pytest.approx([0.05, 0.4, 0.45, 0.8, 0.95], abs=1e-7)
    assert stats.accuracy.tolist() == [0.5, 1.0, 0.0, 1.0, 0.5]
    assert stats.ece == pytest.approx(3.05 / 7, abs=1e-7)
    assert stats.mce == pytest.approx(0.6, abs=1e-7)
    assert stats.n == 7
    assert expected_calibration_error(
        torch.tensor(HAND_CONF, dtype=dtype), torch.tensor(HAND_CORRECT), n_bins=5
    ) == pytest.approx(3.05 / 7, abs=1e-7)
    assert maximum_calibration_error(
        torch.tensor(HAND_CONF, dtype=dtype), torch.tensor(HAND_CORRECT), n_bins=5
    ) == pytest.approx(0.6, abs=1e-7)


def test_bins_empty_bins_and_int_correct():
    # n_bins = 4: 0.3 (F) -> (.25, .5], 0.3 (T) -> same bin; 0.9 (T) -> (.75, 1]. Bins 0, 2 empty.
    # bin 1: acc .5, conf .3, gap .2; bin 3: acc 1, conf .9, gap .1.
    # ECE = 2/3 * .2 + 1/3 * .1 = 1/6; MCE = .2 (empty bins, gap 0 by convention, are skipped).
    stats = calibration_bins(torch.tensor([0.3, 0.3, 0.9]), torch.tensor([0, 1, 1]), n_bins=4)
    assert stats.count.tolist() == [0, 2, 0, 1]
    assert stats.mean_confidence[0] == 0 and stats.accuracy[2] == 0
    assert stats.ece == pytest.approx(1 / 6, abs=1e-7)
    assert stats.mce == pytest.approx(0.2, abs=1e-7)
    # Perfectly calibrated single bin: n_bins = 1, conf .5 each, half correct.
    one = calibration_bins(torch.full((4,), 0.5), torch.tensor([1, 0, 1, 0]).bool(), n_bins=1)
    assert one.count.tolist() == [4] and one.ece == 0.0 and one.mce == 0.0


def test_bins_edges_are_exact_fractions():
    # torch.linspace(0, 1, 11)[3] is 0.30000000000000004; our edges are the doubles nearest i/n,
    # so a literal 0.3 sits on its edge and joins (0.2, 0.3].
    stats = calibration_bins(torch.tensor([0.3], dtype=torch.float64), torch.tensor([True]), 10)
    assert stats.edges[3].item() == 0.3
    assert stats.count.tolist()[2] == 1


@FAST
@given(
    n_bins=st.integers(1, 20),
    data=st.data(),
)
def test_bins_match_python_reference(n_bins, data):
    # Mix arbitrary floats in [0, 1] with values exactly on the edges (incl. 0 and 1).
    on_edge = st.integers(0, n_bins).map(lambda i: i / n_bins)
    conf = data.draw(st.lists(st.floats(0.0, 1.0) | on_edge, min_size=1, max_size=40))
    correct = data.draw(st.lists(st.booleans(), min_size=len(conf), max_size=len(conf)))
    count, ece, mce = _python_bins(conf, correct, n_bins)
    stats = calibration_bins(torch.tensor(conf, dtype=torch.float64), torch.tensor(correct), n_bins)
    assert stats.count.tolist() == count
    assert stats.ece == pytest.approx(ece, abs=1e-12)
    assert stats.mce == pytest.approx(mce, abs=1e-12)
    assert 0.0 <= stats.ece <= stats.mce + 1e-15 <= 1.0 + 1e-15


# ---------------------------------------------------------------------------------------------
# Against torchmetrics
# ---------------------------------------------------------------------------------------------


def _off_edge_confidences(g: torch.Generator, n: int, n_bins: int) -> torch.Tensor:
    """Uniform confidences in [0, 1), kept at least 1e-6 away from every bin edge."""
    conf = torch.rand(n, generator=g, dtype=torch.float64)
    frac = conf * n_bins - (conf * n_bins).round()
    conf = torch.where(frac.abs() < 1e-6 * n_bins, conf + 1e-5 / n_bins, conf)
    return conf.clamp(max=1 - 1e-5)


@FAST
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), n_bins=st.integers(1, 30))
def test_ece_mce_match_torchmetrics_binary(seed, n, n_bins):
    # torchmetrics bins left-closed [i/n, (i+1)/n) (bucketize(right=True) - 1); away from the
    # edges and below 1.0 that is the same partition as ours.
    g = torch.Generator().manual_seed(seed)
    conf = _off_edge_confidences(g, n, n_bins)
    correct = torch.rand(n, generator=g, dtype=torch.float64) < conf
    ref_ece = binary_calibration_error(conf, correct.long(), n_bins=n_bins, norm="l1")
    ref_mce = binary_calibration_error(conf, correct.long(), n_bins=n_bins, norm="max")
    assert expected_calibration_error(conf, correct, n_bins) == pytest.approx(
        float(ref_ece), abs=1e-10
    )
    assert maximum_calibration_error(conf, correct, n_bins) == pytest.approx(
        float(ref_mce), abs=1e-10
    )


def test_confidence_one_differs_from_torchmetrics():
    # torchmetrics issue #3510: bucketize(1.0, linspace(0, 1, n + 1), right=True) - 1 = n, an extra
    # bin past the last one. With n_bins = 10, conf [1.0 (wrong), 0.95 (right)]:
    #   ours (right-closed): both in (0.9, 1]: mean conf .975, acc .5 -> ECE = MCE = .475
    #   torchmetrics: 0.95 in [0.9, 1) gap .05; 1.0 alone in the hidden bin gap 1
    #                 -> ECE (.05 + 1) / 2 = .525, MCE 1.0
    conf = torch.tensor([1.0, 0.95], dtype=torch.float64)
    correct = torch.tensor([False, True])
    stats = calibration_bins(conf, correct, n_bins=10)
    assert stats.count.tolist() == [0] * 9 + [2]
    assert stats.ece == pytest.approx(0.475, abs=1e-12)
    assert stats.mce == pytest.approx(0.475, abs=1e-12)
    tm_ece = float(binary_calibration_error(conf, correct.long(), n_bins=10, norm="l1"))
    tm_mce = float(binary_calibration_error(conf, correct.long(), n_bins=10, norm="max"))
    assert tm_ece == pytest.approx(0.525, abs=1e-12)
    assert tm_mce == pytest.approx(1.0, abs=1e-12)


def test_edge_confidence_differs_from_torchmetrics():
    # On an inner edge torchmetrics is left-closed: with n_bins = 5, 0.4 joins [0.4, 0.6) there
    # and (0.2, 0.4] here. conf [0.4 (right), 0.5 (wrong)]:
    #   ours: bins 1 and 2 -> gaps .6 and .5 -> ECE .55
    #   torchmetrics: one bin, mean .45, acc .5 -> ECE .05
    conf = torch.tensor([0.4, 0.5], dtype=torch.float64)
    correct = torch.tensor([True, False])
    assert expected_calibration_error(conf, correct, 5) == pytest.approx(0.55, abs=1e-12)
    tm = float(binary_calibration_error(conf, correct.long(), n_bins=5, norm="l1"))
    assert tm == pytest.approx(0.05, abs=1e-12)


@pytest.mark.parametrize("grid", [2, 3])
def test_top_label_ece_matches_torchmetrics_multiclass(grid):
    # Translation head with a grid^3 grid = a grid^3-class problem.
    n_bins, n = 10, 400
    g = torch.Generator().manual_seed(grid)
    logits = torch.randn(n, grid, grid, grid, generator=g) * 2.0
    target = torch.randint(0, grid**3, (n,), generator=g)
    probs = logits.reshape(n, -1).softmax(-1)
    top = probs.max(-1)
    # Keep rows whose top probability is clear of every edge (torchmetrics bins in float32).
    keep = ((top.values * n_bins - (top.values * n_bins).round()).abs() > 1e-4) & (top.values < 1)
    probs, target, logits = probs[keep], target[keep], logits[keep]
    tm_multi = float(
        multiclass_calibration_error(probs, target, num_classes=grid**3, n_bins=n_bins, norm="l1")
    )
    max_p, pred = probs.max(-1)
    tm_binary = float(binary_calibration_error(max_p, (pred == target).long(), n_bins=n_bins))
    conf, correct = head_confidence_correct(logits, target, "translation")
    assert correct.tolist() == (pred == target).tolist()
    assert conf.numpy() == pytest.approx(max_p.double().numpy(), abs=1e-6)
    ours = expected_calibration_error(conf, correct, n_bins)
    assert tm_multi == pytest.approx(tm_binary, abs=1e-6)
    assert ours == pytest.approx(tm_multi, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# NLL, Brier, confidences from logits
# ---------------------------------------------------------------------------------------------


def test_nll_and_brier_hand_computed():
    # gripper logits [0, ln 3] -> p = (1/4, 3/4); label 1:
    #   NLL = -ln(3/4) = ln(4/3); Brier = (1/4 - 0)^2 + (3/4 - 1)^2 = 1/8
    logits = torch.tensor([[0.0, math.log(3.0)]], dtype=torch.float64)
    assert negative_log_likelihood(logits, torch.tensor([1]), "gripper") == pytest.approx(
        math.log(4 / 3), abs=1e-12
    )
    assert brier_score(logits, torch.tensor([1]), "gripper") == pytest.approx(1 / 8, abs=1e-12)
    # Same in float32: computed in float32 per chunk, accumulated in float64.
    assert brier_score(logits.float(), torch.tensor([1]), "gripper") == pytest.approx(
        1 / 8, abs=1e-6
    )
    # rotation, 3 axes of 4 uniform bins: NLL = 3 ln 4 per sample, Brier per row = 3/16 + 9/16.
    rot = torch.zeros(2, 3, 4, dtype=torch.float64)
    tgt = torch.tensor([[0, 1, 2], [3, 3, 3]])
    assert negative_log_likelihood(rot, tgt, "rotation") == pytest.approx(3 * math.log(4))
    assert brier_score(rot, tgt, "rotation") == pytest.approx(0.75)


def _random_head(head: str, g: torch.Generator, batch=(5,), bins=6, grid=3):
    if head == "translation":
        logits = torch.randn(*batch, grid, grid, grid, generator=g) * 3
        target = torch.randint(0, grid, (*batch, 3), generator=g)
    elif head == "rotation":
        logits = torch.randn(*batch, 3, bins, generator=g) * 3
        target = torch.randint(0, bins, (*batch, 3), generator=g)
    else:
        logits = torch.randn(*batch, 2, generator=g) * 3
        target = torch.randint(0, 2, batch, generator=g)
    return logits, target


def _dense_reference(head: str, logits: torch.Tensor, target: torch.Tensor):
    """(rows [M, C] float64, labels [M], rows per sample) built without uatorchrl.heads."""
    if head == "translation":
        v = logits.shape[-1]
        rows = logits.reshape(-1, v**3)
        t = target.reshape(-1, 3)
        labels = t[:, 0] * v * v + t[:, 1] * v + t[:, 2]
        return rows.double(), labels, 1
    if head == "rotation":
        return logits.reshape(-1, logits.shape[-1]).double(), target.reshape(-1), 3
    return logits.reshape(-1, 2).double(), target.reshape(-1), 1


@pytest.mark.parametrize("head", ["translation", "rotation", "gripper", "collision"])
@pytest.mark.parametrize("batch", [(5,), (2, 3)])
def test_nll_brier_confidence_against_dense(head, batch):
    g = torch.Generator().manual_seed(sum(map(ord, head)) + len(batch))
    logits, target = _random_head(head, g, batch)
    rows, labels, sub = _dense_reference(head, logits, target)
    # NLL: mean over samples of the summed per-row CE = sub * mean row CE.
    ref_nll = sub * float(F.cross_entropy(rows, labels))
    assert negative_log_likelihood(logits, target, head) == pytest.approx(ref_nll, rel=1e-5)
    # Brier: dense softmax minus one-hot.
    p = rows.softmax(-1)
    ref_brier = float(((p - F.one_hot(labels, p.shape[-1]).double()) ** 2).sum(-1).mean())
    assert brier_score(logits, target, head) == pytest.approx(ref_brier, rel=1e-5, abs=1e-7)
    # Confidence / correctness per sample.
    conf, correct = head_confidence_correct(logits, target, head)
    n = math.prod(batch)
    assert conf.shape == (n,) and conf.dtype == torch.float64
    assert correct.shape == (n,) and correct.dtype == torch.bool
    ref_conf = p.max(-1).values.reshape(n, sub).prod(-1)
    ref_correct = (p.argmax(-1) == labels).reshape(n, sub).all(-1)
    assert conf.numpy() == pytest.approx(ref_conf.numpy(), rel=1e-5)
    assert correct.tolist() == ref_correct.tolist()


def test_translation_flat_target_same_as_voxel_target():
    g = torch.Generator().manual_seed(7)
    logits, target = _random_head("translation", g, (4,), grid=3)
    flat = target[:, 0] * 9 + target[:, 1] * 3 + target[:, 2]
    assert negative_log_likelihood(logits, flat, "translation") == pytest.approx(
        negative_log_likelihood(logits, target, "translation")
    )


def test_rotation_confidence_correct_hand_checked():
    # Axis probabilities (logits = log p): axis 0 [.1 .2 .3 .4] -> max .4 at 3;
    # axis 1 [.5 .25 .125 .125] -> max .5 at 0; axis 2 [.7 .1 .1 .1] -> max .7 at 0.
    # confidence = .4 * .5 * .7 = .14 for both samples; labels [3,0,0] all match -> correct,
    # labels [3,0,1] miss on axis 2 -> wrong.
    axes = _log([[0.1, 0.2, 0.3, 0.4], [0.5, 0.25, 0.125, 0.125], [0.7, 0.1, 0.1, 0.1]])
    logits = torch.stack([axes, axes])
    conf, correct = head_confidence_correct(
        logits, torch.tensor([[3, 0, 0], [3, 0, 1]]), "rotation"
    )
    assert conf.tolist() == pytest.approx([0.14, 0.14], abs=1e-12)
    assert correct.tolist() == [True, False]


def test_joint_confidence_correct_hand_checked():
    # gripper p [[.9 .1], [.3 .7]], labels [0, 0] -> conf [.9, .7], correct [T, F]
    # collision p [[.2 .8], [.6 .4]], labels [1, 0] -> conf [.8, .6], correct [T, T]
    # joint: conf [.9*.8, .7*.6] = [.72, .42], correct [T, F]
    logits = {
        "gripper": _log([[0.9, 0.1], [0.3, 0.7]]),
        "collision": _log([[0.2, 0.8], [0.6, 0.4]]),
    }
    target = {"gripper": torch.tensor([0, 0]), "collision": torch.tensor([1, 0])}
    conf, correct = joint_confidence_correct(logits, target)
    assert conf.tolist() == pytest.approx([0.72, 0.42], abs=1e-12)
    assert correct.tolist() == [True, False]
    # Only the heads present count: gripper alone.
    conf_g, correct_g = joint_confidence_correct(
        {"gripper": logits["gripper"]}, {"gripper": target["gripper"]}
    )
    assert conf_g.tolist() == pytest.approx([0.9, 0.7], abs=1e-12)
    assert correct_g.tolist() == [True, False]


def test_calibration_report():
    logits = {
        "gripper": _log([[0.9, 0.1], [0.3, 0.7]]),
        "collision": _log([[0.2, 0.8], [0.6, 0.4]]),
    }
    target = {"gripper": torch.tensor([0, 0]), "collision": torch.tensor([1, 0])}
    reports = calibration_report(logits, target, n_bins=10)
    assert list(reports) == ["gripper", "collision", "joint"]  # HEADS order, joint last
    # gripper NLL = -(ln .9 + ln .3) / 2; collision NLL = -(ln .8 + ln .6) / 2
    nll_g = -(math.log(0.9) + math.log(0.3)) / 2
    nll_c = -(math.log(0.8) + math.log(0.6)) / 2
    assert reports["gripper"].nll == pytest.approx(nll_g, abs=1e-12)
    assert reports["collision"].nll == pytest.approx(nll_c, abs=1e-12)
    assert reports["joint"].nll == pytest.approx(nll_g + nll_c, abs=1e-12)
    # gripper Brier: row 0 (.1)^2 + (.1)^2 = .02, row 1 (.7)^2 + (.7)^2 = .98 -> .5
    assert reports["gripper"].brier == pytest.approx(0.5, abs=1e-12)
    assert reports["joint"].brier is None
    # joint: conf [.72 (T), .42 (F)] in bins (.7, .8] and (.4, .5]: gaps .28, .42 -> ECE .35
    assert reports["joint"].ece == pytest.approx(0.35, abs=1e-12)
    assert reports["joint"].mce == pytest.approx(0.42, abs=1e-12)
    assert reports["joint"].bins.count.tolist() == [0, 0, 0, 0, 1, 0, 0, 1, 0, 0]
    # gripper: conf [.9 (T), .7 (F)] -> bins (.8, .9] and (.6, .7]: gaps .1, .7 -> ECE .4
    assert reports["gripper"].ece == pytest.approx(0.4, abs=1e-12)
    # heads= picks a subset; the joint is over that subset.
    sub = calibration_report(logits, target, heads=["collision"], n_bins=10)
    assert list(sub) == ["collision", "joint"]
    assert sub["joint"].nll == pytest.approx(nll_c, abs=1e-12)
    assert sub["joint"].ece == pytest.approx(sub["collision"].ece, abs=1e-15)
    assert reports["joint"].as_dict()["bins"]["count"] == reports["joint"].bins.count.tolist()


# ---------------------------------------------------------------------------------------------
# Scale: 10^6 classes, chunking, low precision
# ---------------------------------------------------------------------------------------------


def test_million_classes_matches_cross_entropy():
    # 5 rows x 100^3: with 2^22-element chunks that is a chunk of 4 rows and a chunk of 1.
    g = torch.Generator().manual_seed(0)
    n, v = 5, 100
    logits = torch.randn(n, v, v, v, generator=g) * 4
    target = torch.randint(0, v, (n, 3), generator=g)
    flat = target[:, 0] * v * v + target[:, 1] * v + target[:, 2]
    rows = logits.reshape(n, -1)
    ref = float(F.cross_entropy(rows, flat))
    assert negative_log_likelihood(logits, target, "translation") == pytest.approx(ref, rel=1e-5)
    conf, correct = head_confidence_correct(logits, target, "translation")
    lse = torch.logsumexp(rows, -1)
    assert conf.numpy() == pytest.approx(
        (rows.max(-1).values - lse).exp().double().numpy(), rel=1e-5
    )
    assert correct.tolist() == (rows.argmax(-1) == flat).tolist()
    # bf16 logits: upcast per chunk, same result as upcasting the whole tensor first.
    low = logits.bfloat16()
    ref_low = float(F.cross_entropy(low.float().reshape(n, -1), flat))
    assert negative_log_likelihood(low, target, "translation") == pytest.approx(ref_low, rel=1e-5)


def test_chunking_boundaries(monkeypatch):
    # Tiny chunks (10 elements = 1 row of 8 classes) exercise many chunks and a remainder.
    g = torch.Generator().manual_seed(3)
    logits, target = _random_head("translation", g, (7,), grid=2)
    rows, labels, _ = _dense_reference("translation", logits, target)
    p = rows.softmax(-1)
    ref_brier = float(((p - F.one_hot(labels, 8).double()) ** 2).sum(-1).mean())
    monkeypatch.setattr(metrics_module, "_CHUNK_ELEMENTS", 10)
    assert negative_log_likelihood(logits, target, "translation") == pytest.approx(
        float(F.cross_entropy(rows, labels)), rel=1e-5
    )
    assert brier_score(logits, target, "translation") == pytest.approx(ref_brier, rel=1e-5)
    # Rotation with chunks that split a sample's 3 rows (2 rows per chunk).
    monkeypatch.setattr(metrics_module, "_CHUNK_ELEMENTS", 12)
    rot, rot_t = _random_head("rotation", g, (5,), bins=6)
    ref_rot = 3 * float(F.cross_entropy(rot.reshape(-1, 6), rot_t.reshape(-1)))
    assert negative_log_likelihood(rot, rot_t, "rotation") == pytest.approx(ref_rot, rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_logits(dtype):
    g = torch.Generator().manual_seed(5)
    logits, target = _random_head("rotation", g, (6,), bins=72)
    low = logits.to(dtype)
    ref = 3 * float(F.cross_entropy(low.float().reshape(-1, 72), target.reshape(-1)))
    assert negative_log_likelihood(low, target, "rotation") == pytest.approx(ref, rel=1e-5)
    reports = calibration_report({"rotation": low}, {"rotation": target})
    assert math.isfinite(reports["rotation"].brier)


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("conf", "correct", "n_bins", "match"),
    [
        (torch.tensor([]), torch.tensor([], dtype=torch.bool), 10, "empty"),
        (torch.tensor([0.5, 0.6]), torch.tensor([True]), 10, "same shape"),
        (torch.tensor([0.5, 1.5]), torch.tensor([True, False]), 10, r"in \[0, 1\].*not logits"),
        (torch.tensor([-0.1]), torch.tensor([True]), 10, r"in \[0, 1\]"),
        (torch.tensor([float("nan")]), torch.tensor([True]), 10, "NaN"),
        (torch.tensor([0.5]), torch.tensor([2]), 10, "0/1"),
        (torch.tensor([0.5]), torch.tensor([True]), 0, "n_bins must be an integer >= 1"),
        (torch.tensor([0.5]), torch.tensor([True]), 2.5, "n_bins must be an integer >= 1"),
    ],
)
def test_bin_errors(conf, correct, n_bins, match):
    for fn in (calibration_bins, expected_calibration_error, maximum_calibration_error):
        with pytest.raises(ValueError, match=match):
            fn(conf, correct, n_bins)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize(
    "fn", [negative_log_likelihood, brier_score, head_confidence_correct], ids=lambda f: f.__name__
)
def test_logit_errors_nonfinite(fn, bad):
    logits = torch.zeros(3, 2)
    logits[2, 1] = bad
    with pytest.raises(ValueError, match=r"NaN or inf.*row 2.*sample 2"):
        fn(logits, torch.tensor([0, 1, 0]), "gripper")


def test_logit_errors_other():
    with pytest.raises(ValueError, match="floating-point"):
        negative_log_likelihood(
            torch.zeros(2, 2, dtype=torch.long), torch.tensor([0, 1]), "gripper"
        )
    with pytest.raises(ValueError, match="no samples"):
        negative_log_likelihood(torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), "gripper")
    with pytest.raises(ValueError, match="unknown head"):
        brier_score(torch.zeros(2, 2), torch.tensor([0, 1]), "elbow")
    with pytest.raises(ValueError, match="out of range"):
        head_confidence_correct(torch.zeros(2, 2), torch.tensor([0, 2]), "gripper")
    with pytest.raises(ValueError, match="target must be shaped"):
        negative_log_likelihood(torch.zeros(2, 3, 4), torch.zeros(2, dtype=torch.long), "rotation")
    with pytest.raises(ValueError, match="target is required"):
        negative_log_likelihood(torch.zeros(2, 2), None, "gripper")


def test_mapping_errors():
    g = {"gripper": torch.zeros(2, 2)}
    t = {"gripper": torch.tensor([0, 1])}
    with pytest.raises(ValueError, match="no heads"):
        joint_confidence_correct({}, {})
    with pytest.raises(ValueError, match="same heads"):
        joint_confidence_correct({**g, "collision": torch.zeros(2, 2)}, t)
    with pytest.raises(ValueError, match="unknown head"):
        joint_confidence_correct({"elbow": torch.zeros(2, 2)}, {"elbow": torch.tensor([0, 1])})
    with pytest.raises(ValueError, match="disagree on the number of samples"):
        joint_confidence_correct(
            {**g, "collision": torch.zeros(3, 2)}, {**t, "collision": torch.tensor([0, 1, 0])}
        )
    with pytest.raises(ValueError, match="'collision' is not in logits"):
        calibration_report(g, t, heads=["collision"])
    with pytest.raises(ValueError, match="'gripper' is not in target"):
        calibration_report(g, {"collision": torch.tensor([0, 1])}, heads=["gripper"])
    with pytest.raises(ValueError, match="n_bins"):
        calibration_report(g, t, n_bins=0)


# ---------------------------------------------------------------------------------------------
# Reliability diagram
# ---------------------------------------------------------------------------------------------

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("two_panels", [True, False])
def test_reliability_diagram_png(tmp_path, two_panels):
    g = torch.Generator().manual_seed(1)
    conf = torch.rand(200, generator=g, dtype=torch.float64) ** 0.3
    correct = torch.rand(200, generator=g, dtype=torch.float64) < conf**2
    before = calibration_bins(conf, correct, 15)
    after = calibration_bins(conf**1.8, correct, 15) if two_panels else None
    path = tmp_path / "nested" / "dir" / "open_drawer.png"
    out = plot_reliability_diagram(before, after, str(path), title="open_drawer")
    assert out == path and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == PNG_MAGIC
    image = matplotlib.image.imread(path)
    height, width = image.shape[:2]
    assert image.ndim == 3 and height > 100
    # Two side-by-side panels make a wider figure than one.
    assert (width > 1.5 * height) == two_panels


def test_reliability_diagram_errors_and_empty_bins(tmp_path):
    # Everything in one bin: other bins are empty and must not break the plot.
    stats = calibration_bins(torch.full((3,), 1.0), torch.tensor([True, True, False]), 10)
    out = plot_reliability_diagram(stats, stats, tmp_path / "x.png", title="t", labels=("a", "b"))
    assert out.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="labels must name each"):
        plot_reliability_diagram(stats, stats, tmp_path / "y.png", title="t", labels=("only",))
