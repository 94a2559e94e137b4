"""Calibration variants judged on held-out episodes: cross-validated NLL, bootstrap ECE, and
separable heads.

The calibration set of a task is a few episodes (the paper's 25, i.e. 75-125 keyframes), and the
keyframes of one episode are correlated (same scene, same expert). So everything here splits or
resamples *episodes*, never keyframes:

* :func:`cross_validated_nll` -- k-fold over episodes (folds ``episodes[i::k]`` of the sorted
  episode ids, as :mod:`uatorchrl.calibration.sweep` does): fit ``T`` on the other folds with
  :func:`~uatorchrl.modules.temperature_fit.fit_temperature`, score the held-out fold's NLL
  (same definitions as :func:`~uatorchrl.metrics.calibration_report`: per head the
  mean over keyframes of its cross-entropy, rotation the sum of its 3 axes; joint = the sum of
  the heads). Shared ``T``, per-head ``T`` and ``T = 1`` are all scored on the same folds by
  :func:`cross_validate`.
* :func:`bootstrap_ece` -- a head's ECE with a 95 % percentile interval from an episode-level
  (cluster) bootstrap.
* Separable heads (:func:`is_separable`, :func:`fit_head_temperatures`) -- on ~100 keyframes the
  gripper and collision heads are often *separable*: every argmax is correct, the NLL decreases
  all the way to ``T -> 0`` and the per-head fit stops at the search bound ``T = 1e-4``
  (probabilities of exactly 0 and 1). In per-head mode such a head gets the shared ``T``
  instead (see :func:`fit_head_temperatures` for why), and is flagged ``separable``.

Examples:
    >>> import torch
    >>> from uatorchrl.calibration.cross_validation import bootstrap_ece, cross_validated_nll
    >>> g = torch.Generator().manual_seed(0)
    >>> z = 4 * torch.randn(60, 2, generator=g)  # 20 episodes of 3 keyframes, drawn at T0 = 2
    >>> y = torch.multinomial(torch.softmax(z / 2, -1), 1, generator=g).squeeze(-1)
    >>> episode = torch.arange(60) // 3
    >>> cv = cross_validated_nll({"gripper": z}, {"gripper": y}, episode, folds=5)
    >>> cv["folds"], cv["gripper"] < cv["gripper_t1"]  # held-out NLL: fitted T beats T = 1
    (5.0, True)
    >>> ece, lo, hi = bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", episode, n_boot=500)
    >>> bool(lo <= ece <= hi)
    True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from uatorchrl.heads import select_heads
from uatorchrl.metrics import (
    calibration_bins,
    head_confidence_correct,
    negative_log_likelihood,
    sample_nll,
)
from uatorchrl.modules.temperature_fit import _T_BOUNDS, TemperatureFit, fit_temperature

__all__ = [
    "MODES",
    "SEPARABLE_T",
    "HeadTemperatures",
    "bootstrap_ece",
    "bootstrap_nll",
    "cross_validate",
    "cross_validated_nll",
    "episode_folds",
    "fit_head_temperatures",
    "is_separable",
]

MODES = ("shared", "per_head")
"""The temperature modes: one ``T`` shared by all heads (the paper), or one per head."""

SEPARABLE_T = 1.01 * _T_BOUNDS[0]
"""A fitted ``T`` at or below this is "at the lower search bound" (``1e-4``, within 1 %)."""


# ---------------------------------------------------------------------------------------------
# Episodes and folds
# ---------------------------------------------------------------------------------------------


def _episodes(episode_of: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(episode id per keyframe [N] int64, sorted unique ids [E])``."""
    ep = np.asarray(
        episode_of.detach().cpu().numpy() if isinstance(episode_of, torch.Tensor) else episode_of
    ).reshape(-1)
    if ep.shape[0] != n:
        raise ValueError(
            f"episode_of holds {ep.shape[0]} entries but the calibration set has {n} keyframes; "
            "pass one episode id per keyframe (e.g. kf['episode_seed'].flatten())"
        )
    if ep.dtype.kind not in "iu":
        if ep.dtype.kind == "f" and np.all(ep == np.round(ep)):
            ep = ep.astype(np.int64)
        else:
            raise ValueError(f"episode_of must hold integer episode ids, got dtype {ep.dtype}")
    return ep.astype(np.int64), np.unique(ep)


