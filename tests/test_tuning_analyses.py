"""The tuning study's exploratory analyses on hand-made data: where a selector moved the voxel
(up / towards the cube / sideways, won or lost against greedy) and whether the offline proxy
ranks the candidates as rollouts do."""

from __future__ import annotations

import json
import math

import pytest

from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    KEYFRAMES_FILE,
    EpisodeLog,
    fingerprint,
    write_run_file,
)
from uatorchrl.evaluation.tune import CANDIDATES
from uatorchrl.studies.move_directions import move_components, move_directions, plot_moves
from uatorchrl.studies.proxy_check import proxy_agreement, sweep_row

TASK = "PushCube-v1"
SEEDS = [2_000_000, 2_000_001, 2_000_002]
BOUNDS = (0.0, 0.0, 0.0, 0.48, 0.48, 0.48)  # 1 cm voxels on a 48^3 grid


def test_move_components_by_hand():
    obj = [0.105, 0.3, 0.0]  # straight along +y from voxel (10, 10, *)'s centre
    assert move_components([10, 10, 5], [10, 13, 5], BOUNDS, 48, obj) == pytest.approx((0, 3, 0))
    assert move_components([10, 10, 5], [10, 8, 3], BOUNDS, 48, obj) == pytest.approx((-2, -2, 0))
    up, towards, side = move_components([10, 10, 5], [13, 14, 6], BOUNDS, 48, obj)
    assert (up, towards, side) == pytest.approx((1, 4, 3))  # the 3-4-5 triangle, 1 cm up
    # the object right above the argmax: no horizontal direction, everything sideways
    assert move_components([10, 10, 5], [11, 10, 5], BOUNDS, 48, [0.105, 0.105, 0.2]) == (
        pytest.approx((0.0, 0.0, 1.0)))  # fmt: skip


def _folder(path, strategy, outcomes, moves=None):
    run = {"checkpoint_sha256": "ab", "split": "test", "max_keyframes": 4, "cameras": "default",
           "tau": 5.0, "distance": "euclidean", "selection": "exact", "search_size": None,
           "tasks": [TASK], "strategies": [strategy], "seeds": SEEDS,
           "checkpoint": "unused.pt"}  # fmt: skip
    write_run_file(path, run)
    eps, kfs = EpisodeLog(path / EPISODES_FILE), EpisodeLog(path / KEYFRAMES_FILE)
    for seed, ok in zip(SEEDS, outcomes):
        tag = {"strategy": strategy, "fingerprint": fingerprint(run, strategy), "task": TASK,
               "seed": seed}  # fmt: skip
        rows = (moves or {}).get(seed, [([10, 10, 5], [10, 10, 5])])
        kfs.write_many([{**tag, "keyframe": k, "argmax_voxel": a, "chosen_voxel": c}
                        for k, (a, c) in enumerate(rows)])  # fmt: skip
        eps.write({**tag, "success": ok, "keyframes": len(rows), "planning_failures": 0})
    eps.close()
    kfs.close()
    return path


def test_move_directions_labels_each_move_by_the_paired_outcome(tmp_path):
    moves = {
        SEEDS[0]: [([10, 10, 5], [10, 12, 6]), ([10, 10, 5], [10, 10, 5])],  # won: 2 towards, 1 up
        SEEDS[1]: [([10, 10, 5], [10, 9, 5]), ([10, 10, 5], [10, 10, 7])],  # lost: back, then up
        SEEDS[2]: [([10, 10, 5], [10, 10, 5])],  # never moved
    }
    ua = _folder(tmp_path / "ua", "ua-calibrated", [True, False, True], moves)
    greedy = _folder(tmp_path / "greedy", "greedy", [False, True, True])
    # PushCube's grid: (-0.3, -0.375, -0.05) to (0.45, 0.375, 0.7) m, 48^3: 1.5625 cm voxels;
    # the cube straight along +y from the centre of voxel (10, 10, *)
    v = 1.5625
    pos = {TASK: {s: [-0.3 + 10.5 * v / 100, 0.2, 0.0] for s in SEEDS}}
    doc = move_directions(ua, "ua-calibrated", baseline=(greedy, "greedy"), tasks=[TASK],
                          grid=48, positions=pos)  # fmt: skip
    t = doc["tasks"][TASK]
    got = [(m["seed"], m["keyframe"], m["outcome"], m["up"], m["towards"]) for m in t["moves"]]
    assert got == [(SEEDS[0], 0, "won", pytest.approx(v), pytest.approx(2 * v)),
                   (SEEDS[1], 0, "lost", pytest.approx(0), pytest.approx(-v)),
                   (SEEDS[1], 1, "lost", pytest.approx(2 * v), pytest.approx(0))]  # fmt: skip
    s = t["summary"]
    assert s["first/won"]["up"] == pytest.approx(v)
    assert s["first/lost"]["towards"] == pytest.approx(-v)
    assert s["first/all"]["moves"] == 2 and s["later/lost"]["up"] == pytest.approx(2 * v)
    assert s["first/all"]["length"] == pytest.approx(v * (math.sqrt(5) + 1) / 2)
    assert "first/same" not in s and t["episodes"] == 3
    assert plot_moves(doc, tmp_path / "moves.png").stat().st_size > 10_000


