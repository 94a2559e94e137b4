"""Successive elimination on paired episode outcomes: choose one task's selector by rollouts.

Every policy of a task (greedy and the candidates) plays the same seeds, in blocks: at each
*look* ``n`` (seeds per policy so far, :attr:`EliminationRule.looks`) before the last, a
candidate ``c`` is eliminated if some other policy ``b`` still running (greedy included) beats
it on their paired outcomes by a one-sided exact sign test on the discordant seeds::

    P(Bin(n_b + n_c, 1/2) >= n_b) < alpha / ((L - 1) (m - 1))

(``n_b``: seeds where ``b`` succeeded and ``c`` failed; ``L`` looks, ``m`` policies). Eliminated
candidates play no more seeds; greedy always plays (it is the guard's reference). The task stops
when no candidate is left, or at the last look (the cap). There the candidate with the most
successes wins (ties: the earlier in the candidate order), and the **guard** keeps greedy
unless the winner beats greedy on all its pairs by a one-sided exact McNemar test,
``p < guard_alpha``.

Error rates, per task:

* *The best candidate is eliminated* with probability at most ``alpha``: it can only fall to a
  ``b`` with a success rate no higher than its own, for which each sign test rejects with
  probability at most the per-test level (seeds are independent scenes, so the pairs are i.i.d.
  and, given the number of discordant seeds, ``n_b`` is binomial with ``P <= 1/2``); the union
  over ``L - 1`` looks and ``m - 1`` rivals is ``alpha``. :func:`simulate` measures it.
* The guard's ``p`` is nominal: the winner was chosen on the same pairs, so a task where no
  candidate beats greedy passes the guard more often than ``guard_alpha`` (:func:`simulate`
  measures that too). A profile chosen this way is confirmed on fresh seeds, not by this ``p``.

A fixed design of the same power runs every policy on all ``looks[-1]`` seeds: the winner and the
guard are decided on the same ``looks[-1]`` pairs, so elimination only saves the episodes of the
candidates it drops (:attr:`TaskRace.episodes`).

Examples:
    Three policies on a task where ``"b"`` is clearly worse than greedy:

    >>> import numpy as np
    >>> rule = EliminationRule(looks=(10, 20), alpha=0.1)
    >>> race = TaskRace(["greedy", "a", "b"], rule)
    >>> race.seeds_to_run()
    {'greedy': range(0, 10), 'a': range(0, 10), 'b': range(0, 10)}
    >>> race.update({"greedy": np.ones(10), "a": np.ones(10), "b": np.zeros(10)})
    >>> race.active, race.eliminated["b"]["by"], race.eliminated["b"]["look"]
    (['greedy', 'a'], 'greedy', 10)
    >>> race.update({"greedy": np.r_[np.ones(6), np.zeros(4)], "a": np.ones(10)})
    >>> race.done, race.decision()["winner"], race.decision()["chosen"]
    (True, 'a', 'greedy')
    >>> round(race.decision()["p_guard"], 4)  # 4 discordant seeds, all a's: 1/16, not < 0.05
    0.0625
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["GREEDY", "EliminationRule", "TaskRace", "sign_test_greater", "simulate"]

GREEDY = "greedy"


def sign_test_greater(a: Sequence[int] | np.ndarray, b: Sequence[int] | np.ndarray) -> float:
    """One-sided exact sign (McNemar) test that ``a`` succeeds more often than ``b``.

    ``P(Bin(n, 1/2) >= a_only)`` over the ``n`` discordant pairs (``1.0`` without any).

    Examples:
        >>> sign_test_greater([1, 1, 1, 0], [0, 0, 0, 0])  # 3 of 3 discordant: 1/8
        0.125
        >>> sign_test_greater([0, 1], [1, 1])
        1.0
    """
    from scipy.stats import binom

    x, y = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if x.shape != y.shape:
        raise ValueError(f"outcomes are not paired ({x.shape} vs {y.shape})")
    a_only, b_only = int((x & ~y).sum()), int((~x & y).sum())
    n = a_only + b_only
    return 1.0 if n == 0 else float(binom.sf(a_only - 1, n, 0.5))


@dataclass(frozen=True)
class EliminationRule:
    """The rule of the module docstring, fixed before any episode runs.

    Attributes:
        looks: seeds per policy at each look, increasing; the last is the cap (no elimination
            there: the decision).
        alpha: per task, the probability of eliminating the best candidate is at most this.
        guard_alpha: the guard's one-sided McNemar level (winner against greedy).

    Raises:
        ValueError: looks not strictly increasing positive integers, or a level outside (0, 1).
    """

    looks: tuple[int, ...] = (20, 40, 60, 80)
    alpha: float = 0.10
    guard_alpha: float = 0.05

    def __post_init__(self) -> None:
        looks = tuple(self.looks)
        if (
            not looks
            or any(int(n) != n or n < 1 for n in looks)
            or list(looks) != sorted(set(looks))
        ):
            raise ValueError(
                f"looks must be strictly increasing seed counts >= 1, e.g. (20, 40, 60, 80); "
                f"got {self.looks!r}"
            )
        object.__setattr__(self, "looks", tuple(int(n) for n in looks))
        for name in ("alpha", "guard_alpha"):
            v = getattr(self, name)
            if not 0 < v < 1:
                raise ValueError(f"{name} must lie in (0, 1), got {v!r}")

    def test_level(self, policies: int) -> float:
        """The per-test level of an interim elimination among ``policies`` policies.

        Examples:
            >>> round(EliminationRule().test_level(8), 6)  # 0.1 / (3 looks x 7 rivals)
            0.004762
        """
        return self.alpha / (max(1, len(self.looks) - 1) * max(1, policies - 1))

    def to_dict(self) -> dict[str, Any]:
        return {"looks": list(self.looks), "alpha": self.alpha, "guard_alpha": self.guard_alpha}


class TaskRace:
    """One task's successive elimination (module docstring) over policies ``names``.

    ``names[0]`` must be ``"greedy"``; the candidates follow in tie order. Feed it the
    outcomes of :meth:`seeds_to_run` (seed *positions* within the task's seed list) with
    :meth:`update`, until :attr:`done`; then :meth:`decision`.
    """

    def __init__(self, names: Sequence[str], rule: EliminationRule) -> None:
        names = list(names)
        if not names or names[0] != GREEDY or len(set(names)) != len(names):
            raise ValueError(f"policies must start with 'greedy' and be distinct, got {names}")
        self.names, self.rule = names, rule
        self.active: list[str] = list(names)
        self.outcomes: dict[str, np.ndarray] = {n: np.zeros(0, dtype=np.int8) for n in names}
        self.eliminated: dict[str, dict[str, Any]] = {}
        self.look = 0  # index into rule.looks of the next look

    @property
    def done(self) -> bool:
        return self.look >= len(self.rule.looks) or self.active == [GREEDY]

    @property
    def seen(self) -> int:
        """Seeds every active policy has played."""
        return len(self.outcomes[GREEDY])

    def seeds_to_run(self) -> dict[str, range]:
        """Per active policy, the seed positions of the next block (empty when done)."""
        if self.done:
            return {}
        block = range(self.seen, self.rule.looks[self.look])
        return {n: block for n in self.active}

    def update(self, outcomes: Mapping[str, Sequence[int] | np.ndarray]) -> None:
        """Add the next block's 0/1 outcomes of every active policy, then look.

        Raises:
            ValueError: a missing policy or a block of the wrong length.
        """
        want = self.seeds_to_run()
        got = {n: np.asarray(outcomes.get(n, ()), dtype=np.int8).reshape(-1) for n in want}
        for n, block in want.items():  # all checked before any is added
            if len(got[n]) != len(block):
                raise ValueError(f"{n}: expected {len(block)} outcomes, got {len(got[n])}")
        for n in want:
            self.outcomes[n] = np.concatenate([self.outcomes[n], got[n]])
        n_seen = self.rule.looks[self.look]
        self.look += 1
        if self.look >= len(self.rule.looks):
            return  # the last look decides; it eliminates nothing
        level = self.rule.test_level(len(self.names))
        out = {}
        for c in self.active:
            if c == GREEDY:
                continue
            ps = {b: sign_test_greater(self.outcomes[b], self.outcomes[c]) for b in self.active}
            ps.pop(c)
            by = min(ps, key=lambda b: (ps[b], self.names.index(b)))
            if ps[by] < level:
                out[c] = {"look": n_seen, "by": by, "p": ps[by], "level": level}
        self.eliminated.update(out)  # all at once: a look's tests see the same set of rivals
        self.active = [n for n in self.active if n not in out]

    @property
    def episodes(self) -> int:
        """Policy-episodes played so far (against ``len(names) * looks[-1]`` for a fixed design)."""
        return int(sum(len(v) for v in self.outcomes.values()))

    def decision(self) -> dict[str, Any]:
        """The winner, the guard and the evidence (call when :attr:`done`).

        Returns:
            ``chosen`` (the winner if it passed the guard, else ``"greedy"``), ``winner`` (the
            best surviving candidate, ``None`` if none survived), ``p_guard`` (its one-sided
            McNemar p against greedy), ``guard_passed``, ``episodes``, ``fixed_design_episodes``
            and per policy ``episodes``, ``successes``, and where eliminated ``eliminated``
            (look, by, p, level).
        """
        if not self.done:
            raise RuntimeError("the race is still running: update it until done")
        survivors = [n for n in self.active if n != GREEDY]
        winner = p = None
        if survivors:
            winner = max(
                survivors, key=lambda n: (int(self.outcomes[n].sum()), -self.names.index(n))
            )
            p = sign_test_greater(self.outcomes[winner], self.outcomes[GREEDY])
        passed = p is not None and p < self.rule.guard_alpha
        per = {}
        for n in self.names:
            o = self.outcomes[n]
            per[n] = {"episodes": len(o), "successes": int(o.sum())}
            if n in self.eliminated:
                per[n]["eliminated"] = dict(self.eliminated[n])
        if winner is not None:
            g = self.outcomes[GREEDY]
            w = self.outcomes[winner]
            per[winner]["vs_greedy"] = {
                "pairs": len(w),
                "winner_only": int(((w == 1) & (g == 0)).sum()),
                "greedy_only": int(((w == 0) & (g == 1)).sum()),
            }
        return {
            "chosen": winner if passed else GREEDY,
            "winner": winner,
            "p_guard": p,
            "guard_passed": passed,
            "episodes": self.episodes,
            "fixed_design_episodes": len(self.names) * self.rule.looks[-1],
            "policies": per,
        }


def simulate(
    rates: Mapping[str, float],
    rule: EliminationRule,
    *,
    draws: int = 2000,
    shared: float = 0.7,
    seed: int = 0,
) -> dict[str, float]:
    """Run the rule on synthetic paired outcomes with known success rates.

    Each seed draws one uniform ``u`` shared by all policies with probability ``shared`` (paired
    policies agree on most seeds, as on a real scene) and one per policy otherwise; a policy
    with rate ``r`` succeeds when its uniform is below ``r``.

    Args:
        rates: ``"greedy"`` first, then the candidates in tie order, with their success rates.

    Returns:
        ``best_eliminated`` (share of draws in which a candidate with the highest rate was
        eliminated), ``best_chosen`` (the winner has the highest rate), ``guard_passed``,
        ``chosen_not_greedy_when_none_better`` (the guard passed although no candidate's rate
        exceeds greedy's), ``episodes`` (mean policy-episodes) and ``fixed_design_episodes``.

    Examples:
        >>> s = simulate({"greedy": 0.5, "a": 0.5, "b": 0.1}, EliminationRule(), draws=200)
        >>> s["best_eliminated"] <= 0.1, s["episodes"] < s["fixed_design_episodes"]
        (True, True)
    """
    rng = np.random.default_rng(seed)
    names = list(rates)
    r = np.array([rates[n] for n in names])
    top = r[1:].max() if len(r) > 1 else -1.0
    best = {n for n, v in zip(names[1:], r[1:]) if v == top}
    none_better = top <= r[0]
    counts = dict.fromkeys(("best_eliminated", "best_chosen", "guard_passed"), 0)
    false_pass = episodes = 0
    for _ in range(draws):
        race = TaskRace(names, rule)
        while not race.done:
            want = race.seeds_to_run()
            n = len(next(iter(want.values())))
            common = rng.random(n)
            own = rng.random((n, len(names)))
            use = rng.random(n) < shared
            u = np.where(use[:, None], common[:, None], own)
            out = (u < r[None, :]).astype(np.int8)
            race.update({k: out[:, names.index(k)] for k in want})
        d = race.decision()
        counts["best_eliminated"] += bool(best & set(race.eliminated))
        counts["best_chosen"] += d["winner"] in best
        counts["guard_passed"] += d["guard_passed"]
        false_pass += d["guard_passed"] and none_better
        episodes += d["episodes"]
    out = {k: v / draws for k, v in counts.items()}
    out["chosen_not_greedy_when_none_better"] = false_pass / draws if none_better else 0.0
    out["episodes"] = episodes / draws
    out["fixed_design_episodes"] = float(len(names) * rule.looks[-1])
    return out