def episode_folds(episode_of: Any, folds: int) -> list[torch.Tensor]:
    """Held-out masks of a k-fold split over episodes (every keyframe of an episode together).

    Fold ``i`` holds out the episodes ``ids[i::k]`` of the sorted episode ids (as
    :mod:`uatorchrl.calibration.sweep`), with ``k = min(folds, number of episodes)``.

    Args:
        episode_of: ``[N]`` episode id of each keyframe (tensor, array or list of ints).
        folds: the number of folds wanted, at least 2.

    Returns:
        ``k`` bool tensors ``[N]``; each keyframe is held out in exactly one.

    Raises:
        ValueError: ``folds < 2``, fewer than 2 episodes, or non-integer ids.

    Examples:
        >>> [m.tolist() for m in episode_folds([7, 7, 3, 5, 5], folds=2)]  # ids 3, 5, 7
        [[True, True, True, False, False], [False, False, False, True, True]]
    """
    n = episode_of.numel() if isinstance(episode_of, torch.Tensor) else len(episode_of)
    return _fold_masks(episode_of, folds, n)


def _fold_masks(episode_of: Any, folds: int, n: int) -> list[torch.Tensor]:
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ValueError(f"folds must be an integer >= 2, got {folds!r}")
    ep, ids = _episodes(episode_of, n)
    if len(ids) < 2:
        raise ValueError(
            f"cross-validation over episodes needs at least 2 episodes, got {len(ids)}; "
            "calibrate on more episodes (episodes=N)"
        )
    k = min(folds, len(ids))
    return [torch.from_numpy(np.isin(ep, ids[i::k])) for i in range(k)]


# ---------------------------------------------------------------------------------------------
# Separable heads
# ---------------------------------------------------------------------------------------------


def is_separable(temperature: float, converged: bool, accuracy: float | None) -> bool:
    """Whether a head's own fitted ``T`` is the degenerate ``T -> 0`` of a separable set.

    Separable: the fitted ``T`` is at the lower search bound (:data:`SEPARABLE_T`) **and**
    either every calibration prediction is correct (``accuracy == 1``: every target is the
    argmax, so the NLL decreases for all ``T``) or the fit reports ``converged=False`` (the
    solver stops at the bound only when the NLL still decreases there, e.g. a nearly separable
    set). A small ``T`` that the solver reached as a true optimum (converged, some error) is not
    separable.

    Args:
        temperature: the head's own fitted ``T``.
        converged: the fit's ``converged`` flag.
        accuracy: the head's accuracy on the fitting set (``None``: unknown).

    Returns:
        ``True`` for a separable head.

    Examples:
        >>> is_separable(1e-4, False, 1.0), is_separable(1e-4, True, 1.0), is_separable(1e-4, True, 0.9)
        (True, True, False)
        >>> is_separable(0.05, False, 1.0)
        False
    """
    at_bound = float(temperature) <= SEPARABLE_T
    return at_bound and ((accuracy is not None and accuracy >= 1.0) or not converged)


@dataclass
class HeadTemperatures:
    """Shared and per-head temperatures of one calibration set, with separable heads treated.

    Attributes:
        shared: the ``T`` shared by all heads (the paper's fit).
        own: ``{head: T}`` each head's own NLL-minimising ``T`` (the raw per-head fit).
        treated: ``{head: T}`` what per-head mode uses: ``own``, except that a separable head
            gets the fallback ``T`` (see :func:`fit_head_temperatures`).
        separable: ``{head: bool}`` the heads whose own ``T`` was replaced.
        fallback: the ``T`` given to separable heads: ``shared``, or ``1.0`` when the shared
            ``T`` is itself at the lower bound.
        accuracy: ``{head: accuracy}`` on the fitting set, for the heads whose ``T`` reached the
            bound (the others are not needed and not computed).
        shared_fit: the shared :class:`~uatorchrl.modules.temperature_fit.TemperatureFit`.
        head_fits: ``{head: TemperatureFit}`` of the per-head fits.
    """

    shared: float
    own: dict[str, float]
    treated: dict[str, float]
    separable: dict[str, bool]
    fallback: float
    shared_fit: TemperatureFit
    head_fits: dict[str, TemperatureFit]
    accuracy: dict[str, float] = field(default_factory=dict)


def _accuracy(logits: torch.Tensor, target: torch.Tensor, head: str) -> float:
    _, correct = head_confidence_correct(logits, target, head)
    return float(correct.to(torch.float64).mean())


