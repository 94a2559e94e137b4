"""The plausible-voxel selectors ("restricted", "region") and tau / D in centimetres.

Every result is checked against an independent brute-force reference written as plain Python
loops over voxels (probability ratios as ``exp(logit - max logit)``, scores as Python-integer
sums of the quantised probabilities, regions by flood fill), on small grids.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict

from uatorchrl.config import EvaluateConfig, SelectorConfig, load_config
from uatorchrl.modules import selector as sel
from uatorchrl.modules.selector import (
    UncertaintyAwareSelector,
    probabilities,
    quantise,
    select_voxel,
)

NEG = float("-inf")


# ----------------------------------------------------------------------------------------
# Independent references
# ----------------------------------------------------------------------------------------
def voxels(shape):
    return list(itertools.product(*(range(v) for v in shape)))


def flat(a, shape) -> int:
    return (a[0] * shape[1] + a[1]) * shape[2] + a[2]


def first_argmax(values: list[float]) -> int:
    best = max(values)
    return next(i for i, v in enumerate(values) if v == best)


def ratio_ok(x: list[float], fraction: float) -> list[bool]:
    """p(a) >= fraction * max p, as exp(logit(a) - max logit) >= fraction (plain floats)."""
    top = max(x)
    return [(math.exp(v - top) if v != NEG else 0.0) >= fraction for v in x]


def ball(tau: float, distance: str) -> list[tuple[int, int, int]]:
    r = int(math.ceil(tau if distance == "euclidean" else math.sqrt(tau))) + 1
    out = []
    for d in itertools.product(range(-r, r + 1), repeat=3):
        d2 = d[0] ** 2 + d[1] ** 2 + d[2] ** 2
        if (math.sqrt(d2) < tau) if distance == "euclidean" else (d2 < tau):
            out.append(d)
    return out


def ref_restricted(
    logits: torch.Tensor, tau: float, distance: str, beta: float, level: bool = False
):
    """argmax of S over {a : p(a) >= beta max p} (``level``: and a_z = the greedy voxel's z);
    ties: greedy, then the smallest flat index."""
    shape = tuple(logits.shape)
    x = [float(v) for v in logits.reshape(-1).tolist()]
    q = [int(v) for v in quantise(probabilities(logits)).reshape(-1).tolist()]
    ok = ratio_ok(x, beta)
    offsets = ball(tau, distance)
    greedy_z = voxels(shape)[first_argmax(x)][2]
    scores = {}
    for a in voxels(shape):
        fa = flat(a, shape)
        if not ok[fa] or (level and a[2] != greedy_z):
            continue
        s = 0
        for d in offsets:
            b = (a[0] + d[0], a[1] + d[1], a[2] + d[2])
            if all(0 <= b[i] < shape[i] for i in range(3)):
                s += q[flat(b, shape)]
        scores[fa] = s
    greedy = first_argmax(x)
    best = max(scores.values())
    winners = sorted(f for f, v in scores.items() if v == best)
    chosen = greedy if greedy in winners else winners[0]
    return chosen, best / 2.0**50


def neighbour_steps(connectivity: int) -> list[tuple[int, int, int]]:
    """Offsets to the voxels sharing a face (6), also an edge (18), also a corner (26)."""
    changed = {6: 1, 18: 2, 26: 3}[connectivity]
    return [
        d for d in itertools.product((-1, 0, 1), repeat=3) if 0 < sum(c != 0 for c in d) <= changed
    ]


def ref_region(logits: torch.Tensor, threshold: float, connectivity: int):
    """Flood-fill the voxels with p >= threshold max p; heaviest region (ties: the greedy
    voxel's, then the one with the smallest first flat index); its first maximal logit."""
    shape = tuple(logits.shape)
    x = [float(v) for v in logits.reshape(-1).tolist()]
    q = [int(v) for v in quantise(probabilities(logits)).reshape(-1).tolist()]
    ok = ratio_ok(x, threshold)
    seen: set[int] = set()
    regions = []
    for a in voxels(shape):
        fa = flat(a, shape)
        if not ok[fa] or fa in seen:
            continue
        members, stack = [], [a]
        seen.add(fa)
        while stack:
            c = stack.pop()
            members.append(flat(c, shape))
            for d in neighbour_steps(connectivity):
                b = (c[0] + d[0], c[1] + d[1], c[2] + d[2])
                if all(0 <= b[i] < shape[i] for i in range(3)):
                    fb = flat(b, shape)
                    if ok[fb] and fb not in seen:
                        seen.add(fb)
                        stack.append(b)
        regions.append(sorted(members))
    masses = [sum(q[f] for f in r) for r in regions]
    greedy = first_argmax(x)
    tied = [r for r, m in zip(regions, masses) if m == max(masses)]
    with_greedy = [r for r in tied if greedy in r]
    region = with_greedy[0] if with_greedy else min(tied, key=lambda r: r[0])
    top = max(x[f] for f in region)
    chosen = next(f for f in region if x[f] == top)
    return chosen, max(masses) / 2.0**50


def fidx(index: torch.Tensor, shape) -> int:
    return flat(tuple(index.tolist()), shape)


def random_logits(shape, seed, scale=2.0, rounded=False, masked=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g) * scale
    if rounded:  # ties in p, in scores and in region masses
        x = (x * 2).round() / 2
    if masked:
        x[0] = NEG
    return x


def blobs(shape, centres, sigmas, amps, noise=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    axes = [torch.arange(v, dtype=torch.float64) for v in shape]
    coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    x = torch.randn(shape, generator=g, dtype=torch.float64) * noise
    for c, s, a in zip(centres, sigmas, amps):
        d2 = ((coords - torch.tensor(c, dtype=torch.float64)) ** 2).sum(-1)
        x = x + a * torch.exp(-d2 / (2 * s * s))
    return x.float()


SHAPES = [(9, 9, 9), (7, 8, 9), (1, 4, 11)]


# ----------------------------------------------------------------------------------------
# "restricted" == brute force
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "shape, seed, distance, tau, beta, rounded",
    [
        ((9, 9, 9), 0, "euclidean", 2.5, 0.3, False),
        ((9, 9, 9), 1, "squared", 6.0, 0.05, True),
        ((7, 8, 9), 2, "euclidean", 3.2, 0.7, False),
        ((7, 8, 9), 3, "squared", 10.0, 0.3, True),
        ((1, 4, 11), 4, "euclidean", 1.5, 0.01, False),
        ((1, 4, 11), 5, "squared", 4.0, 0.5, True),
        ((7, 8, 9), 6, "euclidean", 5.0, 0.0, True),
        ((9, 9, 9), 7, "euclidean", 2.0, 1.0, False),
    ],
)
def test_restricted_equals_brute_force(shape, seed, distance, tau, beta, rounded):
    logits = random_logits(shape, seed, scale=[0.7, 2.0][seed % 2], rounded=rounded)
    out = select_voxel(logits, "restricted", tau, distance, beta=beta)
    chosen, score = ref_restricted(logits, tau, distance, beta)
    assert fidx(out.index, shape) == chosen
    assert float(out.score) == pytest.approx(score, rel=1e-6)
    assert fidx(out.greedy_index, shape) == first_argmax(logits.reshape(-1).tolist())


@pytest.mark.parametrize("path", ["gather", "dense"])
@pytest.mark.parametrize("beta", [0.0, 0.2, 0.6])
def test_restricted_both_scoring_paths(path, beta, monkeypatch):
    """Force each of the two scoring strategies (gather per candidate / dense box)."""
    monkeypatch.setattr(sel, "_GATHER_COST_NS", 0 if path == "gather" else 10**12)
    shape = (7, 8, 9)
    logits = random_logits(shape, 11, scale=1.5, rounded=True, masked=True)
    for distance, tau in (("euclidean", 2.5), ("squared", 5.0)):
        out = select_voxel(logits, "restricted", tau, distance, beta=beta)
        chosen, score = ref_restricted(logits, tau, distance, beta)
        assert fidx(out.index, shape) == chosen, (distance, tau)
        assert float(out.score) == pytest.approx(score, rel=1e-6)


# ----------------------------------------------------------------------------------------
# "level" == brute force: "restricted" at the greedy voxel's height
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "shape, seed, distance, tau, beta, rounded",
    [
        ((9, 9, 9), 20, "euclidean", 2.5, 0.0, False),
        ((9, 9, 9), 21, "squared", 6.0, 0.05, True),
        ((7, 8, 9), 22, "euclidean", 5.0, 0.0, True),
        ((7, 8, 9), 23, "euclidean", 3.2, 0.3, False),
        ((1, 4, 11), 24, "euclidean", 1.5, 0.0, False),
    ],
)
@pytest.mark.parametrize("path", ["gather", "dense"])
def test_level_equals_brute_force(shape, seed, distance, tau, beta, rounded, path, monkeypatch):
    monkeypatch.setattr(sel, "_GATHER_COST_NS", 0 if path == "gather" else 10**12)
    logits = random_logits(shape, seed, scale=[0.7, 2.0][seed % 2], rounded=rounded)
    out = select_voxel(logits, "level", tau, distance, beta=beta)
    chosen, score = ref_restricted(logits, tau, distance, beta, level=True)
    assert fidx(out.index, shape) == chosen
    assert float(out.score) == pytest.approx(score, rel=1e-6)
    assert int(out.index[2]) == int(out.greedy_index[2])


def test_level_moves_sideways_where_the_ball_moves_up():
    """Mass above and beside the peak: the exact ball climbs onto it, "level" only slides."""
    shape = (9, 9, 9)
    logits = blobs(shape, [(4, 4, 2), (4, 4, 6), (4, 6, 2)], [0.6, 1.5, 1.0], [6.0, 4.5, 4.0])
    greedy = select_voxel(logits, "greedy").index.tolist()
    exact = select_voxel(logits, "exact", 3.0).index.tolist()
    level = select_voxel(logits, "level", 3.0, beta=0.0).index.tolist()
    assert greedy == [4, 4, 2]
    assert exact[2] > greedy[2]  # the ball moves the voxel up ...
    assert level[2] == greedy[2] and level != greedy  # ... level moves it sideways only
    assert (
        fidx(torch.tensor(level), shape) == ref_restricted(logits, 3.0, "euclidean", 0.0, True)[0]
    )


def test_restricted_threshold_is_inclusive():
    """A voxel with p exactly beta * max p is a candidate (logit -1 and beta = e**-1)."""
    logits = torch.full((1, 1, 9), NEG)
    logits[0, 0, 0] = 0.0  # greedy, alone: S = 1 (unnormalised)
    logits[0, 0, 4] = -1.0  # exactly beta * max p; with tau 1.5 it holds ...
    logits[0, 0, [3, 5]] = -1.1  # ... these two below the threshold: S = e^-1 + 2 e^-1.1 > 1
    beta = math.exp(-1.0)
    assert math.log(beta) == -1.0
    out = select_voxel(logits, "restricted", 1.5, beta=beta)
    assert out.index.tolist() == [0, 0, 4]
    assert fidx(out.index, (1, 1, 9)) == ref_restricted(logits, 1.5, "euclidean", beta)[0]
    # just above the threshold only the greedy voxel is left
    out = select_voxel(logits, "restricted", 1.5, beta=beta * (1 + 1e-9))
    assert out.index.tolist() == [0, 0, 0]


def test_restricted_ties_go_to_the_greedy_voxel_then_smallest_index():
    logits = torch.full((1, 1, 9), NEG)
    logits[0, 0, 2] = -0.5
    logits[0, 0, 3] = 0.0  # greedy; with tau 1.5 voxels 2 and 3 both hold {2, 3}
    out = select_voxel(logits, "restricted", 1.5, beta=0.3)
    assert out.index.tolist() == [0, 0, 3] == out.greedy_index.tolist()
    assert ref_restricted(logits, 1.5, "euclidean", 0.3)[0] == 3
    # without the greedy voxel among the maximisers: the smaller index (4 and 5 tie)
    logits = torch.full((1, 1, 9), NEG)
    logits[0, 0, 0] = 0.0
    logits[0, 0, [4, 5]] = -0.2
    assert select_voxel(logits, "restricted", 1.5, beta=0.3).index.tolist() == [0, 0, 4]


# ----------------------------------------------------------------------------------------
# Invariants: beta = 0 is "exact", beta = 1 is "greedy" (up to ties in the maximal logit)
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_beta_zero_is_exact(seed):
    shape = [(9, 9, 9), (7, 8, 9), (12, 10, 11), (20, 20, 20)][seed]
    if seed < 3:
        logits = random_logits(shape, seed, scale=1.0 + seed, rounded=seed == 1, masked=seed == 2)
    else:
        logits = blobs(shape, [(5, 5, 5), (14, 13, 12)], [1.0, 2.5], [9.0, 8.0], 0.5, seed)
    for distance, tau in (("euclidean", 2.5), ("squared", 10.0), ("euclidean", 5.0)):
        r = select_voxel(logits, "restricted", tau, distance, beta=0.0)
        e = select_voxel(logits, "exact", tau, distance)
        assert r.index.tolist() == e.index.tolist(), (distance, tau)
        assert float(r.score) == float(e.score)


@pytest.mark.parametrize("seed", range(4))
def test_beta_one_is_greedy(seed):
    shape = SHAPES[seed % 3]
    logits = random_logits(shape, 100 + seed, scale=3.0)  # continuous: one maximal logit
    for distance, tau in (("euclidean", 3.0), ("squared", 4.0)):
        r = select_voxel(logits, "restricted", tau, distance, beta=1.0)
        g = select_voxel(logits, "greedy", tau, distance)
        assert r.index.tolist() == g.index.tolist() == r.greedy_index.tolist()
        assert float(r.score) == float(g.score)


def test_beta_one_with_a_tied_maximal_logit():
    """Two voxels share the maximal logit: beta = 1 keeps both and takes the one with the
    heavier ball (the documented exception to 'beta = 1 is greedy')."""
    logits = torch.full((1, 1, 12), -30.0)
    logits[0, 0, 1] = 0.0  # greedy (first in C order), alone
    logits[0, 0, 8] = 0.0  # as probable, with a neighbour
    logits[0, 0, 9] = -1.0
    out = select_voxel(logits, "restricted", 1.5, beta=1.0)
    assert out.greedy_index.tolist() == [0, 0, 1] and out.index.tolist() == [0, 0, 8]


# ----------------------------------------------------------------------------------------
# "region" == brute force
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "shape, seed, threshold, rounded",
    [
        ((9, 9, 9), 0, 0.05, False),
        ((9, 9, 9), 1, 0.2, True),
        ((7, 8, 9), 2, 0.05, True),
        ((7, 8, 9), 3, 0.5, False),
        ((1, 4, 11), 4, 0.1, True),
        ((7, 8, 9), 5, 0.0, False),
        ((9, 9, 9), 6, 1.0, True),
        ((9, 9, 9), 7, 0.02, False),
    ],
)
@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_region_equals_brute_force(shape, seed, threshold, rounded, connectivity):
    logits = random_logits(shape, seed, scale=2.5, rounded=rounded, masked=seed == 5)
    out = select_voxel(logits, "region", region_threshold=threshold, connectivity=connectivity)
    chosen, mass = ref_region(logits, threshold, connectivity)
    assert fidx(out.index, shape) == chosen
    assert float(out.score) == pytest.approx(mass, rel=1e-6)


