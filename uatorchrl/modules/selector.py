"""Uncertainty-aware action selection over a voxel translation grid (the paper's Algorithms 1 and 2).

Greedy deployment executes ``argmax_a p(a)``. Algorithm 1 instead executes the voxel whose
neighbourhood holds the most (calibrated) probability::

    a_hat = argmax_a  S(a),    S(a) = sum_{a'} p(a') 1(d(a, a') < tau)

over the whole grid; Algorithm 2 (the paper's appendix) approximates it by scoring only a box of
side ``D`` around the mean of the most probable voxels. Only the translation head changes:
rotation, gripper and collision stay argmax; this module is the one place where that happens.

Definitions used by every method, so that they agree exactly:

* **Probabilities** ``p = w / sum(w)``, ``w = exp(logits - max(logits))`` in float32
  (:func:`probabilities`). Scores are sums of ``q = round(p * 2**50)``, integers held exactly in
  float64 (every partial sum stays below ``2**53``), so a score does not depend on summation
  order and ties are real ties. :attr:`SelectorOutput.score` reports ``S / 2**50``.
* **Distance** between voxel indices ``a, a'`` (integer offsets ``delta = a - a'``):
  ``"squared"`` is the paper's ``||delta||^2 < tau``; ``"euclidean"`` is the released code's
  ``||delta|| < tau`` (float64 ``sqrt``). The default is ``distance="euclidean", tau=5.0``, the
  setting of the authors' evaluation scripts (the same ball as ``"squared"`` with ``tau=25``).
* **Ties** go to the greedy voxel (``argmax`` of the logits, first in C order) when it is among
  the maximisers, else to the maximiser with the smallest flat index. Deterministic.

``method="exact"`` computes Algorithm 1 exactly but does not score every voxel: block sums of
``p`` (4^3 blocks) give an upper bound on ``S`` for every voxel of a block, exact scores of the
greedy voxel's block and of the blocks with the highest bounds give a lower bound, and only
blocks whose bound reaches it are scored exactly -- block by block (row prefix sums over each
block and its halo) or, when measured costs say it is cheaper, over their bounding box with a
summed-area-table kernel. Nearly uniform grids prune nothing and take that kernel over the whole
grid. ``benchmarks/selector.py`` measures it against dense conv3d, FFT and the released code's
Algorithm 2.

Two selectors never execute an implausible voxel (a large ball's argmax can land between or
beside the modes, where ``p`` is small):

* ``method="restricted"``: Algorithm 1's argmax taken only over the *plausible* voxels,
  ``p(a) >= beta * max p`` (``beta = 0``: ``"exact"``; ``beta = 1``: the argmax voxels).
* ``method="region"``: the voxels with ``p(a) >= region_threshold * max p`` split into
  connected regions (6- or 26-connectivity); the region holding the most probability wins and
  its most probable voxel is executed.

One selector never moves the executed voxel up or down: ``method="level"`` is ``"restricted"``
over the plausible voxels *at the greedy voxel's height* only (the grid's last axis is z), so a
ball whose mass lies above the argmax (on PickCube the tau-5 ball's first move is on average one
voxel upwards) can move the gripper sideways but not off the grasp height. Its scores are the
same 3-D ball sums as ``"exact"``'s.

Both thresholds are decided on the logits in float64 (``logit(a) - max logit >= log(beta)``,
the same inequality as on ``p``, free of the float32 rounding and the ``e**-60`` floor of
:func:`probabilities`).

**Units.** ``tau`` and Algorithm 2's ``D`` are in voxels; ``tau_cm`` / ``search_size_cm`` give
them in centimetres with the grid's ``voxel_size_cm`` (:class:`UncertaintyAwareSelector` derives
it from ``("observation", "scene_bounds")``, which are in metres). ``tau_cm`` is always a radius:
``tau = tau_cm / voxel_size_cm`` for ``"euclidean"``, ``(tau_cm / voxel_size_cm) ** 2`` for
``"squared"`` -- the same ball. A converted radius whose square lies within a relative ``1e-6``
of an integer squared norm is put exactly on that shell (so, like ``tau`` itself, the boundary
stays excluded and float32 round-off in the bounds adds or drops no shell); a converted ``D``
within ``1e-6`` of an integer is rounded to it. The cm ball is a voxel ball only if voxels are
cubes: per-axis voxel sizes that differ by more than a relative ``1e-3`` are an error (their
mean is used otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from uatorchrl.config import DEFAULT_TAU  # defined with the config schema, which is light
from uatorchrl.heads import SCALED_LOGITS_KEY, flat_translation_index, unflatten_translation_index

Distance = Literal["squared", "euclidean"]
Method = Literal["greedy", "exact", "sparse", "restricted", "region", "level"]
METHODS: tuple[str, ...] = ("greedy", "exact", "sparse", "restricted", "region", "level")

SCORE_SCALE = 2.0**50
"""Probabilities are quantised to multiples of ``1 / SCORE_SCALE`` before they are summed."""

_BLOCK = 4  # block side of the exact method's upper bound (see benchmarks/selector.py)
# Measured on a 2-core x86 CPU (benchmarks/selector.py): exact scores cost ~25 us per block of
# 4^3 voxels with its halo, ~22 ns per voxel with the dense kernel over a box.
_BLOCK_COST_NS = 25_000
_VOXEL_COST_NS = 22
_SLAB = 8  # rows per slab of the dense kernel (cache-sized operands)
_SEED_BLOCKS = 8  # blocks scored first to raise the lower bound before pruning
_FLOOR_ALPHA = math.exp(-59.0)  # below this alpha, probabilities()' floor (e**-60) matters
# "restricted" scores its candidates by gathering their ball (~6.5 ns per candidate and offset,
# measured on the same CPU) or densely over their bounding box, whichever is cheaper.
_GATHER_COST_NS = 6
_UNIT_RTOL = 1e-6  # cm -> voxel conversions this close to a shell / an integer snap onto it
_ANISO_RTOL = 1e-3  # per-axis voxel sizes must agree this closely for a cm ball
DEFAULT_SEARCH_SIZE = 20.0
"""Algorithm 2's ``D`` (voxels) when neither ``search_size`` nor ``search_size_cm`` is given."""


# --------------------------------------------------------------------------------------
# Definitions shared by all methods (and by the tests' brute-force references)
# --------------------------------------------------------------------------------------
def in_neighbourhood(
    sq_norm: torch.Tensor | int, tau: float, distance: Distance
) -> torch.Tensor | bool:
    """Whether an integer offset with squared norm ``sq_norm`` lies in the neighbourhood.

    Examples:
        >>> in_neighbourhood(25, 5.0, "euclidean"), in_neighbourhood(24, 5.0, "euclidean")
        (False, True)
        >>> in_neighbourhood(4, 4.0, "squared")  # strict: ||delta||^2 < tau
        False
    """
    if isinstance(sq_norm, int):
        return (math.sqrt(sq_norm) < tau) if distance == "euclidean" else (sq_norm < tau)
    d2 = sq_norm.double()
    return (d2.sqrt() < tau) if distance == "euclidean" else (d2 < tau)


def max_sq_norm(tau: float, distance: Distance) -> int:
    """Largest integer squared norm inside the neighbourhood (``-1`` if none, i.e. empty ball).

    Membership is monotone in the squared norm, so ``delta`` is a neighbour iff
    ``||delta||^2 <= max_sq_norm(tau, distance)``.

    Examples:
        >>> max_sq_norm(5.0, "euclidean"), max_sq_norm(25.0, "squared"), max_sq_norm(2.0, "euclidean")
        (24, 24, 3)
    """
    _check_tau(tau)
    guess = int(math.floor(tau * tau if distance == "euclidean" else tau)) + 2
    while guess >= 0 and not in_neighbourhood(guess, tau, distance):
        guess -= 1
    return guess


