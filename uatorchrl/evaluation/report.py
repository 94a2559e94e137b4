"""The evaluation's report: success per task and strategy, paired comparisons, table and figure.

:func:`summarise` turns the episode rows of one run (:func:`~uatorchrl.evaluation.store.current_rows`)
into ``results.json``, ``results.csv``, ``results.md`` (success ± SE and a Wilson 95 % score
interval per task and strategy, the equal-weight average over tasks ± its SE, each strategy minus
greedy with a stratified paired-bootstrap 95 % CI and McNemar's exact p) and ``figure2.png``
under ``out``.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from uatorchrl.evaluation.store import fingerprint
    >>> run = {"checkpoint_sha256": "ab", "split": "test", "max_keyframes": 10, "cameras": "default",
    ...        "tasks": ["PickCube-v1"], "strategies": ["greedy"], "seeds": [1, 2], "bootstrap": 100}
    >>> rows = [{"task": "PickCube-v1", "strategy": "greedy", "seed": s, "success": s == 1,
    ...          "keyframes": 3, "planning_failures": 0, "fingerprint": fingerprint(run, "greedy")}
    ...         for s in (1, 2)]
    >>> res = summarise(run, rows, Path(tempfile.mkdtemp()))
    >>> res["per_task"]["PickCube-v1"]["greedy"]["success"], res["average"]["greedy"]["episodes"]
    (0.5, 2)
    >>> [round(res["per_task"]["PickCube-v1"]["greedy"][k], 4) for k in ("ci_low", "ci_high")]
    [0.0945, 0.9055]
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from uatorchrl.evaluation.plots import plot_success_bars
from uatorchrl.evaluation.stats import (
    mcnemar_exact,
    paired_bootstrap,
    success_rate,
    wilson_interval,
)
from uatorchrl.evaluation.store import current_rows
from uatorchrl.machine import cpu_model, machine_summary

__all__ = ["markdown_table", "summarise", "video_links"]


def summarise(run: dict[str, Any], rows: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Tables, paired statistics and the figure from the episode rows; written under ``out``."""
    by: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for r in current_rows(run, rows):
        by.setdefault((r["task"], r["strategy"]), {})[r["seed"]] = r
    table: dict[str, dict[str, Any]] = {}
    for task in run["tasks"]:
        table[task] = {}
        for s in run["strategies"]:
            eps = by.get((task, s), {})
            succ = [int(e["success"]) for e in eps.values()]
            p, se = success_rate(succ)
            lo, hi = wilson_interval(sum(succ), len(succ))
            kfs = [e["keyframes"] for e in eps.values()]
            table[task][s] = {
                "success": p,
                "se": se,
                "ci_low": lo,  # Wilson 95 % score interval (not 0-wide at 0 % or 100 %)
                "ci_high": hi,
                "episodes": len(succ),
                "keyframes": int(sum(kfs)),
                "mean_keyframes": float(np.mean(kfs)) if kfs else float("nan"),
                "planning_failures": int(sum(e["planning_failures"] for e in eps.values())),
                "changed_keyframes": int(sum(e.get("changed", 0) for e in eps.values())),
            }
    average = {}
    for s in run["strategies"]:
        ps = [table[t][s]["success"] for t in run["tasks"] if table[t][s]["episodes"]]
        ses = [table[t][s]["se"] for t in run["tasks"] if table[t][s]["episodes"]]
        average[s] = {
            "success": float(np.mean(ps)) if ps else float("nan"),
            # the SE of an equal-weight mean of independent task rates
            "se": float(np.sqrt(np.sum(np.square(ses))) / len(ses)) if ses else float("nan"),
            "episodes": int(sum(table[t][s]["episodes"] for t in run["tasks"])),
        }
    comparisons = {}
    for s in run["strategies"]:
        if s == "greedy" or "greedy" not in run["strategies"]:
            continue
        a, b, per_task = {}, {}, {}
        for task in run["tasks"]:
            common = sorted(set(by.get((task, s), {})) & set(by.get((task, "greedy"), {})))
            if not common:
                continue
            a[task] = np.array([int(by[task, s][x]["success"]) for x in common])
            b[task] = np.array([int(by[task, "greedy"][x]["success"]) for x in common])
            per_task[task] = {
                "difference": float(a[task].mean() - b[task].mean()),
                **mcnemar_exact(a[task], b[task]),
                "pairs": len(common),
            }
        if a:
            boot = paired_bootstrap(a, b, n_boot=int(run["bootstrap"]), seed=0)
            pooled = mcnemar_exact(
                np.concatenate(list(a.values())), np.concatenate(list(b.values()))
            )
            comparisons[f"{s} - greedy"] = {
                "overall": boot,
                "mcnemar": pooled,
                "per_task": per_task,
            }
    result = {
        "config": dict(run),
        "machine": machine_info(),
        "per_task": table,
        "average": average,
        "comparisons": comparisons,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "task",
                "strategy",
                "episodes",
                "success",
                "se",
                "mean_keyframes",
                "planning_failures",
                "changed_keyframes",
                "ci_low",
                "ci_high",
            ]
        )
        for task in run["tasks"]:
            for s in run["strategies"]:
                e = table[task][s]
                w.writerow(
                    [
                        task,
                        s,
                        e["episodes"],
                        e["success"],
                        e["se"],
                        e["mean_keyframes"],
                        e["planning_failures"],
                        e["changed_keyframes"],
                        e["ci_low"],
                        e["ci_high"],
                    ]
                )
        for s in run["strategies"]:
            w.writerow(
                [
                    "average",
                    s,
                    average[s]["episodes"],
                    average[s]["success"],
                    average[s]["se"],
                    "",
                    "",
                    "",
                    "",
                    "",
                ]
            )
    (out / "results.md").write_text(
        markdown_table(run, table, average, comparisons) + video_links(out)
    )
    plot_table = {
        t: {s: (table[t][s]["success"], table[t][s]["se"]) for s in run["strategies"]}
        for t in run["tasks"]
    }
    plot_table["average"] = {
        s: (average[s]["success"], average[s]["se"]) for s in run["strategies"]
    }
    n = min((table[t][s]["episodes"] for t in run["tasks"] for s in run["strategies"]), default=0)
    plot_success_bars(
        plot_table,
        out / "figure2.png",
        strategies=run["strategies"],
        footnote=f"{n}+ episodes per task and strategy, paired seeds; {machine_info()['summary']}",
    )
    return result


