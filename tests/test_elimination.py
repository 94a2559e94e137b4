"""Successive elimination on paired outcomes (uatorchrl/evaluation/elimination.py).

The sign test against scipy's binomial test, the race's stops and decisions on hand-made
outcomes, the guard on a task where no candidate wins, and the stated error rate by simulation
on synthetic paired outcomes with known success rates.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from uatorchrl.evaluation.elimination import (
    EliminationRule,
    TaskRace,
    sign_test_greater,
    simulate,
)


def test_sign_test_matches_scipys_one_sided_binomial_test():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 40))
        a, b = rng.integers(0, 2, n), rng.integers(0, 2, n)
        a_only, b_only = int(((a == 1) & (b == 0)).sum()), int(((a == 0) & (b == 1)).sum())
        want = 1.0 if a_only + b_only == 0 else binomtest(a_only, a_only + b_only, 0.5,
                                                          alternative="greater").pvalue  # fmt: skip
        assert sign_test_greater(a, b) == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError, match="not paired"):
        sign_test_greater([1, 0], [1])


def test_rule_levels_and_bad_rules():
    rule = EliminationRule(looks=(20, 40, 60, 80), alpha=0.1)
    assert rule.test_level(8) == pytest.approx(0.1 / (3 * 7))  # 3 interim looks, 7 rivals
    assert EliminationRule(looks=(80,)).test_level(8) == pytest.approx(0.1 / 7)
    for bad in [(), (20, 20), (40, 20), (0, 10), (2.5,)]:
        with pytest.raises(ValueError, match="strictly increasing"):
            EliminationRule(looks=bad)
    with pytest.raises(ValueError, match="alpha"):
        EliminationRule(alpha=0.0)
    with pytest.raises(ValueError, match="guard_alpha"):
        EliminationRule(guard_alpha=1.0)
    with pytest.raises(ValueError, match="start with 'greedy'"):
        TaskRace(["a", "greedy"], rule)


def test_a_clearly_worse_candidate_stops_at_the_first_look_and_the_rest_play_on():
    rule = EliminationRule(looks=(10, 20, 30), alpha=0.1)
    race = TaskRace(["greedy", "a", "b", "c"], rule)
    level = 0.1 / (2 * 3)
    assert race.seeds_to_run() == {n: range(0, 10) for n in ["greedy", "a", "b", "c"]}
    g = np.array([1, 1, 1, 1, 1, 1, 0, 0, 0, 0])
    # c loses 6 of 6 discordant seeds to greedy: p = 1/64 < level = 0.0167; b 5 of 5: 1/32, no
    race.update({"greedy": g, "a": g, "b": np.r_[0, 0, 0, 0, 0, 1, 0, 0, 0, 0], "c": 0 * g})
    assert 2.0**-6 < level < 2.0**-5
    assert race.active == ["greedy", "a", "b"]
    assert race.eliminated["c"] == {"look": 10, "by": "greedy", "p": 2.0**-6, "level": level}
    assert race.seeds_to_run() == {n: range(10, 20) for n in ["greedy", "a", "b"]}
    with pytest.raises(ValueError, match="expected 10 outcomes"):
        race.update({"greedy": g, "a": g, "b": g[:3]})
    race.update({"greedy": g, "a": np.ones(10), "b": g})
    # b loses 9 of 9 discordant seeds to a (p 1/512) and 5 of 5 to greedy (1/32): a takes it;
    # greedy is never eliminated, whatever a does to it
    assert race.active == ["greedy", "a"] and not race.done
    assert race.eliminated["b"] == {"look": 20, "by": "a", "p": 2.0**-9, "level": level}
    race.update({"greedy": g, "a": np.ones(10)})
    assert race.done and race.seeds_to_run() == {}
    d = race.decision()
    assert d["winner"] == "a" and d["p_guard"] == pytest.approx(2.0**-8)  # 8 of 8 discordant
    assert d["chosen"] == "a" and d["guard_passed"]
    assert d["policies"]["a"]["vs_greedy"] == {"pairs": 30, "winner_only": 8, "greedy_only": 0}
    assert d["policies"]["c"] == {
        "episodes": 10, "successes": 0, "eliminated": race.eliminated["c"]}  # fmt: skip
    assert d["episodes"] == 10 + 20 + 2 * 30 and d["fixed_design_episodes"] == 4 * 30


def test_the_guard_keeps_greedy_where_no_candidate_wins():
    rule = EliminationRule(looks=(20, 40))
    race = TaskRace(["greedy", "a", "b"], rule)
    rng = np.random.default_rng(0)
    while not race.done:
        g = rng.integers(0, 2, 20)
        race.update({"greedy": g, "a": g, "b": g})  # the same outcomes as greedy
    d = race.decision()
    assert d["winner"] == "a"  # ties to the earlier candidate
    assert d["p_guard"] == 1.0 and not d["guard_passed"] and d["chosen"] == "greedy"


def test_a_task_whose_candidates_all_lose_stops_early_with_greedy():
    rule = EliminationRule(looks=(20, 40, 60, 80))
    race = TaskRace(["greedy", "a", "b"], rule)
    race.update({"greedy": np.ones(20), "a": np.zeros(20), "b": np.zeros(20)})
    assert race.done and race.active == ["greedy"]
    d = race.decision()
    assert d["chosen"] == "greedy" and d["winner"] is None and d["p_guard"] is None
    assert d["episodes"] == 60 and d["fixed_design_episodes"] == 240
    with pytest.raises(RuntimeError, match="still running"):
        TaskRace(["greedy", "a"], rule).decision()


def test_a_look_eliminates_against_the_same_rivals():
    """Two candidates that each lose to a third at one look fall together; neither survives
    because the other fell first."""
    rule = EliminationRule(looks=(12, 24), alpha=0.5)
    race = TaskRace(["greedy", "a", "b", "c"], rule)
    z, one = np.zeros(12), np.ones(12)
    race.update({"greedy": z, "a": z, "b": z, "c": one})
    assert race.active == ["greedy", "c"]
    assert {race.eliminated[n]["by"] for n in ("a", "b")} == {"c"}


@pytest.mark.parametrize(
    "rates",
    [
        {"greedy": 0.35, "a": 0.35, "b": 0.35, "c": 0.35},  # all best
        {"greedy": 0.5, "a": 0.45, "b": 0.1, "c": 0.45},  # two best, one far worse
    ],
)
def test_the_best_is_eliminated_at_most_alpha_of_the_time(rates):
    rule = EliminationRule(looks=(20, 40, 60, 80), alpha=0.1)
    s = simulate(rates, rule, draws=400, seed=1)
    # 400 draws: a binomial share at 0.1 exceeds 0.14 with probability < 0.5 %
    assert s["best_eliminated"] <= 0.14
    assert s["episodes"] <= s["fixed_design_episodes"]


def test_simulation_stops_the_worse_early_and_finds_a_clear_winner():
    rule = EliminationRule(looks=(20, 40, 60, 80), alpha=0.1)
    s = simulate({"greedy": 0.3, "a": 0.05, "b": 0.05, "c": 0.75}, rule, draws=200, seed=2)
    assert s["best_chosen"] >= 0.95 and s["guard_passed"] >= 0.95
    assert s["episodes"] < 0.75 * s["fixed_design_episodes"]  # a and b stop early
    # where nothing beats greedy the guard lets through only its nominal rate and the
    # selection's optimism (several candidates of greedy's rate)
    null = simulate({"greedy": 0.4, "a": 0.4, "b": 0.4, "c": 0.4}, rule, draws=300, seed=3)
    assert null["chosen_not_greedy_when_none_better"] == null["guard_passed"]
    assert 0.0 < null["guard_passed"] < 0.2
