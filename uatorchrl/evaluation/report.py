"""The evaluation's report: success per task and strategy, paired comparisons, table and figure.

:func:`summarise` turns the episode rows of one run (:func:`~uatorchrl.evaluation.store.current_rows`)
into ``results.json``, ``results.csv``, ``results.md`` (success ± SE and a Wilson 95 % score
interval per task and strategy, the equal-weight average over tasks ± its SE, each strategy minus
greedy with a stratified paired-bootstrap 95 % CI and McNemar's exact p) and ``figure2.png``
under ``out``. A ``<strategy>+abstain`` run adds ``"abstention"`` (:func:`abstention_summary`):
how often it asked for help, its success among the episodes it completed, and, paired with
``<strategy>``'s episodes on the same seeds, the failures it avoided against the successes it gave
up (counted: an episode it accepts is ``<strategy>``'s episode).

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
from uatorchrl.evaluation.store import current_rows, read_keyframes
from uatorchrl.machine import cpu_model, machine_summary
from uatorchrl.strategies import base_strategy, is_abstain

__all__ = [
    "abstention_summary",
    "distractor_markdown",
    "distractor_seeds",
    "distractor_summary",
    "markdown_table",
    "summarise",
    "video_links",
]


def summarise(run: dict[str, Any], rows: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Tables, paired statistics and the figure from the episode rows; written under ``out``.

    Only the rows whose fingerprint matches ``run`` count. Writes ``results.json`` (the
    returned dict), ``results.csv``, ``results.md`` and ``figure2.png``.
    """
    by: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for r in current_rows(run, rows):
        by.setdefault((r["task"], r["strategy"]), {})[r["seed"]] = r
    table = {
        t: {s: _cell_stats(by.get((t, s), {})) for s in run["strategies"]} for t in run["tasks"]
    }
    average = {s: _average(table, run["tasks"], s) for s in run["strategies"]}
    comparisons = {
        f"{s} - greedy": c
        for s in run["strategies"]
        if s != "greedy" and "greedy" in run["strategies"]
        for c in [_against_greedy(by, run["tasks"], s, int(run["bootstrap"]))]
        if c is not None
    }
    abstention = abstention_summary(run, by)
    # only a run with distractors logs their columns: no keyframe-log read after every block else
    distractors = (
        distractor_summary(run, read_keyframes(out, current_rows(run, rows)), by)
        if (run.get("variation") or {}).get("distractors")
        else {}
    )
    result = {
        "config": dict(run),
        "machine": machine_info(),
        "per_task": table,
        "average": average,
        "comparisons": comparisons,
    }
    if abstention:
        result["abstention"] = abstention
    if distractors:
        result["distractors"] = distractors
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    _write_csv(out / "results.csv", run, table, average)
    (out / "results.md").write_text(
        markdown_table(run, table, average, comparisons)
        + abstention_markdown(abstention)
        + distractor_markdown(distractors)
        + video_links(out)
    )
    _plot(out / "figure2.png", run, table, average)
    return result