def fit_head_temperatures(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    own: Sequence[str] | None = None,
    *,
    shared_fit: TemperatureFit | None = None,
    compute_ece: bool = False,
    n_bins: int = 15,
) -> HeadTemperatures:
    """Fit the shared ``T`` and each head's own ``T``, and treat separable heads.

    **Treatment.** A head is separable when :func:`is_separable` says so for its own fit. Its
    NLL-minimising ``T`` is then ``1e-4`` only because the solver stops there: the calibration
    set holds no error that would pin a finite ``T``, so deploying it would make the head
    infinitely confident (``p = 0`` or ``1``), and the first wrong prediction at deployment
    costs ``margin / 1e-4`` nats. In per-head mode such a head gets the **shared** ``T``
    instead. Why the shared ``T`` rather than ``T = 1``: it is the paper's own estimate for this
    task, fitted on the same keyframes, and finite because the other heads' errors pin it; it is
    what the head would get without ``per_head``, so per-head mode falls back to the shared
    recipe exactly where the data hold no information about the head's own scale, and the head's
    (correct, but overconfident-trained) logits are softened consistently with the rest of the
    action. ``T = 1`` would keep the training-time scale, which is the overconfidence the
    calibration step is there to correct. When the shared ``T`` is itself at the lower bound
    (every head separable) there is no finite estimate at all and the fallback is ``T = 1``.

    Args:
        logits: head -> raw logits of the calibration set (every head of the shared fit).
        target: head -> labels.
        own: the heads that get their own ``T`` (default every head in ``logits``).
        shared_fit: an already computed shared fit on the same data (skips refitting it).
        compute_ece: passed to the fits.
        n_bins: ECE bins, passed to the fits.

    Returns:
        A :class:`HeadTemperatures`.

    Raises:
        ValueError: as :func:`~uatorchrl.modules.temperature_fit.fit_temperature`.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[2.0, 0.0], [2.0, 0.0], [0.0, 2.0], [0.0, 2.0]])
        >>> logits = {"gripper": z, "collision": z}  # gripper all correct: separable
        >>> target = {"gripper": torch.tensor([0, 0, 1, 1]), "collision": torch.tensor([0, 1, 1, 1])}
        >>> ht = fit_head_temperatures(logits, target)
        >>> ht.separable, ht.own["gripper"], ht.treated["gripper"] == ht.shared
        ({'gripper': True, 'collision': False}, 0.0001, True)
    """
    heads = select_heads(logits.keys(), target.keys(), None, purpose="fit")
    own_heads = list(heads if own is None else own)
    for h in own_heads:
        if h not in heads:
            raise ValueError(f"own head {h!r} has no logits/target; the heads are {heads}")
    if shared_fit is None:
        shared_fit = fit_temperature(logits, target, compute_ece=compute_ece, n_bins=n_bins)
    shared = float(shared_fit.temperature)
    fallback = shared if shared > SEPARABLE_T else 1.0
    head_fits: dict[str, TemperatureFit] = {}
    own_t: dict[str, float] = {}
    treated: dict[str, float] = {}
    separable: dict[str, bool] = {}
    accuracy: dict[str, float] = {}
    for h in own_heads:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            fit = fit_temperature(
                {h: logits[h]}, {h: target[h]}, compute_ece=compute_ece, n_bins=n_bins
            )
        t = float(fit.temperature)
        acc = None
        if t <= SEPARABLE_T:
            acc = accuracy[h] = _accuracy(logits[h], target[h], h)
        sep = is_separable(t, fit.converged, acc)
        if not sep:  # a separable head's "no finite optimum" warning is handled here
            for w in caught:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        head_fits[h], own_t[h], separable[h] = fit, t, sep
        treated[h] = fallback if sep else t
    return HeadTemperatures(
        shared=shared,
        own=own_t,
        treated=treated,
        separable=separable,
        fallback=fallback,
        shared_fit=shared_fit,
        head_fits=head_fits,
        accuracy=accuracy,
    )


# ---------------------------------------------------------------------------------------------
# Cross-validated NLL
# ---------------------------------------------------------------------------------------------


def _scaled(x: torch.Tensor, t: float) -> torch.Tensor:
    x = x if x.dtype == torch.float64 else x.float()  # fp16 / T would overflow at small T
    return x if t == 1.0 else x / t


