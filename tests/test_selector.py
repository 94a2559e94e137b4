"""UncertaintyAwareSelector: every method against brute-force transcriptions of the paper."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from uatorchrl.modules import selector as sel
from uatorchrl.modules.selector import (
    UncertaintyAwareSelector,
    neighbourhood_offsets,
    probabilities,
    quantise,
    select_voxel,
)


# ----------------------------------------------------------------------------------------
# Independent references
# ----------------------------------------------------------------------------------------
def near(a: tuple[int, ...], b: tuple[int, ...], tau: float, distance: str) -> bool:
    """The paper's neighbourhood test, written out for two voxel indices."""
    d2 = sum((x - y) ** 2 for x, y in zip(a, b))
    return math.sqrt(d2) < tau if distance == "euclidean" else d2 < tau


def tie_break(scores: dict[int, float], greedy: int) -> int:
    best = max(scores.values())
    winners = [i for i, v in scores.items() if v == best]
    return greedy if greedy in winners else min(winners)


def brute_force_algorithm1(logits: torch.Tensor, tau: float, distance: str) -> tuple[int, float]:
    """Algorithm 1 over every pair of voxels: argmax_a sum_a' q(a') 1(d(a, a') < tau).

    Sums the quantised probabilities as Python integers (exact in any order).
    """
    shape = tuple(logits.shape)
    q = [int(v) for v in quantise(probabilities(logits)).reshape(-1).tolist()]
    coords = list(itertools.product(*(range(v) for v in shape)))
    scores = {}
    for ia, a in enumerate(coords):
        scores[ia] = sum(q[ib] for ib, b in enumerate(coords) if near(a, b, tau, distance))
    greedy = int(torch.argmax(logits.reshape(-1)))
    chosen = tie_break(scores, greedy)
    return chosen, scores[chosen]


def conv_reference(logits: torch.Tensor, tau: float, distance: str) -> torch.Tensor:
    """All scores by float64 conv3d of the quantised probabilities (integers < 2**53: exact)."""
    offsets = [
        (i, j, k)
        for i, j, k in itertools.product(range(-12, 13), repeat=3)
        if near((i, j, k), (0, 0, 0), tau, distance)
    ]
    r = max(max(abs(c) for c in o) for o in offsets)
    kernel = torch.zeros(2 * r + 1, 2 * r + 1, 2 * r + 1, dtype=torch.float64)
    for i, j, k in offsets:
        kernel[i + r, j + r, k + r] = 1.0
    q = quantise(probabilities(logits))
    return F.conv3d(q[None, None], kernel[None, None], padding=r)[0, 0]


def transcription_algorithm2(logits, tau, distance, D, step=1, alpha=None, top_k=4000):
    """The appendix's Algorithm 2, line by line, with Python loops."""
    shape = tuple(logits.shape)
    p = probabilities(logits).reshape(-1)
    q = quantise(p)
    alpha = 1.0 / p.numel() if alpha is None else alpha
    kept = [i for i in range(p.numel()) if p[i] > alpha]  # A' = {a : p_a > alpha}
    if len(kept) > top_k:  # keep the k highest scores (ties: smaller index first)
        kept = sorted(sorted(kept, key=lambda i: (-float(p[i]), i))[:top_k])
    greedy = int(torch.argmax(logits.reshape(-1)))
    if not kept:
        return greedy
    unravel = lambda f: (f // (shape[1] * shape[2]), (f // shape[2]) % shape[1], f % shape[2])  # noqa: E731
    pts = [unravel(i) for i in kept]
    c = [sum(pt[ax] for pt in pts) / len(pts) for ax in range(3)]  # c = mean(a' in A')
    ranges = []
    for ax in range(3):  # H = [c - D/2, c + D/2]^3 ∩ A, sampled every `step`
        lo = max(0, math.ceil(c[ax] - D / 2))
        hi = min(shape[ax] - 1, math.floor(c[ax] + D / 2))
        ranges.append(range(lo, hi + 1, step))
    scores = {}
    for a in itertools.product(*ranges):
        flat = (a[0] * shape[1] + a[1]) * shape[2] + a[2]
        scores[flat] = sum(int(q[i]) for i, b in zip(kept, pts) if near(a, b, tau, distance))
    return tie_break(scores, greedy)


def blobs(shape, centres, sigmas, amps, noise=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    axes = [torch.arange(v, dtype=torch.float64) for v in shape]
    coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    x = torch.randn(shape, generator=g, dtype=torch.float64) * noise
    for c, s, a in zip(centres, sigmas, amps):
        x = x + a * torch.exp(
            -((coords - torch.tensor(c, dtype=torch.float64)) ** 2).sum(-1) / (2 * s * s)
        )
    return x.float()


def flat_of(index: torch.Tensor, shape) -> int:
    i, j, k = index.tolist()
    return (i * shape[1] + j) * shape[2] + k


# ----------------------------------------------------------------------------------------
# Exact mode == brute force
# ----------------------------------------------------------------------------------------
grids = st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6))


