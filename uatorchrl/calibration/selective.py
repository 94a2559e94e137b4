"""Selective deployment with a finite-sample guarantee: which episodes to run at all.

A failure predictor (e.g. :class:`~uatorchrl.modules.success_predictor.SuccessPredictor`) gives
each episode a risk score ``r`` (its predicted probability of failure). Deploying only the
episodes with ``r <= lambda`` trades coverage (the share of episodes run) for the failure rate
among them. :func:`learn_then_test` chooses ``lambda`` on calibration rollouts so that

    P( R(lambda_hat) <= epsilon ) >= 1 - delta,   R(lambda) = P(fail | r <= lambda),

i.e. the failure rate among accepted episodes is at most ``epsilon`` with probability at least
``1 - delta`` over the draw of the calibration episodes (Learn then Test: Angelopoulos, Bates,
Candes, Jordan & Lei 2021).

* **One test per threshold.** For ``lambda`` accepting ``m`` calibration episodes of which ``k``
  failed, the null ``H_lambda: R(lambda) > epsilon`` gets the exact binomial p-value
  ``P(Binomial(m, epsilon) <= k)`` (``scipy.stats.binom.cdf``), or the Hoeffding-Bentkus one
  (``bound="hoeffding_bentkus"``, never smaller). Given ``m``, the accepted episodes are an
  i.i.d. sample of episodes with ``r <= lambda``, so ``k ~ Binomial(m, R(lambda))`` and the
  p-value is valid.
* **Fixed-sequence testing.** Thresholds are tested from strict (small ``lambda``) to loose at
  level ``delta`` each; the sequence stops at the first one not rejected. Every rejected
  threshold is then valid simultaneously with probability ``>= 1 - delta`` (no multiplicity
  correction is needed), and the loosest of them, the one that deploys most, is returned.
* **Where the sequence starts.** The strictest thresholds accept a handful of episodes, too
  few to certify anything (with ``m`` accepted and no failure the p-value is
  ``(1 - epsilon)**m``), and a test there would end the sequence before it started. So the
  sequence starts at the first threshold that accepts at least ``min_accepted`` calibration
  episodes (the earlier ones are ``tested=False``), as in Angelopoulos & Bates's
  selective-classification example, which keeps only thresholds with enough accepted points.
  The default :func:`default_min_accepted` is the fewest episodes at which an observed failure
  rate of ``epsilon / 2`` would be certified (38 for ``epsilon = delta = 0.1``): a start with
  some power, chosen from ``epsilon`` and ``delta`` alone. The start
  depends on the scores only, never on the outcomes. Thresholds that cannot be certified
  whatever the outcomes are never tested.
* **Candidates** are the distinct calibration risk scores by default (each changes the accepted
  set), or a grid given as ``thresholds``.
* **Nothing valid** (too few calibration episodes for ``epsilon`` and ``delta``, or a failure
  rate above ``epsilon`` everywhere) is a result, not an error: ``threshold = -inf`` (accept
  nothing), ``valid=False`` and a ``reason``.

:func:`evaluate_threshold` measures a threshold on test rollouts, :func:`risk_coverage_curve`
gives the whole trade-off and :func:`plot_risk_coverage` draws it (PNG).

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> risk = rng.uniform(size=400)
    >>> failed = rng.uniform(size=400) < risk  # P(fail | r) = r: R(lambda) = lambda / 2
    >>> res = learn_then_test(risk, failed, epsilon=0.2, delta=0.1)
    >>> res.valid, bool(res.threshold <= 0.4), bool(0.0 < res.accepted_share < 0.4)
    (True, True, True)
    >>> ev = evaluate_threshold(risk, failed, res.threshold)
    >>> bool(ev.failure_rate <= 0.2), ev.n_accepted == res.n_accepted
    (True, True)
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import stats
from scipy.special import xlogy

__all__ = [
    "BOUNDS",
    "RiskCoverage",
    "SelectiveEvaluation",
    "SelectiveThreshold",
    "binomial_p_value",
    "default_min_accepted",
    "evaluate_threshold",
    "hoeffding_bentkus_p_value",
    "learn_then_test",
    "plot_risk_coverage",
    "risk_coverage_curve",
]

Bound = Literal["binomial", "hoeffding_bentkus"]
BOUNDS: tuple[str, ...] = ("binomial", "hoeffding_bentkus")
"""The p-values :func:`learn_then_test` can use (``bound=...``)."""


# ---------------------------------------------------------------------------------------------
# p-values of H: R > epsilon, from k failures among m accepted episodes
# ---------------------------------------------------------------------------------------------


def binomial_p_value(k: Any, m: Any, epsilon: float) -> np.ndarray:
    """Exact binomial p-value of ``H: R > epsilon`` after ``k`` failures in ``m`` episodes.

    ``P(Binomial(m, epsilon) <= k)``; ``1`` where ``m == 0`` (no evidence). Vectorised over
    ``k`` and ``m``.

    Examples:
        >>> float(binomial_p_value(0, 3, 0.1))  # 0.9 ** 3
        0.729
        >>> round(float(binomial_p_value(1, 10, 0.2)), 5)  # 0.8**10 + 10 * 0.2 * 0.8**9
        0.37581
    """
    k, m = _counts(k, m)
    _check_level("epsilon", epsilon)
    return np.where(m > 0, stats.binom.cdf(k, m, epsilon), 1.0)


def hoeffding_bentkus_p_value(k: Any, m: Any, epsilon: float) -> np.ndarray:
    """Hoeffding-Bentkus p-value of ``H: R > epsilon`` (Learn then Test, Proposition 3).

    With ``R_hat = k / m`` and ``h(a, b) = a log(a / b) + (1 - a) log((1 - a) / (1 - b))``::

        p = min( exp(-m h(min(R_hat, epsilon), epsilon)),  e * P(Binomial(m, epsilon) <= k) )

    valid for any loss in ``[0, 1]``; for 0/1 failures it is never below
    :func:`binomial_p_value` (kept for comparison with papers that use it). ``1`` where
    ``m == 0``.

    Examples:
        >>> round(float(hoeffding_bentkus_p_value(0, 3, 0.1)), 12)  # 0.9 ** 3 and e * 0.9 ** 3
        0.729
        >>> round(float(hoeffding_bentkus_p_value(1, 10, 0.2)), 5)  # exp(-10 h(0.1, 0.2))
        0.69288
    """
    k, m = _counts(k, m)
    _check_level("epsilon", epsilon)
    safe_m = np.maximum(m, 1)
    r_hat = np.minimum(k / safe_m, epsilon)
    h = xlogy(r_hat, r_hat / epsilon) + xlogy(1.0 - r_hat, (1.0 - r_hat) / (1.0 - epsilon))
    hoeffding = np.exp(-safe_m * h)
    bentkus = math.e * stats.binom.cdf(k, safe_m, epsilon)
    return np.where(m > 0, np.minimum(np.minimum(hoeffding, bentkus), 1.0), 1.0)


_P_VALUES = {"binomial": binomial_p_value, "hoeffding_bentkus": hoeffding_bentkus_p_value}


# ---------------------------------------------------------------------------------------------
# Learn then Test
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SelectiveThreshold:
    """The risk threshold chosen by :func:`learn_then_test` and the evidence behind it.

    Deploy an episode iff its risk is ``<= threshold``.

    Attributes:
        threshold: the loosest threshold whose null was rejected; ``-inf`` (accept nothing)
            when none was.
        valid: whether any threshold was certified.
        epsilon: the failure rate allowed among accepted episodes.
        delta: the allowed probability that the certificate is wrong.
        bound: the p-value used (one of :data:`BOUNDS`).
        min_accepted: where the sequence started (fewest accepted calibration episodes).
        n: calibration episodes.
        n_accepted: calibration episodes accepted at ``threshold``.
        n_failed: failures among them.
        accepted_share: ``n_accepted / n``.
        thresholds: ``[T]`` the candidates, strict to loose.
        accepted: ``[T]`` calibration episodes each accepts.
        failures: ``[T]`` failures among them.
        p_values: ``[T]`` the p-value of each candidate's null.
        tested: ``[T]`` whether the candidate is in the sequence (it accepts at least
            ``min_accepted`` episodes and could be certified with no failure).
        rejected: ``[T]`` the certified candidates (a prefix of the tested ones).
        reason: why nothing is certified (``""`` when something is).
    """

    threshold: float
    valid: bool
    epsilon: float
    delta: float
    bound: str
    min_accepted: int
    n: int
    n_accepted: int
    n_failed: int
    accepted_share: float
    thresholds: np.ndarray
    accepted: np.ndarray
    failures: np.ndarray
    p_values: np.ndarray
    tested: np.ndarray
    rejected: np.ndarray
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``threshold = -inf`` is written as ``None``)."""
        return {
            "threshold": self.threshold if math.isfinite(self.threshold) else None,
            "valid": self.valid,
            "epsilon": self.epsilon,
            "delta": self.delta,
            "bound": self.bound,
            "min_accepted": self.min_accepted,
            "n": self.n,
            "n_accepted": self.n_accepted,
            "n_failed": self.n_failed,
            "accepted_share": self.accepted_share,
            "reason": self.reason,
            "candidates": {
                "thresholds": self.thresholds.tolist(),
                "accepted": self.accepted.tolist(),
                "failures": self.failures.tolist(),
                "p_values": self.p_values.tolist(),
                "tested": self.tested.tolist(),
                "rejected": self.rejected.tolist(),
            },
        }


