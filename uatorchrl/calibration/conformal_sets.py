"""Conformal voxel sets: the voxels the expert's translation lies in, with a guarantee.

KnowNo's idea (Ren et al. 2023) on the translation heatmap, by split conformal prediction:

* **Score.** On calibration keyframes, the nonconformity score of the expert's voxel ``y`` is
  ``s = 1 - p(y)``, with ``p = softmax(logits / T)`` over the whole grid, exactly as
  :func:`~uatorchrl.modules.selector.probabilities` defines it (float32); ``1 - p`` is taken in
  float64, so that voxels of probability below ``2**-24`` keep distinct scores. Pass the
  task's temperature (or already scaled logits) for the calibrated probability.
* **Quantile.** With ``n`` calibration scores, ``q_hat`` is the ``k``-th smallest,
  ``k = ceil((n + 1)(1 - epsilon))`` (the quantile at level ``k / n``), with ``k`` computed
  exactly for ``epsilon`` as written in decimal (so ``n = 9, epsilon = 0.7`` gives ``k = 3``,
  where the float product ``3.0000000000000004`` would give 4). When ``k > n`` (fewer
  than ``1 / epsilon - 1`` keyframes), no finite ``q_hat`` gives the guarantee: ``q_hat = +inf``,
  every set is the full grid, and :func:`conformal_quantile` warns.
* **Set.** For a new heatmap, every voxel whose score is ``<= q_hat``, i.e. whose probability is
  ``>= 1 - q_hat``. If calibration and test keyframes are exchangeable, the set holds the
  expert's voxel with probability ``>= 1 - epsilon`` (and ``< 1 - epsilon + 1 / (n + 1)`` without
  ties).
* **Size** in voxels and in cm^3 (voxel edges ``100 * (hi - lo) / V`` from the scene bounds,
  :func:`~uatorchrl.modules.selector.voxel_size_from_bounds`).

Keyframes of one episode are correlated, so exchangeability holds between episodes rather than
keyframes: calibrate on whole calibration episodes and read the coverage on whole test episodes.

Examples:
    >>> import torch
    >>> logits = torch.zeros(3, 2, 2, 2)
    >>> logits[:, 0, 0, 0] = 3.0  # voxel (0, 0, 0) holds p = 0.742
    >>> target = torch.tensor([[0, 0, 0], [0, 0, 0], [1, 1, 1]])
    >>> cal = conformal_quantile(nonconformity_scores(logits, target), epsilon=0.3)
    >>> cal.k, cal.n, round(cal.qhat, 4)  # ceil(4 * 0.7) = 3: the largest of 3 scores
    (3, 3, 0.9631)
    >>> conformal_set(logits[:1], cal.qhat).sum().item()  # p >= 0.0369: every voxel
    8
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import torch

from uatorchrl.heads import flatten_head
from uatorchrl.modules.selector import probabilities, voxel_size_from_bounds

__all__ = [
    "ConformalEvaluation",
    "ConformalQuantile",
    "conformal_quantile",
    "conformal_set",
    "evaluate_conformal_sets",
    "nonconformity_scores",
    "set_size_cm3",
]

_CHUNK_VOXELS = 8_000_000
"""Voxels per working chunk (8 heatmaps of 100^3): float32 and float64 temporaries ~100 MiB."""


def _rows(logits: torch.Tensor) -> int:
    """Heatmaps per working chunk."""
    return max(1, _CHUNK_VOXELS // max(1, logits[0].numel()))


def _scores_grid(logits: torch.Tensor, temperature: float) -> torch.Tensor:
    """``1 - p`` (float64) of every voxel of ``[M, V, V, V]`` logits."""
    x = logits if temperature == 1.0 else logits.float() / temperature
    return 1.0 - probabilities(x).double()


def nonconformity_scores(
    logits: torch.Tensor, target: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """``1 - p(expert voxel)`` of each calibration keyframe (float64 ``[N]``).

    Args:
        logits: ``[N, V, V, V]`` translation logits (raw; see ``temperature``).
        target: the expert's voxel, ``[N, 3]`` voxel index or ``[N]`` flat index.
        temperature: divide the logits by this first (the task's fitted ``T``; ``1`` when
            ``logits`` are already scaled).

    Raises:
        ValueError: not a ``[N, V, V, V]`` grid, a target of the wrong shape or out of range,
            NaN logits, a non-positive temperature.

    Examples:
        >>> import torch
        >>> nonconformity_scores(torch.zeros(1, 2, 2, 2), torch.tensor([[1, 0, 1]]))
        tensor([0.8750], dtype=torch.float64)
    """
    logits = _check_grid(logits)
    t = _check_temperature(temperature)
    _, flat_target = flatten_head("translation", logits, target)
    out = torch.empty(logits.shape[0], dtype=torch.float64)
    step = _rows(logits)
    for i in range(0, logits.shape[0], step):
        s = _scores_grid(logits[i : i + step], t).reshape(-1, logits[0].numel())
        out[i : i + step] = (
            s.gather(1, flat_target[i : i + step, None].to(s.device)).squeeze(1).cpu()
        )
    return out


@dataclass(frozen=True)
class ConformalQuantile:
    """The split-conformal threshold of :func:`conformal_quantile`.

    Attributes:
        qhat: the score threshold; ``+inf`` when no finite one gives the guarantee.
        epsilon: the miscoverage allowed.
        n: calibration scores.
        k: ``ceil((n + 1)(1 - epsilon))``, the rank of ``qhat`` among them.
        level: ``k / n``, the empirical quantile level (``> 1`` when ``qhat`` is infinite).
        finite: whether ``qhat`` is finite (``k <= n``).
    """

    qhat: float
    epsilon: float
    n: int
    k: int
    level: float
    finite: bool

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (an infinite ``qhat`` is written as ``None``)."""
        d = dict(self.__dict__)
        d["qhat"] = self.qhat if self.finite else None
        return d


