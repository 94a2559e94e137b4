"""select_voxel and the tau sweep against references that are not their code.

* ``paper_algorithm2``: the appendix's Algorithm 2 as plain Python loops (alpha = 1/|A|, top-k,
  box of side D around the mean of the kept actions, each box voxel scored by the summed
  probability of the kept actions within tau), float64 probabilities from ``math.exp``.
* ``released_algorithm2``: the authors' released variant (threshold 1e-6, top 4000, centre =
  the mean truncated to int, box c +- D/2 *shifted* into the grid and sampled with step 2,
  ``||c - v|| < tau``, and on any tie of the best score the most probable kept voxel).

select_voxel follows the paper where the two differ: its box is clipped to the grid (the paper's
``H = [c - D/2, c + D/2]^3 ∩ A``), not shifted, and a tie goes to the greedy voxel only if it is
one of the maximisers (else to the smallest flat index). The released variant is therefore
compared on grids where its box stays inside the grid and the best score is unique; the hand
cases below show both differences.
"""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import pytest
import torch

from uatorchrl.calibration import sweep as sweep_mod
from uatorchrl.calibration.sweep import candidates, choose, hits
from uatorchrl.config import SweepConfig, load_config
from uatorchrl.modules.selector import UncertaintyAwareSelector, probabilities, select_voxel

NEG = float("-inf")


# ----------------------------------------------------------------------------------------
# References (plain Python)
# ----------------------------------------------------------------------------------------
def softmax(values: list[float]) -> list[float]:
    m = max(values)
    w = [math.exp(v - m) for v in values]  # exp(-inf) = 0: masked voxels have p = 0
    total = math.fsum(w)
    return [x / total for x in w]


def voxels(shape) -> list[tuple[int, int, int]]:
    """Every voxel index in C order: ``voxels(shape)[f]`` is the voxel with flat index f."""
    return list(itertools.product(*(range(v) for v in shape)))


def first_max(values) -> int:
    best = max(values)
    return next(i for i, v in enumerate(values) if v == best)


def score(a, pts, tau: float, distance: str) -> float:
    """sum of p over the kept actions a' with d(a, a') < tau (``pts``: [(a', p), ...])."""
    terms = []
    for (x, y, z), p in pts:
        d2 = (a[0] - x) ** 2 + (a[1] - y) ** 2 + (a[2] - z) ** 2
        if (d2 < tau) if distance == "squared" else (math.sqrt(d2) < tau):
            terms.append(p)
    return math.fsum(terms)  # correctly rounded: equal multisets give equal scores (real ties)


def kept_actions(p: list[float], alpha: float, k: int) -> list[int]:
    """A' = {a : p_a > alpha}; if |A'| > k, the k most probable (equal p: smaller index)."""
    kept = [i for i, v in enumerate(p) if v > alpha]
    if len(kept) > k:
        kept = sorted(kept, key=lambda i: (-p[i], i))[:k]
    return kept


def paper_algorithm2(
    logits, tau, distance="squared", D=20.0, alpha=None, top_k=4000, center="mean"
) -> tuple[int, float]:
    """Algorithm 2 (appendix A), with select_voxel's documented tie rule (the paper has none).

    ``center="trunc"`` truncates the mean as the released code does. Returns the chosen flat
    index and its score.
    """
    shape = tuple(logits.shape)
    vals = logits.double().reshape(-1).tolist()
    p = softmax(vals)
    A = voxels(shape)
    alpha = 1.0 / len(A) if alpha is None else alpha
    kept = kept_actions(p, alpha, top_k)
    greedy = first_max(vals)
    if not kept:
        return greedy, 0.0
    c = [math.fsum(A[i][ax] for i in kept) / len(kept) for ax in range(3)]  # c = mean(A')
    if center == "trunc":
        c = [float(int(v)) for v in c]
    pts = [(A[i], p[i]) for i in kept]
    scores = {}
    for f, a in enumerate(A):  # H = [c - D/2, c + D/2]^3 ∩ A
        if all(c[ax] - D / 2 <= a[ax] <= c[ax] + D / 2 for ax in range(3)):
            scores[f] = score(a, pts, tau, distance)
    best = max(scores.values())
    winners = [f for f, v in scores.items() if v == best]
    return (greedy if greedy in winners else min(winners)), best