def test_region_six_versus_twenty_six_connectivity():
    """Blobs that touch only at a corner (or an edge) are one region only with 26 (18)."""
    logits = torch.full((7, 7, 7), -20.0)
    logits[2, 2, 2] = 0.0  # A: the greedy voxel, mass 1 (unnormalised)
    logits[3, 3, 3] = -0.5  # B: corner-adjacent to A; two voxels, mass 2 e^-0.5 = 1.21
    logits[3, 3, 4] = -0.5
    pick = lambda c: select_voxel(logits, "region", connectivity=c).index.tolist()  # noqa: E731
    assert pick(6) == [3, 3, 3]  # separate: B is heavier, its first voxel (tied logits)
    assert pick(18) == [3, 3, 3]  # a corner is not an edge
    assert pick(26) == [2, 2, 2]  # one region, holding the greedy voxel
    for c in (6, 18, 26):
        assert flat(pick(c), (7, 7, 7)) == ref_region(logits, 0.05, c)[0]
    # edge contact: joined by 18 and 26, not by 6
    logits = torch.full((7, 7, 7), -20.0)
    logits[2, 2, 2] = 0.0
    logits[3, 3, 2] = -0.5  # differs from A in two coordinates: shares an edge
    logits[3, 3, 1] = -0.5
    pick = lambda c: select_voxel(logits, "region", connectivity=c).index.tolist()  # noqa: E731
    assert pick(6) == [3, 3, 1] and pick(18) == [2, 2, 2] and pick(26) == [2, 2, 2]


