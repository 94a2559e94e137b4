"""Calibration metrics for the voxel actor's heads: ECE, MCE, NLL, Brier and reliability bins.

Every metric takes raw logits shaped as in :mod:`uatorchrl.heads` and works at PerAct scale
(translation ``100**3`` classes): rows are processed a few at a time, upcast per chunk to
float32 (float64 inputs stay float64), and only per-row statistics are kept, so memory stays at
the size of the input plus a few MiB. Results are accumulated in float64.

Reliability bins are equal-width and right-closed: bin ``i`` of ``n`` holds confidences in
``(i/n, (i+1)/n]``, except that a confidence of exactly 0 joins bin 0. A confidence of exactly
1.0 therefore lands in the last bin (torchmetrics' calibration error puts it in a hidden extra
bin instead, see torchmetrics issue #3510).

The joint ("keyframe action") reliability follows the authors' released code: confidence is the
product of the heads' top probabilities, and a sample is correct only if every head is.

Examples:
    >>> import torch
    >>> from uatorchrl.metrics import calibration_report
    >>> logits = {"gripper": torch.tensor([[2.0, 0.0], [0.0, 1.0]]), "collision": torch.zeros(2, 2)}
    >>> target = {"gripper": torch.tensor([0, 0]), "collision": torch.tensor([1, 1])}
    >>> reports = calibration_report(logits, target, n_bins=10)
    >>> sorted(reports)
    ['collision', 'gripper', 'joint']
    >>> round(reports["gripper"].ece, 4), reports["joint"].brier is None
    (0.4251, True)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from uatorchrl.heads import SUB_DISTRIBUTIONS, check_head, flatten_head, select_heads

__all__ = [
    "BinStats",
    "CalibrationReport",
    "brier_score",
    "calibration_bins",
    "calibration_report",
    "expected_calibration_error",
    "head_confidence_correct",
    "joint_confidence_correct",
    "maximum_calibration_error",
    "negative_log_likelihood",
    "sample_nll",
]

# Elements of one working chunk: 2**22 float32 = 16 MiB, i.e. 4 rows of a 100**3 translation head.
# A chunk's temporaries (upcast copy, exp, 2x for Brier) stay well under 100 MiB.
_CHUNK_ELEMENTS = 1 << 22


# ---------------------------------------------------------------------------------------------
# Reliability bins, ECE, MCE
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # eq=False: tensor fields make a generated __eq__ ambiguous
class BinStats:
    """Per-bin statistics of a reliability diagram (see :func:`calibration_bins`).

    Attributes:
        edges: ``[n_bins + 1]`` float64 bin edges, ``edges[i]`` = the double nearest ``i / n_bins``.
        count: ``[n_bins]`` int64 number of samples per bin.
        mean_confidence: ``[n_bins]`` float64 mean confidence per bin (0 for empty bins).
        accuracy: ``[n_bins]`` float64 fraction correct per bin (0 for empty bins).
        ece: expected calibration error, ``sum_b (count_b / n) |accuracy_b - mean_confidence_b|``.
        mce: maximum calibration error, the largest gap over non-empty bins (0 if all are empty).
        n: number of samples.

    Examples:
        >>> import torch
        >>> stats = calibration_bins(torch.tensor([0.1, 0.9]), torch.tensor([False, True]), n_bins=2)
        >>> stats.count.tolist(), round(stats.ece, 6), stats.n
        ([1, 1], 0.1, 2)
        >>> stats.as_dict()["accuracy"]
        [0.0, 1.0]
    """

    edges: torch.Tensor
    count: torch.Tensor
    mean_confidence: torch.Tensor
    accuracy: torch.Tensor
    ece: float
    mce: float
    n: int

    @property
    def n_bins(self) -> int:
        """Number of bins."""
        return int(self.count.numel())

    def as_dict(self) -> dict:
        """JSON-serialisable plain-Python copy (lists and floats), e.g. for saving next to a plot."""
        return {
            "edges": self.edges.tolist(),
            "count": self.count.tolist(),
            "mean_confidence": self.mean_confidence.tolist(),
            "accuracy": self.accuracy.tolist(),
            "ece": self.ece,
            "mce": self.mce,
            "n": self.n,
        }


def calibration_bins(confidence: torch.Tensor, correct: torch.Tensor, n_bins: int = 15) -> BinStats:
    """Bin ``(confidence, correct)`` pairs into equal-width, right-closed reliability bins.

    Bin ``i`` holds confidences in ``(i/n_bins, (i+1)/n_bins]``; a confidence of 0 joins bin 0,
    so 1.0 lands in the last bin and a confidence on an inner edge joins the bin below it. Edges
    are compared in the confidence's own float precision, so a float32 ``0.4`` is on the 0.4 edge.

    Args:
        confidence: ``[...]`` confidences in ``[0, 1]`` (any real dtype; computed in float64).
        correct: ``[...]`` same shape, bool (or 0/1) correctness of each prediction.
        n_bins: number of bins, at least 1.

    Returns:
        The :class:`BinStats`.

    Raises:
        ValueError: empty input, mismatched shapes, confidence outside ``[0, 1]`` or NaN,
            ``correct`` not 0/1, or ``n_bins < 1``.

    Examples:
        >>> import torch
        >>> conf = torch.tensor([0.0, 0.4, 0.5, 1.0])
        >>> stats = calibration_bins(conf, torch.tensor([False, True, True, True]), n_bins=5)
        >>> stats.count.tolist()  # 0.0 -> bin 0, 0.4 -> (0.2, 0.4], 1.0 -> (0.8, 1.0]
        [1, 1, 1, 0, 1]
        >>> round(stats.ece, 4), round(stats.mce, 4)
        (0.275, 0.6)
    """
    conf, corr, cmp_dtype = _check_confidence_correct(confidence, correct)
    n_bins = _check_n_bins(n_bins)
    # i / n is correctly rounded, so a literal such as 0.3 sits exactly on its edge
    # (torch.linspace(0, 1, 11)[3] is 0.30000000000000004).
    edges = torch.arange(n_bins + 1, dtype=torch.float64, device=conf.device) / n_bins
    # Compare in the caller's precision: a float32 0.4 is 0.4000000059604645 in float64 and would
    # otherwise miss its edge. right=False: edges[i-1] < x <= edges[i] -> i; inner edges only,
    # so 0 -> bin 0 and 1 -> bin n_bins - 1.
    inner = edges[1:-1].to(cmp_dtype)
    index = torch.bucketize(conf.to(cmp_dtype), inner, right=False)
    count = torch.bincount(index, minlength=n_bins)
    conf_sum = torch.zeros(n_bins, dtype=torch.float64, device=conf.device).index_add_(
        0, index, conf
    )
    acc_sum = torch.zeros(n_bins, dtype=torch.float64, device=conf.device).index_add_(
        0, index, corr.to(torch.float64)
    )
    nonempty = count > 0
    denom = count.clamp(min=1).to(torch.float64)
    mean_conf = torch.where(nonempty, conf_sum / denom, torch.zeros_like(conf_sum))
    accuracy = torch.where(nonempty, acc_sum / denom, torch.zeros_like(acc_sum))
    gap = (accuracy - mean_conf).abs()
    n = conf.numel()
    ece = float((count.to(torch.float64) / n * gap).sum())
    mce = float(gap[nonempty].max()) if bool(nonempty.any()) else 0.0
    return BinStats(
        edges=edges,
        count=count,
        mean_confidence=mean_conf,
        accuracy=accuracy,
        ece=ece,
        mce=mce,
        n=n,
    )


def expected_calibration_error(
    confidence: torch.Tensor, correct: torch.Tensor, n_bins: int = 15
) -> float:
    """Expected calibration error: ``sum_b (count_b / n) |accuracy_b - mean_confidence_b|``.

    Args:
        confidence: ``[...]`` confidences in ``[0, 1]``.
        correct: ``[...]`` same shape, bool correctness.
        n_bins: number of equal-width, right-closed bins (see :func:`calibration_bins`).

    Returns:
        The ECE, a float in ``[0, 1]``.

    Raises:
        ValueError: as :func:`calibration_bins`.

    Examples:
        >>> import torch
        >>> ece = expected_calibration_error(torch.tensor([0.8, 0.8]), torch.tensor([True, False]), n_bins=10)
        >>> round(ece, 6)  # one bin, accuracy 0.5, mean confidence 0.8
        0.3
    """
    return calibration_bins(confidence, correct, n_bins).ece


def maximum_calibration_error(
    confidence: torch.Tensor, correct: torch.Tensor, n_bins: int = 15
) -> float:
    """Maximum calibration error: the largest ``|accuracy_b - mean_confidence_b|`` over non-empty bins.

    Args:
        confidence: ``[...]`` confidences in ``[0, 1]``.
        correct: ``[...]`` same shape, bool correctness.
        n_bins: number of equal-width, right-closed bins (see :func:`calibration_bins`).

    Returns:
        The MCE, a float in ``[0, 1]``.

    Raises:
        ValueError: as :func:`calibration_bins`.

    Examples:
        >>> import torch
        >>> conf = torch.tensor([0.25, 0.75, 0.75])
        >>> maximum_calibration_error(conf, torch.tensor([False, True, True]), n_bins=2)
        0.25
    """
    return calibration_bins(confidence, correct, n_bins).mce


# ---------------------------------------------------------------------------------------------
# Per-head statistics from logits (chunked)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _RowStats:
    """Per-row statistics of one head's ``[M, C]`` categorical rows (``M = N * sub``)."""

    log_p_max: torch.Tensor  # [M] log of the top probability
    argmax: torch.Tensor  # [M] int64
    log_p_target: torch.Tensor  # [M] log probability of the label
    sum_sq: torch.Tensor | None  # [M] sum_k p_k^2 (only when asked for: one more pass)
    target: torch.Tensor  # [M] int64
    sub: int  # categoricals per sample