def released_algorithm2(logits, tau=5.0, thresh=1e-6, top_k=4000, D=20, step=2):
    """The authors' released Algorithm 2. Returns ``(flat index, info)``; ``info`` says
    whether the box was shifted into the grid and whether the best score was tied."""
    shape = tuple(logits.shape)
    vals = logits.double().reshape(-1).tolist()
    p = softmax(vals)
    A = voxels(shape)
    kept = kept_actions(p, thresh, top_k)
    c = [int(math.fsum(A[i][ax] for i in kept) / len(kept)) for ax in range(3)]
    axes, shifted = [], False
    for ax in range(3):
        lo, hi = c[ax] - D // 2, c[ax] + D // 2
        if hi - lo > shape[ax] - 1:  # an axis shorter than the box (never on the 100^3 grid)
            lo, hi = 0, shape[ax] - 1
        elif lo < 0:  # shift the whole box into the grid, keeping its side
            lo, hi, shifted = 0, hi - lo, True
        elif hi > shape[ax] - 1:
            lo, hi, shifted = lo - (hi - shape[ax] + 1), shape[ax] - 1, True
        axes.append(range(lo, hi + 1, step))
    pts = [(A[i], p[i]) for i in kept]
    cands = list(itertools.product(*axes))  # 11^3 = 1331 for D = 20, step 2
    scores = [score(a, pts, tau, "euclidean") for a in cands]
    best = max(scores)
    tied = scores.count(best) > 1
    if tied:  # any tie: the most probable kept action
        f = kept[first_max([p[i] for i in kept])]
    else:
        a = cands[scores.index(best)]
        f = (a[0] * shape[1] + a[1]) * shape[2] + a[2]
    return f, {"shifted": shifted, "tied": tied, "candidates": len(cands), "centre": c}


def flat_of(index: torch.Tensor, shape) -> int:
    i, j, k = index.tolist()
    return (i * shape[1] + j) * shape[2] + k


def random_logits(shape, seed, scale=1.5, rounded=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g) * scale
    return (x * 2).round() / 2 if rounded else x  # rounded: many exactly equal probabilities


def blob_logits(shape, centres, amp, sigma, seed, noise=0.3):
    """Gaussian blobs (``sigma``: a number or one per axis) on a noisy floor."""
    g = torch.Generator().manual_seed(seed)
    axes = [torch.arange(v, dtype=torch.float64) for v in shape]
    coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    x = torch.randn(shape, generator=g, dtype=torch.float64) * noise
    sig = torch.as_tensor(sigma, dtype=torch.float64)
    for c in centres:
        d2 = (((coords - torch.tensor(c, dtype=torch.float64)) / sig) ** 2).sum(-1)
        x = x + amp * torch.exp(-d2 / 2)
    return x.float()


# ----------------------------------------------------------------------------------------
# Algorithm 2 (paper) on random grids
# ----------------------------------------------------------------------------------------
# (seed, shape, distance, tau, D, alpha, top_k, center, rounded)
PAPER_CASES = [
    (0, (12, 12, 12), "squared", 5.0, 6, None, 4000, "mean", False),
    (1, (12, 12, 12), "euclidean", 2.3, 6, None, 4000, "mean", False),
    (2, (12, 12, 12), "squared", 9.5, 5, None, 4000, "trunc", False),
    (3, (12, 12, 12), "euclidean", 1.5, 7, None, 4000, "trunc", True),
    (4, (12, 12, 12), "squared", 3.0, 20, None, 60, "mean", True),
    (5, (12, 12, 12), "euclidean", 3.0, 20, None, 40, "trunc", False),
    (6, (12, 12, 12), "squared", 4.0, 6, 2e-3, 4000, "mean", False),
    (7, (12, 12, 12), "euclidean", 2.0, 5, 1e-3, 300, "trunc", True),
    (8, (9, 11, 7), "squared", 6.0, 4.5, 0.0, 4000, "mean", False),
    (9, (9, 11, 7), "euclidean", 2.5, 3.5, 0.0, 150, "trunc", False),
    (10, (7, 12, 10), "squared", 2.0, 9, 5e-3, 4000, "mean", True),
    (11, (10, 6, 12), "euclidean", 1.2, 2, None, 25, "mean", False),
]


