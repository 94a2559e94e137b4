"""``uatorchrl sweep`` (:mod:`uatorchrl.calibration.sweep`) on a synthetic logit cache, against
hit rates derived by hand.

No checkpoint and no demos: ``load_actor`` and ``calibration_set`` are replaced by fakes that
return hand-made 12^3 translation heatmaps. Each keyframe is one of a few *kinds*, built from a
single-voxel spike far from the expert's voxel, a blob centred on it and a decoy cube elsewhere,
with probability ratios chosen so that which voxel each selector executes follows from counting
voxels (written out next to :data:`KINDS`; :func:`test_heatmaps_select_as_derived` checks the
derivation against ``select_voxel`` itself). Per task a candidate's hit rate is then a fraction
counted by hand, and the sweep's rows, its mean over tasks (weighted equally, not pooled over
keyframes), its tie-breaks (smaller tau, then exact before sparse) and the JSON it writes are
compared with those fractions. One case runs with ``calibrated=true`` on heatmaps whose
selections do not depend on the temperature, and checks that each fold's temperature is fitted
on the other folds' episodes only and divides the held-out logits.

The 1-D sweep cases in ``tests/test_selector_reference.py`` cover the same functions on a line
of voxels; these add a 3-D grid, every candidate row, the inclusive tolerance inside
``sweep()``, the calibrated path and the written file.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import torch

from uatorchrl.calibration import sweep as sweep_mod
from uatorchrl.calibration.sweep import candidates, choose, hits
from uatorchrl.config import SweepConfig, load_config
from uatorchrl.heads import flat_translation_index
from uatorchrl.modules.selector import select_voxel

V = 12
GRID = (V, V, V)
Voxel = tuple[int, int, int]
CENTRE: Voxel = (3, 3, 3)  # the blob around the expert's voxel
DECOY: Voxel = (8, 8, 8)  # a competing cube, 5.2 voxels from the blob's nearest voxel
SPIKE: Voxel = (0, 10, 10)  # greedy's spike, 8.5 voxels from the blob, 7.1 from the decoy
BG = -100.0  # background: below probabilities()' e**-60 floor, so it adds 0 to every score
BG_FLAT = -8.0  # the calibrated case's background: finite mass at any temperature


def offsets(max_sq: int) -> list[Voxel]:
    """Offsets in the 3x3x3 cube with squared norm <= ``max_sq`` (1: 7, 2: 19, 3: 27)."""
    return [d for d in itertools.product((-1, 0, 1), repeat=3) if sum(x * x for x in d) <= max_sq]


ONE, PLUS, BALL19, CUBE27 = [(0, 0, 0)], offsets(1), offsets(2), offsets(3)

# Euclidean balls ||d|| < tau: tau 1.0 holds the centre only, 1.5 the 19 offsets with
# ||d||^2 <= 2, 2.0 the 27 of the cube (||d||^2 <= 3). The structures are > 4 voxels apart, so
# no ball of tau <= 2 reaches two of them. Masses in units of one blob voxel (logit 0):
#   easy:    one voxel at the target               -> every selector: CENTRE
#   near:    spike 10, 27-cube blob                -> tau 1.0: 10 > 1 SPIKE; 1.5: 19 > 10 and
#                                                     2.0: 27 > 10 CENTRE
#   wide:    spike 23, 27-cube blob                -> 1.0: SPIKE; 1.5: 23 > 19 SPIKE;
#                                                     2.0: 27 > 23 CENTRE
#   narrow:  spike 10, 19-ball blob, 27-cube       -> 1.0: SPIKE; 1.5: 19 > 0.8 * 19 > 10 CENTRE;
#            decoy at 0.8 each                        2.0: 0.8 * 27 = 21.6 > 19 DECOY
# greedy is the argmax: SPIKE for near, wide and narrow. With uniform balls every other centre
# holds strictly less blob mass than CENTRE, so no ties arise. The calibrated case uses equal
# logits (0) for every structure, so the comparisons are voxel counts whatever the temperature:
#   flat_near:  spike, 27-cube blob; the spike comes first in C order (flat 130 < 314)
#                                              -> greedy SPIKE; tau 1.5 and 2.0 CENTRE
#   flat_decoy: 7-voxel plus at the target, 27-cube decoy; the plus comes first in C order
#                                              -> greedy (2, 3, 3), 1 voxel from CENTRE;
#                                                 1.5: 19 > 7 and 2.0: 27 > 7 + 20 bg DECOY
KINDS: dict[str, list[tuple[Voxel, list[Voxel], float]]] = {
    "easy": [(CENTRE, ONE, 0.0)],
    "near": [(SPIKE, ONE, math.log(10.0)), (CENTRE, CUBE27, 0.0)],
    "wide": [(SPIKE, ONE, math.log(23.0)), (CENTRE, CUBE27, 0.0)],
    "narrow": [(SPIKE, ONE, math.log(10.0)), (CENTRE, BALL19, 0.0), (DECOY, CUBE27, math.log(0.8))],
    "flat_near": [(SPIKE, ONE, 0.0), (CENTRE, CUBE27, 0.0)],
    "flat_decoy": [(CENTRE, PLUS, 0.0), (DECOY, CUBE27, 0.0)],
}
SELECTED: dict[str, dict[float | None, Voxel]] = {  # kind -> tau (None: greedy) -> voxel
    "easy": {None: CENTRE, 1.0: CENTRE, 1.5: CENTRE, 2.0: CENTRE},
    "near": {None: SPIKE, 1.0: SPIKE, 1.5: CENTRE, 2.0: CENTRE},
    "wide": {None: SPIKE, 1.0: SPIKE, 1.5: SPIKE, 2.0: CENTRE},
    "narrow": {None: SPIKE, 1.0: SPIKE, 1.5: CENTRE, 2.0: DECOY},
    "flat_near": {None: SPIKE, 1.5: CENTRE, 2.0: CENTRE},
    "flat_decoy": {None: (2, 3, 3), 1.5: DECOY, 2.0: DECOY},
}
EDGE = (0, 2, 0)  # expert 2 voxels from CENTRE: on the tolerance (2.0), a hit only with <=
BELOW = (0, 0, 2)  # the same, along the other axis


def heatmap(kind: str) -> torch.Tensor:
    """The ``[V, V, V]`` float32 translation logits of one keyframe kind."""
    bg = BG_FLAT if kind.startswith("flat") else BG
    z = torch.full(GRID, bg)
    for centre, offs, logit in KINDS[kind]:
        for d in offs:
            z[tuple(c + o for c, o in zip(centre, d))] = logit
    return z


def target_of(shift: Voxel = (0, 0, 0)) -> Voxel:
    return tuple(c + s for c, s in zip(CENTRE, shift))  # type: ignore[return-value]


Keyframe = tuple[int, str, Voxel]  # (episode seed, kind, expert offset from CENTRE)


def fake_task(keyframes: Sequence[Keyframe]) -> tuple[dict, list[int], SimpleNamespace]:
    """``calibration_set``'s ``(kf, seeds, cache)`` for hand-listed keyframes."""
    logits = torch.stack([heatmap(kind) for _, kind, _ in keyframes])
    voxels = torch.tensor([target_of(shift) for _, _, shift in keyframes])
    ep = torch.tensor([seed for seed, _, _ in keyframes])
    kf = {"episode_seed": ep.reshape(-1, 1)}  # [N, 1], as the demos store it
    cache = SimpleNamespace(
        logits={"translation": logits},
        target={"translation": flat_translation_index(voxels, GRID)},  # flat, as LogitCache
    )
    return kf, list(dict.fromkeys(ep.tolist())), cache


