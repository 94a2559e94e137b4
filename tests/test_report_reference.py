"""The evaluation report on hand-made episode rows, against values computed independently.

Two tasks, three strategies, paired seeds. T1 has 10 seeds, T2 only 6 of them (a run cut short),
so weighting tasks equally and weighting them by episodes give different averages. T1's
ua-calibrated succeeds in every episode and T2's greedy fails in every one: there the Wald SE is
0 and only the Wilson interval says how little 6 or 10 episodes show. Success and SE are written
out by hand, Wilson intervals come from scipy (and a closed form at 0 and n successes), McNemar's
p from scipy's binomial test on discordant pairs counted here.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy.stats import binomtest

from uatorchrl.evaluation.report import summarise
from uatorchrl.evaluation.stats import mcnemar_exact, paired_bootstrap, wilson_interval
from uatorchrl.evaluation.store import fingerprint

Z = 1.959963984540054
SEEDS = list(range(10))
RUN = {
    "checkpoint_sha256": "ab" * 32,
    "split": "test",
    "max_keyframes": 10,
    "cameras": "default",
    "tau": 5.0,
    "distance": "euclidean",
    "selection": "exact",
    "search_size": None,
    "temperatures_sha256": "cd" * 32,
    "tasks": ["T1", "T2"],
    "strategies": ["greedy", "ua-uncalibrated", "ua-calibrated"],
    "seeds": SEEDS,
    "bootstrap": 20_000,
}
OUTCOMES = {  # task -> strategy -> outcomes on the task's seeds 0, 1, 2, ...
    "T1": {
        "greedy": [1, 0, 1, 0, 1, 1, 0, 0, 1, 0],
        "ua-uncalibrated": [0, 1, 1, 0, 1, 1, 1, 0, 1, 0],
        "ua-calibrated": [1] * 10,  # every episode succeeds
    },
    "T2": {
        "greedy": [0] * 6,  # every episode fails
        "ua-uncalibrated": [0, 1, 0, 0, 0, 0],
        "ua-calibrated": [1, 1, 0, 0, 0, 0],
    },
}


def make_rows() -> list[dict]:
    rows = []
    for task, by_strategy in OUTCOMES.items():
        for s, outcomes in by_strategy.items():
            fp = fingerprint(RUN, s)
            for seed, ok in enumerate(outcomes):
                # an earlier attempt of the same episode with the opposite outcome: the last wins
                if seed == 0:
                    rows.append(_row(task, s, seed, not ok, fp))
                rows.append(_row(task, s, seed, ok, fp))
    # rows that are not this run's: each would change some number if it were counted
    other = fingerprint({**RUN, "tau": 9.0}, "ua-calibrated")
    rows.append(_row("T2", "ua-calibrated", 5, True, other))  # other settings
    other_greedy = fingerprint({**RUN, "max_keyframes": 5}, "greedy")
    rows.append(_row("T2", "greedy", 4, True, other_greedy))
    rows.append(_row("T1", "greedy", 99, True, fingerprint(RUN, "greedy")))  # seed not in run
    rows.append(_row("T2", "greedy", 7, True, fingerprint(RUN, "greedy")))  # 7 not run for T2
    rows.append(_row("T3", "greedy", 1, True, fingerprint(RUN, "greedy")))  # task not in run
    rows.append(_row("T1", "oracle", 1, True, "0" * 16))  # strategy not in run
    return rows


def _row(task, strategy, seed, ok, fp):
    return {
        "task": task,
        "strategy": strategy,
        "seed": seed,
        "success": bool(ok),
        "keyframes": 3 + seed % 2,
        "planning_failures": int(seed == 2),
        "changed": seed % 3,
        "fingerprint": fp,
    }


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    rows = make_rows()
    # without the stray T2 greedy seed 7 (see test_a_stray_seed_of_one_strategy_is_not_paired)
    rows.remove(next(r for r in rows if r["task"] == "T2" and r["seed"] == 7))
    out = tmp_path_factory.mktemp("report")
    result = summarise(RUN, rows, out)
    return result, out


# ----------------------------------------------------------------------------------------
# Wilson interval itself
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("k, n", [(0, 1), (0, 6), (1, 6), (3, 7), (5, 10), (16, 20), (10, 10)])
def test_wilson_equals_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(method="wilson")
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)


def test_wilson_hand_formula_and_edges():
    # 16 of 20 by hand: centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(...) / (1 + z^2/n)
    p, n, z2 = 0.8, 20, Z * Z
    centre = (p + z2 / 40) / (1 + z2 / 20)
    half = Z * math.sqrt(p * (1 - p) / n + z2 / 1600) / (1 + z2 / 20)
    assert wilson_interval(16, 20) == pytest.approx((centre - half, centre + half), abs=1e-12)
    # no / every success: the interval is [0, z^2 / (n + z^2)] / [n / (n + z^2), 1], not a point
    assert wilson_interval(0, 6) == (0.0, pytest.approx(z2 / (6 + z2)))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + z2)), 1.0)
    lo, hi = wilson_interval(5, 10, z=1.0)  # a 68 % interval is narrower than the 95 % one
    assert wilson_interval(5, 10)[0] < lo < 0.5 < hi < wilson_interval(5, 10)[1]
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="successes <= n"):
        wilson_interval(3, 2)


# ----------------------------------------------------------------------------------------
# Per task and strategy
# ----------------------------------------------------------------------------------------
def expected_cell(outcomes):
    k, n = sum(outcomes), len(outcomes)
    p = k / n
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return p, math.sqrt(p * (1 - p) / n), ci.low, ci.high, n


def test_per_task_success_se_and_wilson(report):
    result, _ = report
    for task, by_strategy in OUTCOMES.items():
        for s, outcomes in by_strategy.items():
            p, se, lo, hi, n = expected_cell(outcomes)
            got = result["per_task"][task][s]
            assert got["episodes"] == n, (task, s)
            assert got["success"] == pytest.approx(p, abs=1e-12), (task, s)
            assert got["se"] == pytest.approx(se, abs=1e-12), (task, s)
            assert got["ci_low"] == pytest.approx(lo, abs=1e-12), (task, s)
            assert got["ci_high"] == pytest.approx(hi, abs=1e-12), (task, s)
    # the degenerate cells: SE 0, but an interval of real width
    cal, greedy = result["per_task"]["T1"]["ua-calibrated"], result["per_task"]["T2"]["greedy"]
    assert cal["se"] == 0.0 and cal["ci_high"] == 1.0 and cal["ci_low"] < 0.75
    assert greedy["se"] == 0.0 and greedy["ci_low"] == 0.0 and greedy["ci_high"] > 0.35
    # the other columns are still there; keyframes 3 + seed % 2, failures on seed 2
    t1 = result["per_task"]["T1"]["greedy"]
    assert (t1["keyframes"], t1["mean_keyframes"]) == (35, 3.5)
    assert (t1["planning_failures"], t1["changed_keyframes"]) == (1, 9)
    assert result["per_task"]["T2"]["greedy"]["keyframes"] == 3 * 3 + 4 * 3


def test_average_weights_tasks_equally(report):
    result, _ = report
    for s in RUN["strategies"]:
        cells = [expected_cell(OUTCOMES[t][s]) for t in ("T1", "T2")]
        mean = (cells[0][0] + cells[1][0]) / 2
        se = math.sqrt(cells[0][1] ** 2 + cells[1][1] ** 2) / 2
        got = result["average"][s]
        assert got["success"] == pytest.approx(mean, abs=1e-12), s
        assert got["se"] == pytest.approx(se, abs=1e-12), s
        assert got["episodes"] == 16
    # by episodes it would be 5/16 for greedy; equally weighted it is (5/10 + 0/6) / 2
    assert result["average"]["greedy"]["success"] == pytest.approx(0.25)
    assert result["average"]["ua-calibrated"]["success"] == pytest.approx((1 + 2 / 6) / 2)


# ----------------------------------------------------------------------------------------
# Paired comparisons
# ----------------------------------------------------------------------------------------
def discordant(a, b):
    return sum(x and not y for x, y in zip(a, b)), sum(y and not x for x, y in zip(a, b))


@pytest.mark.parametrize("strategy", ["ua-uncalibrated", "ua-calibrated"])
def test_paired_differences_and_mcnemar(report, strategy):
    result, _ = report
    comp = result["comparisons"][f"{strategy} - greedy"]
    pooled = [0, 0]
    diffs = []
    for task in ("T1", "T2"):
        a, b = OUTCOMES[task][strategy], OUTCOMES[task]["greedy"]
        a_only, b_only = discordant(a, b)
        pooled[0] += a_only
        pooled[1] += b_only
        got = comp["per_task"][task]
        diff = sum(a) / len(a) - sum(b) / len(b)
        diffs.append(diff)
        assert got["difference"] == pytest.approx(diff, abs=1e-12)
        assert (got["a_only"], got["b_only"], got["pairs"]) == (a_only, b_only, len(a))
        p = binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
        assert got["p_value"] == pytest.approx(p, abs=1e-12)
    assert (comp["mcnemar"]["a_only"], comp["mcnemar"]["b_only"]) == tuple(pooled)
    p = binomtest(pooled[0], sum(pooled), 0.5).pvalue
    assert comp["mcnemar"]["p_value"] == pytest.approx(p, abs=1e-12)
    overall = comp["overall"]
    # the point estimate is exactly the equal-weight mean of the per-task differences
    assert overall["difference"] == pytest.approx(np.mean(diffs), abs=1e-12)
    assert overall["ci_low"] <= overall["difference"] <= overall["ci_high"]
    assert (overall["n_tasks"], overall["n_pairs"]) == (2, 16)


def test_mcnemar_hand_values(report):
    result, _ = report
    comp = result["comparisons"]["ua-calibrated - greedy"]
    # T1: 5 wins, 0 losses -> two-sided 2 * 2**-5; T2: 2 wins -> 2 * 2**-2; pooled 7 wins -> 2 * 2**-7
    assert comp["per_task"]["T1"]["p_value"] == pytest.approx(2 / 32)
    assert comp["per_task"]["T2"]["p_value"] == pytest.approx(2 / 4)
    assert comp["mcnemar"]["p_value"] == pytest.approx(2 / 128)
    # T1 ua-uncalibrated: 2 wins (seeds 1, 6), 1 loss (seed 0) -> p = 1
    t1 = result["comparisons"]["ua-uncalibrated - greedy"]["per_task"]["T1"]
    assert (t1["a_only"], t1["b_only"], t1["p_value"]) == (2, 1, pytest.approx(1.0))
    # symmetric in the sense of a two-sided test: swapping a and b keeps p
    a, b = OUTCOMES["T1"]["ua-calibrated"], OUTCOMES["T1"]["greedy"]
    assert mcnemar_exact(b, a)["p_value"] == pytest.approx(mcnemar_exact(a, b)["p_value"])


def test_stratified_bootstrap_against_the_analytic_se(report):
    """Each task's seeds are resampled separately, so the bootstrap SE of the equal-weight mean
    is sqrt(sum_t var_t / n_t) / T (population variance of the task's paired differences)."""
    result, _ = report
    overall = result["comparisons"]["ua-calibrated - greedy"]["overall"]
    d = [
        np.subtract(OUTCOMES[t]["ua-calibrated"], OUTCOMES[t]["greedy"]).astype(float)
        for t in ("T1", "T2")
    ]
    se = math.sqrt(sum(x.var() / x.size for x in d)) / 2
    assert overall["se"] == pytest.approx(se, rel=0.05)
    # every paired difference is 0 or 1, so is every resample's mean
    assert 0.0 <= overall["ci_low"] < overall["ci_high"] <= 1.0
    # a direct call agrees with the report's (same resampling seed)
    direct = paired_bootstrap(
        {t: np.array(OUTCOMES[t]["ua-calibrated"]) for t in ("T1", "T2")},
        {t: np.array(OUTCOMES[t]["greedy"]) for t in ("T1", "T2")},
        n_boot=RUN["bootstrap"],
        seed=0,
    )
    assert direct == overall


# ----------------------------------------------------------------------------------------
# Rows of other runs are ignored; the files on disk
# ----------------------------------------------------------------------------------------
def test_rows_of_other_settings_seeds_and_tasks_are_ignored(report, tmp_path):
    result, _ = report
    assert set(result["per_task"]) == {"T1", "T2"}
    assert result["per_task"]["T2"]["greedy"]["episodes"] == 6  # not 7: seed 4's other row
    assert result["per_task"]["T2"]["ua-calibrated"]["success"] == pytest.approx(2 / 6)
    assert result["per_task"]["T1"]["greedy"]["episodes"] == 10  # seed 99 is not in the run
    # the report from only this run's rows is the same report
    clean = [r for r in make_rows() if r["strategy"] in RUN["strategies"]]
    clean = [r for r in clean if r["fingerprint"] == fingerprint(RUN, r["strategy"])]
    clean = [r for r in clean if r["task"] in RUN["tasks"] and r["seed"] in SEEDS]
    clean = [r for r in clean if not (r["task"] == "T2" and r["seed"] >= 6)]
    last = {}
    for r in clean:
        last[(r["task"], r["strategy"], r["seed"])] = r
    again = summarise(RUN, list(last.values()), tmp_path)
    assert again["per_task"] == result["per_task"]
    assert again["average"] == result["average"]
    assert again["comparisons"] == result["comparisons"]


def test_a_stray_seed_of_one_strategy_is_not_paired(tmp_path):
    """T2 greedy gets seed 7 (run for no other strategy): a 7th greedy episode, but the paired
    comparison still uses the 6 common seeds."""
    result = summarise(RUN, make_rows(), tmp_path)
    assert result["per_task"]["T2"]["greedy"]["episodes"] == 7
    assert result["per_task"]["T2"]["greedy"]["success"] == pytest.approx(1 / 7)
    comp = result["comparisons"]["ua-calibrated - greedy"]["per_task"]["T2"]
    assert comp["pairs"] == 6 and comp["difference"] == pytest.approx(2 / 6)


def test_files_on_disk(report):
    result, out = report
    assert json.loads((out / "results.json").read_text())["per_task"] == result["per_task"]
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    by = {(r["task"], r["strategy"]): r for r in rows}
    assert len(rows) == 2 * 3 + 3
    for task, by_strategy in OUTCOMES.items():
        for s, outcomes in by_strategy.items():
            p, se, lo, hi, n = expected_cell(outcomes)
            r = by[task, s]
            assert int(r["episodes"]) == n
            for key, value in (("success", p), ("se", se), ("ci_low", lo), ("ci_high", hi)):
                assert float(r[key]) == pytest.approx(value, abs=1e-12), (task, s, key)
    assert (
        by["average", "greedy"]["ci_low"] == ""
        and float(by["average", "greedy"]["success"]) == 0.25
    )
    md = (out / "results.md").read_text()
    for task, by_strategy in OUTCOMES.items():
        cells = []
        for s in RUN["strategies"]:
            p, se, lo, hi, _ = expected_cell(by_strategy[s])
            cells.append(f"{100 * p:.1f} ± {100 * se:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        assert f"| {task} | " + " | ".join(cells) in md, task
    assert (
        "| T1 | 50.0 ± 15.8 [23.7, 76.3] | 60.0 ± 15.5 [31.3, 83.2] | 100.0 ± 0.0 [72.2, 100.0]"
        in md
    )
    assert "| T2 | 0.0 ± 0.0 [0.0, 39.0] |" in md
    assert "**25.0 ± 7.9**" in md  # the average: (50 + 0) / 2 ± sqrt(15.8^2 + 0) / 2
    assert (out / "figure2.png").stat().st_size > 0