@pytest.mark.parametrize(
    "seed, shape, distance, tau, D, alpha, top_k, center, rounded",
    PAPER_CASES,
    ids=[f"case{c[0]}" for c in PAPER_CASES],
)
def test_sparse_equals_the_papers_algorithm2(
    seed, shape, distance, tau, D, alpha, top_k, center, rounded
):
    logits = random_logits(shape, seed, rounded=rounded)
    if seed % 4 == 1:  # some masked voxels (-inf): probability 0, never in A'
        logits.view(-1)[torch.arange(0, logits.numel(), 7)] = NEG
    out = select_voxel(
        logits,
        "sparse",
        tau,
        distance,
        search_size=D,
        alpha=alpha,
        top_k=top_k,
        center=center,
    )
    chosen, best = paper_algorithm2(logits, tau, distance, D, alpha, top_k, center)
    assert flat_of(out.index, shape) == chosen
    assert float(out.score) == pytest.approx(best, rel=1e-5, abs=1e-12)


# ----------------------------------------------------------------------------------------
# The released variant, where its box stays inside the grid
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(3))
def test_sparse_equals_the_released_algorithm2_at_its_settings(seed):
    """Threshold 1e-6, top 4000, trunc centre, D = 20, step 2, Euclidean < 5 on 24^3 grids
    with two blobs near the middle (a few hundred kept actions, box inside the grid)."""
    shape = (24, 24, 24)
    g = torch.Generator().manual_seed(seed)
    centre = (10 + 4 * torch.rand(3, generator=g)).tolist()
    # a ridge longer than the ball (so no candidate holds all of A'), rotated per seed
    sigma = [[1.2, 1.2, 6.0], [5.0, 1.0, 1.5], [1.0, 4.5, 2.0]][seed]
    logits = blob_logits(shape, [centre], amp=12.0, sigma=sigma, seed=seed)
    ref, info = released_algorithm2(logits)
    assert not info["shifted"] and not info["tied"] and info["candidates"] == 1331
    out = select_voxel(
        logits,
        "sparse",
        5.0,
        "euclidean",
        search_size=20,
        search_step=2,
        alpha=1e-6,
        top_k=4000,
        center="trunc",
    )
    assert flat_of(out.index, shape) == ref


@pytest.mark.parametrize(
    "seed, tau, top_k, rounded", [(0, 2.5, 200, False), (1, 3.0, 120, True), (2, 1.8, 4000, False)]
)
def test_sparse_equals_the_released_rules_at_smaller_sizes(seed, tau, top_k, rounded):
    """The released rules (top-k binding here) with D = 8, step 2 on 16^3 grids."""
    shape = (16, 16, 16)
    logits = random_logits(shape, seed, scale=2.0, rounded=rounded)
    ref, info = released_algorithm2(logits, tau=tau, top_k=top_k, D=8, step=2)
    assert not info["shifted"] and info["candidates"] == 125
    out = select_voxel(
        logits,
        "sparse",
        tau,
        "euclidean",
        search_size=8,
        search_step=2,
        alpha=1e-6,
        top_k=top_k,
        center="trunc",
    )
    if info["tied"]:  # the released code returns the most probable kept voxel
        assert ref == flat_of(out.greedy_index, shape)
    else:
        assert flat_of(out.index, shape) == ref
    # with the released tie rule every case is the released code's choice
    released = select_voxel(
        logits, "sparse", tau, "euclidean", search_size=8, search_step=2, alpha=1e-6,
        top_k=top_k, center="trunc", ties="released",
    )  # fmt: skip
    assert flat_of(released.index, shape) == ref


# ----------------------------------------------------------------------------------------
# Hand-worked cases (1 x 1 x V grids: a line of voxels; -inf elsewhere means p = 0)
# ----------------------------------------------------------------------------------------
def line(n: int, values: dict[int, float]) -> torch.Tensor:
    x = torch.full((1, 1, n), NEG)
    for k, v in values.items():
        x[0, 0, k] = v
    return x