def _cell_stats(eps: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """One task and strategy's row of the table, from its episodes by seed."""
    succ = [int(e["success"]) for e in eps.values()]
    p, se = success_rate(succ)
    lo, hi = wilson_interval(sum(succ), len(succ))
    kfs = [e["keyframes"] for e in eps.values()]
    return {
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


def _average(table: dict[str, dict[str, Any]], tasks: list[str], s: str) -> dict[str, Any]:
    """Strategy ``s``'s equal-weight mean over the tasks that have episodes."""
    ps = [table[t][s]["success"] for t in tasks if table[t][s]["episodes"]]
    ses = [table[t][s]["se"] for t in tasks if table[t][s]["episodes"]]
    return {
        "success": float(np.mean(ps)) if ps else float("nan"),
        # the SE of an equal-weight mean of independent task rates
        "se": float(np.sqrt(np.sum(np.square(ses))) / len(ses)) if ses else float("nan"),
        "episodes": int(sum(table[t][s]["episodes"] for t in tasks)),
    }


def _against_greedy(by, tasks: list[str], s: str, n_boot: int) -> dict[str, Any] | None:
    """``s - greedy`` on the seeds both played: per task the difference and exact McNemar; over
    the tasks the paired bootstrap and the pooled McNemar. ``None``: no common seed."""
    a, b, per_task = {}, {}, {}
    for task in tasks:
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
    if not a:
        return None
    return {
        "overall": paired_bootstrap(a, b, n_boot=n_boot, seed=0),
        "mcnemar": mcnemar_exact(
            np.concatenate(list(a.values())), np.concatenate(list(b.values()))
        ),
        "per_task": per_task,
    }


_CSV_COLUMNS = ("episodes", "success", "se", "mean_keyframes", "planning_failures",
                "changed_keyframes", "ci_low", "ci_high")  # fmt: skip


def _write_csv(path: Path, run: dict[str, Any], table, average) -> None:
    """``results.csv``: a row per task and strategy, then the averages (episodes, success, SE)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "strategy", *_CSV_COLUMNS])
        for task in run["tasks"]:
            for s in run["strategies"]:
                w.writerow([task, s, *(table[task][s][k] for k in _CSV_COLUMNS)])
        for s in run["strategies"]:
            a = average[s]
            w.writerow(["average", s, a["episodes"], a["success"], a["se"], *[""] * 5])


def _plot(path: Path, run: dict[str, Any], table, average) -> None:
    """The success bars with their SEs per task, and the average (the paper's Figure 2)."""
    strategies = run["strategies"]
    plot_table = {
        t: {s: (table[t][s]["success"], table[t][s]["se"]) for s in strategies}
        for t in run["tasks"]
    }
    plot_table["average"] = {s: (average[s]["success"], average[s]["se"]) for s in strategies}
    n = min((table[t][s]["episodes"] for t in run["tasks"] for s in strategies), default=0)
    plot_success_bars(
        plot_table,
        path,
        strategies=strategies,
        footnote=f"{n}+ episodes per task and strategy, paired seeds; {machine_info()['summary']}",
    )


def abstention_summary(
    run: dict[str, Any], by: dict[tuple[str, str], dict[int, dict[str, Any]]]
) -> dict[str, Any]:
    """Per ``+abstain`` strategy, per task and pooled: what asking for help bought.

    Args:
        run: the run settings (``"tasks"``, ``"strategies"``).
        by: ``(task, strategy) -> {seed: episode row}``.

    Returns:
        ``{strategy: {"base", "per_task": {task: counts}, "overall": counts}}`` with counts
        ``{"episodes", "asked", "help_rate", "completed", "completed_successes",
        "success_completed", "success_completed_ci95", "failure_rate_accepted", "pairs",
        "failures_avoided", "successes_given_up", "accepted_mismatch"}``. The pairs are the seeds
        the base strategy also ran: ``failures_avoided`` = asked where the base failed,
        ``successes_given_up`` = asked where it succeeded, ``accepted_mismatch`` = accepted
        episodes whose outcome differs from the base's (0 unless an episode is not a function
        of its seed and actions). A strategy with no episode yet is left out.

    Examples:
        >>> row = lambda seed, ok, asked=False: {"seed": seed, "success": ok, **(
        ...     {"asked_for_help": True} if asked else {})}
        >>> by = {("T", "greedy"): {1: row(1, False), 2: row(2, True), 3: row(3, True)},
        ...       ("T", "greedy+abstain"): {1: row(1, False, True), 2: row(2, False, True),
        ...                                 3: row(3, True)}}
        >>> o = abstention_summary({"tasks": ["T"], "strategies": ["greedy", "greedy+abstain"]},
        ...                        by)["greedy+abstain"]["overall"]
        >>> o["asked"], o["success_completed"], o["failures_avoided"], o["successes_given_up"]
        (2, 1.0, 1, 1)
    """
    out: dict[str, Any] = {}
    for s in run["strategies"]:
        if not is_abstain(s):
            continue
        base = base_strategy(s)
        per_task, pooled = {}, []
        for task in run["tasks"]:
            eps = by.get((task, s), {})
            if not eps:
                continue
            ref = by.get((task, base), {}) if base in run["strategies"] else {}
            per_task[task] = _abstention_counts(eps, ref)
            pooled.append((eps, ref))
        if not per_task:
            continue
        merged_eps = {(i, x): r for i, (e, _) in enumerate(pooled) for x, r in e.items()}
        merged_ref = {(i, x): r for i, (_, f) in enumerate(pooled) for x, r in f.items()}
        out[s] = {
            "base": base,
            "per_task": per_task,
            "overall": _abstention_counts(merged_eps, merged_ref),
        }
    return out


def _abstention_counts(eps: dict[Any, dict[str, Any]], ref: dict[Any, dict[str, Any]]):
    asked = {k for k, r in eps.items() if r.get("asked_for_help")}
    done = [k for k in eps if k not in asked]
    wins = sum(int(eps[k]["success"]) for k in done)
    pairs = [k for k in eps if k in ref]
    lo, hi = wilson_interval(wins, len(done)) if done else (None, None)
    return {
        "episodes": len(eps),
        "asked": len(asked),
        "help_rate": len(asked) / len(eps),
        "completed": len(done),
        "completed_successes": wins,
        "success_completed": wins / len(done) if done else None,
        "success_completed_ci95": None if lo is None else [lo, hi],
        "failure_rate_accepted": 1 - wins / len(done) if done else None,
        "pairs": len(pairs),
        "failures_avoided": sum(1 for k in pairs if k in asked and not ref[k]["success"]),
        "successes_given_up": sum(1 for k in pairs if k in asked and ref[k]["success"]),
        "accepted_mismatch": sum(
            1
            for k in pairs
            if k not in asked and bool(eps[k]["success"]) != bool(ref[k]["success"])
        ),
    }


def distractor_seeds(
    keyframes: list[dict[str, Any]], strategy: str, column: str = "argmax_on_distractor"
) -> set[tuple[str, int]]:
    """The ``(task, seed)`` whose ``strategy`` episode had ``column`` (``argmax_on_distractor``
    or ``chosen_on_distractor``) set at some keyframe of the keyframe log.

    Examples:
        >>> kfs = [{"task": "T", "strategy": "greedy", "seed": 1, "argmax_on_distractor": 0.0},
        ...        {"task": "T", "strategy": "greedy", "seed": 1, "argmax_on_distractor": 1.0},
        ...        {"task": "T", "strategy": "greedy", "seed": 2, "argmax_on_distractor": 0.0}]
        >>> distractor_seeds(kfs, "greedy")
        {('T', 1)}
    """
    return {
        (k["task"], int(k["seed"]))
        for k in keyframes
        if k.get("strategy") == strategy and k.get(column) == 1.0
    }


def distractor_summary(
    run: dict[str, Any],
    keyframes: list[dict[str, Any]],
    by: dict[tuple[str, str], dict[int, dict[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Per task and strategy, how often the argmax and the chosen voxel lay on a distractor, and
    each strategy's success on the seeds where greedy's argmax did.

    Reads the keyframe log's ``argmax_on_distractor`` / ``chosen_on_distractor`` (logged only
    when the scene has distractors); ``{}`` without them. A seed is *lured* when greedy's argmax
    lay on a distractor at some keyframe of greedy's episode (the study plan's exploratory
    split: where the argmax locked onto the wrong object, did the neighbourhood's mass help?).

    Args:
        run: the run settings (``"tasks"``, ``"strategies"``).
        keyframes: the keyframe log's current rows.
        by: ``{(task, strategy): {seed: episode row}}``; with it (and a greedy strategy) each
            entry also holds ``"lured_seeds"``, ``"success_lured"`` and ``"success_not_lured"``
            (``None`` where no episode falls in the group).

    Returns:
        ``{task: {strategy: {"keyframes", "argmax_on_distractor", "chosen_on_distractor", ...}}}``
        (shares of the keyframes; success as a share of the group's episodes).

    Examples:
        >>> kfs = [{"task": "T", "strategy": "greedy", "seed": s, "argmax_on_distractor": x,
        ...         "chosen_on_distractor": x} for s, x in ((1, 1.0), (1, 0.0), (2, 0.0), (2, 0.0))]
        >>> by = {("T", "greedy"): {1: {"success": False}, 2: {"success": True}}}
        >>> distractor_summary({"tasks": ["T"], "strategies": ["greedy"]}, kfs, by)["T"]["greedy"]
        {'keyframes': 4, 'argmax_on_distractor': 0.25, 'chosen_on_distractor': 0.25, \
'lured_seeds': 1, 'success_lured': 0.0, 'success_not_lured': 1.0}
    """
    lured: dict[str, set[int]] = {}
    for task, seed in distractor_seeds(keyframes, "greedy"):
        lured.setdefault(task, set()).add(seed)
    out: dict[str, Any] = {}
    for task in run["tasks"]:
        for s in run["strategies"]:
            rows = [
                k
                for k in keyframes
                if k.get("task") == task
                and k.get("strategy") == s
                and k.get("argmax_on_distractor") is not None
            ]
            if not rows:
                continue
            entry = out.setdefault(task, {})[s] = {
                "keyframes": len(rows),
                "argmax_on_distractor": float(np.mean([k["argmax_on_distractor"] for k in rows])),
                "chosen_on_distractor": float(np.mean([k["chosen_on_distractor"] for k in rows])),
            }
            if by is not None and "greedy" in run["strategies"]:
                eps = by.get((task, s), {})
                on = [int(e["success"]) for x, e in eps.items() if x in lured.get(task, set())]
                off = [int(e["success"]) for x, e in eps.items() if x not in lured.get(task, set())]
                entry["lured_seeds"] = len(on)
                entry["success_lured"] = float(np.mean(on)) if on else None
                entry["success_not_lured"] = float(np.mean(off)) if off else None
    return out


def distractor_markdown(distractors: dict[str, Any]) -> str:
    """The distractor table of ``results.md`` (empty for a run without distractors)."""
    if not distractors:
        return ""

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f}"

    lines = [
        "",
        "| task | strategy | keyframes | argmax on a distractor | chosen on a distractor | "
        "lured seeds | success when lured | success otherwise |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for task, per in distractors.items():
        for s, d in per.items():
            lines.append(
                f"| {task} | {s} | {d['keyframes']} | {pct(d['argmax_on_distractor'])} % | "
                f"{pct(d['chosen_on_distractor'])} % | {d.get('lured_seeds', '-')} | "
                f"{pct(d.get('success_lured'))} | {pct(d.get('success_not_lured'))} |"
            )
    lines += [
        "",
        "Shares of each strategy's keyframes whose argmax / executed voxel lay on a distractor "
        "(within one voxel diagonal of a distractor point, nearer to it than to any task object); "
        "a seed is lured when greedy's argmax lay on a distractor at some keyframe of greedy's "
        "episode; success % of each strategy's episodes on the lured seeds and on the others.",
    ]
    return "\n".join(lines) + "\n"


def abstention_markdown(abstention: dict[str, Any]) -> str:
    """The abstention table of ``results.md`` (empty without a ``+abstain`` strategy)."""
    if not abstention:
        return ""
    lines = [
        "",
        "| strategy | task | episodes | asked for help | success when completed | "
        "failures avoided | successes given up |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s, a in abstention.items():
        for task, c in [*a["per_task"].items(), ("**all**", a["overall"])]:
            ok = c["success_completed"]
            ci = c["success_completed_ci95"]
            cell = "-" if ok is None else f"{100 * ok:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
            lines.append(
                f"| {s} | {task} | {c['episodes']} | {c['asked']} ({100 * c['help_rate']:.0f} %) "
                f"| {cell} | {c['failures_avoided']} | {c['successes_given_up']} |"
            )
        lines.append("")
        lines.append(
            f"{s}: success % [Wilson 95 %] among the episodes it completed; failures avoided and "
            f"successes given up count the seeds where it asked for help against {a['base']}'s "
            "episode on the same seed."
        )
    return "\n".join(lines) + "\n"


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