@settings(max_examples=60, deadline=None)
@given(
    shape=grids,
    seed=st.integers(0, 2**16),
    scale=st.sampled_from([0.0, 0.3, 1.0, 4.0]),
    rounded=st.booleans(),
    tau=st.floats(0.5, 4.5),
    distance=st.sampled_from(["squared", "euclidean"]),
)
def test_exact_equals_brute_force_on_small_grids(shape, seed, scale, rounded, tau, distance):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(shape, generator=g) * scale
    if rounded:  # integer logits: many exact ties in probability
        logits = logits.round()
    out = select_voxel(logits, "exact", tau, distance)
    chosen, score = brute_force_algorithm1(logits, tau, distance)
    assert flat_of(out.index, shape) == chosen
    assert float(out.score) == pytest.approx(score / 2.0**50, rel=1e-6, abs=1e-30)


@pytest.mark.parametrize("distance", ["squared", "euclidean"])
@pytest.mark.parametrize("seed", range(6))
def test_exact_equals_dense_reference_on_larger_grids(seed, distance, monkeypatch):
    """Blob mixtures on up to 40^3 grids: the bounded block search must find the dense argmax."""
    g = torch.Generator().manual_seed(seed)
    shape = tuple(int(v) for v in torch.randint(22, 41, (3,), generator=g))
    n = 1 + seed % 3
    centres = [(torch.rand(3, generator=g) * torch.tensor(shape)).tolist() for _ in range(n)]
    logits = blobs(
        shape,
        centres,
        [1.0 + 2 * (i + seed % 2) for i in range(n)],
        [12.0, 11.5, 11.0][:n],
        0.7,
        seed,
    )
    logits = logits / (1.0 + seed % 4)
    tau = [2.5, 4.0, 5.0][seed % 3]
    tau = tau * tau if distance == "squared" else tau
    ref = conv_reference(logits, tau, distance).reshape(-1)
    out = select_voxel(logits, "exact", tau, distance)
    flat = flat_of(out.index, shape)
    assert ref[flat] == ref.max()
    winners = (ref == ref.max()).nonzero().squeeze(-1).tolist()
    greedy = int(logits.reshape(-1).argmax())
    assert flat == (greedy if greedy in winners else min(winners))


def test_block_search_avoids_the_dense_path_on_peaked_grids(monkeypatch):
    def no_dense(*args, **kwargs):
        raise AssertionError("dense path used")

    monkeypatch.setattr(sel, "_dense_ball_sums", no_dense)
    logits = blobs((48, 48, 48), [(10, 20, 30), (30, 30, 12)], [1.5, 3.0], [15.0, 13.0], 1.0)
    out = select_voxel(logits, "exact", 5.0)
    ref = conv_reference(logits, 5.0, "euclidean").reshape(-1)
    assert ref[flat_of(out.index, (48, 48, 48))] == ref.max()


def test_dense_path_on_a_uniform_grid():
    """Nearly uniform grids fall back to the dense kernel; interior voxels tie, so the
    smallest-index interior maximiser wins (the greedy corner voxel scores less)."""
    shape = (20, 20, 20)
    logits = torch.zeros(shape)
    out = select_voxel(logits, "exact", 2.5)
    ref = conv_reference(logits, 2.5, "euclidean").reshape(-1)
    winners = (ref == ref.max()).nonzero().squeeze(-1)
    assert flat_of(out.index, shape) == int(winners.min())
    assert out.index.tolist() == [2, 2, 2]


