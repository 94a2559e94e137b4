"""Markdown tables of a ``study.json`` (``uatorchrl study``) for ``docs/results.md``.

Per task: each arm's success with its Wilson 95 % interval, the primary paired difference
(e.g. ua-calibrated - greedy; in a report without a primary, its first comparison) with its
bootstrap interval, won / lost pairs and McNemar's p, and from ``selector_moves`` the share of
keyframes the selector moved off the argmax and by how much;
then every comparison in one line each, Spearman's rank correlation of the gain with greedy's
success (exploratory), and the selector moves pooled.

Usage::

    python scripts/study_tables.py docs/results/study.json
"""

from __future__ import annotations

import argparse
import json

from scipy.stats import spearmanr


def _cell(doc: dict, task: str, arm: str) -> str:
    x = doc["tasks"][task].get(arm)
    if not x or not x["episodes"]:
        return "—"
    lo, hi = x["wilson95"]
    return f"{100 * x['successes'] / x['episodes']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _ci(c: dict) -> str:
    return f"**{c['diff_points']:+.1f}** [{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}]"


def _moves(m: dict | None) -> str:
    """The share of keyframes moved off the argmax and the mean move (none moved: no mean)."""
    if not m or not m["keyframes"]:
        return "— | —"
    mean = "—" if m["moved_cm_mean"] is None else f"{m['moved_cm_mean']:.1f}"
    return f"{100 * m['moved_keyframes'] / m['keyframes']:.0f} % | {mean}"


def tables(doc: dict) -> str:
    tasks = list(doc["tasks"])
    # the table's comparison: the primary, or in an exploratory report (none) the first listed
    prim = next((c for c in doc["comparisons"] if c["role"] == "primary"), doc["comparisons"][0])
    a, b = prim["a"], prim["b"]
    moves = doc.get("selector_moves", {}).get(a, {})
    # the baseline first, then the first study's order, then the document's
    known = ["ua-uncalibrated", "ua-calibrated", "released"]
    rest = [x for x in doc["arms"] if x != b]
    arms = [b] + sorted(rest, key=lambda x: known.index(x) if x in known else len(known))
    out = [
        f"| task | pairs | {' | '.join(arms)} | {a} - {b} (points) [95 % CI] | won / lost | "
        "McNemar p | keyframes moved | mean move (cm) |",
        "|---|---:|" + "---:|" * len(arms) + "---:|---:|---:|---:|---:|",
    ]
    gains, greedy = [], []
    for t in tasks:
        c = prim["per_task"][t]
        mv = _moves(moves.get(t))
        out.append(
            f"| {t} | {c['pairs']} | {' | '.join(_cell(doc, t, x) for x in arms)} | {_ci(c)} | "
            f"{c['a_only']} / {c['b_only']} | {c['p_mcnemar']:.3g} | {mv} |"
        )
        gains.append(c["diff_points"])
        g = doc["tasks"][t][b]
        greedy.append(g["successes"] / g["episodes"])

    def mean(arm: str) -> str:
        xs = [doc["tasks"][t][arm] for t in tasks if doc["tasks"][t].get(arm, {}).get("episodes")]
        return (
            f"**{100 * sum(x['successes'] / x['episodes'] for x in xs) / len(xs):.1f}**"
            if xs
            else "—"
        )

    mv = _moves(moves.get("all"))
    out.append(
        f"| **equal-weight mean** | {prim['pairs']} | {' | '.join(mean(x) for x in arms)} | "
        f"{_ci(prim)} | {prim['a_only']} / {prim['b_only']} | {prim['p_mcnemar']:.3g} | {mv} |"
    )
    out.append("")
    for c in doc["comparisons"]:
        seeds = f", first {c['seeds_per_task']} seeds per task" if c.get("seeds_per_task") else ""
        holm = f", Holm p = {c['p_holm']:.3g}" if c["p_holm"] is not None else ""
        out.append(
            f"- {c['a']} - {c['b']} ({c['role']}{seeds}): {c['diff_points']:+.1f} points "
            f"[{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}], {c['pairs']} pairs, {c['a_only']} won / "
            f"{c['b_only']} lost, McNemar p = {c['p_mcnemar']:.3g}{holm}"
        )
    if len(tasks) > 2:
        rho = spearmanr(greedy, gains)
        out.append(
            f"\nSpearman's rho (greedy success, gain) = {rho.statistic:+.2f}, p = {rho.pvalue:.2f} "
            f"over {len(tasks)} tasks (exploratory)"
        )
    for arm, per in doc.get("selector_moves", {}).items():
        x = per["all"]
        if x["moved_cm_mean"] is None:
            out.append(f"- moves of {arm}: none in {x['keyframes']} keyframes")
            continue
        out.append(
            f"- moves of {arm}: {x['moved_keyframes']} of {x['keyframes']} keyframes, mean "
            f"{x['moved_cm_mean']:.2f} cm, median {x['moved_cm_median']:.2f} cm; episodes that "
            f"moved: {x['moved']}; that never moved: {x['unmoved']}"
        )
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("study_json")
    args = p.parse_args()
    with open(args.study_json) as f:
        print(tables(json.load(f)))


if __name__ == "__main__":
    main()