def test_region_is_chosen_by_mass_not_size():
    """A single voxel holding most of the mass beats a larger but lighter region."""
    logits = torch.full((9, 9, 9), -30.0)
    logits[7, 7, 7] = 0.0  # one voxel, p ~ 0.5
    logits[1, 1, 1:5] = -1.5  # four face-connected voxels: 4 e^-1.5 = 0.89 < 1 in all
    logits[1, 1, 2] = -1.49  # the line's most probable voxel
    out = select_voxel(logits, "region", region_threshold=0.05)
    assert out.index.tolist() == [7, 7, 7]
    logits[1, 1, 1:5] += 0.2  # now the line holds more: 4 e^-1.3 = 1.09 > 1
    out = select_voxel(logits, "region", region_threshold=0.05)
    assert out.index.tolist() == [1, 1, 2] and out.greedy_index.tolist() == [7, 7, 7]
    assert fidx(out.index, (9, 9, 9)) == ref_region(logits, 0.05, 6)[0]


def test_region_ties():
    """Equal masses: the greedy voxel's region; without it, the first region in C order."""
    logits = torch.full((1, 1, 12), -30.0)
    logits[0, 0, 1] = 0.0
    logits[0, 0, 7] = 0.0  # two single-voxel regions of equal mass; greedy is 1
    assert select_voxel(logits, "region").index.tolist() == [0, 0, 1]
    # greedy voxel alone (mass 1) vs two regions of mass 2 e^-0.5 each, at 4-5 and 8-9
    logits = torch.full((1, 1, 12), -30.0)
    logits[0, 0, 1] = 0.0
    logits[0, 0, [4, 5, 8, 9]] = -0.5
    logits[0, 0, 9] = -0.5 + 1e-3  # region 8-9 holds slightly more mass
    out = select_voxel(logits, "region")
    assert out.index.tolist() == [0, 0, 9]
    logits[0, 0, 9] = -0.5  # exact tie of 4-5 and 8-9: the first region, its first voxel
    assert select_voxel(logits, "region").index.tolist() == [0, 0, 4]
    assert ref_region(logits, 0.05, 6)[0] == 4
    # a tie between the greedy voxel's region and one that starts earlier in C order: the
    # greedy voxel's. Regions {(0,0,0): -1, (1,0,0): 0} (flats 0, 8) and {(0,0,5): 0,
    # (0,0,6): -1} (flats 5, 6) hold the same mass; the greedy voxel is flat 5.
    logits = torch.full((3, 1, 8), -30.0)
    logits[0, 0, 0], logits[1, 0, 0] = -1.0, 0.0
    logits[0, 0, 5], logits[0, 0, 6] = 0.0, -1.0
    out = select_voxel(logits, "region")
    assert out.greedy_index.tolist() == [0, 0, 5] == out.index.tolist()
    assert ref_region(logits, 0.05, 6)[0] == 5