def _row_stats(
    logits: torch.Tensor, target: torch.Tensor, head: str, *, want_sum_sq: bool = False
) -> _RowStats:
    check_head(head)
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point():
        raise ValueError(
            f"{head} logits must be a floating-point tensor, got "
            f"{getattr(logits, 'dtype', type(logits).__name__)}"
        )
    if target is None:
        raise ValueError(f"{head} target is required; pass the head's labels")
    rows, flat_target = flatten_head(head, logits.detach(), torch.as_tensor(target).detach())
    m, c = rows.shape
    if m == 0:
        raise ValueError(
            f"{head} logits hold no samples (shape {tuple(logits.shape)}); pass N >= 1"
        )
    flat_target = flat_target.to(rows.device)
    work = torch.float64 if rows.dtype == torch.float64 else torch.float32
    out_lpm = torch.empty(m, dtype=work, device=rows.device)
    out_arg = torch.empty(m, dtype=torch.long, device=rows.device)
    out_lpy = torch.empty(m, dtype=work, device=rows.device)
    out_sq = torch.empty(m, dtype=work, device=rows.device) if want_sum_sq else None
    step = max(1, _CHUNK_ELEMENTS // max(c, 1))
    with torch.no_grad():
        for start in range(0, m, step):
            stop = min(start + step, m)
            x = rows[start:stop].to(work)  # fp16/bf16 -> fp32 copy of this chunk only
            if not bool(torch.isfinite(x).all()):
                bad = int((~torch.isfinite(x).all(dim=-1)).nonzero()[0, 0]) + start
                raise ValueError(
                    f"{head} logits contain NaN or inf (first in categorical row {bad}, sample "
                    f"{bad // SUB_DISTRIBUTIONS[head]}); check the model output, and mask classes "
                    "with a large finite negative value (e.g. -1e4) rather than -inf"
                )
            lse = torch.logsumexp(x, dim=-1)
            top, arg = x.max(dim=-1)
            # lse >= top mathematically; the clamp guards against a rounding ulp above 0.
            out_lpm[start:stop] = (top - lse).clamp(max=0.0)
            out_arg[start:stop] = arg
            y = flat_target[start:stop, None]
            out_lpy[start:stop] = (x.gather(-1, y).squeeze(-1) - lse).clamp(max=0.0)
            if out_sq is not None:
                # sum_k p_k^2 = exp(logsumexp(2x) - 2 lse): stable, no dense softmax kept.
                out_sq[start:stop] = torch.exp(torch.logsumexp(2.0 * x, dim=-1) - 2.0 * lse)
            del x
    return _RowStats(
        log_p_max=out_lpm.to(torch.float64),
        argmax=out_arg,
        log_p_target=out_lpy.to(torch.float64),
        sum_sq=None if out_sq is None else out_sq.to(torch.float64),
        target=flat_target,
        sub=SUB_DISTRIBUTIONS[head],
    )


def _confidence_correct(stats: _RowStats) -> tuple[torch.Tensor, torch.Tensor]:
    # Summing log top-probabilities over the sub-distributions = product of the maxes (rotation).
    conf = stats.log_p_max.reshape(-1, stats.sub).sum(dim=-1).exp()
    correct = (stats.argmax == stats.target).reshape(-1, stats.sub).all(dim=-1)
    return conf, correct


def _nll(stats: _RowStats) -> float:
    return float(-stats.log_p_target.reshape(-1, stats.sub).sum(dim=-1).mean())


def _brier(stats: _RowStats) -> float:
    assert stats.sum_sq is not None
    p_y = stats.log_p_target.exp()
    # (1 - p_y)^2 + sum_{k != y} p_k^2; expm1 keeps 1 - p_y accurate when p_y is close to 1.
    rest = (stats.sum_sq - p_y.square()).clamp(min=0.0)
    return float((torch.expm1(stats.log_p_target).square() + rest).mean())


def negative_log_likelihood(logits: torch.Tensor, target: torch.Tensor, head: str) -> float:
    """Mean over samples of the head's cross-entropy (rotation: the sum of its 3 axis CEs).

    Args:
        logits: the head's raw logits, shaped as in :mod:`uatorchrl.heads` (any float dtype).
        target: the head's labels (translation: ``[*B, 3]`` voxel index or ``[*B]`` flat index).
        head: one of :data:`uatorchrl.heads.HEADS`.

    Returns:
        The mean NLL in nats.

    Raises:
        ValueError: unknown head, bad shapes or labels, no samples, or NaN/inf logits.

    Examples:
        >>> import math, torch
        >>> nll = negative_log_likelihood(torch.zeros(2, 2), torch.tensor([0, 1]), "gripper")
        >>> math.isclose(nll, math.log(2), rel_tol=1e-6)
        True
        >>> rot = negative_log_likelihood(torch.zeros(1, 3, 72), torch.zeros(1, 3), "rotation")
        >>> math.isclose(rot, 3 * math.log(72), rel_tol=1e-6)
        True
    """
    return _nll(_row_stats(logits, target, head))


def sample_nll(logits: torch.Tensor, target: torch.Tensor, head: str) -> torch.Tensor:
    """Each sample's cross-entropy of a head (rotation: the sum of its 3 axis CEs), float64.

    Its mean is :func:`negative_log_likelihood`; per sample, it is what an episode bootstrap
    resamples.

    Examples:
        >>> import math, torch
        >>> nll = sample_nll(torch.tensor([[0.0, 0.0], [2.0, 0.0]]), torch.tensor([0, 0]), "gripper")
        >>> [round(float(v), 4) for v in nll], round(math.log(1 + math.exp(-2)), 4)
        ([0.6931, 0.1269], 0.1269)
    """
    stats = _row_stats(logits, target, head)
    return -stats.log_p_target.reshape(-1, stats.sub).sum(dim=-1)


def brier_score(logits: torch.Tensor, target: torch.Tensor, head: str) -> float:
    """Mean over categorical rows of ``sum_k (p_k - 1[k = y])^2 = 1 - 2 p_y + sum_k p_k^2``.

    Rotation contributes 3 rows per sample (one per euler axis); the other heads one.

    Args:
        logits: the head's raw logits, shaped as in :mod:`uatorchrl.heads`.
        target: the head's labels.
        head: one of :data:`uatorchrl.heads.HEADS`.

    Returns:
        The mean Brier score, in ``[0, 2]``.

    Raises:
        ValueError: as :func:`negative_log_likelihood`.

    Examples:
        >>> import torch
        >>> round(brier_score(torch.zeros(1, 2), torch.tensor([1]), "collision"), 6)  # (0.5-1)^2 + 0.5^2
        0.5
    """
    return _brier(_row_stats(logits, target, head, want_sum_sq=True))


def head_confidence_correct(
    logits: torch.Tensor, target: torch.Tensor, head: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample top-label confidence and correctness of one head.

    Rotation's confidence is the product of its 3 axes' top probabilities and a sample is correct
    only if all 3 axes' argmaxes match.

    Args:
        logits: the head's raw logits ``[*B, ...]``, shaped as in :mod:`uatorchrl.heads`.
        target: the head's labels.
        head: one of :data:`uatorchrl.heads.HEADS`.

    Returns:
        ``(confidence [N] float64, correct [N] bool)`` with ``N = prod(B)``.

    Raises:
        ValueError: as :func:`negative_log_likelihood`.

    Examples:
        >>> import torch
        >>> conf, correct = head_confidence_correct(torch.tensor([[0.0, 0.0], [3.0, 0.0]]), torch.tensor([1, 1]), "gripper")
        >>> [round(c, 4) for c in conf.tolist()], correct.tolist()
        ([0.5, 0.9526], [False, False])
    """
    return _confidence_correct(_row_stats(logits, target, head))


def joint_confidence_correct(
    logits: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keyframe-action reliability of the released code: product of head confidences, all correct.

    Args:
        logits: head name -> raw logits; the heads are the keys present (a subset of ``HEADS``).
        target: head name -> labels, with the same keys as ``logits``.

    Returns:
        ``(confidence [N] float64, correct [N] bool)``.

    Raises:
        ValueError: no heads, unknown heads, keys of ``logits`` and ``target`` differ, heads
            disagree on the number of samples, or any per-head error.

    Examples:
        >>> import torch
        >>> logits = {"gripper": torch.tensor([[1.0, 1.0]]), "collision": torch.tensor([[0.0, 5.0]])}
        >>> conf, correct = joint_confidence_correct(logits, {"gripper": torch.tensor([0]), "collision": torch.tensor([1])})
        >>> round(conf.item(), 4), correct.tolist()  # 0.5 * sigmoid(5)
        (0.4967, [True])
    """
    heads = _present_heads(logits, target, None)
    return _joint({h: _confidence_correct(_row_stats(logits[h], target[h], h)) for h in heads})


def _joint(
    per_head: Mapping[str, tuple[torch.Tensor, torch.Tensor]],
) -> tuple[torch.Tensor, torch.Tensor]:
    sizes = {h: int(c.numel()) for h, (c, _) in per_head.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(
            f"heads disagree on the number of samples {sizes}; pass the same batch for every head"
        )
    conf = torch.stack([c for c, _ in per_head.values()]).prod(dim=0)
    correct = torch.stack([k for _, k in per_head.values()]).all(dim=0)
    return conf, correct


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CalibrationReport:
    """Calibration metrics of one head (or of the joint action), as a calibration step reports them.

    Attributes:
        nll: mean negative log-likelihood in nats (joint: the sum of the head NLLs).
        ece: expected calibration error of the top-label confidence.
        mce: maximum calibration error over non-empty bins.
        brier: mean Brier score per categorical row (``None`` for the joint action).
        bins: the reliability bins behind ``ece`` and ``mce``.

    Examples:
        >>> import torch
        >>> report = calibration_report({"gripper": torch.zeros(4, 2)}, {"gripper": torch.tensor([0, 0, 1, 1])})["gripper"]
        >>> round(report.nll, 4), round(report.ece, 6), round(report.brier, 6)
        (0.6931, 0.0, 0.5)
    """

    nll: float
    ece: float
    mce: float
    brier: float | None
    bins: BinStats

    def as_dict(self) -> dict:
        """JSON-serialisable plain-Python copy."""
        return {
            "nll": self.nll,
            "ece": self.ece,
            "mce": self.mce,
            "brier": self.brier,
            "bins": self.bins.as_dict(),
        }


def calibration_report(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    heads: Sequence[str] | None = None,
    n_bins: int = 15,
) -> dict[str, CalibrationReport]:
    """NLL, ECE, MCE and Brier of each head, plus the joint keyframe action under ``"joint"``.

    Each head's logits are read once (one chunked pass), so this is the cheap way to get every
    metric at ``100**3`` classes.

    Args:
        logits: head name -> raw logits (e.g. the ``"logits"`` or ``"scaled_logits"`` sub-dict).
        target: head name -> labels.
        heads: the heads to report, in order; ``None`` = every head present in ``logits``
            (in :data:`~uatorchrl.heads.HEADS` order). The joint action is over these heads.
        n_bins: number of reliability bins.

    Returns:
        ``{head: CalibrationReport, ..., "joint": CalibrationReport}``.

    Raises:
        ValueError: no heads, a requested head missing from ``logits`` or ``target``, unknown
            heads, ``n_bins < 1``, or any per-head error.

    Examples:
        >>> import torch
        >>> logits = {"gripper": torch.tensor([[2.0, 0.0]]), "collision": torch.tensor([[0.0, 2.0]])}
        >>> target = {"gripper": torch.tensor([0]), "collision": torch.tensor([1])}
        >>> reports = calibration_report(logits, target, n_bins=10)
        >>> round(reports["joint"].nll, 4) == round(reports["gripper"].nll + reports["collision"].nll, 4)
        True
    """
    n_bins = _check_n_bins(n_bins)
    chosen = _present_heads(logits, target, heads)
    reports: dict[str, CalibrationReport] = {}
    per_head: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for h in chosen:
        stats = _row_stats(logits[h], target[h], h, want_sum_sq=True)
        per_head[h] = _confidence_correct(stats)
        bins = calibration_bins(*per_head[h], n_bins=n_bins)
        reports[h] = CalibrationReport(
            nll=_nll(stats), ece=bins.ece, mce=bins.mce, brier=_brier(stats), bins=bins
        )
    joint_bins = calibration_bins(*_joint(per_head), n_bins=n_bins)
    reports["joint"] = CalibrationReport(
        nll=math.fsum(r.nll for r in reports.values()),
        ece=joint_bins.ece,
        mce=joint_bins.mce,
        brier=None,
        bins=joint_bins,
    )
    return reports


# ---------------------------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------------------------


def _check_n_bins(n_bins: int) -> int:
    if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 1:
        raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    return n_bins


def _check_confidence_correct(
    confidence: torch.Tensor, correct: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.dtype]:
    conf = torch.as_tensor(confidence).detach()
    corr = torch.as_tensor(correct).detach()
    cmp_dtype = conf.dtype if conf.is_floating_point() else torch.float64
    if conf.shape != corr.shape:
        raise ValueError(
            f"confidence and correct must have the same shape, got {tuple(conf.shape)} and "
            f"{tuple(corr.shape)}; pass one correctness flag per confidence"
        )
    if conf.numel() == 0:
        raise ValueError("confidence is empty; calibration needs at least one sample")
    if conf.is_complex():
        raise ValueError(f"confidence must be real, got {conf.dtype}")
    conf = conf.reshape(-1).to(torch.float64)
    if bool(conf.isnan().any()):
        raise ValueError(
            f"confidence contains {int(conf.isnan().sum())} NaN value(s); check the probabilities "
            "(NaN logits?) before binning"
        )
    lo, hi = float(conf.min()), float(conf.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(
            f"confidence must lie in [0, 1], got values in [{lo}, {hi}]; pass probabilities "
            "(e.g. softmax(logits).max(-1)), not logits"
        )
    corr = corr.reshape(-1).to(conf.device)
    if corr.dtype != torch.bool:
        if corr.is_complex() or not bool(((corr == 0) | (corr == 1)).all()):
            raise ValueError(
                "correct must be bool or hold only 0/1 values; pass (prediction == target)"
            )
        corr = corr != 0
    return conf, corr, cmp_dtype


def _present_heads(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    heads: Sequence[str] | None,
) -> list[str]:
    # .keys() rather than iter(): TensorDict views work too
    return select_heads(logits.keys(), target.keys(), heads, purpose="evaluate")
