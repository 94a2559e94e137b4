"""Selective deployment (uatorchrl/calibration/selective.py) against hand-computed p-values,
scipy's exact binomial test, a plain re-implementation of fixed-sequence testing, and a
simulation where the true failure rate among accepted episodes is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from uatorchrl.calibration.selective import (
    binomial_p_value,
    default_min_accepted,
    evaluate_threshold,
    hoeffding_bentkus_p_value,
    learn_then_test,
    plot_risk_coverage,
    risk_coverage_curve,
)

# ---------------------------------------------------------------------------------------------
# p-values
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("k", "m", "eps", "expected"),
    [
        (0, 3, 0.1, 0.9**3),
        (1, 10, 0.2, 0.8**10 + 10 * 0.2 * 0.8**9),
        (2, 5, 0.5, (1 + 5 + 10) / 32),
        (4, 4, 0.3, 1.0),
        (0, 0, 0.1, 1.0),  # nothing accepted: no evidence
    ],
)
def test_binomial_p_value_by_hand(k, m, eps, expected):
    assert float(binomial_p_value(k, m, eps)) == pytest.approx(expected, rel=1e-12)


def test_binomial_p_value_matches_scipy_binomtest():
    for m in (1, 7, 30, 101):
        for k in range(0, m + 1, max(1, m // 7)):
            for eps in (0.05, 0.1, 0.37):
                ref = stats.binomtest(k, m, eps, alternative="less").pvalue
                assert float(binomial_p_value(k, m, eps)) == pytest.approx(ref, rel=1e-9, abs=1e-15)


def _h(a, b):
    return (a * math.log(a / b) if a > 0 else 0.0) + (1 - a) * math.log((1 - a) / (1 - b))


@pytest.mark.parametrize(
    ("k", "m", "eps"), [(0, 3, 0.1), (1, 10, 0.2), (3, 10, 0.2), (5, 100, 0.1), (0, 50, 0.05)]
)
def test_hoeffding_bentkus_by_hand(k, m, eps):
    r = min(k / m, eps)
    hoeffding = math.exp(-m * _h(r, eps))
    bentkus = math.e * sum(math.comb(m, i) * eps**i * (1 - eps) ** (m - i) for i in range(k + 1))
    expected = min(hoeffding, bentkus, 1.0)
    got = float(hoeffding_bentkus_p_value(k, m, eps))
    assert got == pytest.approx(expected, rel=1e-9)
    assert got >= float(binomial_p_value(k, m, eps)) - 1e-12  # never tighter than exact
    if k == 1 and m == 10:
        assert got == pytest.approx(0.6928788322, rel=1e-9)
    if k == 3 and m == 10:
        assert got == 1.0  # R_hat > eps: the Hoeffding term is 1, e * cdf exceeds 1


def test_default_min_accepted_is_the_first_m_certifying_half_epsilon():
    for eps, delta in ((0.1, 0.1), (0.2, 0.05), (0.05, 0.1)):
        m = default_min_accepted(eps, delta)
        ok = [
            stats.binomtest(math.floor(j * eps / 2), j, eps, "less").pvalue <= delta
            for j in range(1, m + 1)
        ]
        assert ok[-1] and not any(ok[:-1])


# ---------------------------------------------------------------------------------------------
# learn then test
# ---------------------------------------------------------------------------------------------


def _reference_ltt(risk, failed, eps, delta, min_accepted):
    """Fixed-sequence testing written out plainly: scipy's exact test, strict to loose."""
    chosen = -math.inf
    started = False
    for lam in sorted(set(risk)):
        acc = [f for r, f in zip(risk, failed) if r <= lam]
        m, k = len(acc), sum(acc)
        if m < min_accepted or (1 - eps) ** m > delta:
            assert not started  # only a prefix is left out
            continue
        started = True
        if stats.binomtest(k, m, eps, alternative="less").pvalue > delta:
            break
        chosen = lam
    return chosen


def test_stops_at_the_first_kept_null():
    # 120 episodes, risk i / 200; no failure among the first 24, three in a row at 25-27,
    # none afterwards: m = 100 alone would be certified, but the sequence stops at m = 25
    risk = [i / 200 for i in range(1, 121)]
    failed = [i in (25, 26, 27) for i in range(1, 121)]
    res = learn_then_test(risk, failed, epsilon=0.1, delta=0.1, min_accepted=1)
    j100 = int(np.flatnonzero(res.accepted == 100)[0])
    assert res.p_values[j100] <= 0.1
    # m = 25, k = 1: 0.9**25 + 25 * 0.1 * 0.9**24 = 0.271 > delta
    assert res.p_values[24] == pytest.approx(0.9**25 + 2.5 * 0.9**24)
    assert res.threshold == 0.12 == _reference_ltt(risk, failed, 0.1, 0.1, 1)
    assert res.n_accepted == 24 and res.n_failed == 0 and res.accepted_share == 24 / 120
    # the tested prefix starts at m = 22, the first m with 0.9 ** m <= 0.1
    assert int(res.accepted[np.flatnonzero(res.tested)[0]]) == 22
    assert res.rejected.sum() == 3  # m = 22, 23, 24