# ----------------------------------------------------------------------------------------
# Batching, and the bimodal case that motivates both methods
# ----------------------------------------------------------------------------------------
def test_batched_equals_brute_force_per_grid():
    shape = (7, 8, 9)
    logits = torch.stack(
        [random_logits(shape, s, scale=2.0, rounded=s % 2 == 0) for s in range(6)]
    ).reshape(2, 3, *shape)
    r = select_voxel(logits, "restricted", 2.5, beta=0.3)
    g = select_voxel(logits, "region", region_threshold=0.1, connectivity=26)
    assert r.index.shape == g.index.shape == (2, 3, 3)
    assert r.score.shape == g.score.shape == (2, 3)
    for b, c in itertools.product(range(2), range(3)):
        assert fidx(r.index[b, c], shape) == ref_restricted(logits[b, c], 2.5, "euclidean", 0.3)[0]
        assert fidx(g.index[b, c], shape) == ref_region(logits[b, c], 0.1, 26)[0]
        one = select_voxel(logits[b, c], "region", region_threshold=0.1, connectivity=26)
        assert torch.equal(one.index, g.index[b, c]) and one.score == g.score[b, c]


def test_bimodal_heatmap_large_tau_lands_between_modes():
    """Two equal Gaussian modes 10 voxels apart: Algorithm 1 with tau 8 executes the midpoint,
    where p is ~1e-5 of the peak; the new methods execute a mode's peak."""
    shape = (30, 20, 20)
    modes = [(10, 10, 10), (20, 10, 10)]
    logits = blobs(shape, modes, [1.5, 1.5], [12.0, 12.0]).double()
    logits += 1e-6 * torch.arange(logits.numel(), dtype=torch.float64).reshape(shape) / 1e4
    p = probabilities(logits)
    exact = select_voxel(logits, "exact", 8.0)
    assert abs(exact.index[0].item() - 15) <= 1  # between the modes
    assert float(p[tuple(exact.index.tolist())]) < 1e-3 * float(p.max())
    for out in (
        select_voxel(logits, "restricted", 8.0, beta=0.3),
        select_voxel(logits, "region", region_threshold=0.05),
        select_voxel(logits, "region", region_threshold=0.05, connectivity=26),
    ):
        idx = out.index.tolist()
        assert min(max(abs(a - b) for a, b in zip(idx, m)) for m in modes) <= 1
        assert float(p[tuple(idx)]) >= 0.3 * float(p.max())