def conformal_quantile(scores: Any, epsilon: float) -> ConformalQuantile:
    """The ``ceil((n + 1)(1 - epsilon))``-th smallest calibration score (``+inf`` past ``n``).

    Args:
        scores: ``[n]`` nonconformity scores of the calibration keyframes.
        epsilon: the miscoverage allowed, in ``(0, 1)``.

    Returns:
        The :class:`ConformalQuantile`.

    Warns:
        UserWarning: ``k > n``: too few calibration scores for ``epsilon``; ``qhat = +inf`` and
            every set is the full grid.

    Raises:
        ValueError: no scores, NaN scores, ``epsilon`` outside ``(0, 1)``.

    Examples:
        >>> cal = conformal_quantile([0.5, 0.1, 0.9, 0.3], epsilon=0.4)
        >>> cal.k, cal.qhat, cal.level  # ceil(5 * 0.6) = 3: the 3rd smallest
        (3, 0.5, 0.75)
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")
        ...     conformal_quantile([0.5, 0.1], epsilon=0.1).qhat
        inf
    """
    s = torch.as_tensor(scores, dtype=torch.float64).reshape(-1)
    if s.numel() == 0:
        raise ValueError("no calibration scores: pass one score per calibration keyframe")
    if torch.isnan(s).any():
        raise ValueError(f"scores hold {int(torch.isnan(s).sum())} NaN values; check the logits")
    if not (isinstance(epsilon, (int, float)) and 0.0 < float(epsilon) < 1.0):
        raise ValueError(f"epsilon must be a number in (0, 1), got {epsilon!r}")
    n = int(s.numel())
    # exact for the decimal epsilon: in floats (9 + 1)(1 - 0.7) is 3.0000000000000004, whose
    # ceiling (4, what torchcp 1.2.1 computes) asks for one score more than needed
    k = math.ceil((n + 1) * (1 - Fraction(repr(float(epsilon)))))
    if k > n:
        warnings.warn(
            f"{n} calibration scores are too few for epsilon={epsilon}: the conformal quantile "
            f"is the {k}-th smallest (level {k}/{n} > 1), so q_hat = +inf and every set is the "
            f"full grid; use at least {math.ceil(1.0 / float(epsilon)) - 1} calibration "
            "keyframes, or a larger epsilon",
            stacklevel=2,
        )
        return ConformalQuantile(math.inf, float(epsilon), n, k, k / n, False)
    qhat = float(torch.kthvalue(s, k).values)
    return ConformalQuantile(qhat, float(epsilon), n, k, k / n, True)