def cross_validate(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    episode_of: Any,
    folds: int = 5,
    modes: Sequence[str] = MODES,
) -> dict[str, Any]:
    """Held-out NLL of ``T = 1``, the shared ``T`` and the per-head ``T`` on the same folds.

    Per fold (:func:`episode_folds`), the temperatures are fitted on the other folds' keyframes
    and the held-out keyframes' NLL is computed per head (as
    :func:`~uatorchrl.metrics.calibration_report`). Every keyframe is held out
    exactly once, and the result is the mean over all keyframes of their held-out NLL (i.e. the
    fold means weighted by fold size). Per-head mode uses :func:`fit_head_temperatures`'
    ``treated`` temperatures (separable heads get the fold's shared ``T``). The fits' warnings
    (separable heads, expected here) are silenced; ``separable`` counts the treated folds.

    Args:
        logits: head -> raw logits ``[N, ...]`` of the calibration set.
        target: head -> labels ``[N, ...]``.
        episode_of: ``[N]`` episode id of each keyframe.
        folds: folds wanted (``min(folds, episodes)`` are used), at least 2.
        modes: which fitted modes to score, from :data:`MODES`; ``T = 1`` is always scored.

    Returns:
        ``{"t1": {head: nll, "joint": nll}, "<mode>": {...} for each mode, "separable":
        {head: folds treated} (per-head mode), "temperatures": {"<mode>": [per-fold T]},
        "folds": k}``.

    Raises:
        ValueError: unknown modes, bad folds / episode ids (see :func:`episode_folds`), or any
            error of :func:`~uatorchrl.modules.temperature_fit.fit_temperature`.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[1.0, 0.0]] * 8)
        >>> y = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0])
        >>> cv = cross_validate({"collision": z}, {"collision": y}, [0, 0, 1, 1, 2, 2, 3, 3], folds=2)
        >>> cv["folds"], sorted(cv), round(cv["t1"]["collision"], 4)
        (2, ['folds', 'per_head', 'separable', 'shared', 't1', 'temperatures'], 0.5633)
    """
    modes = list(dict.fromkeys(modes))
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"unknown temperature mode(s) {bad}; use {list(MODES)}")
    heads = select_heads(logits.keys(), target.keys(), None, purpose="fit")
    n = int(logits[heads[0]].shape[0])
    if n == 0:
        raise ValueError("the calibration set is empty; nothing to cross-validate")
    masks = _fold_masks(episode_of, folds, n)
    sums = {m: dict.fromkeys(heads, 0.0) for m in ["t1", *modes]}
    separable = dict.fromkeys(heads, 0)
    temps: dict[str, list] = {m: [] for m in modes}
    for test in masks:
        train = ~test
        tr_l = {h: logits[h][train] for h in heads}
        tr_t = {h: target[h][train] for h in heads}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            shared_fit = fit_temperature(tr_l, tr_t, compute_ece=False)
            ht = (
                fit_head_temperatures(tr_l, tr_t, shared_fit=shared_fit)
                if "per_head" in modes
                else None
            )
        del tr_l, tr_t
        t_of: dict[str, dict[str, float]] = {"t1": dict.fromkeys(heads, 1.0)}
        if "shared" in modes:
            t_of["shared"] = dict.fromkeys(heads, float(shared_fit.temperature))
            temps["shared"].append(float(shared_fit.temperature))
        if ht is not None:
            t_of["per_head"] = dict(ht.treated)
            temps["per_head"].append(dict(ht.treated))
            for h in heads:
                separable[h] += int(ht.separable[h])
        n_test = int(test.sum())
        for h in heads:
            x, y = logits[h][test], target[h][test]
            for m, t in t_of.items():
                sums[m][h] += n_test * negative_log_likelihood(_scaled(x, t[h]), y, h)
    out: dict[str, Any] = {}
    for m, s in sums.items():
        per = {h: max(v / n, 0.0) for h, v in s.items()}  # -1e-12 is float noise
        per["joint"] = math.fsum(per.values())
        out[m] = per
    if "per_head" in modes:
        out["separable"] = separable
    out["temperatures"] = temps
    out["folds"] = len(masks)
    return out