# ----------------------------------------------------------------------------------------
# Centimetres
# ----------------------------------------------------------------------------------------
def corner_peaked(shape, seed):
    """Random logits whose greedy voxel is (0, 0, 0): the shell at squared norm 25 exists
    (e.g. (0, 3, 4)), so the greedy score tells tau = 5 from anything slightly larger."""
    x = random_logits(shape, seed, scale=0.5)
    x[0, 0, 0] = 3.0
    return x


@pytest.mark.parametrize("method", ["greedy", "exact", "restricted"])
@pytest.mark.parametrize("distance", ["euclidean", "squared"])
def test_tau_cm_equals_voxel_tau(method, distance):
    shape = (7, 8, 9)
    logits = corner_peaked(shape, 3)
    tau_vox = 5.0 if distance == "euclidean" else 25.0
    ref = select_voxel(logits, method, tau_vox, distance)
    bigger = select_voxel(logits, method, tau_vox * (1 + 1e-9), distance)
    # float32 round-off either side of 1.46 (7.3 / 1.4599999 = 5.0000003: snapped to 5)
    for vs in (1.46, 1.4600000381469727, 1.4599999, [1.46, 1.46, 1.4600000381469727]):
        out = select_voxel(logits, method, distance=distance, tau_cm=7.3, voxel_size_cm=vs)
        assert out.index.tolist() == ref.index.tolist()
        assert float(out.score) == float(ref.score)
    if method == "greedy":  # the score resolves the strict boundary
        assert float(bigger.score) > float(ref.score)


