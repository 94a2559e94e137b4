"""``uatorchrl/studies/distractor_split.py`` (``scripts/distractor_split.py`` drives it): the seed splits by which episode touched a distractor,
against counts worked out by hand on a six-seed folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    KEYFRAMES_FILE,
    EpisodeLog,
    fingerprint,
    write_run_file,
)

TASK = "PushCube-v1"
SEEDS = list(range(2_000_000, 2_000_006))


def _script():
    from uatorchrl.studies import distractor_split

    return distractor_split


def _folder(path: Path, with_columns: bool = True) -> Path:
    # per seed: greedy's argmax on a distractor at some keyframe (g), ua's argmax (ua_arg) and
    # executed voxel (ua_ch), and who succeeded
    g = [1, 1, 1, 0, 0, 0]
    ua_arg = [1, 0, 0, 1, 1, 0]
    ua_ch = [1, 0, 0, 0, 1, 0]
    ok = {"greedy": [0, 0, 1, 1, 0, 1], "ua-calibrated": [0, 1, 1, 1, 0, 0]}
    run = {
        "checkpoint_sha256": "ab" * 32, "temperatures_sha256": "cd" * 32, "split": "test",
        "max_keyframes": 6, "cameras": "default", "tau": 1.5, "distance": "euclidean",
        "selection": "restricted", "search_size": None, "selector_extra": None, "tasks": [TASK],
        "strategies": ["greedy", "ua-calibrated"], "seeds": SEEDS,
        "signal_temperatures_sha256": None,
    }  # fmt: skip
    write_run_file(path, run)
    eps, kfs = EpisodeLog(path / EPISODES_FILE), EpisodeLog(path / KEYFRAMES_FILE)
    for s in ("greedy", "ua-calibrated"):
        tag = {"strategy": s, "fingerprint": fingerprint(run, s), "task": TASK}
        for i, seed in enumerate(SEEDS):
            arg, ch = (g[i], g[i]) if s == "greedy" else (ua_arg[i], ua_ch[i])
            # the flag at the second of two keyframes: "at some keyframe", not the first
            cols = [(0.0, 0.0), (float(arg), float(ch))]
            kfs.write_many(
                {**tag, "seed": seed, "keyframe": k,
                 **({"argmax_on_distractor": a, "chosen_on_distractor": c} if with_columns else {})}
                for k, (a, c) in enumerate(cols)
            )  # fmt: skip
            eps.write({**tag, "seed": seed, "success": bool(ok[s][i]), "keyframes": 2})
    eps.close()
    kfs.close()
    return path


def test_the_splits_match_the_hand_count(tmp_path):
    mod = _script()
    rows = {
        r["group"].split(" (")[0]: r
        for r in mod.split_rows(_folder(tmp_path), "ua-calibrated", "greedy")
    }
    # (seeds, greedy successes, ua successes, ua won, ua lost), counted from the table above
    want = {
        "all seeds": (6, 3, 3, 1, 1),
        "greedy's argmax on a distractor": (3, 1, 2, 1, 0),  # seeds 0, 1, 2
        "not so": (3, 2, 1, 0, 1),  # seeds 3, 4, 5
        "ua-calibrated's argmax on a distractor": (3, 1, 1, 0, 0),  # seeds 0, 3, 4
        "ua-calibrated's executed voxel on a distractor": (2, 0, 0, 0, 0),  # seeds 0, 4
        "greedy's argmax only": (2, 1, 2, 1, 0),  # seeds 1, 2
        "ua-calibrated's executed voxel only": (1, 0, 0, 0, 0),  # seed 4
        "both": (1, 0, 0, 0, 0),  # seed 0
    }
    got = {
        k: (r["seeds"], r["b_successes"], r["a_successes"], r["a_only"], r["b_only"])
        for k, r in rows.items()
    }
    assert got == want
    assert rows["all seeds"]["p_mcnemar"] == 1.0  # one won, one lost
    assert rows["greedy's argmax on a distractor"]["p_mcnemar"] == 1.0  # binomial(1, 1): p = 1
    table = mod.split_table(list(rows.values()), "ua-calibrated", "greedy")
    assert "| all seeds | 6 | 3 | 3 | 1 / 1 | 1 |" in table


def test_a_folder_without_distractor_columns_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no distractor columns"):
        _script().split_rows(_folder(tmp_path, with_columns=False), "ua-calibrated", "greedy")