def install(monkeypatch: pytest.MonkeyPatch, tasks: dict[str, Sequence[Keyframe]]) -> list:
    """Replace the checkpoint and the demos by ``tasks``; returns the calibration_set calls."""
    calls: list[tuple] = []
    data = {t: fake_task(k) for t, k in tasks.items()}

    def fake_calibration_set(actor, root, task, split, episodes, batch=8):
        calls.append((actor, task, split, episodes))
        return data[task]

    monkeypatch.setattr(sweep_mod, "load_actor", lambda path: (None, {"tasks": list(tasks)}))
    monkeypatch.setattr(sweep_mod, "calibration_set", fake_calibration_set)
    return calls


def config(tmp_path: Path, *overrides: str) -> SweepConfig:
    return load_config(SweepConfig, overrides=[f"out={tmp_path / 'selector.json'}", *overrides])


def rates(result: dict[str, Any]) -> dict[tuple, float]:
    """(method, tau, search size) -> mean hit rate, for every candidate row."""
    return {(r["method"], r["tau"], r["search_size"]): r["hit_rate"] for r in result["candidates"]}


def check_written(result: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    written = json.loads((tmp_path / "selector.json").read_text())
    assert written == result
    return written


# ----------------------------------------------------------------------------------------
# The building blocks
# ----------------------------------------------------------------------------------------
def test_heatmaps_select_as_derived() -> None:
    """The hand derivation of :data:`SELECTED` is what ``select_voxel`` does (exact and
    sparse with a box covering the grid)."""
    for kind, by_tau in SELECTED.items():
        z = heatmap(kind)
        for tau, voxel in by_tau.items():
            if tau is None:
                assert select_voxel(z, "greedy").index.tolist() == list(voxel), kind
                continue
            for kw in ({"method": "exact"}, {"method": "sparse", "search_size": 24.0}):
                got = select_voxel(z, tau=tau, distance="euclidean", **kw).index.tolist()
                assert got == list(voxel), (kind, tau, kw)


def test_hits_tolerance_is_inclusive() -> None:
    """Greedy picks CENTRE in ``easy``; the expert at 0, 2 (on the tolerance) and sqrt(5)
    voxels from it."""
    z = heatmap("easy").expand(3, *GRID)
    target = flat_translation_index(
        torch.tensor([target_of(), target_of(EDGE), target_of((0, 2, 1))]), GRID
    )
    greedy = {"method": "greedy", "tau": None, "distance": None, "search_size": None}
    assert hits(z, target, greedy, 2.0).tolist() == [1.0, 1.0, 0.0]
    assert hits(z, target, greedy, 1.999).tolist() == [1.0, 0.0, 0.0]
    assert hits(z, target, greedy, math.sqrt(5.0)).tolist() == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("t", [0.05, 1.0, 20.0])
def test_flat_kinds_do_not_depend_on_the_temperature(t: float) -> None:
    """What makes the calibrated case hand-derivable: dividing the flat kinds' logits by any
    temperature leaves every selection of :data:`SELECTED` as it is."""
    for kind in ("flat_near", "flat_decoy", "easy"):
        z = heatmap(kind) / t
        for tau, voxel in SELECTED[kind].items():
            method = "greedy" if tau is None else "exact"
            assert select_voxel(z, method, tau=tau).index.tolist() == list(voxel), (kind, tau)


def test_choose_ties_to_the_smaller_tau_whatever_the_order() -> None:
    cfg = load_config(SweepConfig, overrides=["taus=[2.0,1.5]", "search_sizes=[24]"])
    cands = candidates(cfg)  # greedy, exact 2, sparse 2, exact 1.5, sparse 1.5
    assert [(c["method"], c["tau"]) for c in cands] == [
        ("greedy", None),
        ("exact", 2.0),
        ("sparse", 2.0),
        ("exact", 1.5),
        ("sparse", 1.5),
    ]
    assert choose(cands, {"t": [1.0, 0.5, 0.5, 0.5, 0.5]})[0] == 3  # greedy never wins
    # equal to 6 decimals is a tie; a difference at the 5th decimal is not
    assert choose(cands, {"t": [0.0, 0.5 + 4e-7, 0.5, 0.5, 0.5]})[0] == 3
    assert choose(cands, {"t": [0.0, 0.5 + 1e-5, 0.5, 0.5, 0.5]})[0] == 1
    assert choose(cands, {"t": [0.0, 0.5, 0.5, 0.25, 0.5]})[0] == 4  # sparse 1.5 beats exact 2


# ----------------------------------------------------------------------------------------
# sweep() end to end on the fake cache
# ----------------------------------------------------------------------------------------
def test_sweep_known_winner_every_row(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """One task, 5 episodes of 2 keyframes, one fold per episode. ``wide``'s expert sits on the
    tolerance (EDGE), so tau 2.0 hits it only because the tolerance is inclusive.

    hits out of 10:   near x3  wide x3  narrow x2  easy x2  ->  rate
    greedy              0        0        0          2         0.2
    exact tau 1.0       0        0        0          2         0.2
    exact tau 1.5       3        0        2          2         0.7
    exact tau 2.0       3        3        0          2         0.8   <- chosen
    """
    calls = install(
        monkeypatch,
        {
            "T": [
                (100, "near", (0, 0, 0)),
                (100, "near", (0, 0, 0)),
                (101, "near", (0, 0, 0)),
                (101, "wide", EDGE),
                (102, "wide", EDGE),
                (102, "wide", EDGE),
                (103, "narrow", (0, 0, 0)),
                (103, "narrow", (0, 0, 0)),
                (104, "easy", (0, 0, 0)),
                (104, "easy", (0, 0, 0)),
            ]
        },
    )
    cfg = config(tmp_path, "taus=[1.0,1.5,2.0]", "folds=5", "episodes=5", "calibrated=false")
    result = sweep_mod.sweep(cfg)
    assert calls == [(None, "T", "calib", 5)]
    assert rates(result) == pytest.approx(
        {
            ("greedy", None, None): 0.2,
            ("exact", 1.0, None): 0.2,
            ("exact", 1.5, None): 0.7,
            ("exact", 2.0, None): 0.8,
        },
        abs=1e-12,
    )
    per_task = [{"T": 0.2}, {"T": 0.2}, {"T": 0.7}, {"T": 0.8}]
    for row, want in zip(result["candidates"], per_task, strict=True):
        assert row["per_task"] == pytest.approx(want, abs=1e-12)
    assert result["chosen"] == {"tau": 2.0, "distance": "euclidean", "selection": "exact"}
    # headroom by hand: greedy misses 8 of 10; tau 2.0 rescues near x3 and wide x3, loses none;
    # tau 1.5 rescues near x3 and narrow x2
    h = result["headroom"]["T"]
    assert h["greedy_miss"] == pytest.approx(0.8) and h["best_candidate"].startswith("exact tau 2")
    assert (h["rescued"], h["lost"]) == (pytest.approx(0.6), 0.0)
    assert result["candidates"][2]["rescued"] == {"T": pytest.approx(0.5)}
    assert result["candidates"][2]["lost"] == {"T": 0.0}
    assert result["greedy_hit_rate"] == pytest.approx(0.2, abs=1e-12)
    assert result["best_hit_rate"] == pytest.approx(0.8, abs=1e-12)
    assert result["tasks"] == ["T"] and result["folds"] == 5 and result["calibrated"] is False
    assert result["criterion"] == "selected voxel within 2.0 voxels of the expert's"
    written = check_written(result, tmp_path)
    assert written["chosen"] == {"tau": 2.0, "distance": "euclidean", "selection": "exact"}


def test_sweep_tie_smaller_tau_then_exact(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``wide`` is hit by tau 2.0 only, ``narrow`` by tau 1.5 only: both taus hit 3 of 4, and
    sparse (its box covers the grid) matches exact. Taus are listed larger first, so the
    earliest best candidate would be exact tau 2.0; the tie must go to exact tau 1.5.

    hits out of 4:    wide  narrow  near  easy  ->  rate
    greedy             0      0      0     1       0.25
    exact/sparse 2.0   1      0      1     1       0.75
    exact/sparse 1.5   0      1      1     1       0.75  <- exact chosen
    """
    install(
        monkeypatch,
        {
            "T": [
                (7, "wide", (0, 0, 0)),
                (7, "narrow", (0, 0, 0)),
                (9, "near", (0, 0, 0)),
                (9, "easy", (0, 0, 0)),
            ]
        },
    )
    cfg = config(tmp_path, "taus=[2.0,1.5]", "search_sizes=[24]", "folds=2", "calibrated=false")
    result = sweep_mod.sweep(cfg)
    assert rates(result) == pytest.approx(
        {
            ("greedy", None, None): 0.25,
            ("exact", 2.0, None): 0.75,
            ("sparse", 2.0, 24.0): 0.75,
            ("exact", 1.5, None): 0.75,
            ("sparse", 1.5, 24.0): 0.75,
        },
        abs=1e-12,
    )
    assert result["chosen"] == {"tau": 1.5, "distance": "euclidean", "selection": "exact"}
    assert result["best_hit_rate"] == pytest.approx(0.75, abs=1e-12)
    assert check_written(result, tmp_path)["chosen"]["tau"] == 1.5


def test_sweep_weighs_tasks_equally(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A: 3 keyframes (one per episode), B: 6 (two per episode); folds=3.

    per task          A (of 3)   B (of 6)   mean of tasks   pooled (of 9, wrong)
    greedy              1/3        1/6         1/4              2/9
    exact tau 1.5       3/3        3/6         3/4  <- chosen   6/9
    exact tau 2.0       1/3        6/6         2/3              7/9  (would win pooled)
    """
    install(
        monkeypatch,
        {
            "A": [(1, "narrow", (0, 0, 0)), (2, "narrow", (0, 0, 0)), (3, "easy", (0, 0, 0))],
            "B": [
                (1, "wide", (0, 0, 0)),
                (1, "wide", (0, 0, 0)),
                (2, "wide", (0, 0, 0)),
                (2, "near", (0, 0, 0)),
                (3, "near", (0, 0, 0)),
                (3, "easy", (0, 0, 0)),
            ],
        },
    )
    result = sweep_mod.sweep(config(tmp_path, "taus=[1.5,2.0]", "folds=3", "calibrated=false"))
    assert result["tasks"] == ["A", "B"]  # tasks=null: the checkpoint's
    rows = result["candidates"]
    per_task = [{"A": 1 / 3, "B": 1 / 6}, {"A": 1.0, "B": 0.5}, {"A": 1 / 3, "B": 1.0}]
    for row, want in zip(rows, per_task, strict=True):
        assert row["per_task"] == pytest.approx(want, abs=1e-12)
    assert [r["hit_rate"] for r in rows] == pytest.approx([1 / 4, 3 / 4, 2 / 3], abs=1e-12)
    assert result["greedy_hit_rate"] == pytest.approx(0.25, abs=1e-12)
    assert result["chosen"] == {"tau": 1.5, "distance": "euclidean", "selection": "exact"}
    check_written(result, tmp_path)


def test_sweep_calibrated_fits_each_fold_on_the_other_episodes(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """calibrated=true on the temperature-free flat kinds. Episodes 10..13, folds=2: fold 0
    holds out 10 and 12, fold 1 holds out 11 and 13. Each fold's train rows (4 keyframes, some
    experts on background voxels, so the fitted T is finite) must be exactly the other
    episodes', and the held-out logits must be divided by that fold's T.

    hits out of 8:    flat_near x3  flat_decoy x2  easy x3  ->  rate
    greedy                0              2            3         5/8
    exact tau 1.5         3              0            3         6/8  <- tie, smaller tau
    exact tau 2.0         3              0            3         6/8
    """
    keyframes = [
        (10, "flat_near", BELOW),
        (10, "easy", (0, 0, 0)),
        (11, "flat_decoy", (0, 0, 0)),
        (11, "easy", (0, 0, 0)),
        (12, "flat_near", (0, 0, 0)),
        (12, "flat_decoy", (0, 0, 0)),
        (13, "flat_near", BELOW),
        (13, "easy", (0, 0, 0)),
    ]
    install(monkeypatch, {"T": keyframes})
    raw = torch.stack([heatmap(kind) for _, kind, _ in keyframes])
    held_out = [torch.tensor([s in fold for s, _, _ in keyframes]) for fold in ((10, 12), (11, 13))]

    fits: list[tuple[torch.Tensor, Any]] = []
    real_fit = sweep_mod.fit_temperature

    def spy_fit(logits, target, **kw):
        fit = real_fit(logits, target, **kw)
        fits.append((logits["translation"], fit))
        return fit

    seen: list[torch.Tensor] = []  # the logits greedy sees, per fold
    real_hits = sweep_mod.hits

    def spy_hits(logits, target, cand, tol):
        if cand["method"] == "greedy":
            seen.append(logits)
        return real_hits(logits, target, cand, tol)

    monkeypatch.setattr(sweep_mod, "fit_temperature", spy_fit)
    monkeypatch.setattr(sweep_mod, "hits", spy_hits)
    result = sweep_mod.sweep(config(tmp_path, "taus=[1.5,2.0]", "folds=2", "calibrated=true"))

    assert len(fits) == 2 and len(seen) == 2
    for test, (train_logits, fit), scaled in zip(held_out, fits, seen):
        assert torch.equal(train_logits, raw[~test])
        assert fit.converged and abs(fit.temperature - 1.0) > 0.05  # a real rescaling
        assert torch.equal(scaled, raw[test] / fit.temperature)
    assert rates(result) == pytest.approx(
        {("greedy", None, None): 5 / 8, ("exact", 1.5, None): 6 / 8, ("exact", 2.0, None): 6 / 8},
        abs=1e-12,
    )
    assert result["chosen"] == {"tau": 1.5, "distance": "euclidean", "selection": "exact"}
    assert result["calibrated"] is True
    check_written(result, tmp_path)


# ----------------------------------------------------------------------------------------
# The selector family in the sweep, and the chosen one in evaluate
# ----------------------------------------------------------------------------------------
FAMILY = [
    (100, "near", (0, 0, 0)), (100, "near", (0, 0, 0)), (101, "near", (0, 0, 0)),
    (101, "wide", EDGE), (102, "wide", EDGE), (102, "wide", EDGE),
    (103, "narrow", (0, 0, 0)), (103, "narrow", (0, 0, 0)),
    (104, "easy", (0, 0, 0)), (104, "easy", (0, 0, 0)),
]  # fmt: skip


def test_the_sweep_tries_the_whole_selector_family(monkeypatch, tmp_path) -> None:
    """The known-winner keyframes of ``test_sweep_known_winner_every_row``, by hand:

    * restricted beta 0.3: only voxels with p >= 0.3 max p are scored; in near, wide and narrow
      that is greedy's spike alone (the blob voxels hold 1/10, 1/23, 1/10 of it), so it hits
      what greedy hits: easy only, 0.2;
    * region 0.05: voxels with p >= 0.05 max p form the regions. near: the spike (10 units) and
      the blob (27 voxels of 1 > 0.5): the blob wins, and every voxel of the 27-cube is within
      2 voxels of the target; wide: 0.05 x 23 = 1.15 > 1, the blob is below the threshold and
      the spike is the only region; narrow: spike 10, blob 19, decoy 21.6: the decoy. So
      3 + 0 + 0 + 2 = 0.5;
    * the released setting: the transcription of the authors' code, keyframe by keyframe.
    """
    from test_selector_reference import released_algorithm2  # tests/ is on the path

    install(monkeypatch, {"T": FAMILY})
    cfg = config(
        tmp_path, "taus=[2.0]", "betas=[0.3]", "region_thresholds=[0.05]", "released=true",
        "folds=5", "episodes=5", "calibrated=false",
    )  # fmt: skip
    result = sweep_mod.sweep(cfg)
    by = {(r["method"], r.get("beta"), r.get("region_threshold")): r for r in result["candidates"]}
    assert set(by) == {("greedy", None, None), ("exact", None, None), ("restricted", 0.3, None),
                       ("region", None, 0.05), ("sparse", None, None)}  # fmt: skip
    assert by["restricted", 0.3, None]["hit_rate"] == pytest.approx(0.2, abs=1e-12)
    assert by["region", None, 0.05]["hit_rate"] == pytest.approx(0.5, abs=1e-12)
    want = []
    for _, kind, shift in FAMILY:
        f, _ = released_algorithm2(heatmap(kind))
        got = (f // (V * V), (f // V) % V, f % V)
        want.append(math.dist(got, target_of(shift)) <= 2.0)
    assert by["sparse", None, None]["hit_rate"] == pytest.approx(sum(want) / len(want), abs=1e-12)
    assert result["chosen"] == {"tau": 2.0, "distance": "euclidean", "selection": "exact"}


def test_evaluate_reads_a_chosen_family_member_from_the_selector_file(tmp_path) -> None:
    from uatorchrl.checkpoint import export_policy
    from uatorchrl.config import EvaluateConfig
    from uatorchrl.evaluation.evaluate import resolve
    from uatorchrl.modules import VoxelActor, VoxelActorConfig

    ckpt = tmp_path / "policy.pt"
    cfg_a = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1)
    export_policy(VoxelActor.from_config(cfg_a), ckpt, tasks=["PickCube-v1"])
    sel = tmp_path / "selector.json"
    chosen = {**sweep_mod.RELEASED}
    chosen["selection"] = chosen.pop("method")
    for pick, extra in (
        (chosen, {"search_step": 2, "alpha": 1e-6, "center": "trunc", "ties": "released"}),
        ({"tau": 3.0, "distance": "euclidean", "selection": "restricted", "beta": 0.5},
         {"beta": 0.5}),
        ({"tau": 5.0, "distance": "euclidean", "selection": "region", "region_threshold": 0.1},
         {"region_threshold": 0.1, "connectivity": 6}),
    ):  # fmt: skip
        sel.write_text(json.dumps({"chosen": pick}))
        run = resolve(load_config(EvaluateConfig, overrides=[
            f"checkpoint={ckpt}", f"selector_file={sel}", "strategies=[greedy,ua-uncalibrated]"]))  # fmt: skip
        assert run["selection"] == pick["selection"] and run["tau"] == pick["tau"]
        assert run["selector_extra"] == extra