def cross_validated_nll(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    episode_of: Any,
    folds: int = 5,
    per_head: bool = False,
) -> dict[str, float]:
    """Mean held-out NLL of temperature scaling under k-fold cross-validation over episodes.

    See :func:`cross_validate` (this is its single-mode, flat view).

    Args:
        logits: head -> raw logits ``[N, ...]`` of the calibration set (e.g. a
            :class:`~uatorchrl.modules.temperature_fit.LogitCache`'s ``logits``).
        target: head -> labels.
        episode_of: ``[N]`` episode id of each keyframe (``kf["episode_seed"].flatten()``).
        folds: folds wanted, at least 2 (fewer episodes: one fold per episode).
        per_head: score one ``T`` per head (separable heads treated, see
            :func:`fit_head_temperatures`) instead of one shared ``T``.

    Returns:
        ``{head: held-out NLL at the fitted T, "joint": sum over heads, "<head>_t1" and
        "joint_t1": the same at T = 1, "folds": k}``, plus ``"separable_<head>"`` (the number
        of folds in which the head was treated) when ``per_head``.

    Raises:
        ValueError: as :func:`cross_validate`.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[1.0, 0.0]] * 8)
        >>> y = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0])
        >>> cv = cross_validated_nll({"collision": z}, {"collision": y}, [0, 0, 1, 1, 2, 2, 3, 3], folds=2)
        >>> sorted(cv), cv["joint"] == cv["collision"]
        (['collision', 'collision_t1', 'folds', 'joint', 'joint_t1'], True)
    """
    mode = "per_head" if per_head else "shared"
    cv = cross_validate(logits, target, episode_of, folds, modes=[mode])
    out: dict[str, float] = dict(cv[mode])
    out.update({f"{h}_t1": v for h, v in cv["t1"].items()})
    out["folds"] = float(cv["folds"])
    if per_head:
        out.update({f"separable_{h}": float(c) for h, c in cv["separable"].items()})
    return out


# ---------------------------------------------------------------------------------------------
# Episode-level bootstrap of the ECE
# ---------------------------------------------------------------------------------------------