def neighbourhood_offsets(tau: float, distance: Distance = "euclidean") -> torch.Tensor:
    """All integer offsets ``delta`` (``[K, 3]``, int64) with ``d(0, delta) < tau``.

    Examples:
        >>> neighbourhood_offsets(1.5, "euclidean").shape  # the centre, 6 faces and 12 edges
        torch.Size([19, 3])
    """
    d2max = max_sq_norm(tau, distance)
    if d2max < 0:
        return torch.zeros(0, 3, dtype=torch.long)
    r = math.isqrt(d2max)
    ax = torch.arange(-r, r + 1)
    grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return grid[(grid * grid).sum(-1) <= d2max]


def probabilities(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the last three dims, as every selection method here defines it.

    ``w = exp(max(logits - max, -60))``, ``p = w * (1 / sum(w))``, in float32 (upcast from
    fp16/bf16). The floor at ``e**-60`` changes no quantised probability (they round to 0 either
    way) and no ``sum(w) >= 1`` in float32, but keeps ``exp`` off subnormal results, which are
    50-100x slower on x86 -- a peaked 10^6-voxel heatmap puts most voxels there.

    Examples:
        >>> p = probabilities(torch.zeros(2, 4, 4, 4))
        >>> p.shape, float(p[0].sum())
        (torch.Size([2, 4, 4, 4]), 1.0)
    """
    shape = logits.shape
    flat = logits.reshape(-1, shape[-3] * shape[-2] * shape[-1]).float()
    w = (flat - flat.amax(-1, keepdim=True)).clamp_min_(-60.0).exp_()
    w.mul_(1.0 / w.sum(-1, keepdim=True))
    return w.reshape(shape)


def quantise(p: torch.Tensor) -> torch.Tensor:
    """``round(p * 2**50)`` as float64 integers: the units in which scores are summed exactly.

    Examples:
        >>> quantise(torch.tensor([0.5, 2.0**-60]))
        tensor([5.6295e+14, 0.0000e+00], dtype=torch.float64)
    """
    return (p.double() * SCORE_SCALE).round_()


# --------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _RowPlan:
    """The ball as rows along the last axis: for each (di, dj) the half-width ``e`` of its run.

    Rows with equal half-width are grouped so that one prefix-sum difference serves them all.
    """

    radius: int  # max |component| of any offset
    groups: tuple[tuple[int, tuple[tuple[int, int], ...]], ...]  # (e, ((di, dj), ...))


_PLANS: dict[tuple[float, str], _RowPlan] = {}


def _row_plan(tau: float, distance: Distance) -> _RowPlan:
    key = (float(tau), distance)
    if key not in _PLANS:
        offsets = neighbourhood_offsets(tau, distance)
        width: dict[tuple[int, int], int] = {}
        for di, dj, dk in offsets.tolist():
            width[(di, dj)] = max(width.get((di, dj), 0), abs(dk))
        by_e: dict[int, list[tuple[int, int]]] = {}
        for ij, e in sorted(width.items()):
            by_e.setdefault(e, []).append(ij)
        radius = int(offsets.abs().max()) if len(offsets) else 0
        _PLANS[key] = _RowPlan(radius, tuple((e, tuple(v)) for e, v in sorted(by_e.items())))
    return _PLANS[key]


def _ball_sums(halo: torch.Tensor, plan: _RowPlan, out_shape: tuple[int, int, int]) -> torch.Tensor:
    """Exact ball sums of the inner ``out_shape`` voxels of zero-padded halos ``[n, *out + 2r]``.

    ``halo`` holds float64 integers; the result (``[n, *out_shape]``) is exact because every
    partial sum is an integer below ``2**53``.
    """
    r = plan.radius
    n = halo.shape[0]
    oi, oj, ok = out_shape
    # Prefix sums along the last axis with a leading zero: run [k-e, k+e] = P[k+e+1] - P[k-e].
    prefix = torch.zeros(halo.shape[:-1] + (halo.shape[-1] + 1,), dtype=torch.float64)
    torch.cumsum(halo, dim=-1, out=prefix[..., 1:])
    out = torch.zeros(n, oi, oj, ok, dtype=torch.float64)
    acc = torch.empty(n, oi, oj, ok + 2 * r + 1, dtype=torch.float64)
    for e, rows in plan.groups:
        # Sum the prefix rows of this half-width first, then take one difference for all of them.
        acc.zero_()
        for di, dj in rows:
            acc += prefix[:, r + di : r + di + oi, r + dj : r + dj + oj, :]
        out += acc[..., r + e + 1 : r + e + 1 + ok]
        out -= acc[..., r - e : r - e + ok]
    return out


@dataclass(frozen=True)
class _DiscPlan:
    """The ball as slices along the last axis: slice ``t`` is a disc in the first two axes.

    Each distinct disc is a union of disjoint rectangles ``(i0, i1, j0, j1)`` (rows of equal
    half-width), summed with four look-ups in a 2-D summed-area table.
    """

    radius: int
    discs: tuple[tuple[tuple[int, int, int, int], ...], ...]  # distinct discs as rectangles
    slice_disc: tuple[int, ...]  # for t = -r..r: index into ``discs``


_DISC_PLANS: dict[tuple[float, str], _DiscPlan] = {}


def _disc_plan(tau: float, distance: Distance) -> _DiscPlan:
    key = (float(tau), distance)
    if key not in _DISC_PLANS:
        offsets = neighbourhood_offsets(tau, distance)
        r = int(offsets.abs().max()) if len(offsets) else 0
        discs: list[tuple[tuple[int, int, int, int], ...]] = []
        slice_disc = []
        for t in range(-r, r + 1):
            sl = offsets[offsets[:, 2] == t]
            half = {}
            for di, dj in sl[:, :2].tolist():
                half[di] = max(half.get(di, 0), abs(dj))
            rects, rows = [], sorted(half)
            while rows:  # runs of consecutive rows with equal half-width -> one rectangle
                start = rows.pop(0)
                end = start
                while rows and rows[0] == end + 1 and half[rows[0]] == half[start]:
                    end = rows.pop(0)
                rects.append((start, end, -half[start], half[start]))
            rects_t = tuple(rects)
            if rects_t not in discs:
                discs.append(rects_t)
            slice_disc.append(discs.index(rects_t))
        _DISC_PLANS[key] = _DiscPlan(r, tuple(discs), tuple(slice_disc))
    return _DISC_PLANS[key]


def _dense_ball_sums(
    halo: torch.Tensor, plan: _DiscPlan, out_shape: tuple[int, int, int]
) -> torch.Tensor:
    """Exact ball sums over a whole box from its float32 probability halo ``[*out + 2r]``.

    About half the passes of the row-run kernel: a 2-D summed-area table (of the quantised
    probabilities, float64 integers) over the first two axes turns each disc slice into a few
    rectangles, and slices that share a disc share its sums. The disc sums run over slabs of
    ``_SLAB`` rows so that their operands stay in cache (2-3x faster than whole-grid passes),
    and no large buffer is zero-filled.
    """
    r = plan.radius
    oi, oj, ok = out_shape
    hi, hj, hk = halo.shape
    sat = torch.empty(hi + 1, hj + 1, hk, dtype=torch.float64)
    sat[0].zero_()
    sat[:, 0].zero_()
    body = sat[1:, 1:]
    body.copy_(halo)
    body.mul_(SCORE_SCALE).round_()  # == quantise(halo)
    sat.cumsum_(0)
    sat.cumsum_(1)
    out = torch.empty(oi, oj, ok, dtype=torch.float64)
    buf = torch.empty(min(_SLAB, oi), oj, hk, dtype=torch.float64)
    for s0 in range(0, oi, _SLAB):
        n_rows = min(_SLAB, oi - s0)
        d, o = buf[:n_rows], out[s0 : s0 + n_rows]
        first = True
        for c, rects in enumerate(plan.discs):
            for n, (i0, i1, j0, j1) in enumerate(rects):
                a0, a1, b0, b1 = s0 + r + i0, s0 + r + i1 + 1, r + j0, r + j1 + 1
                if n == 0:
                    torch.sub(
                        sat[a1 : a1 + n_rows, b1 : b1 + oj],
                        sat[a0 : a0 + n_rows, b1 : b1 + oj],
                        out=d,
                    )
                else:
                    d += sat[a1 : a1 + n_rows, b1 : b1 + oj]
                    d -= sat[a0 : a0 + n_rows, b1 : b1 + oj]
                d -= sat[a1 : a1 + n_rows, b0 : b0 + oj]
                d += sat[a0 : a0 + n_rows, b0 : b0 + oj]
            for t, disc in zip(range(-r, r + 1), plan.slice_disc):
                if disc == c:
                    if first:
                        o.copy_(d[:, :, r + t : r + t + ok])
                        first = False
                    else:
                        o += d[:, :, r + t : r + t + ok]
    return out


def _check_tau(tau: float) -> None:
    if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be a finite number > 0 (the neighbourhood radius), got {tau!r}")


# --------------------------------------------------------------------------------------
# Selection methods on one grid [Vi, Vj, Vk]
# --------------------------------------------------------------------------------------
def _greedy(logits: torch.Tensor) -> int:
    """Flat index of the first maximal logit (C order); ``max(0)`` is 3x faster than ``argmax``."""
    return int(logits.reshape(-1).max(0).indices)


def _pick(parts: list[tuple[float, torch.Tensor]], greedy_flat: int) -> tuple[int, float]:
    """The tie rule over ``(best score, flat indices attaining it)`` parts: the greedy voxel if
    it is a maximiser, else the maximiser with the smallest flat index."""
    best = max(b for b, _ in parts)
    winners = torch.cat([w for b, w in parts if b == best])
    chosen = greedy_flat if bool((winners == greedy_flat).any()) else int(winners.min())
    return chosen, best


def _best(scores: torch.Tensor, flat_index: torch.Tensor) -> tuple[float, torch.Tensor]:
    best = scores.max()
    return float(best), flat_index[scores == best]


def dense_scores(p: torch.Tensor, tau: float, distance: Distance = "euclidean") -> torch.Tensor:
    """Exact ``S(a)`` for every voxel of one grid ``[Vi, Vj, Vk]``, in units of ``2**-50``.

    Examples:
        >>> p = torch.zeros(3, 3, 3); p[1, 1, 1] = 1.0
        >>> int((dense_scores(p, 1.5) > 0).sum())  # the 19 voxels within distance < 1.5
        19
    """
    plan = _disc_plan(tau, distance)
    r = plan.radius
    return _dense_ball_sums(F.pad(p.float(), (r, r, r, r, r, r)), plan, tuple(p.shape))


def _select_exact_one(
    logits: torch.Tensor, tau: float, distance: Distance
) -> tuple[int, float, int]:
    shape = tuple(logits.shape)
    plan = _row_plan(tau, distance)
    r, s = plan.radius, _BLOCK
    greedy = _greedy(logits)
    p = probabilities(logits)

    nb = tuple(-(-v // s) for v in shape)  # blocks per axis
    padded = tuple(n * s for n in nb)
    # Padded copy of p: zeros beyond the grid (its halo and the last partial block).
    ppad = torch.zeros(tuple(v + 2 * r for v in padded), dtype=torch.float32)
    ppad[r : r + shape[0], r : r + shape[1], r : r + shape[2]] = p
    inner = (
        p
        if padded == shape
        else F.pad(p, (0, padded[2] - shape[2], 0, padded[1] - shape[1], 0, padded[0] - shape[0]))
    )
    # Staged reductions (last axis first) are ~3x faster than one strided 6-D sum.
    block_sum = (
        inner.reshape(padded[0], padded[1], nb[2], s)
        .sum(-1)
        .reshape(padded[0], nb[1], s, nb[2])
        .sum(2)
        .reshape(nb[0], s, nb[1], nb[2])
        .sum(1)
    )

    # Upper bound per block: the mass of every block that holds a neighbour of some voxel of it.
    # Blocks Delta apart are at least g_i = max(0, s|Delta_i| - s + 1) apart on each axis.
    d2max = max_sq_norm(tau, distance)
    rb = -(-r // s) if r else 0
    ax = torch.arange(-rb, rb + 1)
    gap = (ax.abs() * s - s + 1).clamp(min=0)
    g2 = gap[:, None, None] ** 2 + gap[None, :, None] ** 2 + gap[None, None, :] ** 2
    kernel = (g2 <= d2max).float()
    upper = F.conv3d(block_sum[None, None], kernel[None, None], padding=rb)[0, 0].double()
    # float32 sums of 64 terms, then of <= 27 blocks, err by < 91 * 2**-24 (6e-6) relative;
    # quantisation adds <= 0.5 per voxel. The margin keeps the bound an upper bound.
    upper = upper * (SCORE_SCALE * (1 + 1e-4)) + 0.5 * float(kernel.sum()) * s**3 + 1.0

    unfolded = ppad.unfold(0, s + 2 * r, s).unfold(1, s + 2 * r, s).unfold(2, s + 2 * r, s)
    ar = torch.arange(s)
    local = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)

    def score_blocks(block_idx: torch.Tensor):
        halo = quantise(unfolded[block_idx[:, 0], block_idx[:, 1], block_idx[:, 2]])
        sc = _ball_sums(halo, plan, (s, s, s)).reshape(len(block_idx), -1)
        coords = block_idx[:, None, :] * s + local[None]
        valid = (coords < torch.tensor(shape)).all(-1)
        flat = (coords[..., 0] * shape[1] + coords[..., 1]) * shape[2] + coords[..., 2]
        return sc[valid], flat[valid]

    # Lower bound: the best exact score among the greedy voxel's block and the top-bound blocks.
    gi = unflatten_translation_index(torch.tensor(greedy), shape)
    flat_upper = upper.reshape(-1)
    seed = torch.topk(flat_upper, min(_SEED_BLOCKS, flat_upper.numel())).indices
    seed = torch.unique(torch.cat([seed, flat_translation_index(gi // s, nb).reshape(1)]))
    seed_idx = unflatten_translation_index(seed, nb)
    parts = [_best(*score_blocks(seed_idx))]
    lower = parts[0][0]

    survivors = (flat_upper >= lower).nonzero().squeeze(-1)
    survivors = survivors[~torch.isin(survivors, seed)]
    if len(survivors) == 0:
        chosen, best = _pick(parts, greedy)
        return chosen, best, greedy
    # Score the survivors block by block, or densely over their bounding box, whichever the
    # measured costs say is cheaper (blocks carry a 27x halo; the dense kernel has none).
    surv_idx = unflatten_translation_index(survivors, nb)
    lo = surv_idx.min(0).values * s
    hi = torch.minimum((surv_idx.max(0).values + 1) * s, torch.tensor(shape))
    box = tuple((hi - lo).tolist())
    if len(survivors) * _BLOCK_COST_NS > math.prod(box) * _VOXEL_COST_NS:
        (i0, j0, k0), (i1, j1, k1) = lo.tolist(), hi.tolist()
        halo = ppad[i0 : i1 + 2 * r, j0 : j1 + 2 * r, k0 : k1 + 2 * r]
        box_scores = _dense_ball_sums(halo, _disc_plan(tau, distance), box)
        box_best = box_scores.max()
        local_win = (box_scores == box_best).nonzero() + lo
        parts.append((float(box_best), flat_translation_index(local_win, shape)))
        chosen, best = _pick(parts, greedy)
        return chosen, best, greedy
    chunk = 1024  # blocks per batch: bounds the halo buffers (~14 MB each at r = 4)
    for start in range(0, len(survivors), chunk):
        parts.append(_best(*score_blocks(surv_idx[start : start + chunk])))
    chosen, best = _pick(parts, greedy)
    return chosen, best, greedy


def _kept_actions(p_flat: torch.Tensor, alpha: float, top_k: int) -> torch.Tensor:
    """Algorithm 2's ``A'``: flat indices with ``p > alpha``, at most the ``top_k`` most probable.

    Ties at the k-th probability keep the smaller flat indices (deterministic).
    """
    kept = (p_flat > alpha).nonzero().squeeze(-1)
    if len(kept) > top_k:
        vals = p_flat[kept]
        kth = torch.topk(vals, top_k).values[-1]
        above = kept[vals > kth]
        at = kept[vals == kth][: top_k - len(above)]  # nonzero() is ascending: smallest first
        kept = torch.cat([above, at]).sort().values
    return kept


def _select_sparse_one(
    logits: torch.Tensor,
    tau: float,
    distance: Distance,
    search_size: float,
    search_step: int,
    alpha: float | None,
    top_k: int,
    center: str,
    ties: str = "paper",
) -> tuple[int, float, int]:
    shape = tuple(logits.shape)
    greedy = _greedy(logits)
    p = probabilities(logits).reshape(-1)
    alpha = 1.0 / p.numel() if alpha is None else alpha
    p_keep = p
    if alpha < _FLOOR_ALPHA:
        # probabilities() floors exp at e**-60, so a masked (-inf) voxel would pass p > alpha
        # here and shift the centre; decide A' on unfloored float64 probabilities instead.
        x = logits.reshape(-1).double()
        p_keep = (x - x.max()).exp_()
        p_keep /= p_keep.sum()
    kept = _kept_actions(p_keep, alpha, top_k)
    if len(kept) == 0:  # nothing above alpha: no neighbourhood information, act greedily
        return greedy, 0.0, greedy
    kept_idx = unflatten_translation_index(kept, shape)
    c = kept_idx.double().mean(0)
    if center == "trunc":  # the released code: .int() of the mean
        c = c.trunc()
    axes = []
    for i in range(3):
        lo = max(0, math.ceil(float(c[i]) - search_size / 2))
        hi = min(shape[i] - 1, math.floor(float(c[i]) + search_size / 2))
        axes.append(torch.arange(lo, hi + 1, search_step))
    box = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = quantise(p[kept])
    d2max = max_sq_norm(tau, distance)
    scores = torch.empty(len(box), dtype=torch.float64)
    for start in range(0, len(box), 256):  # bounds the [box, kept] pairwise buffer
        diff = box[start : start + 256, None, :] - kept_idx[None]
        near = (diff * diff).sum(-1) <= d2max
        scores[start : start + 256] = (near.double() * q).sum(-1)
    best_score, winners = _best(scores, flat_translation_index(box, shape))
    if ties == "released" and len(winners) > 1:
        # the released code: any tie executes the most probable kept action (the argmax)
        return greedy, best_score, greedy
    chosen, best = _pick([(best_score, winners)], greedy)
    return chosen, best, greedy


def plausible(logits: torch.Tensor, fraction: float) -> torch.Tensor:
    """Which voxels of one grid have ``p(a) >= fraction * max p`` (bool, the grid's shape).

    Decided as ``logit(a) - max logit >= log(fraction)`` in float64: ``fraction = 1`` keeps
    exactly the maximal logits, ``fraction = 0`` every voxel (masked ``-inf`` ones included).

    Examples:
        >>> plausible(torch.tensor([[[0.0, -1.0, -2.0]]]), math.exp(-1.0)).tolist()
        [[[True, True, False]]]
    """
    x = logits.double()
    floor = math.log(fraction) if fraction > 0 else -math.inf
    return (x - x.max()) >= floor


def _select_restricted_one(
    logits: torch.Tensor, tau: float, distance: Distance, beta: float, level: bool = False
) -> tuple[int, float, int]:
    """Algorithm 1's argmax over the voxels with ``p >= beta * max p`` (exact scores); with
    ``level``, over those of them at the greedy voxel's height (its last index) only."""
    shape = tuple(logits.shape)
    greedy = _greedy(logits)
    mask = plausible(logits, beta)  # holds the greedy voxel: beta <= 1
    if level:
        k = greedy % shape[2]
        mask[..., :k] = False
        mask[..., k + 1 :] = False
    n_cand = int(mask.sum())
    cand = cand_idx = None
    if n_cand <= 2**16:  # the candidates' bounding box from their indices ...
        cand = mask.reshape(-1).nonzero().squeeze(-1)  # ascending flat indices
        cand_idx = unflatten_translation_index(cand, shape)
        lo = cand_idx.min(0).values.tolist()
        hi = (cand_idx.max(0).values + 1).tolist()
    else:  # ... or, for many, from the mask's projections on each axis
        lo, hi = [], []
        for axis in range(3):
            hit = mask.any(dim=tuple(a for a in range(3) if a != axis)).nonzero().squeeze(-1)
            lo.append(int(hit[0]))
            hi.append(int(hit[-1]) + 1)
    box = tuple(b - a for a, b in zip(lo, hi))
    p = probabilities(logits)
    offsets = neighbourhood_offsets(tau, distance)
    r = int(offsets.abs().max()) if len(offsets) else 0
    ppad = F.pad(p, (r, r, r, r, r, r))
    if n_cand * len(offsets) * _GATHER_COST_NS > math.prod(box) * _VOXEL_COST_NS:
        # many candidates: dense ball sums over their bounding box, non-candidates masked out
        (i0, j0, k0), (i1, j1, k1) = lo, hi
        halo = ppad[i0 : i1 + 2 * r, j0 : j1 + 2 * r, k0 : k1 + 2 * r]
        box_scores = _dense_ball_sums(halo, _disc_plan(tau, distance), box)
        box_scores.masked_fill_(~mask[i0:i1, j0:j1, k0:k1], -1.0)  # scores are >= 0
        best = box_scores.max()
        win = (box_scores == best).nonzero() + torch.tensor(lo)
        parts = [(float(best), flat_translation_index(win, shape))]
    else:
        # few candidates: gather each one's ball from the zero-padded grid, quantise, sum
        if cand is None:
            cand = mask.reshape(-1).nonzero().squeeze(-1)
            cand_idx = unflatten_translation_index(cand, shape)
        pflat = ppad.reshape(-1)
        ps = ppad.shape
        strides = torch.tensor([ps[1] * ps[2], ps[2], 1])
        off_flat = offsets @ strides
        base = (cand_idx + r) @ strides
        scores = torch.empty(len(cand), dtype=torch.float64)
        chunk = max(1, 2**20 // max(1, len(offsets)))  # bounds the [chunk, K] gather buffer
        for start in range(0, len(cand), chunk):
            idx = base[start : start + chunk, None] + off_flat[None]
            scores[start : start + chunk] = quantise(pflat[idx]).sum(-1)
        parts = [_best(scores, cand)]
    chosen, best_score = _pick(parts, greedy)
    return chosen, best_score, greedy


_STRUCTURES = {6: 1, 18: 2, 26: 3}  # connectivity -> ndimage.generate_binary_structure rank


def _select_region_one(
    logits: torch.Tensor, threshold: float, connectivity: int
) -> tuple[int, float, int]:
    """Most probable voxel of the heaviest connected region of ``p >= threshold * max p``."""
    greedy = _greedy(logits)
    mask = plausible(logits, threshold)
    structure = ndimage.generate_binary_structure(3, _STRUCTURES[connectivity])
    labels_np, n = ndimage.label(mask.numpy(), structure=structure)
    labels = torch.from_numpy(labels_np.astype(np.int64, copy=False)).reshape(-1)
    fg = labels.nonzero().squeeze(-1)  # the voxels above the threshold, ascending
    fg_labels = labels[fg]
    q = quantise(probabilities(logits).reshape(-1)[fg])
    # Region masses: sums of float64 integers below 2**53, exact in any order. Label 0 is the
    # background (voxels under the threshold).
    mass = torch.zeros(n + 1, dtype=torch.float64).index_add_(0, fg_labels, q)
    mass[0] = -1.0
    best = mass.max()
    tied = (mass == best).nonzero().squeeze(-1)
    g_label = int(labels[greedy])  # the greedy voxel always passes the threshold
    if bool((tied == g_label).any()):
        region = g_label
    else:  # the tied region whose first voxel (C order) comes first
        first = torch.full((n + 1,), labels.numel(), dtype=torch.long)
        first.scatter_reduce_(0, fg_labels, fg, reduce="amin")
        region = int(tied[first[tied].argmin()])
    members = fg[fg_labels == region]  # ascending
    vals = logits.reshape(-1)[members]
    chosen = int(members[(vals == vals.max()).nonzero()[0, 0]])  # first maximal logit
    return chosen, float(best), greedy


# --------------------------------------------------------------------------------------
# Units: centimetres -> voxels
# --------------------------------------------------------------------------------------
def _grid_voxel_sizes(voxel_size_cm, batch: tuple[int, ...]) -> list[float]:
    """One isotropic voxel size (cm) per grid from a number or a tensor broadcastable to
    ``[*B, 3]``; per-axis sizes that differ by more than ``_ANISO_RTOL`` are an error."""
    v = torch.as_tensor(voxel_size_cm, dtype=torch.float64)
    try:
        v = torch.broadcast_to(v if v.dim() else v.reshape(1), batch + (3,))
    except RuntimeError as exc:
        raise ValueError(
            f"voxel_size_cm must be a number or broadcast to [*B, 3] = {list(batch + (3,))} "
            f"(cm per voxel, per grid and axis), got shape {list(v.shape)}"
        ) from exc
    v = v.reshape(-1, 3)
    if not (torch.isfinite(v).all() and (v > 0).all()):
        raise ValueError(f"voxel_size_cm must be finite and > 0, got {voxel_size_cm!r}")
    spread = (v.max(-1).values - v.min(-1).values) / v.min(-1).values
    if (spread > _ANISO_RTOL).any():
        bad = v[int(spread.argmax())].tolist()
        raise ValueError(
            f"tau_cm / search_size_cm need cubic voxels (the ball is isotropic in voxel "
            f"indices), but a grid's voxels are {bad} cm along (x, y, z); give tau / "
            "search_size in voxels instead"
        )
    return v.mean(-1).tolist()


def cm_to_tau(tau_cm: float, voxel_size_cm: float, distance: Distance = "euclidean") -> float:
    """The voxel ``tau`` of the ball of radius ``tau_cm`` centimetres (see the module doc).

    Examples:
        >>> cm_to_tau(7.3, 1.46), cm_to_tau(7.3, 1.46, "squared")
        (5.0, 25.0)
        >>> cm_to_tau(7.3, 1.4600000381)  # float32 bounds' round-off: still exactly 5 voxels
        5.0
    """
    ratio = float(tau_cm) / float(voxel_size_cm)
    r2 = ratio * ratio
    n = round(r2)
    if abs(r2 - n) <= _UNIT_RTOL * max(1.0, r2):
        r2, ratio = float(n), math.sqrt(n)
    return r2 if distance == "squared" else ratio


def cm_to_search_size(search_size_cm: float, voxel_size_cm: float) -> float:
    """Algorithm 2's ``D`` in voxels from centimetres (within ``1e-6`` of an integer: it).

    Examples:
        >>> cm_to_search_size(29.2, 1.46)
        20.0
    """
    d = float(search_size_cm) / float(voxel_size_cm)
    n = round(d)
    return float(n) if abs(d - n) <= _UNIT_RTOL * max(1.0, d) else d


def _resolve_units(
    tau, tau_cm, search_size, search_size_cm, voxel_size_cm, distance, n_grids, batch
) -> tuple[list[float], list[float]]:
    """Per grid: ``tau`` and ``D`` in voxels."""
    if tau is not None and tau_cm is not None:
        raise ValueError(
            f"give tau (voxels) or tau_cm (centimetres), not both (got tau={tau!r}, "
            f"tau_cm={tau_cm!r})"
        )
    if search_size is not None and search_size_cm is not None:
        raise ValueError(
            f"give search_size (voxels) or search_size_cm (centimetres), not both (got "
            f"search_size={search_size!r}, search_size_cm={search_size_cm!r})"
        )
    for name, value in (("tau_cm", tau_cm), ("search_size_cm", search_size_cm)):
        if value is not None and not (
            isinstance(value, (int, float)) and math.isfinite(value) and value > 0
        ):
            raise ValueError(f"{name} must be a finite number of centimetres > 0, got {value!r}")
    if tau_cm is None and search_size_cm is None:
        taus = [DEFAULT_TAU if tau is None else tau] * n_grids
        sizes = [DEFAULT_SEARCH_SIZE if search_size is None else search_size] * n_grids
        return taus, sizes
    if voxel_size_cm is None:
        given = "tau_cm" if tau_cm is not None else "search_size_cm"
        raise ValueError(
            f"{given} needs the grid's voxel size: pass voxel_size_cm= (cm per voxel), or use "
            "UncertaintyAwareSelector, which reads ('observation', 'scene_bounds')"
        )
    vs = _grid_voxel_sizes(voxel_size_cm, batch)
    if tau_cm is not None:
        taus = [cm_to_tau(tau_cm, v, distance) for v in vs]
    else:
        taus = [DEFAULT_TAU if tau is None else tau] * n_grids
    if search_size_cm is not None:
        sizes = [cm_to_search_size(search_size_cm, v) for v in vs]
    else:
        sizes = [DEFAULT_SEARCH_SIZE if search_size is None else search_size] * n_grids
    return taus, sizes


# --------------------------------------------------------------------------------------
# Public functional API and the TensorDict module
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SelectorOutput:
    """What :func:`select_voxel` returns for a batch of grids ``[*B, Vi, Vj, Vk]``.

    Attributes:
        index: the chosen voxel ``[*B, 3]`` (int64).
        score: ``[*B]`` (float32): the chosen voxel's neighbourhood probability ``S / 2**50``
            (``"greedy"``, ``"exact"``, ``"restricted"``, ``"level"``); for ``"sparse"`` the mass of the
            kept actions only, as Algorithm 2 defines it; for ``"region"`` the probability of
            the chosen region.
        greedy_index: the argmax voxel ``[*B, 3]``.
    """

    index: torch.Tensor
    score: torch.Tensor
    greedy_index: torch.Tensor


def select_voxel(
    logits: torch.Tensor,
    method: Method = "exact",
    tau: float | None = None,
    distance: Distance = "euclidean",
    *,
    search_size: float | None = None,
    search_step: int = 1,
    alpha: float | None = None,
    top_k: int = 4000,
    center: Literal["mean", "trunc"] = "mean",
    ties: Literal["paper", "released"] = "paper",
    beta: float = 0.3,
    region_threshold: float = 0.05,
    connectivity: int = 6,
    tau_cm: float | None = None,
    search_size_cm: float | None = None,
    voxel_size_cm: float | torch.Tensor | None = None,
) -> SelectorOutput:
    """Choose a voxel per grid of translation logits ``[*B, Vi, Vj, Vk]``.

    Args:
        logits: (temperature-scaled) translation logits; softmax is taken over the last 3 dims.
        method: ``"greedy"`` (argmax), ``"exact"`` (Algorithm 1 over the whole grid),
            ``"sparse"`` (Algorithm 2), ``"restricted"`` (Algorithm 1's argmax over the voxels
            with ``p >= beta * max p`` only) or ``"region"`` (the most probable voxel of the
            connected region of ``p >= region_threshold * max p`` holding the most probability)
            or ``"level"`` (``"restricted"`` over the voxels at the greedy voxel's height only:
            the executed voxel never moves along z).
        tau: neighbourhood threshold, > 0, in voxels (``"squared"``: in voxels squared);
            ``None``: 5.0, or ``tau_cm`` converted. Not used by ``"region"``.
        distance: ``"euclidean"`` (``||a - a'|| < tau``, the released code) or ``"squared"``
            (``||a - a'||^2 < tau``, the paper).
        search_size: Algorithm 2's box side ``D`` (>= 1): voxels within ``D / 2`` of the centre
            on every axis, clipped to the grid; ``None``: 20, or ``search_size_cm`` converted.
        search_step: Algorithm 2's sampling step inside the box (the released code uses 2).
        alpha: Algorithm 2's probability threshold; ``None`` means ``1 / |A|``. Masked voxels
            (logit ``-inf``, ``p = 0``) are never kept, even with ``alpha = 0``.
        top_k: Algorithm 2 keeps at most this many actions above ``alpha``.
        center: Algorithm 2's centre: ``"mean"`` of the kept voxels (the paper) or ``"trunc"``
            (the mean truncated to integers, as the released code).
        ties: Algorithm 2's tie rule: ``"paper"`` (the greedy voxel if it is among the best
            candidates, else the first in C order, as every method here) or ``"released"`` (any
            tie executes the most probable kept action, as the released code does; with a
            search step above 1 the greedy voxel is often not a candidate).
        beta: ``"restricted"``, ``"level"``: only voxels with ``p >= beta * max p`` (in
            ``[0, 1]``) are scored. ``0`` is ``"exact"`` (``"level"``: on one height); ``1`` keeps the maximal-logit voxels only, i.e.
            ``"greedy"`` unless several voxels share the maximal logit (then the one of them
            with the largest ``S``). Ties in ``S``: as ``"exact"`` (below).
        region_threshold: ``"region"``: the voxels with ``p >= region_threshold * max p`` (in
            ``[0, 1]``) form the regions. ``0`` makes the whole grid one region (greedy).
        connectivity: ``"region"``: voxels are neighbours if they share a face (``6``), a face
            or an edge (``18``) or a face, edge or corner (``26``).
        tau_cm: ``tau`` as a ball radius in centimetres (for ``"squared"`` too); needs
            ``voxel_size_cm``; exclusive with ``tau``.
        search_size_cm: ``D`` in centimetres; needs ``voxel_size_cm``; exclusive with
            ``search_size``.
        voxel_size_cm: centimetres per voxel: a number, or a tensor broadcastable to ``[*B, 3]``
            (per grid and axis; the axes must agree within a relative ``1e-3``). Only used to
            convert ``tau_cm`` / ``search_size_cm``.

    Returns:
        A :class:`SelectorOutput`.

    Ties: ``"exact"``, ``"sparse"``, ``"restricted"`` and ``"level"`` give a tie in ``S`` (exact integer sums)
    to the greedy voxel when it is among the maximisers, else to the maximiser with the smallest
    flat (C-order) index. ``"region"`` gives a tie in region mass to the region holding the
    greedy voxel, else to the region whose first voxel (C order) comes first, and executes the
    region's first maximal-logit voxel (C order).

    Cost on a 100^3 grid (float32 logits, one thread of a 2-core x86 CPU shared with a training
    run, so +-50%; ``python`` timings of this module): on peaked mixtures of Gaussian blobs
    ``"greedy"`` ~3 ms, ``"exact"`` (tau 5) 6-17 ms, ``"restricted"`` (tau 5, beta 0.3)
    8-25 ms, ``"region"`` (0.05) 11-18 ms (26-connectivity ~15% more); on a near-uniform grid
    (every voxel plausible) ``"exact"`` 30-50 ms, ``"restricted"`` 35-60 ms (also ``beta = 0``
    on any grid: dense scores of the candidates' box), ``"region"`` 30-75 ms.

    Raises:
        ValueError: not a 3-D grid, NaN or +inf logits, ``tau <= 0``, ``search_size < 1``,
            ``search_step < 1``, ``top_k < 1``, ``beta`` or ``region_threshold`` outside
            ``[0, 1]``, ``connectivity`` not 6, 18 or 26, an unknown method/distance, both
            ``tau`` and ``tau_cm`` (or ``search_size`` and ``search_size_cm``), centimetres
            without ``voxel_size_cm``, or non-cubic voxels with centimetres.

    Examples:
        >>> logits = torch.full((5, 5, 5), -10.0)
        >>> logits[0, 0, 0] = 0.0          # one sharp peak ...
        >>> logits[3, 3, 2:5] = -0.5       # ... and a broader ridge holding more mass
        >>> select_voxel(logits, "greedy").index.tolist()
        [0, 0, 0]
        >>> select_voxel(logits, "exact", tau=1.2).index.tolist()
        [3, 3, 3]

        Two modes 8 voxels apart: a large ball's argmax lands between them, where ``p`` is
        tiny; ``"restricted"`` and ``"region"`` stay on a mode.

        >>> logits = torch.full((1, 1, 17), -20.0)
        >>> logits[0, 0, [4, 12]] = 0.0
        >>> logits[0, 0, [3, 5, 11, 13]] = -1.0
        >>> select_voxel(logits, "exact", tau=5.0).index.tolist()
        [0, 0, 8]
        >>> select_voxel(logits, "restricted", tau=5.0, beta=0.3).index.tolist()
        [0, 0, 4]
        >>> select_voxel(logits, "region").index.tolist()
        [0, 0, 4]

        Centimetres: 7.3 cm on 1.46 cm voxels is tau = 5 voxels.

        >>> a = select_voxel(logits, "exact", tau_cm=7.3, voxel_size_cm=1.46)
        >>> a.index.tolist() == select_voxel(logits, "exact", tau=5.0).index.tolist()
        True
    """
    _check_args(
        logits,
        method=method,
        tau=tau,
        distance=distance,
        search_size=search_size,
        search_step=search_step,
        top_k=top_k,
        center=center,
        ties=ties,
        beta=beta,
        region_threshold=region_threshold,
        connectivity=connectivity,
    )
    batch = tuple(logits.shape[:-3])
    grids = logits.detach().reshape((-1,) + tuple(logits.shape[-3:])).cpu()
    taus, sizes = _resolve_units(
        tau, tau_cm, search_size, search_size_cm, voxel_size_cm, distance, len(grids), batch
    )
    if method == "sparse" and search_size_cm is not None:
        for d in sizes:
            if d < 1:
                raise ValueError(
                    f"search_size_cm={search_size_cm!r} is {d:.3g} voxels; D must be >= 1 voxel"
                )
    chosen, scores, greedy = [], [], []
    with torch.no_grad():
        for g, t, d in zip(grids, taus, sizes):
            if method == "greedy":
                gf = _greedy(g)
                c, sc = gf, float(dense_scores_at(g, gf, t, distance))
            elif method == "exact":
                c, sc, gf = _select_exact_one(g, t, distance)
            elif method == "sparse":
                c, sc, gf = _select_sparse_one(
                    g, t, distance, d, search_step, alpha, top_k, center, ties
                )
            elif method in ("restricted", "level"):
                c, sc, gf = _select_restricted_one(
                    g, t, distance, float(beta), level=method == "level"
                )
            else:
                c, sc, gf = _select_region_one(g, float(region_threshold), connectivity)
            chosen.append(c)
            scores.append(sc / SCORE_SCALE)
            greedy.append(gf)
    grid = tuple(logits.shape[-3:])
    to_idx = lambda f: unflatten_translation_index(torch.tensor(f, dtype=torch.long), grid)  # noqa: E731
    return SelectorOutput(
        index=to_idx(chosen).reshape(batch + (3,)).to(logits.device),
        score=torch.tensor(scores, dtype=torch.float32).reshape(batch).to(logits.device),
        greedy_index=to_idx(greedy).reshape(batch + (3,)).to(logits.device),
    )


def dense_scores_at(
    logits: torch.Tensor, flat: int, tau: float, distance: Distance = "euclidean"
) -> float:
    """Exact ``S(a)`` (units of ``2**-50``) of one voxel ``a`` (flat index) of one logits grid."""
    shape = tuple(logits.shape)
    p = probabilities(logits)
    centre = unflatten_translation_index(torch.tensor(flat), shape)
    nbrs = centre + neighbourhood_offsets(tau, distance)
    ok = ((nbrs >= 0) & (nbrs < torch.tensor(shape))).all(-1)
    nbrs = nbrs[ok]
    return float(quantise(p[nbrs[:, 0], nbrs[:, 1], nbrs[:, 2]]).sum())


def voxel_size_from_bounds(bounds: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """Centimetres per voxel ``[*B, 3]`` from scene bounds in metres ``[*B, 6]`` (lo xyz, hi xyz).

    ``100 * (hi - lo) / V`` per axis, in float64 (the grid's axes are ``x, y, z``).

    Examples:
        >>> voxel_size_from_bounds(torch.tensor([-0.73, -0.73, 0.0, 0.73, 0.73, 1.46]), (100, 100, 100))
        tensor([1.4600, 1.4600, 1.4600], dtype=torch.float64)
    """
    b = torch.as_tensor(bounds).double()
    if b.shape[-1:] != (6,):
        raise ValueError(
            f"scene bounds must be [*B, 6] (xmin, ymin, zmin, xmax, ymax, zmax), got {list(b.shape)}"
        )
    return (b[..., 3:] - b[..., :3]) * 100.0 / torch.tensor(grid, dtype=torch.float64)


def _check_fraction(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 1):
        raise ValueError(f"{name} must be a number in [0, 1] (a fraction of max p), got {value!r}")


def _check_args(
    logits,
    *,
    method,
    tau,
    distance,
    search_size,
    search_step,
    top_k,
    center,
    ties="paper",
    beta=0.3,
    region_threshold=0.05,
    connectivity=6,
) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if distance not in ("squared", "euclidean"):
        raise ValueError(
            f"distance must be 'squared' (the paper) or 'euclidean' (the released code), got {distance!r}"
        )
    if center not in ("mean", "trunc"):
        raise ValueError(f"center must be 'mean' or 'trunc', got {center!r}")
    if ties not in ("paper", "released"):
        raise ValueError(f"ties must be 'paper' or 'released', got {ties!r}")
    if tau is not None:
        _check_tau(tau)
    _check_fraction("beta", beta)
    _check_fraction("region_threshold", region_threshold)
    if connectivity not in _STRUCTURES or isinstance(connectivity, bool):
        raise ValueError(
            f"connectivity must be 6 (faces), 18 (faces, edges) or 26 (faces, edges, corners), "
            f"got {connectivity!r}"
        )
    if not isinstance(logits, torch.Tensor) or logits.dim() < 3 or min(logits.shape[-3:]) < 1:
        shape = tuple(logits.shape) if isinstance(logits, torch.Tensor) else type(logits).__name__
        raise ValueError(
            f"translation logits must be a voxel grid shaped [*B, V, V, V], got {shape}; "
            "pass the actor's ('logits', 'translation') entry, not a flattened or pooled tensor"
        )
    if not logits.dtype.is_floating_point:
        raise ValueError(f"translation logits must be floating point, got {logits.dtype}")
    # One reduction checks all three: amax propagates NaN, and is +inf / -inf exactly when some
    # voxel is +inf / every voxel is -inf.
    peak = logits.detach().amax(dim=(-3, -2, -1))
    if torch.isnan(peak).any():
        raise ValueError(
            "translation logits contain NaN; check the actor's input (point cloud, instruction)"
        )
    if torch.isposinf(peak).any():
        raise ValueError(
            "translation logits contain +inf; -inf is allowed (masked voxels), +inf is not"
        )
    if torch.isneginf(peak).any():
        raise ValueError("a translation grid is -inf everywhere: no voxel has probability > 0")
    if search_size is not None and not (math.isfinite(search_size) and search_size >= 1):
        raise ValueError(f"search_size D must be >= 1 voxel, got {search_size!r}")
    if not (isinstance(search_step, int) and search_step >= 1):
        raise ValueError(f"search_step must be an integer >= 1, got {search_step!r}")
    if not (isinstance(top_k, int) and top_k >= 1):
        raise ValueError(f"top_k must be an integer >= 1, got {top_k!r}")


class UncertaintyAwareSelector(TensorDictModuleBase):
    """Picks the discrete keyframe action: uncertainty-aware translation, argmax for the rest.

    Reads ``(logits_key, head)`` for the translation head (``[*B, V, V, V]``) and for every head
    in ``discrete_heads`` (and ``bounds_key`` when centimetres need the voxel size); writes

    * ``("action_index", "translation")`` — the chosen voxel ``[*B, 3]`` (int64),
    * ``("action_index", "greedy_translation")`` — the argmax voxel ``[*B, 3]``,
    * ``"neighbourhood_score"`` — :attr:`SelectorOutput.score` of the chosen voxel ``[*B]``,
    * ``("action_index", "rotation")`` ``[*B, 3]``, ``("action_index", "gripper")`` ``[*B]``,
      ``("action_index", "collision")`` ``[*B]`` — argmax of those heads (as the paper).

    Args:
        method: ``"greedy"``, ``"exact"`` (default), ``"sparse"``, ``"restricted"``,
            ``"region"`` or ``"level"``; see :func:`select_voxel`.
        tau: neighbourhood threshold in voxels (``None``: 5.0 with ``distance="euclidean"``,
            or ``tau_cm``).
        distance: ``"euclidean"`` (default, the released code) or ``"squared"`` (the paper).
        grid_size: expected ``V`` (an int or a 3-tuple); ``None`` accepts any grid.
        logits_key: where the (scaled) logits live; default ``"scaled_logits"``.
        discrete_heads: heads that stay argmax.
        search_size, search_step, alpha, top_k, center, ties: Algorithm 2's settings.
        beta: ``"restricted"``'s and ``"level"``'s plausibility fraction (default 0.3).
        region_threshold, connectivity: ``"region"``'s settings (default 0.05, 6).
        tau_cm, search_size_cm: ``tau`` / ``D`` in centimetres (exclusive with ``tau`` /
            ``search_size``).
        voxel_size_cm: a fixed voxel size (cm) for the conversion; ``None`` derives it per
            sample from ``bounds_key`` (metres, ``[*B, 6]``: lo xyz, hi xyz) and the grid shape,
            ``100 * (hi - lo) / V`` per axis. Non-cubic voxels are an error.
        bounds_key: where the scene bounds live; read only for centimetres without
            ``voxel_size_cm``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> sel = UncertaintyAwareSelector(method="exact", tau=1.5)
        >>> td = TensorDict(
        ...     {"scaled_logits": {"translation": torch.randn(2, 8, 8, 8), "rotation": torch.randn(2, 3, 72),
        ...                        "gripper": torch.randn(2, 2), "collision": torch.randn(2, 2)}},
        ...     batch_size=[2])
        >>> out = sel(td)
        >>> out["action_index", "translation"].shape, out["neighbourhood_score"].shape
        (torch.Size([2, 3]), torch.Size([2]))

        Centimetres, with the voxel size from the scene bounds (1.46 m / 8 voxels):

        >>> td["observation"] = TensorDict(
        ...     {"scene_bounds": torch.tensor([0.0, 0, 0, 1.46, 1.46, 1.46]).expand(2, 6)}, [2])
        >>> sel = UncertaintyAwareSelector(method="restricted", tau_cm=36.5, beta=0.3)
        >>> sel.in_keys[-1]
        ('observation', 'scene_bounds')
        >>> sel(td)["action_index", "translation"].shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        method: Method = "exact",
        tau: float | None = None,
        distance: Distance = "euclidean",
        *,
        grid_size: int | tuple[int, int, int] | None = None,
        logits_key: NestedKey = SCALED_LOGITS_KEY,
        discrete_heads: tuple[str, ...] = ("rotation", "gripper", "collision"),
        search_size: float | None = None,
        search_step: int = 1,
        alpha: float | None = None,
        top_k: int = 4000,
        center: Literal["mean", "trunc"] = "mean",
        ties: Literal["paper", "released"] = "paper",
        beta: float = 0.3,
        region_threshold: float = 0.05,
        connectivity: int = 6,
        tau_cm: float | None = None,
        search_size_cm: float | None = None,
        voxel_size_cm: float | None = None,
        bounds_key: NestedKey = ("observation", "scene_bounds"),
    ) -> None:
        super().__init__()
        dummy = torch.zeros(1, 1, 1)
        _check_args(
            dummy,
            method=method,
            tau=tau,
            distance=distance,
            search_size=search_size,
            search_step=search_step,
            top_k=top_k,
            center=center,
            ties=ties,
            beta=beta,
            region_threshold=region_threshold,
            connectivity=connectivity,
        )
        # the unit checks (both given, bad cm, bad fixed voxel size) fail here, not mid-episode
        _resolve_units(
            tau,
            tau_cm,
            search_size,
            search_size_cm,
            1.0 if voxel_size_cm is None else voxel_size_cm,
            distance,
            1,
            (),
        )
        if isinstance(grid_size, int):
            grid_size = (grid_size,) * 3
        if tau is None and tau_cm is None:
            tau = DEFAULT_TAU
        self.method, self.distance, self.grid_size = method, distance, grid_size
        self.tau = None if tau is None else float(tau)
        self.tau_cm, self.voxel_size_cm = tau_cm, voxel_size_cm
        self.select_kwargs = dict(
            search_size=search_size,
            search_step=search_step,
            alpha=alpha,
            top_k=top_k,
            center=center,
            ties=ties,
            beta=beta,
            region_threshold=region_threshold,
            connectivity=connectivity,
            tau_cm=tau_cm,
            search_size_cm=search_size_cm,
        )
        prefix = (logits_key,) if isinstance(logits_key, str) else tuple(logits_key)
        self.discrete_heads = tuple(discrete_heads)
        self.in_keys = [prefix + ("translation",)] + [prefix + (h,) for h in self.discrete_heads]
        self.bounds_key = (bounds_key,) if isinstance(bounds_key, str) else tuple(bounds_key)
        self.reads_bounds = (tau_cm is not None or search_size_cm is not None) and (
            voxel_size_cm is None
        )
        if self.reads_bounds:
            self.in_keys.append(self.bounds_key)
        self.out_keys = [
            ("action_index", "translation"),
            ("action_index", "greedy_translation"),
            "neighbourhood_score",
        ] + [("action_index", h) for h in self.discrete_heads]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits = tensordict.get(self.in_keys[0])
        if self.grid_size is not None and tuple(logits.shape[-3:]) != tuple(self.grid_size):
            raise ValueError(
                f"translation grid {tuple(logits.shape[-3:])} does not match the selector's "
                f"grid_size {self.grid_size}; build the selector with the actor's voxel size"
            )
        voxel_size = self.voxel_size_cm
        if self.reads_bounds:
            bounds = tensordict.get(self.bounds_key, None)
            if bounds is None:
                raise ValueError(
                    f"tau_cm / search_size_cm need the voxel size: the tensordict has no "
                    f"{self.bounds_key} (scene bounds in metres, [*B, 6]); pass "
                    "voxel_size_cm= to the selector or give tau / search_size in voxels"
                )
            voxel_size = voxel_size_from_bounds(bounds, tuple(logits.shape[-3:]))
        out = select_voxel(
            logits,
            self.method,
            self.tau,
            self.distance,
            voxel_size_cm=voxel_size,
            **self.select_kwargs,
        )
        tensordict.set(self.out_keys[0], out.index)
        tensordict.set(self.out_keys[1], out.greedy_index)
        tensordict.set(self.out_keys[2], out.score)
        for key, head in zip(self.in_keys[1 : 1 + len(self.discrete_heads)], self.discrete_heads):
            tensordict.set(("action_index", head), tensordict.get(key).argmax(-1))
        return tensordict

    def extra_repr(self) -> str:
        tau = f"tau_cm={self.tau_cm}" if self.tau_cm is not None else f"tau={self.tau}"
        extra = ""
        if self.method in ("restricted", "level"):
            extra = f", beta={self.select_kwargs['beta']}"
        elif self.method == "region":
            extra = (
                f", region_threshold={self.select_kwargs['region_threshold']}, "
                f"connectivity={self.select_kwargs['connectivity']}"
            )
        return f"method={self.method!r}, {tau}, distance={self.distance!r}{extra}"