def markdown_table(run, table, average, comparisons) -> str:
    """The results as a markdown table (success % ± SE [Wilson 95 % CI]) plus the paired
    comparisons."""
    s_list = run["strategies"]
    lines = [
        "| task | " + " | ".join(s_list) + " | episodes |",
        "|---|" + "---:|" * (len(s_list) + 1),
    ]
    for task in run["tasks"]:
        cells = [_cell(table[task][s]) for s in s_list]
        n = min(table[task][s]["episodes"] for s in s_list)
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {n} |")
    cells = [
        f"**{100 * average[s]['success']:.1f} ± {100 * average[s]['se']:.1f}**" for s in s_list
    ]
    lines.append("| **average** | " + " | ".join(cells) + " | |")
    lines.append("")
    lines.append(
        "Success % ± standard error [Wilson 95 % score interval] over the episodes of each task; "
        "the average weights tasks equally (± the SE of that mean)."
    )
    for name, c in comparisons.items():
        o = c["overall"]
        lines.append("")
        lines.append(
            f"Paired difference {name}: {100 * o['difference']:+.1f} points, 95 % CI "
            f"[{100 * o['ci_low']:+.1f}, {100 * o['ci_high']:+.1f}] (stratified paired bootstrap, "
            f"{o['n_pairs']} pairs over {o['n_tasks']} tasks); McNemar exact p = "
            f"{c['mcnemar']['p_value']:.3g} ({c['mcnemar']['a_only']} won / "
            f"{c['mcnemar']['b_only']} lost)."
        )
    return "\n".join(lines) + "\n"


def _cell(e: dict[str, Any]) -> str:
    """``"80.0 ± 8.9 [58.4, 91.9]"``: success %, its SE and the Wilson interval."""
    return (
        f"{100 * e['success']:.1f} ± {100 * e['se']:.1f} "
        f"[{100 * e['ci_low']:.1f}, {100 * e['ci_high']:.1f}]"
    )


def video_links(out: Path) -> str:
    """A markdown list linking the rollout videos under ``<out>/videos/<strategy>/`` (if any)."""
    videos = sorted(Path(out).glob("videos/*/*.mp4"))
    if not videos:
        return ""
    lines = ["", "Rollout videos (ManiSkill's render camera):", ""]
    lines += [f"- [{p.parent.name} {p.stem}]({p.relative_to(out).as_posix()})" for p in videos]
    return "\n".join(lines) + "\n"


def machine_info() -> dict[str, Any]:
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "summary": machine_summary()}