def test_near_tie_is_resolved_exactly():
    """Two identical blobs, one raised by a relative 1e-9 in probability: the heavier wins."""
    shape = (30, 30, 30)
    base = blobs(shape, [(8, 8, 8), (21, 21, 21)], [2.0, 2.0], [10.0, 10.0])
    for heavier, centre in (("first", (8, 8, 8)), ("second", (21, 21, 21))):
        logits = base.double().clone()
        sl = tuple(slice(c - 2, c + 3) for c in centre)
        logits[sl] += 2e-9  # ~1e-9 more mass around that centre
        out = select_voxel(logits, "exact", 3.0)
        ref = conv_reference(logits, 3.0, "euclidean").reshape(-1)
        assert ref[flat_of(out.index, shape)] == ref.max(), heavier
        assert max(abs(a - b) for a, b in zip(out.index.tolist(), centre)) <= 1, heavier


def test_exact_ties_go_to_the_greedy_voxel_then_smallest_index():
    # Two single voxels of equal probability: both tie; the greedy (first) one wins.
    logits = torch.full((9, 9, 9), -30.0)
    logits[1, 1, 1] = 0.0
    logits[7, 7, 7] = 0.0
    out = select_voxel(logits, "exact", 1.5)
    assert out.index.tolist() == [1, 1, 1] == out.greedy_index.tolist()
    # A sharp peak beside a symmetric ridge: the ridge's two middle voxels tie above the peak.
    logits = torch.full((3, 3, 8), -30.0)
    logits[0, 0, 0] = 0.0  # greedy, alone
    logits[1, 1, 3:5] = -0.2  # two voxels, each holds the other in its neighbourhood
    out = select_voxel(logits, "exact", 1.5)
    assert out.greedy_index.tolist() == [0, 0, 0]
    assert out.index.tolist() == [1, 1, 3]  # smaller flat index of the tied pair


# ----------------------------------------------------------------------------------------
# Neighbourhood definition: strict boundary, both distances
# ----------------------------------------------------------------------------------------
def test_tau_on_the_boundary_is_excluded():
    # squared: ||d||^2 < 4 excludes (2,0,0) and keeps (1,1,1) (=3)
    sq = {tuple(o) for o in neighbourhood_offsets(4.0, "squared").tolist()}
    assert (2, 0, 0) not in sq and (1, 1, 1) in sq and len(sq) == 1 + 6 + 12 + 8
    # euclidean: ||d|| < 2 is the same set; just above 2 adds the 6 axis voxels at distance 2
    eu = {tuple(o) for o in neighbourhood_offsets(2.0, "euclidean").tolist()}
    assert eu == sq
    assert len(neighbourhood_offsets(2.0 + 1e-9, "euclidean")) == len(eu) + 6
    # sqrt(2) exactly: edges (1,1,0) have distance sqrt(2), not < sqrt(2)
    assert len(neighbourhood_offsets(math.sqrt(2), "euclidean")) == 7


def test_boundary_changes_the_choice():
    """A mass 2 voxels away counts for tau=2+eps but not for tau=2 (strict <)."""
    logits = torch.full((1, 1, 10), -40.0)
    logits[0, 0, 0] = 0.0  # greedy, p ~ 1 / 2.8
    logits[0, 0, 5] = -0.1  # p ~ 0.9 / 2.8 each, 2 voxels either side of index 7
    logits[0, 0, 9] = -0.1
    # tau = 2: neighbours are 1 voxel away only; no voxel beats the greedy one
    assert select_voxel(logits, "exact", 2.0).index.tolist() == [0, 0, 0]
    # just above 2: voxel 7 holds both masses
    assert select_voxel(logits, "exact", 2.0 + 1e-9).index.tolist() == [0, 0, 7]
    assert select_voxel(logits, "exact", 4.0, "squared").index.tolist() == [0, 0, 0]
    assert select_voxel(logits, "exact", 4.0 + 1e-9, "squared").index.tolist() == [0, 0, 7]