def test_cm_conversion_helpers():
    assert sel.cm_to_tau(7.3, 1.46) == 5.0 and sel.cm_to_tau(7.3, 1.46, "squared") == 25.0
    assert sel.cm_to_tau(7.3, 0.73) == 10.0
    assert sel.cm_to_tau(3.0, 1.5) == 2.0
    assert sel.cm_to_tau(3.65, 1.46) == pytest.approx(2.5)  # not near a shell: unchanged
    assert sel.cm_to_tau(math.sqrt(2) * 1.46, 1.46) == math.sqrt(2)  # put on the shell 2
    assert sel.cm_to_search_size(29.2, 1.46) == 20.0
    assert sel.cm_to_search_size(10.0, 4.0) == 2.5


def test_search_size_cm_equals_voxel_search_size():
    shape = (9, 9, 9)
    logits = random_logits(shape, 8, scale=2.0, rounded=True)
    for D_cm, vs, D in ((29.2, 1.46, 20), (5.84, 1.46, 4), (4.38, 0.73, 6)):
        for center in ("mean", "trunc"):
            a = select_voxel(
                logits,
                "sparse",
                2.0,
                search_size_cm=D_cm,
                voxel_size_cm=vs,
                search_step=2,
                center=center,
            )
            b = select_voxel(logits, "sparse", 2.0, search_size=D, search_step=2, center=center)
            assert a.index.tolist() == b.index.tolist() and float(a.score) == float(b.score)