def default_min_accepted(epsilon: float, delta: float, bound: Bound = "binomial") -> int:
    """The fewest accepted episodes at which a failure rate of ``epsilon / 2`` is certified.

    The smallest ``m`` whose p-value with ``floor(m * epsilon / 2)`` failures is ``<= delta``:
    where :func:`learn_then_test` starts its sequence unless told otherwise.

    Examples:
        >>> default_min_accepted(0.1, 0.1), default_min_accepted(0.2, 0.1)
        (38, 18)
    """
    _check_level("epsilon", epsilon)
    _check_level("delta", delta)
    p_value = _P_VALUES[bound]
    m = 1
    while p_value(math.floor(m * epsilon / 2), m, epsilon) > delta:
        m += 1
    return m


def learn_then_test(
    risk: Any,
    failed: Any,
    epsilon: float,
    delta: float,
    *,
    thresholds: Sequence[float] | np.ndarray | None = None,
    bound: Bound = "binomial",
    min_accepted: int | None = None,
) -> SelectiveThreshold:
    """Choose a risk threshold so that the failure rate among accepted episodes is ``<= epsilon``
    with probability ``>= 1 - delta`` (see the module docstring for the procedure).

    Args:
        risk: ``[n]`` risk score of each calibration episode (higher = more likely to fail).
        failed: ``[n]`` whether each calibration episode failed (bool or 0/1).
        epsilon: the failure rate allowed among accepted episodes, in ``(0, 1)``.
        delta: the allowed probability of a wrong certificate, in ``(0, 1)``.
        thresholds: candidate thresholds (any order; tested strict to loose); default: the
            distinct calibration risks.
        bound: ``"binomial"`` (exact, the default) or ``"hoeffding_bentkus"``.
        min_accepted: the sequence starts at the first candidate accepting at least this many
            calibration episodes; default :func:`default_min_accepted`. ``1`` starts at the
            first candidate that can be certified at all.

    Returns:
        The :class:`SelectiveThreshold`; ``threshold = -inf`` and ``valid=False`` when no
        candidate can be certified.

    Raises:
        ValueError: empty or mismatched inputs, NaN risks, ``failed`` not 0/1, ``epsilon`` or
            ``delta`` outside ``(0, 1)``, NaN thresholds, an unknown ``bound``.

    Examples:
        >>> res = learn_then_test([0.1] * 30, [False] * 30, epsilon=0.1, delta=0.1, min_accepted=1)
        >>> res.threshold, res.accepted_share, round(float(res.p_values[0]), 4)  # 0.9 ** 30
        (0.1, 1.0, 0.0424)
        >>> res = learn_then_test([0.1] * 10, [False] * 10, epsilon=0.1, delta=0.1)
        >>> res.threshold, res.valid, res.reason.split(":")[0]
        (-inf, False, 'no threshold is certified')
    """
    r, f = _risk_failed(risk, failed)
    _check_level("epsilon", epsilon)
    _check_level("delta", delta)
    if bound not in _P_VALUES:
        raise ValueError(f"unknown bound {bound!r}; use one of {BOUNDS}")
    if min_accepted is None:
        min_accepted = default_min_accepted(epsilon, delta, bound)
    elif (
        isinstance(min_accepted, bool)
        or not isinstance(min_accepted, (int, np.integer))
        or min_accepted < 1
    ):
        raise ValueError(f"min_accepted must be an integer >= 1 (or None), got {min_accepted!r}")
    if thresholds is None:
        grid = np.unique(r)
    else:
        grid = np.unique(np.asarray(thresholds, dtype=np.float64).reshape(-1))
        if grid.size == 0 or np.isnan(grid).any():
            raise ValueError(
                "thresholds must be a non-empty list of numbers without NaN; leave it out to "
                "use the distinct calibration risks"
            )
    order = np.argsort(r, kind="stable")
    cum_fail = np.concatenate([[0], np.cumsum(f[order])])
    accepted = np.searchsorted(r[order], grid, side="right")  # r <= lambda
    failures = cum_fail[accepted]
    p_value = _P_VALUES[bound]
    p = p_value(failures, accepted, epsilon)
    certifiable = p_value(np.zeros_like(accepted), accepted, epsilon) <= delta
    tested = certifiable & (accepted >= min_accepted)
    rejected = np.zeros(grid.shape, dtype=bool)
    for j in np.flatnonzero(tested):  # strict to loose; stop at the first null kept
        if p[j] > delta:
            break
        rejected[j] = True
    n = int(r.size)
    if rejected.any():
        j = int(np.flatnonzero(rejected)[-1])
        threshold, reason = float(grid[j]), ""
        n_acc, n_fail = int(accepted[j]), int(failures[j])
    else:
        threshold, n_acc, n_fail = -math.inf, 0, 0
        need = max(int(min_accepted), math.ceil(math.log(delta) / math.log1p(-epsilon)))
        if not tested.any():
            reason = (
                f"no threshold is certified: the sequence starts at {need} accepted calibration "
                f"episodes (epsilon={epsilon}, delta={delta}, min_accepted={min_accepted}), and "
                f"the loosest candidate accepts {int(accepted.max())} of {n}; add calibration "
                "rollouts or relax epsilon / delta / min_accepted (accept nothing meanwhile)"
            )
        else:
            j = int(np.flatnonzero(tested)[0])
            reason = (
                f"no threshold is certified: the first testable threshold {grid[j]:.6g} "
                f"accepts {int(accepted[j])} episodes with {int(failures[j])} failures "
                f"(p = {p[j]:.3g} > delta = {delta}); the predictor cannot single out episodes "
                f"that fail less than {epsilon} often on this calibration set (accept nothing)"
            )
    return SelectiveThreshold(
        threshold=threshold,
        valid=bool(rejected.any()),
        epsilon=float(epsilon),
        delta=float(delta),
        bound=bound,
        min_accepted=int(min_accepted),
        n=n,
        n_accepted=n_acc,
        n_failed=n_fail,
        accepted_share=n_acc / n,
        thresholds=grid,
        accepted=accepted.astype(np.int64),
        failures=failures.astype(np.int64),
        p_values=p,
        tested=tested,
        rejected=rejected,
        reason=reason,
    )