def test_squared_tau_squared_equals_euclidean_tau():
    logits = blobs((16, 16, 16), [(4, 4, 4), (11, 10, 9)], [1.0, 2.5], [9.0, 8.0], 0.5)
    for tau in (1.5, 3.0, 5.0):
        a = select_voxel(logits, "exact", tau, "euclidean")
        b = select_voxel(logits, "exact", tau * tau + 1e-9, "squared")
        assert a.index.tolist() == b.index.tolist()


# ----------------------------------------------------------------------------------------
# Batching, greedy, sparse
# ----------------------------------------------------------------------------------------
def test_batched_equals_one_by_one():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 3, 10, 10, 10, generator=g) * 2
    for method in ("greedy", "exact", "sparse"):
        out = select_voxel(logits, method, 2.0)
        assert out.index.shape == (2, 3, 3) and out.score.shape == (2, 3)
        for b, c in itertools.product(range(2), range(3)):
            one = select_voxel(logits[b, c], method, 2.0)
            assert torch.equal(out.index[b, c], one.index)
            assert out.score[b, c] == one.score


def test_greedy_is_argmax():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(5, 12, 11, 10, generator=g)
    out = select_voxel(logits, "greedy")
    flat = logits.reshape(5, -1).argmax(-1)
    expect = torch.stack([flat // 110, (flat // 10) % 11, flat % 10], -1)
    assert torch.equal(out.index, expect) and torch.equal(out.greedy_index, expect)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    shape=st.tuples(st.integers(3, 9), st.integers(3, 9), st.integers(3, 9)),
    D=st.sampled_from([1, 2, 3.5, 6, 20]),
    step=st.sampled_from([1, 2]),
    top_k=st.sampled_from([3, 50, 4000]),
    tau=st.floats(0.8, 3.5),
    distance=st.sampled_from(["squared", "euclidean"]),
    scale=st.sampled_from([0.5, 2.0, 5.0]),
)
def test_sparse_equals_transcription_of_algorithm2(
    seed, shape, D, step, top_k, tau, distance, scale
):
    g = torch.Generator().manual_seed(seed)
    logits = (torch.randn(shape, generator=g) * scale).round() / 2  # ties in p and in scores
    out = select_voxel(
        logits, "sparse", tau, distance, search_size=D, search_step=step, top_k=top_k
    )
    assert flat_of(out.index, shape) == transcription_algorithm2(
        logits, tau, distance, D, step, top_k=top_k
    )


def test_sparse_with_nothing_above_alpha_is_greedy():
    logits = torch.zeros(4, 4, 4)  # p = 1/|A| everywhere: nothing is > alpha
    out = select_voxel(logits, "sparse", 2.0)
    assert out.index.tolist() == [0, 0, 0] and float(out.score) == 0.0


def test_strategies_differ_on_a_multimodal_distribution():
    """A sharp, narrow peak (greedy) vs a broad blob with more mass (uncertainty-aware)."""
    logits = blobs((40, 40, 40), [(8, 8, 8), (28, 26, 24)], [0.6, 3.0], [11.5, 10.0], 0.3)
    greedy = select_voxel(logits, "greedy", 4.0).index
    exact = select_voxel(logits, "exact", 4.0).index
    assert greedy.tolist() == [8, 8, 8]
    assert (exact - torch.tensor([28, 26, 24])).abs().max() <= 1
    # calibration flattens the distribution: with T > 1 the broad blob wins by more
    scaled = select_voxel(logits / 3.0, "exact", 4.0).index
    assert (scaled - torch.tensor([28, 26, 24])).abs().max() <= 1


# ----------------------------------------------------------------------------------------
# The TensorDict module
# ----------------------------------------------------------------------------------------
def _td(batch=(2,), V=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "scaled_logits": {
                "translation": torch.randn(*batch, V, V, V, generator=g),
                "rotation": torch.randn(*batch, 3, 72, generator=g),
                "gripper": torch.randn(*batch, 2, generator=g),
                "collision": torch.randn(*batch, 2, generator=g),
            }
        },
        batch_size=list(batch),
    )