def conformal_set(logits: torch.Tensor, qhat: float, temperature: float = 1.0) -> torch.Tensor:
    """The conformal voxel set of each heatmap: a bool mask ``[*B, V, V, V]``, score ``<= qhat``.

    Args:
        logits: ``[*B, V, V, V]`` translation logits.
        qhat: e.g. :attr:`ConformalQuantile.qhat` (``+inf``: the full grid).
        temperature: as in :func:`nonconformity_scores` (use the same one).

    Examples:
        >>> import torch
        >>> logits = torch.zeros(2, 2, 2)
        >>> logits[0, 0, 0] = 2.0  # p = 0.5128, the rest 0.0694 each
        >>> conformal_set(logits, 0.5).sum().item(), conformal_set(logits, 0.95).sum().item()
        (1, 8)
    """
    if isinstance(qhat, bool) or not isinstance(qhat, (int, float)) or math.isnan(qhat):
        raise ValueError(f"qhat must be a number (or +inf), got {qhat!r}")
    t = _check_temperature(temperature)
    if logits.dim() < 3:
        raise ValueError(
            f"translation logits must be shaped [*B, V, V, V], got {tuple(logits.shape)}"
        )
    batch, grid = logits.shape[:-3], logits.shape[-3:]
    flat = _check_grid(logits.reshape(-1, *grid))
    out = torch.empty(flat.shape, dtype=torch.bool, device=logits.device)
    step = _rows(flat)
    for i in range(0, flat.shape[0], step):
        out[i : i + step] = _scores_grid(flat[i : i + step], t) <= qhat
    return out.reshape(*batch, *grid)


def set_size_cm3(size_voxels: Any, bounds: Any, grid: Sequence[int]) -> torch.Tensor:
    """Volume in cm^3 of sets of ``size_voxels`` voxels, from scene bounds in metres.

    Args:
        size_voxels: ``[*B]`` voxels per set.
        bounds: ``[6]`` or ``[*B, 6]`` scene bounds ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        grid: the grid's shape ``(V, V, V)``.

    Examples:
        >>> set_size_cm3(torch.tensor([1, 3]), [0.0, 0, 0, 0.4, 0.4, 0.4], (4, 4, 4))
        tensor([1000., 3000.], dtype=torch.float64)
    """
    b = torch.as_tensor(bounds, dtype=torch.float64)
    edges = voxel_size_from_bounds(b, tuple(int(g) for g in grid))
    return torch.as_tensor(size_voxels).double() * edges.prod(-1)


@dataclass(frozen=True, eq=False)
class ConformalEvaluation:
    """Coverage and size of conformal voxel sets on labelled keyframes (:func:`evaluate_conformal_sets`).

    Attributes:
        coverage: share of keyframes whose expert voxel lies in its set.
        n: keyframes.
        covered: ``[n]`` bool, per keyframe.
        size_voxels: ``[n]`` voxels per set.
        mean_size_voxels, median_size_voxels: their mean and median.
        size_cm3: ``[n]`` volume per set (``None`` without bounds).
        mean_size_cm3: their mean (``None`` without bounds).
        qhat: the threshold used.
    """

    coverage: float
    n: int
    covered: torch.Tensor
    size_voxels: torch.Tensor
    mean_size_voxels: float
    median_size_voxels: float
    size_cm3: torch.Tensor | None
    mean_size_cm3: float | None
    qhat: float

    def to_dict(self) -> dict[str, Any]:
        """The summary numbers as a JSON-ready dict (no per-keyframe tensors)."""
        return {
            "coverage": self.coverage,
            "n": self.n,
            "mean_size_voxels": self.mean_size_voxels,
            "median_size_voxels": self.median_size_voxels,
            "mean_size_cm3": self.mean_size_cm3,
            "qhat": self.qhat if math.isfinite(self.qhat) else None,
        }