def bounds_for(shape, voxel_cm, lo=(0.1, -0.2, 0.05)):
    """Scene bounds in metres (float32, as the env writes them) for cubic voxels."""
    lo_t = torch.tensor(lo, dtype=torch.float64)
    hi_t = lo_t + torch.tensor(shape, dtype=torch.float64) * voxel_cm / 100
    return torch.cat([lo_t, hi_t]).float()


def test_module_reads_voxel_size_from_scene_bounds():
    """A 7x8x9 grid over a 7x8x9-voxel box (1.46 cm cubes; the extents differ per axis) and a
    second sample on 0.73 cm voxels: tau_cm 7.3 is 5 and 10 voxels."""
    shape = (7, 8, 9)
    logits = torch.stack([corner_peaked(shape, 1), corner_peaked(shape, 2)])
    bounds = torch.stack([bounds_for(shape, 1.46), bounds_for(shape, 0.73)])
    td = TensorDict(
        {"scaled_logits": {"translation": logits}, "observation": {"scene_bounds": bounds}},
        batch_size=[2],
    )
    for method in ("greedy", "exact", "restricted"):
        module = UncertaintyAwareSelector(method, tau_cm=7.3, discrete_heads=())
        assert ("observation", "scene_bounds") in module.in_keys
        out = module(td.clone())
        for b, tau in ((0, 5.0), (1, 10.0)):
            ref = select_voxel(logits[b], method, tau)
            assert out["action_index", "translation"][b].tolist() == ref.index.tolist()
            assert float(out["neighbourhood_score"][b]) == float(ref.score), (method, b)
    # a fixed voxel size instead of the bounds
    module = UncertaintyAwareSelector("greedy", tau_cm=7.3, voxel_size_cm=1.46, discrete_heads=())
    assert ("observation", "scene_bounds") not in module.in_keys
    out = module(TensorDict({"scaled_logits": {"translation": logits}}, batch_size=[2]))
    assert torch.equal(out["neighbourhood_score"], select_voxel(logits, "greedy", 5.0).score)


def test_voxel_size_from_bounds_per_axis():
    got = sel.voxel_size_from_bounds(bounds_for((7, 8, 9), 1.46), (7, 8, 9))
    assert torch.allclose(got, torch.full((3,), 1.46, dtype=torch.float64), rtol=1e-6)
    b = torch.tensor([0.0, 0.0, 0.0, 0.7, 1.6, 2.7])  # 0.1, 0.2, 0.3 m per voxel on 7x8x9
    got = sel.voxel_size_from_bounds(b, (7, 8, 9))
    assert torch.allclose(got, torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64))


# ----------------------------------------------------------------------------------------
# Module, policy and config plumbing
# ----------------------------------------------------------------------------------------
def test_module_passes_the_new_options():
    logits = random_logits((2, 7, 8, 9), 5, scale=2.0)
    td = TensorDict({"scaled_logits": {"translation": logits}}, batch_size=[2])
    for method, kw in (
        ("restricted", dict(tau=2.5, beta=0.6)),
        ("region", dict(region_threshold=0.2, connectivity=26)),
    ):
        module = UncertaintyAwareSelector(method, discrete_heads=(), **kw)
        out = module(td.clone())
        ref = select_voxel(logits, method, **kw)
        assert torch.equal(out["action_index", "translation"], ref.index)
        assert torch.equal(out["neighbourhood_score"], ref.score)
        assert method in module.extra_repr()