def test_tie_that_includes_the_greedy_voxel_goes_to_it():
    # p = 1/2 at k = 1 and k = 7; tau 1.5 -> voxels 0-2 and 6-8 all score 1/2
    logits = line(9, {1: 0.0, 7: 0.0})
    for method in ("sparse", "exact"):
        out = select_voxel(logits, method, 1.5)
        assert out.index.tolist() == [0, 0, 1] and float(out.score) == pytest.approx(0.5)
    assert paper_algorithm2(logits, 1.5, "euclidean")[0] == 1
    assert released_algorithm2(logits, tau=1.5, D=8, step=1)[0] == 1


def test_tie_between_two_candidates_goes_to_the_smaller_index():
    """Greedy k = 0 (p_g = 1 / (1 + 2 e^-0.1) = 0.356) against a pair at k = 3, 4 (0.322 each).
    With tau 1.5 voxels 3 and 4 both hold 0.644 > p_g: a two-way tie without the greedy voxel.
    select_voxel takes the smaller index (3); the released code falls back to the argmax (0)."""
    logits = line(9, {0: 0.0, 3: -0.1, 4: -0.1})
    pg = 1 / (1 + 2 * math.exp(-0.1))
    for method in ("sparse", "exact"):
        out = select_voxel(logits, method, 1.5)
        assert out.index.tolist() == [0, 0, 3], method
        assert float(out.score) == pytest.approx(2 * math.exp(-0.1) * pg, rel=1e-6)
        assert out.greedy_index.tolist() == [0, 0, 0]
    assert paper_algorithm2(logits, 1.5, "euclidean")[0] == 3
    ref, info = released_algorithm2(logits, tau=1.5, D=8, step=1)
    assert info["tied"] and ref == 0


def test_box_excludes_the_algorithm1_winner():
    """Greedy k = 0, pair at k = 10, 11 (logit -0.3). A' = {0, 10, 11}, c = 7, D = 4: H = 5..9;
    only 9 reaches the pair (10), so Algorithm 2 picks 9 while Algorithm 1 picks 10."""
    logits = line(12, {0: 0.0, 10: -0.3, 11: -0.3})
    pr = math.exp(-0.3) / (1 + 2 * math.exp(-0.3))
    out = select_voxel(logits, "sparse", 1.5, search_size=4)
    assert out.index.tolist() == [0, 0, 9] and float(out.score) == pytest.approx(pr, rel=1e-6)
    assert paper_algorithm2(logits, 1.5, "euclidean", D=4)[0] == 9
    assert select_voxel(logits, "exact", 1.5).index.tolist() == [0, 0, 10]


def test_box_that_would_leave_the_grid():
    """A' = {5, 10, 11} (logits -0.2, -0.2, 0): mean 8.67, trunc 8; D = 8; tau 1.5.

    * trunc, step 2, clipped (select_voxel): box 4..12 -> 4..11, samples 4, 6, 8, 10; 10 holds
      {10, 11}, the most: chosen 10.
    * mean, step 2: box 4.67..12.67 -> 5..11, samples 5, 7, 9, 11; 11 holds {10, 11}: chosen 11.
    * released (trunc, shifted): box 3..11, samples 3, 5, ..., 11; 11 holds {10, 11}: chosen 11.
    """
    logits = line(12, {5: -0.2, 10: -0.2, 11: 0.0})
    kw = dict(search_size=8, search_step=2, alpha=1e-6)
    assert select_voxel(logits, "sparse", 1.5, center="trunc", **kw).index.tolist() == [0, 0, 10]
    assert select_voxel(logits, "sparse", 1.5, center="mean", **kw).index.tolist() == [0, 0, 11]
    ref, info = released_algorithm2(logits, tau=1.5, D=8, step=2)
    assert info["shifted"] and info["candidates"] == 5 and ref == 11
    # step 1: clipped 4..11 either way; 10 and 11 tie with the greedy voxel 11 among them
    for center in ("trunc", "mean"):
        out = select_voxel(logits, "sparse", 1.5, search_size=8, center=center)
        assert out.index.tolist() == [0, 0, 11]
        assert paper_algorithm2(logits, 1.5, "euclidean", D=8, center=center)[0] == 11


