"""Success statistics, paired comparisons and the episode folding of collector batches."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from uatorchrl.evaluation import (
    EpisodeFolder,
    mcnemar_exact,
    paired_bootstrap,
    plot_success_bars,
    success_rate,
)
from uatorchrl.evaluation.plots import _bar_styles


def test_success_rate_hand_values():
    assert success_rate([1, 1, 0, 0, 0]) == pytest.approx((0.4, math.sqrt(0.4 * 0.6 / 5)))
    assert success_rate([1, 1, 1]) == (1.0, 0.0)
    p, se = success_rate([])
    assert math.isnan(p) and math.isnan(se)


def test_mcnemar_matches_hand_binomial():
    # 1 discordant pair one way, 5 the other: p = 2 * P(X <= 1), X ~ Bin(6, 1/2) = 2 * 7 / 64
    a = np.array([1] * 1 + [0] * 5 + [1] * 4 + [0] * 3)
    b = np.array([0] * 1 + [1] * 5 + [1] * 4 + [0] * 3)
    res = mcnemar_exact(a, b)
    assert (res["a_only"], res["b_only"]) == (1, 5)
    assert res["p_value"] == pytest.approx(2 * 7 / 64)
    assert mcnemar_exact([1, 0], [1, 0])["p_value"] == 1.0


def test_paired_bootstrap_against_exact_enumeration():
    # With 4 pairs every resample can be enumerated: 4^4 equally likely index tuples.
    a = {"t": np.array([1, 1, 1, 0])}
    b = {"t": np.array([0, 1, 0, 0])}
    diffs = a["t"] - b["t"]
    exact = np.array([diffs[list(ix)].mean() for ix in itertools.product(range(4), repeat=4)])
    res = paired_bootstrap(a, b, n_boot=200_000, seed=1)
    assert res["difference"] == pytest.approx(0.5)
    assert res["ci_low"] == pytest.approx(np.quantile(exact, 0.025), abs=1e-9)
    assert res["ci_high"] == pytest.approx(np.quantile(exact, 0.975), abs=1e-9)
    assert res["se"] == pytest.approx(exact.std(), rel=0.02)


def test_paired_bootstrap_weights_tasks_equally():
    a = {"x": np.ones(10), "y": np.zeros(2)}
    b = {"x": np.zeros(10), "y": np.zeros(2)}
    res = paired_bootstrap(a, b, n_boot=500)
    assert res["difference"] == pytest.approx(0.5)  # not 10/12
    assert res["ci_low"] == res["ci_high"] == pytest.approx(0.5)  # no variance in either task
    with pytest.raises(ValueError, match="same tasks"):
        paired_bootstrap({"x": np.ones(2)}, {"y": np.ones(2)})
    with pytest.raises(ValueError, match="not paired"):
        paired_bootstrap({"x": np.ones(2)}, {"x": np.ones(3)})


def _frames(seeds, done, success, failed=None, changed=None):
    n = len(seeds)
    td = TensorDict(
        {
            "episode_seed": torch.tensor(seeds).reshape(n, 1),
            "next": {
                "done": torch.tensor(done).reshape(n, 1),
                "success": torch.tensor(success).reshape(n, 1),
                "truncated": torch.tensor([d and not s for d, s in zip(done, success)]).reshape(
                    n, 1
                ),
                "planning_failed": torch.tensor(failed or [False] * n).reshape(n, 1),
            },
        },
        batch_size=[n],
    )
    if changed is not None:
        idx = torch.zeros(n, 3, dtype=torch.long)
        td["action_index", "greedy_translation"] = idx
        td["action_index", "translation"] = idx + torch.tensor(changed).long().reshape(n, 1)
    return td


def test_folder_joins_episodes_across_batches_and_workers():
    folder = EpisodeFolder(wanted=[10, 11, 12])
    # worker 0 runs seed 10 over two batches; worker 1 runs 11 (one frame) then 12
    b1 = torch.stack(
        [
            _frames([10, 10], [False, False], [False, False], [True, False], [True, False]),
            _frames([11, 12], [True, False], [True, False], [False, False], [False, True]),
        ],
        0,
    )
    got = folder.add(b1, worker_dim=True)
    assert [(r["seed"], r["success"], r["keyframes"]) for r in got] == [(11, True, 1)]
    b2 = torch.stack(
        [
            _frames([10, 99], [True, True], [False, False], [True, False], [False, False]),
            _frames([12, 13], [True, True], [True, True], [False, False], [True, False]),
        ],
        0,
    )
    got = folder.add(b2, worker_dim=True)
    by = {r["seed"]: r for r in got}
    assert set(by) == {10, 12}  # 99 and 13 are not wanted
    assert (by[10]["keyframes"], by[10]["planning_failures"], by[10]["changed"]) == (3, 2, 1)
    assert by[10]["truncated"] and not by[10]["success"]
    assert (by[12]["keyframes"], by[12]["changed"], by[12]["success"]) == (2, 2, True)
    assert folder.remaining == set()


def test_a_hand_over_on_the_cut_keyframe_is_not_a_truncation():
    # the collector's max_frames_per_traj marks the cut frame truncated; the env's hand-over
    # (nothing executed) marks it terminated: the episode ended because it asked, as the
    # branching pool reports it (tests/test_branching.py plays both on real episodes)
    frames = _frames([5, 5], [False, True], [False, False])
    frames["next", "truncated"] = torch.tensor([[False], [True]])
    frames["asked_for_help"] = torch.tensor([[False], [True]])
    (r,) = EpisodeFolder(wanted=[5]).add(frames)
    assert (r["truncated"], r["asked_for_help"], r["help_keyframe"], r["keyframes"]) == (
        False, True, 1, 2)  # fmt: skip
    frames["asked_for_help"] = torch.tensor([[False], [False]])  # the cut alone: truncated
    (r,) = EpisodeFolder(wanted=[5]).add(frames)
    assert r["truncated"] and "asked_for_help" not in r


def test_folder_reports_a_seed_once():
    folder = EpisodeFolder(wanted=[5])
    assert len(folder.add(_frames([5], [True], [False]))) == 1
    assert folder.add(_frames([5], [True], [True])) == []


def test_plot_success_bars(tmp_path):
    table = {
        "A": {"greedy": (0.2, 0.05), "ua-calibrated": (0.3, 0.06)},
        "average": {"greedy": (0.2, 0.05), "ua-calibrated": (0.3, 0.06)},
    }
    path = plot_success_bars(table, tmp_path / "f.png", footnote="test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="empty"):
        plot_success_bars({}, tmp_path / "g.png")


def test_bar_styles_are_distinct():
    # the study's four arms once drew ua-uncalibrated and ua-calibrated+abstain in one blue
    names = ["greedy", "ua-uncalibrated", "ua-calibrated", "ua-calibrated+abstain", "released",
             "other", "greedy+abstain"]  # fmt: skip
    st = _bar_styles(names)
    assert len({(v["color"], v["hatch"]) for v in st.values()}) == len(names)
    assert st["greedy"] == {"color": "#7f7f7f", "hatch": None}  # the report's fixed colours
    assert st["ua-calibrated+abstain"]["color"] == st["ua-calibrated"]["color"]
