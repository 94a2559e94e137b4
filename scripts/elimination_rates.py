"""The tuning rule's error rates and episode savings by simulation (uatorchrl tune's defaults).

Synthetic paired outcomes with known success rates (``uatorchrl.evaluation.elimination.simulate``:
per seed, one uniform shared by all policies with probability 0.7, else one each) for greedy and
seven candidates, in scenarios like the ten-task study's. Prints a Markdown table: how often the
best candidate is eliminated (the rule bounds it by alpha = 0.1), chosen as the winner, passes
the guard, and the policy-episodes used against the fixed design (8 x 80 = 640).

Usage::

    python scripts/elimination_rates.py [--draws 2000]
"""

from __future__ import annotations

import argparse

from uatorchrl.evaluation.elimination import EliminationRule, simulate

SCENARIOS = {
    "no candidate better (all 35 %)": [0.35] * 8,
    "one +10 points": [0.35] * 7 + [0.45],
    "one +30 points": [0.35] * 7 + [0.65],
    "first study's PushCube-like (greedy 40 %; 10, 10, 30, 35, 38, 40, 74 %)": [
        0.40,
        0.10,
        0.10,
        0.30,
        0.35,
        0.38,
        0.40,
        0.74,
    ],  # fmt: skip
    "grasp-task-like (greedy 50 %; 10, 20, 42, 45, 48, 50, 50 %)": [
        0.50,
        0.10,
        0.20,
        0.42,
        0.45,
        0.48,
        0.50,
        0.50,
    ],  # fmt: skip
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--draws", type=int, default=2000)
    args = p.parse_args()
    rule = EliminationRule()
    print(f"rule: looks {rule.looks}, alpha {rule.alpha}, guard one-sided p < {rule.guard_alpha}; "
          f"{args.draws} draws per scenario\n")  # fmt: skip
    print(
        "| scenario | best eliminated | best chosen | guard passed | policy-episodes (fixed 640) |"
    )
    print("| --- | --- | --- | --- | --- |")
    for name, rates in SCENARIOS.items():
        names = ["greedy"] + [f"c{i}" for i in range(1, len(rates))]
        s = simulate(dict(zip(names, rates)), rule, draws=args.draws, seed=0)
        print(f"| {name} | {s['best_eliminated']:.3f} | {s['best_chosen']:.3f} | "
              f"{s['guard_passed']:.3f} | {s['episodes']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