def test_matches_plain_reference_on_random_data():
    rng = np.random.default_rng(3)
    for _ in range(30):
        n = int(rng.integers(20, 120))
        risk = np.round(rng.uniform(size=n), 2)  # ties
        failed = rng.uniform(size=n) < risk * rng.uniform(0.2, 1.0)
        eps, delta = float(rng.choice([0.1, 0.2, 0.3])), float(rng.choice([0.05, 0.1, 0.2]))
        m0 = int(rng.integers(1, 30))
        res = learn_then_test(risk, failed, epsilon=eps, delta=delta, min_accepted=m0)
        ref = _reference_ltt(risk.tolist(), failed.tolist(), eps, delta, m0)
        assert res.threshold == ref
        ev = evaluate_threshold(risk, failed, res.threshold)
        assert (ev.n_accepted, ev.n_failed) == (res.n_accepted, res.n_failed)


def test_hand_counts_and_given_grid():
    risk = [0.05, 0.1, 0.1, 0.3, 0.6]
    failed = [0, 0, 1, 0, 1]
    res = learn_then_test(risk, failed, epsilon=0.5, delta=0.51, thresholds=[1.0, 0.0, 0.2, 0.5])
    assert res.thresholds.tolist() == [0.0, 0.2, 0.5, 1.0]
    assert res.accepted.tolist() == [0, 3, 4, 5] and res.failures.tolist() == [0, 1, 1, 2]
    # p-values by hand: P(Bin(3, .5) <= 1) = 4/8, P(Bin(4, .5) <= 1) = 5/16, P(Bin(5, .5) <= 2) = 1/2
    assert res.p_values.tolist() == pytest.approx([1.0, 0.5, 5 / 16, 0.5])
    # min_accepted default for (0.5, 0.51) is 1, and m = 0 is never tested
    assert res.tested.tolist() == [False, True, True, True]
    assert res.threshold == 1.0 and res.accepted_share == 1.0


def test_nothing_valid_is_a_result():
    res = learn_then_test([0.1, 0.2, 0.3] * 20, [True] * 60, epsilon=0.1, delta=0.1, min_accepted=1)
    assert res.threshold == -math.inf and not res.valid and res.accepted_share == 0.0
    assert res.reason.startswith("no threshold is certified") and "accept nothing" in res.reason
    few = learn_then_test([0.1] * 10, [False] * 10, epsilon=0.1, delta=0.1)
    assert not few.valid and "add calibration rollouts" in few.reason and not few.tested.any()
    ev = evaluate_threshold([0.1, 0.2], [0, 1], few.threshold)
    assert ev.n_accepted == 0 and math.isnan(ev.failure_rate) and ev.failure_rate_all == 0.5
    assert few.to_dict()["threshold"] is None


def test_guarantee_holds_in_simulation():
    # r ~ U(0, 1), P(fail | r) = r: R(lambda) = lambda / 2, so a violation is lambda_hat > 2 eps
    eps, delta, draws, n = 0.2, 0.1, 200, 200
    rng = np.random.default_rng(0)
    violations = naive_violations = certified = 0
    for _ in range(draws):
        risk = rng.uniform(size=n)
        failed = rng.uniform(size=n) < risk
        res = learn_then_test(risk, failed, epsilon=eps, delta=delta)
        violations += res.threshold > 2 * eps
        certified += res.valid
        # no test: the loosest threshold whose empirical failure rate is <= eps
        c = risk_coverage_curve(risk, failed)
        naive = c.thresholds[c.failure_rate <= eps].max()
        naive_violations += naive > 2 * eps
    tolerance = 3 * math.sqrt(delta * (1 - delta) / draws)
    assert violations / draws <= delta + tolerance
    assert naive_violations / draws > 0.4  # the simulation does see violations when there are
    assert certified / draws > 0.6  # and the procedure is not vacuous


def test_hoeffding_bentkus_is_valid_and_more_conservative():
    rng = np.random.default_rng(1)
    risk = rng.uniform(size=400)
    failed = rng.uniform(size=400) < risk
    exact = learn_then_test(risk, failed, epsilon=0.2, delta=0.1)
    hb = learn_then_test(risk, failed, epsilon=0.2, delta=0.1, bound="hoeffding_bentkus")
    assert hb.threshold <= exact.threshold
    assert (hb.p_values >= exact.p_values - 1e-12).all()


# ---------------------------------------------------------------------------------------------
# evaluation, curve, plot, errors
# ---------------------------------------------------------------------------------------------


def test_evaluate_and_curve_by_hand():
    ev = evaluate_threshold([0.1, 0.2, 0.3, 0.9], [0, 1, 0, 1], 0.25)
    assert (ev.n, ev.n_accepted, ev.n_failed, ev.accepted_share) == (4, 2, 1, 0.5)
    assert ev.failure_rate == 0.5 and ev.failure_rate_all == 0.5
    c = risk_coverage_curve([0.3, 0.1, 0.3, 0.9], [1, 0, 0, 1])
    assert c.thresholds.tolist() == [0.1, 0.3, 0.9]
    assert c.n_accepted.tolist() == [1, 3, 4]
    assert c.failure_rate.tolist() == pytest.approx([0.0, 1 / 3, 0.5])