def test_module_keys_and_argmax_heads():
    td = _td()
    module = UncertaintyAwareSelector(method="exact", tau=2.0, grid_size=8)
    assert module.in_keys[0] == ("scaled_logits", "translation")
    out = module(td.clone())
    expect = select_voxel(td["scaled_logits", "translation"], "exact", 2.0)
    assert torch.equal(out["action_index", "translation"], expect.index)
    assert torch.equal(out["action_index", "greedy_translation"], expect.greedy_index)
    assert torch.equal(out["neighbourhood_score"], expect.score)
    assert torch.equal(out["action_index", "rotation"], td["scaled_logits", "rotation"].argmax(-1))
    assert torch.equal(out["action_index", "gripper"], td["scaled_logits", "gripper"].argmax(-1))
    assert torch.equal(
        out["action_index", "collision"], td["scaled_logits", "collision"].argmax(-1)
    )
    for key in module.out_keys:
        assert key in out.keys(include_nested=True)


def test_module_unbatched_and_in_a_sequential():
    td = _td(batch=())
    seq = TensorDictSequential(UncertaintyAwareSelector(method="sparse", tau=2.0))
    out = seq(td)
    assert out["action_index", "translation"].shape == (3,)
    assert out["action_index", "rotation"].shape == (3,)
    assert out["action_index", "gripper"].shape == ()


def test_module_custom_logits_key():
    td = TensorDict({"logits": {"translation": torch.randn(6, 6, 6)}}, batch_size=[])
    out = UncertaintyAwareSelector(tau=1.5, logits_key="logits", discrete_heads=())(td)
    assert out["action_index", "translation"].shape == (3,)


# ----------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, logits, match",
    [
        ({}, torch.zeros(8, 8), "voxel grid"),
        ({"tau": 0.0}, torch.zeros(4, 4, 4), "tau must be"),
        ({"tau": -1.0}, torch.zeros(4, 4, 4), "tau must be"),
        ({"tau": float("nan")}, torch.zeros(4, 4, 4), "tau must be"),
        (
            {"method": "sparse", "search_size": 0.5},
            torch.zeros(4, 4, 4),
            "search_size D must be >= 1",
        ),
        ({"method": "sparse", "search_step": 0}, torch.zeros(4, 4, 4), "search_step"),
        ({"method": "sparse", "top_k": 0}, torch.zeros(4, 4, 4), "top_k"),
        ({"method": "argmax"}, torch.zeros(4, 4, 4), "method must be"),
        ({"distance": "manhattan"}, torch.zeros(4, 4, 4), "distance must be"),
        ({}, torch.full((4, 4, 4), float("nan")), "NaN"),
        ({}, torch.zeros(4, 4, 4).index_fill_(0, torch.tensor([1]), float("inf")), r"\+inf"),
        ({}, torch.full((4, 4, 4), float("-inf")), "-inf everywhere"),
        ({}, torch.zeros(4, 4, 4, dtype=torch.long), "floating point"),
    ],
)
def test_errors(kwargs, logits, match):
    with pytest.raises(ValueError, match=match):
        select_voxel(logits, **kwargs)


def test_module_errors():
    with pytest.raises(ValueError, match="tau must be"):
        UncertaintyAwareSelector(tau=0)
    with pytest.raises(ValueError, match="search_size D must be >= 1"):
        UncertaintyAwareSelector(method="sparse", search_size=0)
    module = UncertaintyAwareSelector(grid_size=10)
    with pytest.raises(ValueError, match="does not match the selector's grid_size"):
        module(_td(V=8))
    td = TensorDict({"scaled_logits": {"translation": torch.zeros(2, 64)}}, batch_size=[2])
    with pytest.raises(ValueError, match="voxel grid"):
        UncertaintyAwareSelector(discrete_heads=())(td)


@pytest.mark.parametrize("distance, tau", [("euclidean", 3.2), ("squared", 7.0)])
def test_dense_scores_and_greedy_score_equal_the_conv_reference(distance, tau):
    logits = blobs((17, 13, 11), [(4, 5, 6), (12, 8, 3)], [1.5, 2.5], [8.0, 7.0], 0.5)
    ref = conv_reference(logits, tau, distance)
    assert torch.equal(sel.dense_scores(probabilities(logits), tau, distance), ref)
    out = select_voxel(logits, "greedy", tau, distance)
    flat = flat_of(out.greedy_index, logits.shape)
    assert float(out.score) == pytest.approx(float(ref.reshape(-1)[flat]) / 2.0**50, rel=1e-6)