def test_squared_and_euclidean_distance_differ_in_algorithm2():
    """Greedy k = 0 (p_g = 0.356) and k = 4, 6 (p_r = 0.322 each), tau = 2.5.

    Euclidean ||d|| < 2.5 reaches |d| <= 2: voxel 2 holds {0, 4} = p_g + p_r = 0.678, the most
    (4, 5 and 6 hold {4, 6} = 0.644). Squared ||d||^2 < 2.5 reaches |d| <= 1 only: voxel 5 holds
    {4, 6} = 0.644, the most.
    """
    logits = line(9, {0: 0.0, 4: -0.1, 6: -0.1})
    pg = 1 / (1 + 2 * math.exp(-0.1))
    pr = math.exp(-0.1) * pg
    e = select_voxel(logits, "sparse", 2.5, "euclidean")
    s = select_voxel(logits, "sparse", 2.5, "squared")
    assert e.index.tolist() == [0, 0, 2] and float(e.score) == pytest.approx(pg + pr, rel=1e-6)
    assert s.index.tolist() == [0, 0, 5] and float(s.score) == pytest.approx(2 * pr, rel=1e-6)
    for distance in ("euclidean", "squared"):
        for tau in (1.5, 2.5, 3.0, 4.5, 6.5):
            got = flat_of(select_voxel(logits, "sparse", tau, distance).index, (1, 1, 9))
            assert got == paper_algorithm2(logits, tau, distance)[0], (distance, tau)


def test_masked_voxels_are_not_kept_with_alpha_zero():
    """alpha = 0 keeps every action with p > 0 -- not the masked (-inf) ones, which must not
    move the centre: A' = {0, 1, 2}, c = 1, D = 2 -> H = 0..2; voxel 1 holds all the mass."""
    logits = line(12, {0: 0.0, 1: -0.1, 2: -0.1})
    for alpha in (0.0, 1e-30):
        out = select_voxel(logits, "sparse", 1.5, search_size=2, alpha=alpha)
        assert out.index.tolist() == [0, 0, 1] and float(out.score) == pytest.approx(1.0)
    assert paper_algorithm2(logits, 1.5, "euclidean", D=2, alpha=0.0)[0] == 1


# ----------------------------------------------------------------------------------------
# Invariant: a box over the whole grid, alpha 0, top-k = |A| -> Algorithm 2 is Algorithm 1
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "seed, shape, distance, tau, rounded",
    [
        (0, (8, 8, 8), "euclidean", 2.5, False),
        (1, (9, 6, 7), "squared", 5.0, True),
        (2, (10, 10, 10), "euclidean", 4.0, True),
        (3, (5, 11, 4), "squared", 2.0, False),
    ],
)
def test_sparse_with_everything_kept_and_a_full_box_is_exact(seed, shape, distance, tau, rounded):
    logits = random_logits(shape, seed, scale=1.0 + seed, rounded=rounded)
    if seed == 2:
        logits[:, :3] = NEG  # masked voxels change nothing either
    n = logits.numel()
    full = dict(search_size=2 * max(shape) + 1, alpha=0.0, top_k=n)
    for center in ("mean", "trunc"):
        sparse = select_voxel(logits, "sparse", tau, distance, center=center, **full)
        exact = select_voxel(logits, "exact", tau, distance)
        assert sparse.index.tolist() == exact.index.tolist()
        assert float(sparse.score) == float(exact.score)


# ----------------------------------------------------------------------------------------
# Probabilities and scores against torch.softmax
# ----------------------------------------------------------------------------------------
def softmax_scores(logits, index, tau, distance, kept=None):
    """sum of torch.softmax (float64) over the voxels within tau of ``index`` (of ``kept``)."""
    shape = logits.shape
    p = torch.softmax(logits.double().reshape(-1), 0)
    coords = torch.tensor(voxels(shape), dtype=torch.float64)
    d2 = ((coords - index.double()) ** 2).sum(-1)
    near = d2 < tau if distance == "squared" else d2.sqrt() < tau
    if kept is not None:
        near &= kept
    return float(p[near].sum())