# ---------------------------------------------------------------------------------------------
# Test rollouts: one threshold, the whole curve, the plot
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SelectiveEvaluation:
    """A threshold measured on rollouts (:func:`evaluate_threshold`).

    Attributes:
        threshold: the threshold (accept iff risk ``<= threshold``).
        n: episodes.
        n_accepted: episodes accepted.
        n_failed: failures among them.
        accepted_share: ``n_accepted / n``.
        failure_rate: realised failure rate among accepted episodes (NaN if none is accepted).
        failure_rate_all: failure rate of all episodes (what deploying everything gives).
    """

    threshold: float
    n: int
    n_accepted: int
    n_failed: int
    accepted_share: float
    failure_rate: float
    failure_rate_all: float


def evaluate_threshold(risk: Any, failed: Any, threshold: float) -> SelectiveEvaluation:
    """The accepted share and the realised failure rate among accepted episodes at ``threshold``.

    Args:
        risk: ``[n]`` risk score of each (test) episode.
        failed: ``[n]`` whether each episode failed.
        threshold: e.g. :attr:`SelectiveThreshold.threshold` (``-inf`` accepts nothing).

    Raises:
        ValueError: as :func:`learn_then_test`, or a NaN threshold.

    Examples:
        >>> ev = evaluate_threshold([0.1, 0.2, 0.3, 0.9], [False, True, False, True], 0.3)
        >>> ev.n_accepted, ev.accepted_share, round(ev.failure_rate, 4), ev.failure_rate_all
        (3, 0.75, 0.3333, 0.5)
    """
    r, f = _risk_failed(risk, failed)
    if not isinstance(threshold, (int, float, np.floating)) or math.isnan(threshold):
        raise ValueError(f"threshold must be a number (or -inf), got {threshold!r}")
    acc = r <= threshold
    n_acc, n_fail = int(acc.sum()), int(f[acc].sum())
    return SelectiveEvaluation(
        threshold=float(threshold),
        n=int(r.size),
        n_accepted=n_acc,
        n_failed=n_fail,
        accepted_share=n_acc / r.size,
        failure_rate=n_fail / n_acc if n_acc else math.nan,
        failure_rate_all=float(f.mean()),
    )