def _resample_counts(n_e: int, n_boot: int, seed: int) -> np.ndarray:
    """``[n_boot, n_e]``: how often each of ``n_e`` episodes is drawn in each resample
    (``default_rng(seed).integers(0, n_e, size=(n_boot, n_e))``)."""
    draws = np.random.default_rng(seed).integers(0, n_e, size=(n_boot, n_e))
    return np.bincount(
        (draws + n_e * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * n_e
    ).reshape(n_boot, n_e)


def bootstrap_ece(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    head: str,
    episode_of: Any,
    n_boot: int = 2000,
    seed: int = 0,
    n_bins: int = 15,
    temperature: float = 1.0,
) -> tuple[float, float, float]:
    """A head's ECE with a 95 % percentile interval from an episode (cluster) bootstrap.

    Each resample draws ``E`` episodes with replacement out of the ``E`` calibration episodes
    (sorted ids; ``numpy.random.default_rng(seed).integers(0, E, size=(n_boot, E))``) and takes
    *all* keyframes of each drawn episode, so the within-episode correlation of the keyframes
    is kept. The ECE of a resample uses the full sample's bins (equal-width, right-closed, as
    :func:`~uatorchrl.metrics.calibration_bins`): ``sum_b |correct_b -
    confidence_b| / n`` with per-bin sums over the drawn keyframes. Vectorised: per-episode bin
    sums times a ``[n_boot, E]`` count matrix.

    Caveat: the ECE is biased upwards on small samples, and resampling adds that bias once
    more, so for a nearly calibrated head the interval may lie above the point estimate. With a
    single episode the interval is the point.

    Args:
        logits: head -> raw logits (only ``head`` is read).
        target: head -> labels.
        head: the head, e.g. ``"translation"`` (rotation: confidence = product of its 3 axes).
        episode_of: ``[N]`` episode id of each keyframe.
        n_boot: bootstrap resamples, at least 1.
        seed: seed of the numpy ``Generator``; the result is deterministic given it.
        n_bins: ECE bins.
        temperature: divide the logits by this first (e.g. the fitted ``T``).

    Returns:
        ``(ece, lo, hi)``: the full-sample ECE and the 2.5 / 97.5 percentiles of the bootstrap.

    Raises:
        ValueError: ``n_boot < 1``, a non-positive temperature, mismatched episode ids, or as
            :func:`~uatorchrl.metrics.calibration_bins`.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[2.0, 0.0]] * 6)
        >>> y = torch.tensor([0, 0, 1, 0, 1, 1])
        >>> ece, lo, hi = bootstrap_ece({"gripper": z}, {"gripper": y}, "gripper", [0, 0, 1, 1, 2, 2])
        >>> round(ece, 4), bool(lo <= ece <= hi)  # |0.5 - sigmoid(2)|
        (0.3808, True)
    """
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    if not (isinstance(temperature, (int, float)) and 0.0 < float(temperature) < math.inf):
        raise ValueError(f"temperature must be a finite number > 0, got {temperature!r}")
    if head not in logits or head not in target:
        raise ValueError(f"head {head!r} has no logits or no target; heads: {list(logits)}")
    conf, correct = head_confidence_correct(
        _scaled(logits[head], float(temperature)), target[head], head
    )
    bins = calibration_bins(conf, correct, n_bins)
    ep, ids = _episodes(episode_of, int(conf.numel()))
    # the same bin assignment as calibration_bins (float64 confidences, inner edges, right-closed)
    inner = bins.edges[1:-1]
    index = torch.bucketize(conf, inner, right=False).numpy()
    e_idx = np.searchsorted(ids, ep)
    n_e = len(ids)
    cell = e_idx * n_bins + index
    size = n_e * n_bins
    gap = np.bincount(cell, weights=correct.numpy().astype(np.float64), minlength=size)
    gap -= np.bincount(cell, weights=conf.numpy(), minlength=size)
    gap = gap.reshape(n_e, n_bins)  # per episode and bin: sum(correct) - sum(confidence)
    count = np.bincount(e_idx, minlength=n_e).astype(np.float64)
    weights = _resample_counts(n_e, n_boot, seed)
    eces = np.abs(weights @ gap).sum(axis=1) / (weights @ count)
    lo, hi = np.percentile(eces, [2.5, 97.5])
    return float(bins.ece), float(lo), float(hi)


def bootstrap_nll(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    heads: str | Sequence[str],
    episode_of: Any,
    n_boot: int = 2000,
    seed: int = 0,
    temperature: float | Mapping[str, float] = 1.0,
) -> tuple[float, float, float]:
    """The mean NLL of a head (or of several heads summed: the joint action's NLL) with a 95 %
    percentile interval from an episode (cluster) bootstrap.

    The resampling is :func:`bootstrap_ece`'s (the same ``seed`` draws the same episodes): each
    resample takes ``E`` of the ``E`` episodes with replacement and *all* keyframes of each, and
    its NLL is the mean over the drawn keyframes.

    Args:
        logits: head -> raw logits.
        target: head -> labels.
        heads: one head, or the heads whose NLLs are summed per keyframe (e.g. all four).
        episode_of: ``[N]`` episode id of each keyframe.
        n_boot: bootstrap resamples, at least 1.
        seed: seed of the numpy ``Generator``.
        temperature: divide the logits by it first; a mapping gives each head its own.

    Returns:
        ``(nll, lo, hi)``: the full-sample mean NLL and the 2.5 / 97.5 percentiles.

    Raises:
        ValueError: ``n_boot < 1``, a non-positive temperature, a head without logits, or
            mismatched episode ids.

    Examples:
        >>> import torch
        >>> z, y = torch.zeros(4, 2), torch.tensor([0, 1, 0, 1])
        >>> nll, lo, hi = bootstrap_nll({"gripper": z}, {"gripper": y}, "gripper", [0, 0, 1, 1])
        >>> round(nll, 4), round(lo, 4), round(hi, 4)  # every keyframe costs log 2
        (0.6931, 0.6931, 0.6931)
    """
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    heads = [heads] if isinstance(heads, str) else list(heads)
    per = np.zeros(0)
    for head in heads:
        if head not in logits or head not in target:
            raise ValueError(f"head {head!r} has no logits or no target; heads: {list(logits)}")
        t = temperature[head] if isinstance(temperature, Mapping) else temperature
        if not (isinstance(t, (int, float)) and 0.0 < float(t) < math.inf):
            raise ValueError(f"temperature must be a finite number > 0, got {t!r}")
        nll = sample_nll(_scaled(logits[head], float(t)), target[head], head).numpy()
        per = nll if per.size == 0 else per + nll
    ep, ids = _episodes(episode_of, int(per.size))
    e_idx = np.searchsorted(ids, ep)
    n_e = len(ids)
    total = np.bincount(e_idx, weights=per, minlength=n_e)
    count = np.bincount(e_idx, minlength=n_e).astype(np.float64)
    weights = _resample_counts(n_e, n_boot, seed)
    means = (weights @ total) / (weights @ count)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(per.mean()), float(lo), float(hi)