def evaluate_conformal_sets(
    logits: torch.Tensor,
    target: torch.Tensor,
    qhat: float,
    *,
    temperature: float = 1.0,
    bounds: Any = None,
) -> ConformalEvaluation:
    """Coverage and set size (voxels, and cm^3 with ``bounds``) of the sets at ``qhat``.

    Args:
        logits: ``[N, V, V, V]`` translation logits of held-out keyframes.
        target: their expert voxels, ``[N, 3]`` or flat ``[N]``.
        qhat: the threshold (:attr:`ConformalQuantile.qhat`).
        temperature: as in :func:`nonconformity_scores`.
        bounds: scene bounds in metres, ``[6]`` or ``[N, 6]``, for the size in cm^3.

    Raises:
        ValueError: as :func:`nonconformity_scores` and :func:`conformal_set`.

    Examples:
        >>> import torch
        >>> logits = torch.zeros(2, 4, 4, 4)
        >>> logits[:, 0, 0, 0] = 6.0  # p = 0.863 there, 0.0022 elsewhere
        >>> ev = evaluate_conformal_sets(logits, torch.tensor([0, 5]), 0.5,
        ...                              bounds=[0.0, 0, 0, 0.4, 0.4, 0.4])
        >>> ev.coverage, ev.mean_size_voxels, ev.mean_size_cm3  # 10 cm voxels
        (0.5, 1.0, 1000.0)
    """
    scores = nonconformity_scores(logits, target, temperature)
    covered = scores <= qhat
    size = torch.empty(logits.shape[0], dtype=torch.int64)
    step = _rows(logits)
    for i in range(0, logits.shape[0], step):
        mask = conformal_set(logits[i : i + step], qhat, temperature)
        size[i : i + step] = mask.reshape(mask.shape[0], -1).sum(-1).cpu()
    cm3 = None if bounds is None else set_size_cm3(size, bounds, tuple(logits.shape[-3:]))
    return ConformalEvaluation(
        coverage=float(covered.double().mean()),
        n=int(scores.numel()),
        covered=covered,
        size_voxels=size,
        mean_size_voxels=float(size.double().mean()),
        median_size_voxels=float(size.double().median()),
        size_cm3=cm3,
        mean_size_cm3=None if cm3 is None else float(cm3.mean()),
        qhat=float(qhat),
    )


def _check_grid(logits: torch.Tensor) -> torch.Tensor:
    if not isinstance(logits, torch.Tensor) or logits.dim() != 4:
        shape = tuple(logits.shape) if isinstance(logits, torch.Tensor) else type(logits).__name__
        raise ValueError(
            f"translation logits must be a [N, V, V, V] tensor (one heatmap per keyframe), got "
            f"{shape}; stack the keyframes' ('logits', 'translation') along dim 0"
        )
    if logits.shape[0] == 0:
        raise ValueError("no keyframes: the logits hold 0 heatmaps")
    if torch.isnan(logits).any():
        raise ValueError("translation logits hold NaN values; check the actor's output")
    return logits


def _check_temperature(temperature: float) -> float:
    if isinstance(temperature, bool) or not (
        isinstance(temperature, (int, float)) and 0.0 < float(temperature) < math.inf
    ):
        raise ValueError(f"temperature must be a finite number > 0, got {temperature!r}")
    return float(temperature)