@pytest.mark.parametrize("seed", range(3))
def test_probabilities_and_scores_match_torch_softmax(seed):
    shape = (10, 9, 8)
    logits = random_logits(shape, seed, scale=[1.0, 4.0, 12.0][seed])
    logits[0, 0, : seed + 1] = NEG
    logits[1, 1, 1] = logits.max() - 80  # below probabilities()' e**-60 floor
    ref = torch.softmax(logits.double().reshape(-1), 0).reshape(shape)
    got = probabilities(logits)
    assert got.dtype == torch.float32 and float(got.sum()) == pytest.approx(1.0, abs=1e-6)
    assert torch.allclose(got.double(), ref, rtol=1e-5, atol=1e-25)
    tau, distance = [(2.0, "euclidean"), (5.0, "squared"), (3.5, "euclidean")][seed]
    for method in ("greedy", "exact"):
        out = select_voxel(logits, method, tau, distance)
        assert float(out.score) == pytest.approx(
            softmax_scores(logits, out.index, tau, distance), rel=1e-5
        )
    # sparse: the mass of the kept actions only (p > 1/|A|)
    out = select_voxel(logits, "sparse", tau, distance, search_size=6)
    kept = ref.reshape(-1) > 1.0 / logits.numel()
    assert float(out.score) == pytest.approx(
        softmax_scores(logits, out.index, tau, distance, kept), rel=1e-5
    )
    # the TensorDict module reports the same number
    from tensordict import TensorDict  # noqa: PLC0415

    td = TensorDict({"scaled_logits": {"translation": logits}}, batch_size=[])
    td = UncertaintyAwareSelector("exact", tau, distance, discrete_heads=())(td)
    exact = select_voxel(logits, "exact", tau, distance)
    assert float(td["neighbourhood_score"]) == pytest.approx(
        softmax_scores(logits, exact.index, tau, distance), rel=1e-5
    )


# ----------------------------------------------------------------------------------------
# The tau sweep on a synthetic logit cache
# ----------------------------------------------------------------------------------------
# One line of 16 voxels. Cluster A: 2, 3, 4 at logit 0 (p = a each); cluster B: 9, 11, 13 at
# logit 0.1 (b = 1.105 a). tau 1.5 (|d| <= 1): voxel 3 holds 3a, the most (10 and 12 hold 2b).
# tau 2.5 (|d| <= 2): voxel 11 holds 3b > 3a. tau 0.5 and greedy: voxel 9 (the first b).
# Sparse, D = 4: A' = all six, c = 7, H = 5..9 -> voxel 9 for either tau (or 8, tied with it).
LINE = {2: 0.0, 3: 0.0, 4: 0.0, 9: 0.1, 11: 0.1, 13: 0.1}
HIT_A, HIT_B = 3, 11  # targets: a keyframe of type A is hit by tau 1.5, type B by tau 2.5


def cache(types: str) -> torch.Tensor:
    logits = line(16, LINE).expand(len(types), 1, 1, 16).clone()
    target = torch.tensor([HIT_A if t == "A" else HIT_B for t in types])
    return logits, target


def sweep_cfg(tmp_path=None, **kw):
    over = ["taus=[0.5,1.5,2.5]", "search_sizes=[4]", "tolerance=0.5"]
    over += [f"{k}={v}" for k, v in kw.items()]
    if tmp_path is not None:
        over.append(f"out={tmp_path / 'selector.json'}")
    return load_config(SweepConfig, overrides=over)


def test_candidates_order():
    cfg = load_config(
        SweepConfig,
        overrides=["taus=[1.5,5]", "distances=[euclidean,squared]", "search_sizes=[10]"],
    )
    got = [(c["method"], c["tau"], c["distance"], c["search_size"]) for c in candidates(cfg)]
    assert got == [
        ("greedy", None, None, None),
        ("exact", 1.5, "euclidean", None),
        ("sparse", 1.5, "euclidean", 10.0),
        ("exact", 5.0, "euclidean", None),
        ("sparse", 5.0, "euclidean", 10.0),
        ("exact", 1.5, "squared", None),
        ("sparse", 1.5, "squared", 10.0),
        ("exact", 5.0, "squared", None),
        ("sparse", 5.0, "squared", 10.0),
    ]


def test_hits_on_the_synthetic_cache():
    cands = candidates(sweep_cfg())
    names = [(c["method"], c["tau"]) for c in cands]
    assert names == [
        ("greedy", None),
        ("exact", 0.5),
        ("sparse", 0.5),
        ("exact", 1.5),
        ("sparse", 1.5),
        ("exact", 2.5),
        ("sparse", 2.5),
    ]
    logits, target = cache("AB")
    got = [hits(logits, target, c, 0.5).tolist() for c in cands]
    assert got == [[0, 0], [0, 0], [0, 0], [1, 0], [0, 0], [0, 1], [0, 0]]
    # the tolerance is inclusive: greedy picks 9, 2 voxels from the target 11
    greedy = cands[0]
    assert hits(logits[1:], target[1:], greedy, 2.0).tolist() == [1.0]
    assert hits(logits[1:], target[1:], greedy, 1.999).tolist() == [0.0]