@dataclass(frozen=True, eq=False)
class RiskCoverage:
    """The risk-coverage trade-off: one point per distinct risk score (:func:`risk_coverage_curve`).

    Attributes:
        thresholds: ``[T]`` distinct risks, ascending.
        coverage: ``[T]`` share of episodes accepted at each.
        failure_rate: ``[T]`` failure rate among them.
        n_accepted: ``[T]`` episodes accepted.
    """

    thresholds: np.ndarray
    coverage: np.ndarray
    failure_rate: np.ndarray
    n_accepted: np.ndarray


def risk_coverage_curve(risk: Any, failed: Any) -> RiskCoverage:
    """Coverage and failure rate among accepted episodes at every distinct risk threshold.

    Examples:
        >>> c = risk_coverage_curve([0.1, 0.2, 0.2, 0.9], [False, True, False, True])
        >>> c.thresholds.tolist(), c.coverage.tolist(), c.failure_rate.round(4).tolist()
        ([0.1, 0.2, 0.9], [0.25, 0.75, 1.0], [0.0, 0.3333, 0.5])
    """
    r, f = _risk_failed(risk, failed)
    order = np.argsort(r, kind="stable")
    grid = np.unique(r)
    m = np.searchsorted(r[order], grid, side="right")
    k = np.concatenate([[0], np.cumsum(f[order])])[m]
    return RiskCoverage(
        thresholds=grid, coverage=m / r.size, failure_rate=k / m, n_accepted=m.astype(np.int64)
    )


