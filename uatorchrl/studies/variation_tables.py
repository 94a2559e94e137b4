"""Markdown tables of the second study (deployment under change) for ``docs/results.md``.

From ``variations.json`` (``uatorchrl study variations=[...]``): per variation and magnitude the
equal-weight mean success of each strategy with its bootstrap interval, the paired degradation
against nominal (varied - nominal on the same seeds) and the within-variation comparisons; then,
per varied entry with a comparison, the gain per task. Optionally the experts' table
(``scripts/variation_experts.py --json``) and the calibration on the deployment condition
(``uatorchrl calibrate compare_temperatures=...``'s ``calibration.json``: the variation's own
temperatures against the nominal ones on the same varied demos).

Usage::

    python scripts/variation_tables.py docs/results/variations.json \\
        --experts outputs/ten_task/variations/experts.json \\
        --calibration checkpoints/ten_task/calibration/distractors/calibration.json
"""

from __future__ import annotations

import argparse
import json


def _ci(x: list[float]) -> str:
    return f"[{x[0]:+.1f}, {x[1]:+.1f}]"


def variation_tables(doc: dict) -> str:
    """The summary table (one row per variation and magnitude) and the per-task gains."""
    entries = doc["variations"]
    arms = list(dict.fromkeys(a for e in entries for a in e["average"]))
    out = [
        "| variation | magnitude | "
        + " | ".join(f"{a} % [95 % CI]" for a in arms)
        + " | greedy - nominal (points) [95 % CI], pairs, p |",
        "|---|---:|" + "---:|" * len(arms) + "---:|",
    ]
    for e in entries:
        cells = []
        for a in arms:
            x = e["average"].get(a)
            cells.append(
                f"{x['success_points']:.1f} [{x['ci95'][0]:.1f}, {x['ci95'][1]:.1f}]" if x else "—"
            )
        deg = next((d for d in e.get("against_nominal", []) if d["arm"] == "greedy"), None)
        dcell = (
            f"**{deg['diff_points']:+.1f}** {_ci(deg['ci95'])}, {deg['pairs']}, "
            f"{deg['p_mcnemar']:.2g}"
            if deg
            else "—"
        )
        out.append(f"| {e['name']} | {e['magnitude']:g} | {' | '.join(cells)} | {dcell} |")
    out.append("")
    for e in entries:
        for c in e["comparisons"]:
            out.append(
                f"- {e['name']}@{e['magnitude']:g}: {c['a']} - {c['b']} = {c['diff_points']:+.1f} "
                f"points {_ci(c['ci95'])}, {c['pairs']} pairs, {c['a_only']} won / "
                f"{c['b_only']} lost, McNemar p = {c['p_mcnemar']:.3g}"
            )
    for e in entries:
        comps = [c for c in e["comparisons"] if c.get("per_task")]
        if not comps or e["name"] == "nominal":
            continue
        tasks = list(e["tasks"])
        out += [
            "",
            f"Per task, {e['name']} at magnitude {e['magnitude']:g} (success %; gains in points "
            "[95 % CI], won / lost):",
            "",
            "| task | "
            + " | ".join(arms_e := [a for a in arms if a in e["average"]])
            + " | "
            + " | ".join(f"{c['a']} - {c['b']}" for c in comps)
            + " |",
            "|---|" + "---:|" * (len(arms_e) + len(comps)),
        ]
        for t in tasks:
            cells = [
                f"{100 * x['successes'] / x['episodes']:.1f}"
                if (x := e["tasks"][t].get(a)) and x["episodes"]
                else "—"
                for a in arms_e
            ]
            gains = [
                f"{p['diff_points']:+.1f} {_ci(p['ci95'])}, {p['a_only']} / {p['b_only']}"
                if (p := c["per_task"].get(t))
                else "—"
                for c in comps
            ]
            out.append(f"| {t} | {' | '.join(cells + gains)} |")
    return "\n".join(out)


def expert_table(rows: list[dict]) -> str:
    """Task x preset: expert success and replay among the expert's successes (of 20 seeds)."""
    names = list(dict.fromkeys(r["variation"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(r["task"], r["variation"]): r for r in rows}
    out = [
        "| task | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for t in tasks:
        cells = []
        for v in names:
            r = by.get((t, v))
            cells.append(
                f"{r['expert_success']}/{r['episodes']} -> {r['replay_success']}" if r else "—"
            )
        out.append(f"| {t} | {' | '.join(cells)} |")
    out.append("")
    out.append(
        "Expert successes of the seeds, -> how many of them replayed to success (a calib demo "
        "needs both; a task stays in a variation with >= 10 of 20)."
    )
    return "\n".join(out)


def calibration_table(rows: list[dict]) -> str:
    """Per task: the variation's own T against the nominal T on the same varied demos."""
    out = [
        "| task | keyframes | T (varied demos) | T (nominal) | translation ECE, own T [95 % CI] | "
        "translation ECE, nominal T [95 % CI] | CV NLL, own T | NLL, nominal T |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r["head"] != "translation":
            continue
        own = f"{r['ece_after']:.3f} [{r['ece_after_lo']:.3f}, {r['ece_after_hi']:.3f}]"
        nom = (
            f"{r['ece_compared']:.3f} [{r['ece_compared_lo']:.3f}, {r['ece_compared_hi']:.3f}]"
            if r.get("ece_compared") is not None
            else "—"
        )
        tn = f"{r['temperature_compared']:.3f}" if r.get("temperature_compared") else "—"
        nll = f"{r['nll_compared']:.3f}" if r.get("nll_compared") is not None else "—"
        out.append(
            f"| {r['task']} | {r['keyframes']} | {r['temperature']:.3f} | {tn} | {own} | {nom} | "
            f"{r['cv_nll_shared']:.3f} | {nll} |"
        )
    out.append("")
    out.append(
        "Own T: fitted on the varied calib demos (its in-sample ECE; read its NLL from the CV "
        "column); nominal T: the nominal calibration applied to the same demos, which it never saw."
    )
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("variations_json", nargs="?", help="uatorchrl study's variations.json")
    p.add_argument("--experts", help="scripts/variation_experts.py's --json file")
    p.add_argument("--calibration", nargs="*", default=[], help="calibration.json files")
    args = p.parse_args()
    parts = []
    if args.experts:
        with open(args.experts) as f:
            parts.append(expert_table(json.load(f)))
    for path in args.calibration:
        with open(path) as f:
            parts.append(f"{path}:\n\n{calibration_table(json.load(f))}")
    if args.variations_json:
        with open(args.variations_json) as f:
            parts.append(variation_tables(json.load(f)))
    print("\n\n".join(parts))


if __name__ == "__main__":
    main()