def test_choose_known_winner_ties_and_task_weights():
    cands = candidates(sweep_cfg())  # greedy, (exact, sparse) x tau 0.5, 1.5, 2.5
    # a known winner: tau 2.5 exact
    rates = {"t": [0.2, 0.2, 0.1, 0.5, 0.1, 0.75, 0.3]}
    assert choose(cands, rates)[0] == 5
    # greedy never wins, even when it is the best
    assert choose(cands, {"t": [0.9, 0.2, 0.1, 0.5, 0.1, 0.5, 0.3]})[0] == 3
    # a tie between tau 1.5 and 2.5 goes to the smaller tau; exact before sparse
    assert choose(cands, {"t": [0.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.5]})[0] == 3
    assert choose(cands, {"t": [0.0, 0.0, 0.0, 0.5, 0.5 + 1e-8, 0.5, 0.5]})[0] == 3
    assert choose(cands, {"t": [0.0, 0.0, 0.0, 0.4, 0.5, 0.5, 0.5]})[0] == 4
    # tasks weigh equally whatever their keyframe counts (choose only sees rates)
    best, mean = choose(
        cands,
        {"few": [0, 0, 0, 1.0, 0, 0.0, 0], "many": [0, 0, 0, 0.2, 0, 0.8, 0]},
    )
    assert best == 3 and mean[3] == pytest.approx(0.6) and mean[5] == pytest.approx(0.4)


def _fake_sweep_inputs(monkeypatch, per_task: dict[str, str]):
    """sweep() without a checkpoint or demos: ``per_task`` maps a task to its keyframe types,
    two keyframes per episode."""

    def fake_calibration_set(actor, root, task, split, episodes, batch):
        logits, target = cache(per_task[task])
        seeds = torch.arange(len(target)) // 2
        kf = {"episode_seed": seeds.reshape(-1, 1)}
        data = SimpleNamespace(logits={"translation": logits}, target={"translation": target})
        return kf, sorted(set(seeds.tolist())), data

    monkeypatch.setattr(sweep_mod, "load_actor", lambda path: (None, {"tasks": list(per_task)}))
    monkeypatch.setattr(sweep_mod, "calibration_set", fake_calibration_set)


def test_sweep_weighs_tasks_equally_and_picks_the_known_winner(monkeypatch, tmp_path):
    """few: AAAA (tau 1.5: 1.0, tau 2.5: 0.0); many: AA + 8 x B (0.2, 0.8). Equal weights:
    tau 1.5 0.6 > tau 2.5 0.4 (pooled over keyframes it would be 6/14 < 8/14)."""
    _fake_sweep_inputs(monkeypatch, {"few": "AAAA", "many": "AABBBBBBBB"})
    result = sweep_mod.sweep(sweep_cfg(tmp_path, folds=2, calibrated="false"))
    assert result["chosen"] == {"tau": 1.5, "distance": "euclidean", "selection": "exact"}
    assert result["best_hit_rate"] == pytest.approx(0.6)
    assert result["greedy_hit_rate"] == 0.0
    rows = {(r["method"], r["tau"]): r for r in result["candidates"]}
    assert rows["exact", 2.5]["per_task"] == {"few": 0.0, "many": 0.8}
    assert rows["exact", 2.5]["hit_rate"] == pytest.approx(0.4)
    assert rows["sparse", 1.5]["hit_rate"] == 0.0
    assert (tmp_path / "selector.json").is_file()


def test_sweep_tie_goes_to_the_smaller_tau(monkeypatch, tmp_path):
    _fake_sweep_inputs(monkeypatch, {"t1": "ABAB", "t2": "BBAA"})
    result = sweep_mod.sweep(sweep_cfg(tmp_path, folds=2, calibrated="false"))
    rows = {(r["method"], r["tau"]): r["hit_rate"] for r in result["candidates"]}
    assert rows["exact", 1.5] == rows["exact", 2.5] == 0.5
    assert result["chosen"]["tau"] == 1.5
