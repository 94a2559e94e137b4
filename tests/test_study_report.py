"""study.json and variations.json from real evaluation folders (run.json + episodes.jsonl as
``uatorchrl evaluate`` writes them) against hand computations: Holm by its definition, McNemar
by scipy's binomial test on the counted discordant pairs, the paired difference by hand."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy.stats import binomtest

from uatorchrl.cli import main
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    KEYFRAMES_FILE,
    EpisodeLog,
    fingerprint,
    keyframe_blocks,
    write_run_file,
)
from uatorchrl.studies.study_report import (
    holm,
    load_arm,
    parse_arm,
    parse_comparison,
    parse_quality_point,
    parse_variation,
    quality_document,
    selector_moves,
    study_document,
    variations_document,
)

TASKS = ["PickCube-v1", "PushCube-v1", "StackCube-v1"]
SEEDS = list(range(2_000_000, 2_000_040))


def _run(strategies, sha="ab" * 32, split="test", seeds=SEEDS):
    return {
        "checkpoint_sha256": sha, "temperatures_sha256": "cd" * 32,
        "signal_temperatures_sha256": "cd" * 32, "split": split, "max_keyframes": 10,
        "cameras": "default", "tau": 5.0, "distance": "euclidean", "selection": "exact",
        "search_size": None, "selector_extra": None, "tasks": TASKS, "strategies": strategies,
        "seeds": list(seeds),
    }  # fmt: skip


def _folder(path, outcomes, **kw):
    """outcomes: strategy -> task -> seed -> success."""
    run = _run(list(outcomes), **kw)
    write_run_file(path, run)
    log = EpisodeLog(path / EPISODES_FILE)
    for s, per_task in outcomes.items():
        for task, seeds in per_task.items():
            for seed, ok in seeds.items():
                log.write({"strategy": s, "fingerprint": fingerprint(run, s), "task": task,
                           "seed": seed, "success": bool(ok), "keyframes": 3,
                           "planning_failures": 0})  # fmt: skip
    log.close()
    return path


def _draw(p, seed):
    rng = np.random.default_rng(seed)
    return {t: {s: bool(rng.random() < p[i]) for s in SEEDS} for i, t in enumerate(TASKS)}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    greedy = _draw([0.5, 0.7, 0.3], 1)
    cal = _draw([0.6, 0.7, 0.4], 2)
    uncal = _draw([0.55, 0.65, 0.35], 3)
    _folder(root / "main", {"greedy": greedy, "ua-calibrated": cal, "ua-uncalibrated": uncal})
    released = {
        t: dict(itertools.islice(v.items(), 25)) for t, v in _draw([0.4, 0.6, 0.3], 4).items()
    }
    _folder(root / "released", {"ua-calibrated": released})
    return root, {"greedy": greedy, "ua-calibrated": cal, "ua-uncalibrated": uncal,
                  "released": released}  # fmt: skip


def test_holm_by_its_definition():
    rng = np.random.default_rng(0)
    for m in (1, 2, 3, 5):
        p = rng.random(m) ** 2
        want = np.empty(m)
        order = np.argsort(p)
        running = 0.0
        for rank, i in enumerate(order):  # step down: (m - rank) p_(rank), never below earlier
            running = max(running, min(1.0, (m - rank) * p[i]))
            want[i] = running
        assert holm(p.tolist()) == pytest.approx(want.tolist(), abs=1e-12)
    assert holm([0.01, 0.01]) == [0.02, 0.02]  # ties
    assert holm([0.9, 0.8]) == [1.0, 1.0]  # capped


def test_study_document_against_hand_counts(folders):
    root, out = folders
    arms = {
        "greedy": (root / "main", "greedy"),
        "ua-calibrated": (root / "main", "ua-calibrated"),
        "ua-uncalibrated": (root / "main", "ua-uncalibrated"),
        "released": (root / "released", "ua-calibrated"),
    }
    doc = study_document(
        arms,
        secondary=[("ua-uncalibrated", "greedy"), ("released", "greedy"),
                   ("ua-calibrated", "ua-uncalibrated")],
        n_boot=2000,
    )  # fmt: skip
    assert doc["checkpoint_sha256"] == "ab" * 32
    assert doc["seeds"] == {"split": "test", "first": SEEDS[0], "count": len(SEEDS)}
    for t in TASKS:
        for name in arms:
            row = doc["tasks"][t][name]
            assert row["episodes"] == len(out[name][t])
            assert row["successes"] == sum(out[name][t].values())
    comps = {(c["a"], c["b"]): c for c in doc["comparisons"]}
    for (a, b), c in comps.items():
        # by hand: pairs on the shared seeds, equal-weight mean of per-task differences
        diffs, a_only, b_only, pairs = [], 0, 0, 0
        for t in TASKS:
            seeds = sorted(set(out[a][t]) & set(out[b][t]))
            x = np.array([out[a][t][s] for s in seeds], dtype=float)
            y = np.array([out[b][t][s] for s in seeds], dtype=float)
            diffs.append(100 * (x.mean() - y.mean()))
            a_only += int(((x == 1) & (y == 0)).sum())
            b_only += int(((x == 0) & (y == 1)).sum())
            pairs += len(seeds)
            pt = c["per_task"][t]
            assert pt["diff_points"] == pytest.approx(diffs[-1])
            assert pt["ci95"][0] <= pt["diff_points"] <= pt["ci95"][1]
        assert c["pairs"] == pairs and (c["a_only"], c["b_only"]) == (a_only, b_only)
        assert c["diff_points"] == pytest.approx(np.mean(diffs))
        want_p = binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
        assert c["p_mcnemar"] == pytest.approx(want_p)
        assert c["ci95"][0] < c["diff_points"] < c["ci95"][1]
    assert comps["released", "greedy"]["pairs"] == 3 * 25  # only the seeds both ran
    assert comps["ua-calibrated", "greedy"]["role"] == "primary"
    assert comps["ua-calibrated", "greedy"]["p_holm"] is None  # not in the family
    family = [c for c in doc["comparisons"] if c["role"] == "secondary"]
    assert [c["p_holm"] for c in family] == holm([c["p_mcnemar"] for c in family])


def test_secondary_comparisons_on_the_first_seeds_only(folders):
    # the plan: secondary comparisons on the first 100 seeds per task while the arms ran 150;
    # here the first 10 of 40 (released ran 25): the primary keeps every shared seed
    root, out = folders
    arms = {s: (root / "main", s) for s in ("greedy", "ua-calibrated", "ua-uncalibrated")}
    arms["released"] = (root / "released", "ua-calibrated")
    doc = study_document(
        arms, secondary=[("ua-uncalibrated", "greedy"), ("released", "greedy")], n_boot=300,
        secondary_seeds=10,
    )  # fmt: skip
    comps = {(c["a"], c["b"]): c for c in doc["comparisons"]}
    assert comps["ua-calibrated", "greedy"]["pairs"] == 3 * len(SEEDS)
    assert "seeds_per_task" not in comps["ua-calibrated", "greedy"]
    for a in ("ua-uncalibrated", "released"):
        c = comps[a, "greedy"]
        assert c["pairs"] == 3 * 10 and c["seeds_per_task"] == 10
        diffs = [
            100 * np.mean([out[a][t][x] - out["greedy"][t][x] for x in SEEDS[:10]]) for t in TASKS
        ]  # by hand, on seeds 2,000,000-2,000,009
        assert c["diff_points"] == pytest.approx(np.mean(diffs))
    family = [comps["ua-uncalibrated", "greedy"], comps["released", "greedy"]]
    assert [c["p_holm"] for c in family] == holm([c["p_mcnemar"] for c in family])


def test_study_errors(folders, tmp_path):
    root, _ = folders
    with pytest.raises(ConfigError, match="not 'name=<evaluate folder>"):
        parse_arm("greedy")
    assert parse_arm("greedy=outputs/x") == ("greedy", "outputs/x", "greedy")
    with pytest.raises(ConfigError, match="not 'a vs b'"):
        parse_comparison("ua-calibrated - greedy")
    with pytest.raises(ConfigError, match="holds no run.json"):
        study_document({"greedy": (tmp_path, "greedy")})
    with pytest.raises(ConfigError, match="not 'ua-uncalibrated'"):
        study_document({"ua-uncalibrated": (root / "released", "ua-uncalibrated")})
    with pytest.raises(ConfigError, match="name arms \\['nobody'\\]"):
        study_document(
            {"greedy": (root / "main", "greedy")}, primary=[("nobody", "greedy")], n_boot=10
        )
    other = _folder(tmp_path / "other", {"greedy": _draw([0.5] * 3, 9)}, sha="ff" * 32)
    with pytest.raises(ConfigError, match="differ in checkpoint_sha256.*across_policies=true"):
        study_document(
            {"greedy": (other, "greedy"), "ua-calibrated": (root / "main", "ua-calibrated")},
            n_boot=10,
        )
    test_split = _folder(tmp_path / "calib", {"greedy": _draw([0.5] * 3, 9)}, split="calib")
    with pytest.raises(ConfigError, match="differ in split"):  # policies: still one split
        study_document({"greedy": (test_split, "greedy"), "ua": (root / "main", "ua-calibrated")},
                       n_boot=10, across_policies=True)  # fmt: skip


def test_policies_compared_on_the_same_seeds(tmp_path):
    # one policy's greedy against another's on the same seeds: the paired difference by hand
    longer = {t: {s: True for s in SEEDS} for t in TASKS}  # every seed
    shorter = {t: {s: s % 4 == 0 for s in SEEDS} for t in TASKS}  # one seed in four
    a = _folder(tmp_path / "long", {"greedy": longer}, sha="aa" * 32)
    b = _folder(tmp_path / "short", {"greedy": shorter}, sha="bb" * 32)
    doc = study_document({"greedy": (a, "greedy"), "greedy-short": (b, "greedy")},
                         primary=[("greedy", "greedy-short")], n_boot=200,
                         across_policies=True)  # fmt: skip
    assert doc["checkpoint_sha256"] == "aa" * 32  # the primary's first arm's policy
    assert doc["arms"]["greedy"]["checkpoint_sha256"] == "aa" * 32
    assert doc["arms"]["greedy-short"]["checkpoint_sha256"] == "bb" * 32
    (c,) = doc["comparisons"]
    assert c["pairs"] == len(TASKS) * len(SEEDS) and c["diff_points"] == pytest.approx(75.0)
    assert (c["a_only"], c["b_only"]) == (len(TASKS) * 30, 0)


def test_the_study_command_writes_json_and_figure(folders, tmp_path, capsys):
    root, _ = folders
    out = tmp_path / "results" / "study.json"
    args = [
        "study", f"arms=[greedy={root / 'main'},ua-calibrated={root / 'main'}]", "secondary=[]",
        f"out={out}", "bootstrap=500", "temperatures=null",
    ]  # fmt: skip
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert [(c["a"], c["b"]) for c in doc["comparisons"]] == [("ua-calibrated", "greedy")]
    assert (out.parent / "gain_per_task.png").stat().st_size > 10_000
    assert "ua-calibrated - greedy (primary)" in capsys.readouterr().out
    assert main(["study", "arms=[greedy]", f"out={out}"]) == 2  # a clear error, no traceback
    # another name beside it: its figure takes its stem and leaves the first study's alone
    before = (out.parent / "gain_per_task.png").read_bytes()
    other = out.parent / "tuned_study.json"
    assert main([*args[:-3], f"out={other}", "bootstrap=500", "temperatures=null"]) == 0
    assert (out.parent / "tuned_study_gain_per_task.png").stat().st_size > 10_000
    assert (out.parent / "gain_per_task.png").read_bytes() == before


def test_variations_document(folders, tmp_path):
    root, out = folders
    shifted = _folder(tmp_path / "cam", {"greedy": _draw([0.2] * 3, 5),
                                         "ua-calibrated": _draw([0.3] * 3, 6)})  # fmt: skip
    doc = variations_document(
        [
            {"name": "nominal", "magnitude": 0.0,
             "arms": {s: (root / "main", s) for s in ("greedy", "ua-calibrated")}},
            {"name": "camera_shift", "magnitude": 1.0,
             "arms": {s: (shifted, s) for s in ("greedy", "ua-calibrated")}},
        ],
        n_boot=200,
    )  # fmt: skip
    names = [(v["name"], v["magnitude"]) for v in doc["variations"]]
    assert names == [("nominal", 0.0), ("camera_shift", 1.0)]
    nominal = doc["variations"][0]
    assert nominal["tasks"]["PickCube-v1"]["greedy"] == {
        "episodes": len(SEEDS), "successes": sum(out["greedy"]["PickCube-v1"].values())}  # fmt: skip
    (c,) = nominal["comparisons"]
    assert {"a", "b", "pairs", "diff_points", "ci95", "p_mcnemar"} <= set(c)
    assert "p_holm" not in c and c["pairs"] == 3 * len(SEEDS)
    # the same through the command
    vout = tmp_path / "variations.json"
    args = ["study", f"arms=[greedy={root / 'main'},ua-calibrated={root / 'main'}]",
            "secondary=[]", f"out={tmp_path / 'study.json'}", "bootstrap=200",
            f"variations=[nominal@0={root / 'main'},camera_shift@1.0={shifted}]",
            "variation_comparisons=[ua-calibrated vs greedy]", f"variations_out={vout}"]  # fmt: skip
    assert main(args) == 0
    assert json.loads(vout.read_text()) == doc
    with pytest.raises(ConfigError, match="not 'name@magnitude"):
        parse_variation("camera_shift=outputs/x")


def test_variations_document_takes_every_entry_on_the_tasks_all_of_them_ran(folders, tmp_path):
    # the nominal run has a task (StackCube) the varied run left out: its average must be over
    # the two shared tasks, or the nominal point sits higher or lower for another reason
    root, out = folders
    two = TASKS[:2]
    draws = {t: v for t, v in _draw([0.1, 0.2, 0.0], 31).items() if t in two}
    varied = _folder(tmp_path / "stale", {"greedy": draws})
    entries = [
        {"name": "nominal", "magnitude": 0.0, "arms": {"greedy": (root / "main", "greedy")}},
        {"name": "stale_calibration", "magnitude": 1.0, "arms": {"greedy": (varied, "greedy")}},
    ]
    doc = variations_document(entries, n_boot=200)
    assert doc["tasks"] == two
    nominal, stale = doc["variations"]
    assert set(nominal["tasks"]) == set(two)
    assert nominal["average"]["greedy"]["success_points"] == pytest.approx(
        100 * np.mean([np.mean(list(out["greedy"][t].values())) for t in two])
    )
    assert stale["against_nominal"][0]["pairs"] == 2 * len(SEEDS)
    # tasks given: taken as given
    one = variations_document(entries, tasks=["PushCube-v1"], n_boot=200)
    assert one["tasks"] == ["PushCube-v1"]
    assert one["variations"][0]["average"]["greedy"]["success_points"] == pytest.approx(
        100 * np.mean(list(out["greedy"]["PushCube-v1"].values()))
    )
    # no shared task: a clear error
    other = _folder(tmp_path / "other", {"greedy": {"StackCube-v1": {SEEDS[0]: True}}})
    with pytest.raises(ConfigError, match="share no task"):
        variations_document(
            [entries[1], {"name": "x", "magnitude": 1.0, "arms": {"greedy": (other, "greedy")}}],
            n_boot=10,
        )


def test_quality_document_on_the_seeds_every_snapshot_ran(folders, tmp_path):
    root, out = folders
    # two snapshots on the first 20 seeds (their own checkpoints); the final policy's folder
    # holds 40: its point must be taken on the 20 shared seeds only
    first20 = SEEDS[:20]

    def snap(name, sha, pg, pc, seed):
        g, c = _draw(pg, seed), _draw(pc, seed + 1)
        cut = {s: {t: {x: v[x] for x in first20} for t, v in d.items()} for s, d in
               (("greedy", g), ("ua-calibrated", c))}  # fmt: skip
        return _folder(tmp_path / name, cut, sha=sha, seeds=first20), cut

    s1, o1 = snap("s1500", "11" * 32, [0.2, 0.3, 0.1], [0.4, 0.4, 0.3], 7)
    s3, o3 = snap("s3000", "33" * 32, [0.4, 0.5, 0.2], [0.5, 0.5, 0.3], 9)
    points = [
        {"name": "final", "step": 6000, "folder": root / "main"},
        {"name": "step1500", "step": 1500, "folder": s1},
        {"name": "step3000", "step": 3000, "folder": s3},
    ]
    doc = quality_document(points, n_boot=300)
    assert [p["step"] for p in doc["points"]] == [1500, 3000, 6000]  # sorted by step
    assert doc["pairs_per_point"] == 3 * 20 and doc["tasks"] == TASKS
    final_cut = {s: {t: {x: out[s][t][x] for x in first20} for t in TASKS}
                 for s in ("greedy", "ua-calibrated")}  # fmt: skip
    for p, o in zip(doc["points"], (o1, o3, final_cut)):
        g = [np.mean([o["greedy"][t][x] for x in first20]) for t in TASKS]
        c = [np.mean([o["ua-calibrated"][t][x] for x in first20]) for t in TASKS]
        assert p["quality_points"] == pytest.approx(100 * np.mean(g))  # by hand
        assert p["diff_points"] == pytest.approx(100 * (np.mean(c) - np.mean(g)))
        assert p["quality_ci95"][0] <= p["quality_points"] <= p["quality_ci95"][1]
        a_only = sum(o["ua-calibrated"][t][x] and not o["greedy"][t][x] for t in TASKS
                     for x in first20)  # fmt: skip
        b_only = sum(o["greedy"][t][x] and not o["ua-calibrated"][t][x] for t in TASKS
                     for x in first20)  # fmt: skip
        assert (p["a_only"], p["b_only"]) == (a_only, b_only)
        assert p["p_mcnemar"] == pytest.approx(
            binomtest(a_only, a_only + b_only).pvalue if a_only + b_only else 1.0
        )
    assert doc["points"][0]["checkpoint_sha256"] == "11" * 32
    # the command writes quality.json and the figure
    qout = tmp_path / "q" / "quality.json"
    args = ["study", f"arms=[greedy={root / 'main'},ua-calibrated={root / 'main'}]",
            "secondary=[]", f"out={tmp_path / 'study.json'}", "bootstrap=300",
            f"quality=[step1500@1500={s1},step3000@3000={s3},final@6000={root / 'main'}]",
            f"quality_out={qout}"]  # fmt: skip
    assert main(args) == 0
    assert json.loads(qout.read_text()) == doc
    assert (qout.parent / "gain_vs_quality.png").stat().st_size > 10_000
    # errors: the same checkpoint twice, no shared scene, a bad spec
    with pytest.raises(ConfigError, match="same checkpoint"):
        quality_document([{**points[1], "name": "x"}, points[1]], n_boot=10)
    other = _folder(tmp_path / "other", {"greedy": {t: {7: True} for t in TASKS},
                                         "ua-calibrated": {t: {7: False} for t in TASKS}},
                    sha="77" * 32, seeds=[7])  # fmt: skip
    with pytest.raises(ConfigError, match="share no"):
        quality_document([points[1], {"name": "o", "step": 1, "folder": other}], n_boot=10)
    with pytest.raises(ConfigError, match="not 'name@step"):
        parse_quality_point("step1500@1.5=outputs/x")


def test_degradation_runs_of_greedy_alone_and_the_success_figure(folders, tmp_path):
    root, out = folders
    draws = {m: _draw([0.5 - 0.2 * m] * 3, 20 + int(10 * m)) for m in (0.5, 1.0)}
    runs = {m: _folder(tmp_path / f"noise{m}", {"greedy": d}) for m, d in draws.items()}
    entries = [
        {
            "name": "nominal",
            "magnitude": 0.0,
            "arms": {s: (root / "main", s) for s in ("greedy", "ua-calibrated")},
        }
    ]
    entries += [{"name": "depth_noise", "magnitude": m, "arms": {"greedy": (f, "greedy")}}
                for m, f in runs.items()]  # fmt: skip
    doc = variations_document(entries, n_boot=300)
    nominal, half, one = doc["variations"]
    assert nominal["comparisons"] and half["comparisons"] == [] == one["comparisons"]
    for v, o in ((nominal, out["greedy"]), (half, draws[0.5]), (one, draws[1.0])):
        by_hand = 100 * np.mean([np.mean(list(o[t].values())) for t in TASKS])
        avg = v["average"]["greedy"]
        assert avg["success_points"] == pytest.approx(by_hand)
        assert avg["ci95"][0] <= avg["success_points"] <= avg["ci95"][1]
    assert nominal["average"]["ua-calibrated"]["success_points"] == pytest.approx(
        100 * np.mean([np.mean(list(out["ua-calibrated"][t].values())) for t in TASKS])
    )
    # the degradation, paired against nominal greedy on the same seeds, by hand
    assert "against_nominal" not in nominal
    (d,) = one["against_nominal"]
    assert d["arm"] == "greedy" and d["pairs"] == 3 * len(SEEDS)
    by_hand = [np.mean([draws[1.0][t][s] - out["greedy"][t][s] for s in SEEDS]) for t in TASKS]
    assert d["diff_points"] == pytest.approx(100 * np.mean(by_hand))
    assert d["per_task"]["PushCube-v1"]["diff_points"] == pytest.approx(100 * by_hand[1])
    worse = sum(out["greedy"][t][s] and not draws[1.0][t][s] for t in TASKS for s in SEEDS)
    better = sum(draws[1.0][t][s] and not out["greedy"][t][s] for t in TASKS for s in SEEDS)
    assert (d["a_only"], d["b_only"]) == (better, worse)
    assert d["p_mcnemar"] == pytest.approx(binomtest(better, better + worse).pvalue)
    # through the command: a greedy-only folder is taken as such, and the figure is written
    vout = tmp_path / "v" / "variations.json"
    args = ["study", f"arms=[greedy={root / 'main'},ua-calibrated={root / 'main'}]",
            "secondary=[]", f"out={tmp_path / 'study.json'}", "bootstrap=300",
            f"variations=[nominal@0={root / 'main'},depth_noise@0.5={runs[0.5]},"
            f"depth_noise@1={runs[1.0]}]", "variation_comparisons=[ua-calibrated vs greedy]",
            f"variations_out={vout}"]  # fmt: skip
    assert main(args) == 0
    assert json.loads(vout.read_text()) == doc
    assert (vout.parent / "success_vs_magnitude.png").stat().st_size > 10_000
    # the variation tables (scripts/variation_tables.py): one row per entry, the paired
    # degradation in the last column
    from uatorchrl.studies import variation_tables as mod  # noqa: PLC0415

    rows = [
        r for r in mod.variation_tables(doc).splitlines() if r.startswith("| depth_noise | 1 |")
    ]
    assert len(rows) == 1 and f"**{d['diff_points']:+.1f}**" in rows[0]
    assert f"{d['pairs']}, {d['p_mcnemar']:.2g} |" in rows[0]


def _moves_folder(path, ok=None):
    """greedy and ua-calibrated on four seeds of one task, with ua's keyframe log: seeds 0 and 2
    move (0 once, 2 twice), 1 and 3 never do."""
    seeds = SEEDS[:4]
    run = _run(["greedy", "ua-calibrated"], seeds=seeds)
    write_run_file(path, run)
    ok = ok or {"greedy": [False, True, True, False], "ua-calibrated": [True, True, False, False]}
    moved = {0: [0.0, 2.0, 0.0], 1: [0.0, 0.0, 0.0], 2: [1.0, 0.0, 2.0], 3: [0.0, 0.0, 0.0]}
    cm = {0: [0.0, 3.1, 0.0], 1: [0.0] * 3, 2: [1.56, 0.0, 3.0], 3: [0.0] * 3}
    eps, kfs = EpisodeLog(path / EPISODES_FILE), EpisodeLog(path / KEYFRAMES_FILE)
    for s in ("greedy", "ua-calibrated"):
        fp = fingerprint(run, s)
        for i, seed in enumerate(seeds):
            tag = {"strategy": s, "fingerprint": fp, "task": TASKS[0], "seed": seed}
            kfs.write_many(
                {**tag, "keyframe": k, "moved_voxels": moved[i][k] if s != "greedy" else 0.0,
                 "moved_cm": cm[i][k] if s != "greedy" else 0.0}
                for k in range(3)
            )  # fmt: skip
            eps.write({**tag, "success": ok[s][i], "keyframes": 3, "planning_failures": 0})
    eps.close()
    kfs.close()
    return path


def test_selector_moves_against_hand_counts(tmp_path):
    folder = _moves_folder(tmp_path / "moves")
    greedy, _ = load_arm(folder, "greedy")
    m = selector_moves(folder, "ua-calibrated", greedy)
    t = m[TASKS[0]]
    assert (t["episodes"], t["keyframes"], t["moved_keyframes"]) == (4, 12, 3)
    assert t["moved_cm_mean"] == pytest.approx((3.1 + 1.56 + 3.0) / 3)
    assert t["moved_cm_median"] == pytest.approx(3.0)
    # seeds 0 and 2 moved: ua won seed 0, greedy seed 2; the unmoved seeds agree
    assert t["moved"] == {"episodes": 2, "successes": 1, "baseline_successes": 1, "discordant": 2}
    assert t["unmoved"] == {
        "episodes": 2, "successes": 1, "baseline_successes": 1, "discordant": 0
    }  # fmt: skip
    assert m["all"] == t
    # the log read once and handed in (as `uatorchrl study` does for arms sharing a folder)
    assert selector_moves(folder, "ua-calibrated", greedy, blocks=keyframe_blocks(folder)) == m
    # greedy itself never moves
    assert selector_moves(folder, "greedy", greedy)["all"]["moved_keyframes"] == 0
    # through the command: every non-baseline arm with a keyframe log
    out = tmp_path / "study.json"
    args = [f"arms=[greedy={folder},ua-calibrated={folder}]", "secondary=[]", "bootstrap=200"]
    assert main(["study", *args, f"out={out}", "temperatures=null"]) == 0
    doc = json.loads(out.read_text())
    assert doc["selector_moves"]["ua-calibrated"][TASKS[0]] == t
    bad = ["study", *args, f"out={out}", "temperatures=null", "moves_baseline=greddy"]
    assert main(bad) == 2  # a mistyped baseline is an error, not a silent skip


def test_an_arm_of_another_condition_is_paired_with_its_own_greedy(tmp_path):
    # the second study's document holds the distractor run and the stale-calibration run on the
    # same seeds: the stale run's selector moves must be paired with the stale run's greedy (its
    # unmoved episodes then agree with it), not with the distractor run's, and a gain figure of
    # that comparison is drawn on request
    a = _moves_folder(tmp_path / "distractors")
    b = _moves_folder(
        tmp_path / "stale",
        ok={"greedy": [False, False, True, True], "ua-calibrated": [True, False, False, True]},
    )
    out = tmp_path / "r" / "study.json"
    args = [
        f"arms=[greedy={a},ua-calibrated={a},greedy@stale={b}:greedy,"
        f"ua-calibrated@stale={b}:ua-calibrated]",
        "secondary=[ua-calibrated@stale vs greedy@stale]", "bootstrap=200",
        "temperatures=null", f"out={out}",
    ]  # fmt: skip
    assert main(["study", *args, "gain_figures=[ua-calibrated@stale vs greedy@stale]"]) == 0
    moves = json.loads(out.read_text())["selector_moves"]
    assert set(moves) == {"ua-calibrated", "ua-calibrated@stale"}  # no greedy arm is "moved"
    own = selector_moves(b, "ua-calibrated", load_arm(b, "greedy")[0])
    assert moves["ua-calibrated@stale"] == own
    assert own["all"]["unmoved"]["discordant"] == 0  # paired with the distractor greedy: 2
    other = selector_moves(b, "ua-calibrated", load_arm(a, "greedy")[0])
    assert other["all"]["unmoved"]["discordant"] == 2
    fig = out.parent / "gain_per_task_ua-calibrated@stale_vs_greedy@stale.png"
    assert fig.stat().st_size > 10_000
    # a figure of a comparison the document does not hold: a clear error, before any file
    out.unlink()
    assert main(["study", *args, "gain_figures=[ua-calibrated vs greedy@stale]"]) == 2
    assert not out.exists()


def test_gain_figure_keeps_long_labels_inside(folders, tmp_path, monkeypatch):
    # the second study's arm names ("ua-calibrated@stale_calibration") made the gain axis'
    # label longer than the axis: it ran off the top and bottom of the PNG
    import uatorchrl.studies.study_report as report

    root, _ = folders
    long_a, long_b = "ua-calibrated@stale_calibration", "greedy@stale_calibration"
    doc = study_document(
        {long_b: (root / "main", "greedy"), long_a: (root / "main", "ua-calibrated")},
        primary=[(long_a, long_b)], n_boot=50,
    )  # fmt: skip
    seen = []
    save = report._save_figure

    def check(fig, path, footnote, *, bottom):
        fig.tight_layout(rect=(0, bottom, 1, 1))
        fig.canvas.draw()
        box = fig.bbox
        for ax in fig.axes:
            label = ax.yaxis.label.get_window_extent()
            seen.append(label.height)
            assert box.y0 <= label.y0 and label.y1 <= box.y1, ax.get_ylabel()
        return save(fig, path, footnote, bottom=bottom)

    monkeypatch.setattr(report, "_save_figure", check)
    report.plot_gain_per_task(doc, tmp_path / "g.png", a=long_a, b=long_b)
    assert seen and (tmp_path / "g.png").stat().st_size > 10_000
    assert report.gain_label("ua-calibrated", "greedy") == "ua-calibrated - greedy (points)"


def test_a_tuned_study_carries_each_task_s_profile_and_its_evidence(folders, tmp_path, capsys):
    from uatorchrl.deployment_profile import DeploymentProfile, TaskProfile

    root, _ = folders
    entries = {t: TaskProfile({"method": "greedy"}, evidence={"p_guard": 0.3}) for t in TASKS}
    entries[TASKS[0]] = TaskProfile({"method": "exact", "tau": 5.0}, evidence={"p_guard": 0.01})
    prof = DeploymentProfile(entries).save(tmp_path / "profile.json")
    out = tmp_path / "tuned_study.json"
    arms = f"arms=[greedy={root / 'main'},tuned={root / 'main'}:ua-calibrated]"
    base = ["study", arms, "primary=[tuned vs greedy]", "secondary=[]", f"out={out}",
            "bootstrap=200", "temperatures=null"]  # fmt: skip
    assert main([*base, f"profile={prof}"]) == 0
    doc = json.loads(out.read_text())
    assert doc["profiles"][TASKS[0]] == {
        "selector": {"method": "exact", "tau": 5.0}, "temperature_mode": "shared",
        "evidence": {"p_guard": 0.01}}  # fmt: skip
    assert set(doc["profiles"]) == set(TASKS)
    DeploymentProfile({TASKS[0]: entries[TASKS[0]]}).save(tmp_path / "short.json")
    assert main([*base, f"profile={tmp_path / 'short.json'}"]) == 2
    assert f"has no entry for ['{TASKS[1]}'" in capsys.readouterr().err


def test_a_folder_two_evaluations_filled_keeps_both_arms(tmp_path):
    # three strategies on the first 20 seeds, then two of them on all 40 (the third study's
    # layout): the second run.json keeps the first's settings, so every arm stays readable
    first = _draw([0.5, 0.7, 0.3], 1)
    _folder(tmp_path, {"greedy": first, "ua-calibrated": first, "ua-uncalibrated": first},
            seeds=SEEDS[:20])  # fmt: skip
    _folder(tmp_path, {"greedy": first, "ua-calibrated": first}, seeds=SEEDS)
    from uatorchrl.evaluation.store import run_configs
    from uatorchrl.studies.study_report import load_arm

    cfgs = run_configs(tmp_path)
    assert [c["strategies"] for c in cfgs] == [
        ["greedy", "ua-calibrated"],
        ["greedy", "ua-calibrated", "ua-uncalibrated"],
    ]
    greedy, _ = load_arm(tmp_path, "greedy")
    uncal, run = load_arm(tmp_path, "ua-uncalibrated")
    assert len(greedy) == 3 * 40 and len(uncal) == 3 * 20 and len(run["seeds"]) == 20
    # the first command again (a resume): greedy is still read on all 40 seeds
    _folder(tmp_path, {"greedy": first, "ua-calibrated": first, "ua-uncalibrated": first},
            seeds=SEEDS[:20])  # fmt: skip
    assert len(run_configs(tmp_path)) == 2
    assert len(load_arm(tmp_path, "greedy")[0]) == 3 * 40
    # a later run that covers the earlier one's episodes (every strategy, its seeds) drops it
    _folder(tmp_path, {"greedy": first, "ua-calibrated": first, "ua-uncalibrated": first})
    assert [c["strategies"] for c in run_configs(tmp_path)] == [
        ["greedy", "ua-calibrated", "ua-uncalibrated"]
    ]
    # another checkpoint: its fingerprints differ, so the earlier settings stay
    _folder(tmp_path, {"greedy": first}, sha="ef" * 32)
    assert len(run_configs(tmp_path)) == 2