def plot_risk_coverage(
    risk: Any,
    failed: Any,
    path: str | os.PathLike,
    *,
    epsilon: float | None = None,
    threshold: float | None = None,
    test: tuple[Any, Any] | None = None,
    title: str = "",
) -> Path:
    """Draw the risk-coverage curve (failure rate among accepted vs accepted share) to a PNG.

    Args:
        risk, failed: the calibration episodes' risks and failures.
        path: where to write the PNG; parent directories are created.
        epsilon: draw the target failure rate as a horizontal line.
        threshold: mark this threshold's point (e.g. :attr:`SelectiveThreshold.threshold`) on
            each curve.
        test: ``(risk, failed)`` of test episodes, drawn as a second curve.
        title: the figure title.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_risk_coverage([0.1, 0.5, 0.9], [0, 0, 1], Path(d) / "rc.png", epsilon=0.2)
        ...     out.read_bytes()[:4]
        b'\\x89PNG'
    """
    # Imported here so that importing the statistics never pays for matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    curves = [("calibration", risk, failed)]
    if test is not None:
        curves.append(("test", *test))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(6.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for label, r, f in curves:
        c = risk_coverage_curve(r, f)
        line = ax.step(c.coverage, c.failure_rate, where="post", label=label)[0]
        if threshold is not None:
            ev = evaluate_threshold(r, f, threshold)
            if ev.n_accepted:
                ax.plot(ev.accepted_share, ev.failure_rate, "o", color=line.get_color())
    if epsilon is not None:
        ax.axhline(
            epsilon, linestyle="--", color="0.3", linewidth=1.0, label=f"epsilon = {epsilon}"
        )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("accepted share (coverage)")
    ax.set_ylabel("failure rate among accepted")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    if title:
        ax.set_title(title)
    fig.savefig(path, format="png", dpi=120)
    return path


# ---------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------


def _check_level(name: str, value: float) -> None:
    if not (isinstance(value, (int, float, np.floating)) and 0.0 < float(value) < 1.0):
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}")


def _counts(k: Any, m: Any) -> tuple[np.ndarray, np.ndarray]:
    k, m = np.asarray(k), np.asarray(m)
    if np.any(k < 0) or np.any(k > m):
        raise ValueError(f"failures k must lie in [0, m], got k={k.tolist()}, m={m.tolist()}")
    return k, m


def _risk_failed(risk: Any, failed: Any) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(risk, dtype=np.float64).reshape(-1)
    f = np.asarray(failed).reshape(-1)
    if r.size == 0:
        raise ValueError("no episodes: pass one risk score and one outcome per episode")
    if r.shape != f.shape:
        raise ValueError(
            f"risk holds {r.size} episodes but failed holds {f.size}; pass one outcome per episode"
        )
    if np.isnan(r).any():
        raise ValueError(
            f"risk holds {int(np.isnan(r).sum())} NaN scores; score every episode (a NaN "
            "signal, e.g. a calibrated one logged without a temperature file, gives a NaN risk)"
        )
    if f.dtype != bool:
        if not np.isin(f, (0, 1)).all():
            raise ValueError("failed must be bool or 0/1 (1 = the episode failed)")
        f = f.astype(bool)
    return r, f