def test_make_policy_passes_the_new_options():
    from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig  # noqa: PLC0415
    from uatorchrl.policy import make_policy  # noqa: PLC0415

    actor = VoxelActor.from_config(
        VoxelActorConfig(
            voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2
        )
    )
    policy = make_policy(actor, "ua-uncalibrated", selection="restricted", beta=0.5, tau_cm=7.3)
    module = next(m for m in policy.module if isinstance(m, UncertaintyAwareSelector))
    assert module.method == "restricted" and module.select_kwargs["beta"] == 0.5
    assert module.tau is None and module.tau_cm == 7.3
    assert ("observation", "scene_bounds") in module.in_keys
    policy = make_policy(actor, "ua-uncalibrated", selection="region", connectivity=26)
    module = next(m for m in policy.module if isinstance(m, UncertaintyAwareSelector))
    assert module.method == "region" and module.select_kwargs["connectivity"] == 26
    assert module.tau == 5.0


def test_selector_config_fields_keep_todays_defaults():
    cfg = SelectorConfig()
    assert (cfg.method, cfg.tau, cfg.tau_cm, cfg.search_size_cm) == ("exact", 5.0, None, None)
    assert (cfg.beta, cfg.region_threshold, cfg.connectivity) == (0.3, 0.05, 6)
    cfg = load_config(EvaluateConfig, overrides=["selector.beta=0.5", "selector.tau_cm=7.3"])
    assert cfg.selector.beta == 0.5 and cfg.selector.tau_cm == 7.3


# ----------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "restricted", "beta": -0.1}, "beta must be a number in"),
        ({"method": "restricted", "beta": 1.5}, "beta must be a number in"),
        ({"method": "restricted", "beta": float("nan")}, "beta must be a number in"),
        ({"method": "region", "region_threshold": 2.0}, "region_threshold must be"),
        ({"method": "region", "connectivity": 8}, "connectivity must be 6"),
        ({"tau": 5.0, "tau_cm": 7.3, "voxel_size_cm": 1.46}, "not both"),
        ({"search_size": 20, "search_size_cm": 29.2, "voxel_size_cm": 1.46}, "not both"),
        ({"tau_cm": 7.3}, "needs the grid's voxel size"),
        ({"method": "sparse", "search_size_cm": 29.2}, "needs the grid's voxel size"),
        ({"tau_cm": 0.0, "voxel_size_cm": 1.46}, "tau_cm must be"),
        ({"tau_cm": 7.3, "voxel_size_cm": 0.0}, "voxel_size_cm must be finite and > 0"),
        ({"tau_cm": 7.3, "voxel_size_cm": [1.46, 1.46, 2.0]}, "need cubic voxels"),
        ({"tau_cm": 7.3, "voxel_size_cm": torch.ones(3, 3)}, "broadcast to"),
        (
            {"method": "sparse", "search_size_cm": 1.0, "voxel_size_cm": 1.46},
            "D must be >= 1 voxel",
        ),
        ({"method": "peak"}, "method must be one of"),
    ],
)
def test_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        select_voxel(torch.zeros(4, 4, 4), **kwargs)


def test_module_errors():
    with pytest.raises(ValueError, match="not both"):
        UncertaintyAwareSelector(tau=5.0, tau_cm=7.3)
    with pytest.raises(ValueError, match="beta must be"):
        UncertaintyAwareSelector("restricted", beta=2.0)
    with pytest.raises(ValueError, match="need cubic voxels"):
        UncertaintyAwareSelector(tau_cm=7.3, voxel_size_cm=(1.0, 1.0, 1.5))
    td = TensorDict({"scaled_logits": {"translation": torch.zeros(2, 6, 6, 6)}}, batch_size=[2])
    with pytest.raises(ValueError, match="has no .*scene_bounds"):
        UncertaintyAwareSelector(tau_cm=7.3, discrete_heads=())(td)
    td["observation"] = TensorDict(
        {"scene_bounds": torch.tensor([0.0, 0, 0, 0.06, 0.06, 0.09]).expand(2, 6)}, [2]
    )
    with pytest.raises(ValueError, match="need cubic voxels"):
        UncertaintyAwareSelector(tau_cm=7.3, discrete_heads=())(td)