def test_sweep_rows_of_every_candidate_but_level():
    rows = json.loads(open("checkpoints/ten_task/calibration/selector.json").read())["candidates"]
    found = {k: sweep_row(rows, s) for k, s in CANDIDATES.items()}
    assert found["level-5"] is None  # the sweep predates it
    assert found["released"]["search_step"] == 2 and found["released"]["method"] == "sparse"
    assert found["restricted-1.5"]["beta"] == 0.3 and found["exact-5"]["tau"] == 5.0
    assert all(r["temperature_mode"] == "shared" for k, r in found.items() if r is not None)


def test_proxy_agreement_by_hand(tmp_path):
    folder = tmp_path / "tune"
    folder.mkdir()
    names = ["exact-2", "exact-5", "level-5"]
    first = 1_002_000
    (folder / "tune.json").write_text(json.dumps({
        "rule": {"looks": [4, 8]}, "seeds": {"first": first, "count": 8},
        "candidates": {n: CANDIDATES[n] for n in names}, "tasks": {"T1": {}, "T2": {}}}))  # fmt: skip
    # online success on the first 4 seeds; a 5th seed (the second look) is not counted
    online = {"T1": {"greedy": [1, 0, 0, 0], "exact-2": [1, 1, 0, 0], "exact-5": [1, 1, 1, 0],
                     "level-5": [1, 1, 1, 1]},
              "T2": {"greedy": [1, 1, 1, 0], "exact-2": [1, 1, 0, 0], "exact-5": [0, 0, 0, 0],
                     "level-5": [0, 0, 0, 0]}}  # fmt: skip
    log = EpisodeLog(folder / "episodes.jsonl")
    for task, per in online.items():
        for name, outs in per.items():
            for i, ok in enumerate([*outs, 0]):
                log.write({"task": task, "candidate": name, "seed": first + i, "success": ok})
    log.close()
    sel = tmp_path / "selector.json"
    sel.write_text(json.dumps({"candidates": [
        {"method": "greedy", "per_task": {"T1": 0.5, "T2": 0.9}},
        {"method": "exact", "tau": 2.0, "temperature_mode": "shared", "per_task": {"T1": 0.6, "T2": 0.7}},
        {"method": "exact", "tau": 5.0, "temperature_mode": "shared", "per_task": {"T1": 0.2, "T2": 0.1}},
    ]}))  # fmt: skip
    doc = proxy_agreement(folder, sel)
    assert doc["seeds"] == 4 and doc["unscored"] == ["level-5"]
    t1, t2 = doc["tasks"]["T1"], doc["tasks"]["T2"]
    # T1: offline 0.5 / 0.6 / 0.2, online 0.25 / 0.5 / 0.75 -> ranks reversed at the top
    assert t1["candidates"]["exact-5"] == {"offline": 0.2, "online": 0.75}
    assert t1["spearman"] == pytest.approx(-0.5) and t1["offline_best"] == "exact-2"
    assert t1["online_best"] == ["exact-5"] and not t1["agree"]
    # T2: both put greedy first (offline 0.9, online 0.75)
    assert t2["spearman"] == pytest.approx(1.0) and t2["agree"]
    assert doc["agree_tasks"] == 1
    # another offline score in place of the sweep's (e.g. the counterfactual one): level-5 too
    other = {"greedy": {"T1": 0.1, "T2": 0.9}, "exact-2": {"T1": 0.2, "T2": 0.8},
             "exact-5": {"T1": 0.3, "T2": 0.1}, "level-5": {"T1": 0.4, "T2": 0.2}}  # fmt: skip
    doc = proxy_agreement(folder, offline=other)
    assert doc["unscored"] == [] and doc["tasks"]["T1"]["spearman"] == pytest.approx(1.0)
    assert doc["tasks"]["T1"]["agree"] and doc["agree_tasks"] == 2
    with pytest.raises(ValueError, match="give one offline score"):
        proxy_agreement(folder, sel, offline=other)