def test_plot_writes_png(tmp_path):
    rng = np.random.default_rng(2)
    r = rng.uniform(size=100)
    f = rng.uniform(size=100) < r
    res = learn_then_test(r, f, epsilon=0.2, delta=0.1)
    out = plot_risk_coverage(
        r,
        f,
        tmp_path / "a" / "rc.png",
        epsilon=0.2,
        threshold=res.threshold,
        test=(r[::-1], f),
        title="t",
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"epsilon": 0.0}, "epsilon must be a number in"),
        ({"delta": 1.0}, "delta must be a number in"),
        ({"bound": "chernoff"}, "unknown bound"),
        ({"min_accepted": 0}, "min_accepted must be an integer"),
        ({"thresholds": [0.1, float("nan")]}, "thresholds must be"),
    ],
)
def test_errors(kwargs, match):
    args = {"epsilon": 0.1, "delta": 0.1, **kwargs}
    with pytest.raises(ValueError, match=match):
        learn_then_test([0.1, 0.2], [0, 1], **args)


def test_input_errors():
    with pytest.raises(ValueError, match="pass one outcome per episode"):
        learn_then_test([0.1, 0.2], [0], epsilon=0.1, delta=0.1)
    with pytest.raises(ValueError, match="NaN scores"):
        learn_then_test([0.1, float("nan")], [0, 1], epsilon=0.1, delta=0.1)
    with pytest.raises(ValueError, match="failed must be bool or 0/1"):
        learn_then_test([0.1, 0.2], [0, 2], epsilon=0.1, delta=0.1)
    with pytest.raises(ValueError, match="no episodes"):
        evaluate_threshold([], [], 0.5)
    with pytest.raises(ValueError, match="threshold must be a number"):
        evaluate_threshold([0.1], [0], float("nan"))


def test_fixed_sequence_keeps_the_guarantee_where_testing_every_threshold_breaks_it():
    # A risk whose failure rate among accepted episodes is *not* monotone in the threshold: the
    # strictest band is safe (2 %), every looser threshold a true null (cumulative rate
    # alternating 10.4 % / 10.1 %, above epsilon = 10 %). Testing every threshold and keeping the
    # loosest rejected one picks a violating threshold far more often than delta; the fixed
    # sequence (strict to loose, stop at the first kept null) stays within delta.
    eps, delta, draws = 0.1, 0.1, 1000
    sizes = [300] + [150] * 12
    rates = [0.02] + [0.104 if i % 2 == 0 else 0.101 for i in range(12)]
    total = np.cumsum(sizes)
    band_rate = [rates[0]] + [
        (rates[j] * total[j] - rates[j - 1] * total[j - 1]) / sizes[j] for j in range(1, 13)
    ]
    assert all(0 <= q <= 1 for q in band_rate)
    risk = np.concatenate([np.full(n, float(j + 1)) for j, n in enumerate(sizes)])
    p_fail = np.concatenate([np.full(n, q) for n, q in zip(sizes, band_rate)])
    rng = np.random.default_rng(0)
    ltt = every = hb = certified = 0
    for _ in range(draws):
        failed = rng.uniform(size=risk.size) < p_fail
        res = learn_then_test(risk, failed, eps, delta, min_accepted=1)
        certified += res.valid
        ltt += res.valid and rates[int(res.threshold) - 1] > eps
        res = learn_then_test(risk, failed, eps, delta, min_accepted=1, bound="hoeffding_bentkus")
        hb += res.valid and rates[int(res.threshold) - 1] > eps
        fails = np.cumsum([failed[risk == j + 1].sum() for j in range(len(sizes))])
        rejected = np.flatnonzero(binomial_p_value(fails, total, eps) <= delta)
        every += rejected.size > 0 and rates[rejected[-1]] > eps
    assert certified / draws > 0.95  # the safe band is found: not a vacuous procedure
    assert ltt / draws <= delta and hb / draws <= delta
    assert every / draws > delta + 0.03  # uncorrected: the guarantee breaks


@pytest.mark.parametrize(("m", "eps"), [(50, 0.1), (200, 0.1), (100, 0.2), (400, 0.3)])
def test_hoeffding_bentkus_p_value_is_valid_at_the_null_boundary(m, eps):
    # At R = epsilon (the null hypothesis' most favourable point) a valid p-value rejects at
    # level delta at most a delta share of the time
    delta, draws = 0.1, 20000
    k = np.random.default_rng(m).binomial(m, eps, size=draws)
    rejected = hoeffding_bentkus_p_value(k, np.full(draws, m), eps) <= delta
    assert rejected.mean() <= delta + 3 * math.sqrt(delta * (1 - delta) / draws)
