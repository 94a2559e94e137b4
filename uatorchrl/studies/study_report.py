"""The study's machine-readable results: ``study.json`` and ``variations.json`` from evaluation folders.

An *arm* is one strategy's episodes in one ``uatorchrl evaluate`` folder
(``"<name>=<folder>[:<strategy>]"``; the strategy defaults to the name), so arms of different
runs (the authors' released selector setting is a run of its own) are compared on the seeds
they share. :func:`study_document` pairs the arms per ``(task, seed)`` and computes, per
comparison ``a vs b``: the equal-weight mean over tasks of the per-task paired success
difference (points) with a stratified paired-bootstrap 95 % interval
(:func:`~uatorchrl.evaluation.stats.paired_bootstrap`), McNemar's exact p on the pooled
discordant pairs, and for the secondary comparisons Holm's step-down adjusted p
(:func:`holm`; the primary comparison is not in the family). Per task it keeps the paired
difference, its bootstrap interval and McNemar's p. :func:`variations_document` does the same
per deployment variation and magnitude, and :func:`quality_document` per policy snapshot (the
gain against policy quality, on the scenes every snapshot ran).

``study.json``::

    {"checkpoint_sha256", "seeds": {"split", "first", "count"},
     "tasks": {task: {arm: {"episodes", "successes"}}},
     "comparisons": [{"a", "b", "role", "pairs", "diff_points", "ci95", "p_mcnemar", "p_holm",
                      "a_only", "b_only", "per_task": {task: {...}}}],
     "selector_moves": {arm: {task: {...}, "all": {...}}}}   # exploratory, selector_moves()

Examples:
    >>> holm([0.01, 0.04, 0.03])  # sorted 0.01 x 3, 0.03 x 2, 0.04 x 1, made monotone
    [0.03, 0.06, 0.06]
    >>> parse_arm("released=outputs/released:ua-calibrated")
    ('released', 'outputs/released', 'ua-calibrated')
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.stats import mcnemar_exact, paired_bootstrap, wilson_interval
from uatorchrl.evaluation.store import (
    KEYFRAMES_FILE,
    RUN_FILE,
    current_rows,
    keyframe_blocks,
    log_files,
    read_episodes,
    read_keyframes,
    run_configs,
)
from uatorchrl.machine import machine_summary
from uatorchrl.shipped import check_writable

__all__ = [
    "compare_arms",
    "holm",
    "load_arm",
    "parse_arm",
    "parse_comparison",
    "parse_variation",
    "parse_quality_point",
    "label_offsets",
    "gain_label",
    "plot_gain_per_task",
    "plot_quality_curve",
    "plot_variations",
    "quality_document",
    "selector_moves",
    "study_document",
    "variations_document",
]

Arm = dict[tuple[str, int], dict[str, Any]]
"""``(task, seed) -> episode row`` of one strategy in one evaluation folder."""


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error), in the input order.

    The ``i``-th smallest p (0-based) is multiplied by ``m - i``, the sequence is made
    non-decreasing and capped at 1.

    Examples:
        >>> holm([0.2])
        [0.2]
        >>> holm([])
        []
        >>> holm([1e-23, 0.5])  # a tiny p stays itself times m, not 0
        [2e-23, 0.5]
    """
    p = np.asarray(pvalues, dtype=np.float64)
    m = p.size
    if m == 0:
        return []
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    out = np.empty(m)
    out[order] = adj
    # 15 decimals drop float noise (0.30000000000000004); a p below that is kept as it is
    return [float(round(x, 15)) if x >= 1e-15 else float(x) for x in out]


def parse_arm(spec: str) -> tuple[str, str, str]:
    """``"name=folder[:strategy]"`` -> ``(name, folder, strategy)``.

    Raises:
        ConfigError: no ``=`` or an empty part.
    """
    name, sep, rest = spec.partition("=")
    folder, colon, strategy = rest.rpartition(":") if ":" in rest else (rest, "", name)
    if not sep or not name or not folder or (colon and not strategy):
        raise ConfigError(
            f"arm {spec!r} is not 'name=<evaluate folder>[:<strategy>]', e.g. "
            "'greedy=outputs/study' or 'released=outputs/released:ua-calibrated'"
        )
    return name, folder, strategy


def parse_comparison(spec: str) -> tuple[str, str]:
    """``"a vs b"`` -> ``(a, b)`` (a difference ``a - b``).

    Raises:
        ConfigError: not of that form.
    """
    parts = [x.strip() for x in spec.split(" vs ")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"comparison {spec!r} is not 'a vs b', e.g. 'ua-calibrated vs greedy'")
    return parts[0], parts[1]


def load_arm(folder: str | os.PathLike, strategy: str) -> tuple[Arm, dict[str, Any]]:
    """The current episodes of ``strategy`` in an evaluation folder, and the folder's settings.

    Raises:
        ConfigError: no ``run.json``, or no episode of that strategy.
    """
    folder = Path(folder)
    run = _run_config(folder)
    # a folder several commands filled keeps the earlier ones' settings (store.write_run_file):
    # of those that ran the strategy with the latest one's fingerprints, the one with the most
    # seeds (ties: the latest)
    ran = [c for c in run_configs(folder) if strategy in c.get("strategies", [])]
    if ran:
        prints = _strategy_prints(ran[0], strategy)
        run = max((c for c in ran if _strategy_prints(c, strategy) == prints),
                  key=lambda c: len(c.get("seeds", [])))  # fmt: skip
    if strategy not in run.get("strategies", []):
        raise ConfigError(
            f"{folder} ran the strategies {run.get('strategies')}, not {strategy!r}: name the "
            "arm's strategy after a colon, e.g. 'released=<folder>:ua-calibrated'"
        )
    rows = [r for r in current_rows(run, read_episodes(folder)) if r["strategy"] == strategy]
    if not rows:
        raise ConfigError(f"{folder} holds no finished {strategy!r} episode yet")
    return {(r["task"], int(r["seed"])): r for r in rows}, run


def _strategy_prints(run: dict[str, Any], strategy: str) -> dict[str, str] | None:
    """``{task: fingerprint}`` of one strategy in a run's settings (``None``: unreadable)."""
    from uatorchrl.evaluation.store import fingerprint

    try:
        return {t: fingerprint(run, strategy, t) for t in run["tasks"]}
    except (KeyError, TypeError):
        return None


def compare_arms(
    a: Arm, b: Arm, tasks: Sequence[str], *, n_boot: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """``a - b`` on their shared ``(task, seed)`` pairs: pooled and per task.

    Returns:
        ``{"pairs", "diff_points", "ci95", "se_points", "p_mcnemar", "a_only", "b_only",
        "n_tasks", "per_task": {task: {"pairs", "diff_points", "ci95", "p_mcnemar", "a_only",
        "b_only"}}}``; ``diff_points`` is the equal-weight mean over the tasks with pairs.

    Raises:
        ValueError: no shared pair.
    """
    xa, xb, per_task = {}, {}, {}
    for task in tasks:
        seeds = sorted({s for t, s in a if t == task} & {s for t, s in b if t == task})
        if not seeds:
            continue
        xa[task] = np.array([int(a[task, s]["success"]) for s in seeds])
        xb[task] = np.array([int(b[task, s]["success"]) for s in seeds])
        boot = paired_bootstrap({task: xa[task]}, {task: xb[task]}, n_boot=n_boot, seed=seed)
        mc = mcnemar_exact(xa[task], xb[task])
        per_task[task] = {
            "pairs": len(seeds),
            "diff_points": 100.0 * boot["difference"],
            "ci95": [100.0 * boot["ci_low"], 100.0 * boot["ci_high"]],
            "p_mcnemar": mc["p_value"],
            "a_only": int(mc["a_only"]),
            "b_only": int(mc["b_only"]),
        }
    if not xa:
        raise ValueError("the two arms share no (task, seed) pair")
    boot = paired_bootstrap(xa, xb, n_boot=n_boot, seed=seed)
    mc = mcnemar_exact(np.concatenate(list(xa.values())), np.concatenate(list(xb.values())))
    return {
        "pairs": int(boot["n_pairs"]),
        "diff_points": 100.0 * boot["difference"],
        "ci95": [100.0 * boot["ci_low"], 100.0 * boot["ci_high"]],
        "se_points": 100.0 * boot["se"],
        "p_mcnemar": mc["p_value"],
        "a_only": int(mc["a_only"]),
        "b_only": int(mc["b_only"]),
        "n_tasks": int(boot["n_tasks"]),
        "per_task": per_task,
    }


def _task_table(arms: Mapping[str, Arm], tasks: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for task in tasks:
        out[task] = {}
        for name, arm in arms.items():
            rows = [r for (t, _), r in arm.items() if t == task]
            k = sum(int(r["success"]) for r in rows)
            lo, hi = wilson_interval(k, len(rows)) if rows else (None, None)
            out[task][name] = {"episodes": len(rows), "successes": k, "wilson95": [lo, hi]}
    return out


def _mean_success(
    arm: Arm, tasks: Sequence[str], *, n_boot: int, seed: int
) -> tuple[float, list[float]]:
    """The equal-weight mean success over ``tasks`` (points) and its stratified bootstrap 95 %
    interval (each task's seeds resampled, then the tasks averaged)."""
    x = {
        t: np.array([int(r["success"]) for (t2, _), r in sorted(arm.items()) if t2 == t])
        for t in tasks
    }
    x = {t: v for t, v in x.items() if v.size}
    zero = {t: np.zeros_like(v) for t, v in x.items()}  # a - 0: the bootstrap of the mean itself
    boot = paired_bootstrap(x, zero, n_boot=n_boot, seed=seed)
    return 100.0 * boot["difference"], [100.0 * boot["ci_low"], 100.0 * boot["ci_high"]]


def _comparisons(
    arms: Mapping[str, Arm],
    tasks: Sequence[str],
    primary: Sequence[tuple[str, str]],
    secondary: Sequence[tuple[str, str]],
    n_boot: int,
    seed: int,
    secondary_seeds: int | None = None,
) -> list[dict[str, Any]]:
    unknown = sorted({x for pair in [*primary, *secondary] for x in pair} - set(arms))
    if unknown:
        raise ConfigError(f"comparisons name arms {unknown} that are not given; arms: {list(arms)}")
    out = []
    for role, pairs in (("primary", primary), ("secondary", secondary)):
        cap = secondary_seeds if role == "secondary" else None
        for a, b in pairs:
            xa, xb = arms[a], arms[b]
            if cap is not None:
                xa, xb = _first_seeds(xa, xb, tasks, cap)
            c = compare_arms(xa, xb, tasks, n_boot=n_boot, seed=seed)
            out.append({"a": a, "b": b, "role": role, **c, "p_holm": None})
            if cap is not None:
                out[-1]["seeds_per_task"] = cap
    family = [c for c in out if c["role"] == "secondary"]
    for c, p in zip(family, holm([c["p_mcnemar"] for c in family])):
        c["p_holm"] = p
    return out


def _first_seeds(a: Arm, b: Arm, tasks: Sequence[str], n: int) -> tuple[Arm, Arm]:
    """``a`` and ``b`` on the ``n`` smallest seeds per task that both ran (the plan's "first
    100 seeds" of a secondary comparison, when the arms ran more)."""
    keep = set()
    for task in tasks:
        shared = sorted({s for t, s in a if t == task} & {s for t, s in b if t == task})
        keep.update((task, s) for s in shared[:n])
    return {k: v for k, v in a.items() if k in keep}, {k: v for k, v in b.items() if k in keep}


def study_document(
    arms: Mapping[str, tuple[str | os.PathLike, str]],
    *,
    primary: Sequence[tuple[str, str]] = (("ua-calibrated", "greedy"),),
    secondary: Sequence[tuple[str, str]] = (),
    tasks: Sequence[str] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    secondary_seeds: int | None = None,
    across_policies: bool = False,
) -> dict[str, Any]:
    """``study.json`` from evaluation folders (module docstring).

    Args:
        arms: ``name -> (folder, strategy)``.
        primary, secondary: comparisons ``(a, b)`` by arm name (``a - b``); Holm over the
            secondary ones.
        tasks: the tasks reported (default: every task some arm ran, in first-seen order).
        n_boot, seed: the paired bootstrap.
        secondary_seeds: the secondary comparisons use only the first (smallest) this many
            seeds per task that both arms ran (their ``seeds_per_task``); None: every shared seed.
        across_policies: the arms may come from different checkpoints (e.g. one policy's greedy
            against a longer-trained one's on the same seeds); each arm then records its
            ``checkpoint_sha256``, and the document's is the first primary comparison's first
            arm's. Off: arms of different checkpoints are refused.

    Raises:
        ConfigError: a missing folder or strategy, arms of different checkpoints or splits, a
            comparison of an unknown arm.
    """
    if not arms:
        raise ConfigError(
            "arms is empty: give arms=[<name>=<evaluation folder>[:<strategy>], ...], two or more"
        )
    loaded, runs = {}, {}
    for name, (folder, strategy) in arms.items():
        loaded[name], runs[name] = load_arm(folder, strategy)
    for key in ("split",) if across_policies else ("checkpoint_sha256", "split"):
        values = {n: r.get(key) for n, r in runs.items()}
        if len(set(values.values())) > 1:
            fix = "" if across_policies else " (across_policies=true compares policies)"
            raise ConfigError(
                f"the arms differ in {key}: {values}; a study pairs one policy's seeds{fix}"
            )
    if tasks is None:
        tasks = list(dict.fromkeys(t for arm in loaded.values() for t, _ in arm))
    seeds = sorted({s for arm in loaded.values() for t, s in arm if t in tasks})
    lead = primary[0][0] if across_policies and primary else next(iter(runs))
    run = runs[lead]
    described = {n: {"folder": str(f), "strategy": s} for n, (f, s) in arms.items()}
    if across_policies:
        for n in described:
            described[n]["checkpoint_sha256"] = runs[n].get("checkpoint_sha256")
    return {
        "checkpoint_sha256": run.get("checkpoint_sha256"),
        "seeds": {"split": run.get("split"), "first": seeds[0], "count": len(seeds)},
        "arms": described,
        "tasks": _task_table(loaded, tasks),
        "comparisons": _comparisons(
            loaded, tasks, primary, secondary, n_boot, seed, secondary_seeds
        ),
        "bootstrap": {"resamples": n_boot, "seed": seed, "stratified_by": "task"},
    }


def selector_moves(
    folder: str | os.PathLike,
    strategy: str,
    baseline: Arm,
    tasks: Sequence[str] | None = None,
    *,
    blocks: dict[tuple, list[dict[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Where the selector moved off the argmax, and what that did, from ``keyframes.jsonl``.

    A keyframe is *moved* when the strategy's chosen voxel is not its own argmax voxel
    (``moved_voxels > 0``). An episode that never moves executes the argmax at every keyframe,
    i.e. greedy's actions on greedy's seed, so its outcome must equal the baseline's
    (``unmoved.discordant`` counts the exceptions and should be 0); the whole paired difference
    lives in the moved episodes, which is why their success is reported beside the baseline's on
    the same seeds.

    Args:
        folder: the strategy's evaluation folder (with its keyframe log).
        strategy: the strategy whose keyframes are read.
        baseline: the greedy arm (:func:`load_arm`), paired by ``(task, seed)``.
        tasks: the tasks reported (default: every task of the strategy's episodes).
        blocks: the folder's keyframe blocks
            (:func:`~uatorchrl.evaluation.store.keyframe_blocks`), when already read.

    Returns:
        ``{task: {...}, "all": {...}}``, each with ``episodes`` (paired, with keyframe rows),
        ``keyframes``, ``moved_keyframes``, ``moved_cm_mean`` / ``moved_cm_median`` (over the
        moved keyframes; ``None`` if none), ``moved`` and ``unmoved``: ``{"episodes",
        "successes", "baseline_successes", "discordant"}``.

    Raises:
        ConfigError: the folder has no keyframe rows for the strategy's episodes.

    Examples:
        >>> greedy, _ = load_arm("outputs/study", "greedy")  # doctest: +SKIP
        >>> selector_moves("outputs/study", "ua-calibrated", greedy)["all"]["moved"]  # doctest: +SKIP
        {'episodes': 412, 'successes': 120, 'baseline_successes': 98, 'discordant': 60}
    """
    arm, _ = load_arm(folder, strategy)
    rows = read_keyframes(Path(folder), list(arm.values()), blocks)
    if not rows:
        raise ConfigError(
            f"{Path(folder) / KEYFRAMES_FILE} holds no keyframe of the {strategy!r} episodes: "
            "selector moves need the keyframe log `uatorchrl evaluate` writes"
        )
    by_ep: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        by_ep.setdefault((r["task"], int(r["seed"])), []).append(r)
    tasks = list(tasks or dict.fromkeys(t for t, _ in arm))

    def part(keys: list[tuple[str, int]]) -> dict[str, int]:
        a = [int(arm[k]["success"]) for k in keys]
        b = [int(baseline[k]["success"]) for k in keys]
        return {
            "episodes": len(keys),
            "successes": sum(a),
            "baseline_successes": sum(b),
            "discordant": sum(x != y for x, y in zip(a, b)),
        }

    def summary(keys: list[tuple[str, int]]) -> dict[str, Any]:
        kf = [r for k in keys for r in by_ep[k]]
        cm = [float(r["moved_cm"]) for r in kf if float(r["moved_voxels"]) > 0]
        moved = [k for k in keys if any(float(r["moved_voxels"]) > 0 for r in by_ep[k])]
        moved_set = set(moved)
        unmoved = [k for k in keys if k not in moved_set]
        return {
            "episodes": len(keys),
            "keyframes": len(kf),
            "moved_keyframes": len(cm),
            "moved_cm_mean": float(np.mean(cm)) if cm else None,
            "moved_cm_median": float(np.median(cm)) if cm else None,
            "moved": part(moved),
            "unmoved": part(unmoved),
        }

    out: dict[str, Any] = {}
    every: list[tuple[str, int]] = []
    for task in tasks:
        keys = sorted(k for k in arm if k[0] == task and k in baseline and k in by_ep)
        if keys:
            out[task] = summary(keys)
            every += keys
    out["all"] = summary(every)
    return out


def variations_document(
    entries: Sequence[Mapping[str, Any]],
    *,
    comparisons: Sequence[tuple[str, str]] = (("ua-calibrated", "greedy"),),
    tasks: Sequence[str] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
) -> dict[str, Any]:
    """``variations.json``: per deployment variation and magnitude, success per task and arm
    and the paired comparisons (no multiplicity correction: each is a separate condition).

    Args:
        entries: ``{"name", "magnitude", "arms": {name: (folder, strategy)}}`` each; the name
            ``"nominal"`` with magnitude 0 for the unvaried env. An entry may hold only some of
            the compared strategies (a degradation run of greedy alone): a comparison is made
            where both of its arms are there.

    Returns:
        ``{"tasks", "variations": [{"name", "magnitude", "tasks": {task: {arm: {"episodes",
        "successes"}}}, "average": {arm: {"success_points", "ci95"}}, "comparisons": [{"a",
        "b", "pairs", "diff_points", "ci95", "p_mcnemar"}], "against_nominal": [{"arm",
        "pairs", "diff_points", "ci95", "p_mcnemar", "per_task"}]}]}``; every entry is taken
        on the same ``tasks`` (by default those every entry ran: a nominal run with a task the
        varied runs left out would otherwise average over other tasks than they do, and its
        point would not be comparable), and ``average`` is the equal-weight mean over them with a
        stratified bootstrap 95 % interval;
        ``against_nominal`` (a varied entry, when a nominal one is given) is each arm's varied
        - nominal success on the seeds both ran (the degradation, paired: a seed's varied scene
        is its nominal scene changed).
    """
    out = []
    nominal = next((e for e in entries if e["name"] == "nominal"), None)
    arms = [
        {n: load_arm(f, s)[0] for n, (f, s) in e["arms"].items()} for e in entries
    ]  # every folder is read once
    ran = [{t for arm in a.values() for t, _ in arm} for a in arms]
    ts = list(tasks) if tasks else [
        t for t in dict.fromkeys(t for a in arms for arm in a.values() for t, _ in arm)
        if all(t in r for r in ran)
    ]  # fmt: skip
    if not ts:
        raise ConfigError(
            "the variation runs share no task: give tasks=[...] that every one of them ran"
        )
    nominal_arms = arms[entries.index(nominal)] if nominal else {}
    for e, loaded in zip(entries, arms):
        table = {
            t: {n: {k: v for k, v in c.items() if k != "wilson95"} for n, c in row.items()}
            for t, row in _task_table(loaded, ts).items()
        }
        average = {}
        for n, arm in loaded.items():
            mean, ci = _mean_success(arm, ts, n_boot=n_boot, seed=seed)
            average[n] = {"success_points": mean, "ci95": ci}
        here = [(a, b) for a, b in comparisons if a in loaded and b in loaded]
        comps = [
            {k: v for k, v in c.items() if k not in ("role", "p_holm")}
            for c in _comparisons(loaded, ts, here, (), n_boot, seed)
        ]
        entry = {"name": e["name"], "magnitude": e["magnitude"], "tasks": table,
                 "average": average, "comparisons": comps}  # fmt: skip
        if e is not nominal and nominal_arms:
            entry["against_nominal"] = [
                {"arm": n, **{k: v for k, v in c.items() if k not in ("se_points", "n_tasks")}}
                for n in loaded
                if n in nominal_arms
                for c in [compare_arms(loaded[n], nominal_arms[n], ts, n_boot=n_boot, seed=seed)]
            ]
        out.append(entry)
    return {"tasks": ts, "variations": out}


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display on a CI machine)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_figure(fig, path: str | os.PathLike, footnote: str, *, bottom: float) -> Path:
    """Write ``fig`` to ``path`` (parents created) with ``footnote`` (the machine) at its foot."""
    if footnote:
        fig.text(0.01, 0.01, footnote, fontsize=6, color="#555555")
    fig.tight_layout(rect=(0, bottom, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
    return path


def plot_variations(doc: Mapping[str, Any], path: str | os.PathLike, *, footnote: str = "") -> Path:
    """Success against variation magnitude: one panel per variation, one line per strategy
    (equal-weight mean over tasks, bootstrap 95 % bars); the nominal run, if given, at 0.

    Where the entries carry ``against_nominal``, a second row shows each strategy's paired
    change against nominal on the seeds both ran: the top row's points may stand on different
    seeds (a 30-seed degradation run beside a 150-seed nominal one), the bottom row's do not.
    """
    plt = _pyplot()

    entries = doc["variations"]
    nominal = [e for e in entries if e["name"] == "nominal"]
    names = list(dict.fromkeys(e["name"] for e in entries if e["name"] != "nominal"))
    if not names:
        raise ValueError("no varied entry to plot (only nominal)")
    paired = any(e.get("against_nominal") for e in entries)
    rows = 2 if paired else 1
    # one y scale per row: the presets' drops are compared across panels
    fig, axes = plt.subplots(
        rows,
        len(names),
        figsize=(4.2 * len(names), 3.6 * rows),
        squeeze=False,
        sharey="row",
        sharex="col",
    )
    colours = {"greedy": "#7f7f7f", "ua-uncalibrated": "#1f77b4", "ua-calibrated": "#d62728"}
    n_tasks = len(doc.get("tasks", ())) or "all"

    order = list(dict.fromkeys(s for e in entries for s in e["average"]))

    def line(ax, row, strategy):
        # strategies side by side at a magnitude (their bars would hide each other)
        x = np.array([m for m, _ in row]) + 0.03 * (order.index(strategy) - (len(order) - 1) / 2)
        y = np.array([a[0] for _, a in row])
        err = np.abs(np.array([a[1] for _, a in row]).T - y)
        ax.errorbar(x, y, yerr=err, fmt="o-", capsize=3, label=strategy,
                    color=colours.get(strategy))  # fmt: skip

    for k, name in enumerate(names):
        ax = axes[0][k]
        pts = sorted(nominal + [e for e in entries if e["name"] == name],
                     key=lambda e: e["magnitude"])  # fmt: skip
        for strategy in dict.fromkeys(s for e in pts for s in e["average"]):
            line(ax, [(e["magnitude"], (e["average"][strategy]["success_points"],
                                         e["average"][strategy]["ci95"]))
                      for e in pts if strategy in e["average"]], strategy)  # fmt: skip
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("magnitude (0: nominal)")
        ax.tick_params(labelbottom=True)  # sharex hides them above the second row
        if k == 0:
            ax.set_ylabel(f"success, {n_tasks} tasks weighted equally (%)")
        ax.legend(frameon=False, fontsize=7)
        if not paired:
            continue
        ax = axes[1][k]
        ax.axhline(0.0, color="#bbbbbb", lw=0.8)
        diffs: dict[str, list] = {}
        for e in pts:
            for d in e.get("against_nominal", []):
                diffs.setdefault(d["arm"], []).append(
                    (e["magnitude"], (d["diff_points"], d["ci95"]))
                )
        for strategy, row in diffs.items():
            line(ax, row, strategy)
        ax.set_xlabel("magnitude")
        if k == 0:
            ax.set_ylabel("varied - nominal, same seeds (points)")
    return _save_figure(fig, path, footnote, bottom=0.04 / rows)


def quality_document(
    points: Sequence[Mapping[str, Any]],
    *,
    a: str = "ua-calibrated",
    b: str = "greedy",
    tasks: Sequence[str] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
) -> dict[str, Any]:
    """``quality.json``: does the gain ``a - b`` shrink as the policy gets better?

    Each point is one policy snapshot's evaluation folder holding both strategies. Every point
    is measured on the same scenes: the ``(task, seed)`` pairs that *every* point ran with both
    strategies (the final policy's study run covers the snapshots' seeds, so its point is taken
    on those seeds too, not on all of its own). Policy quality is ``b``'s success there, the
    equal-weight mean over tasks with a stratified bootstrap 95 % interval.

    Args:
        points: ``{"name", "step", "folder"}`` each (e.g. from :func:`parse_quality_point`).
        a, b: the strategies compared in each folder.

    Returns:
        ``{"a", "b", "pairs_per_point", "tasks", "points": [{"name", "step",
        "checkpoint_sha256", "quality_points", "quality_ci95", "diff_points", "ci95",
        "p_mcnemar", "a_only", "b_only", "per_task": {task: {...}}}]}``, sorted by step.

    Raises:
        ConfigError: a folder without both strategies, two points of the same checkpoint, or
            no scene that every point ran.
    """
    loaded = []
    for pt in points:
        arm_a, run = load_arm(pt["folder"], a)
        arm_b, _ = load_arm(pt["folder"], b)
        loaded.append((pt, run.get("checkpoint_sha256"), arm_a, arm_b))
    shas = [sha for _, sha, _, _ in loaded]
    if len(set(shas)) < len(shas):
        raise ConfigError(
            f"two quality points evaluate the same checkpoint ({shas}): one folder per snapshot"
        )
    common = None
    for _, _, arm_a, arm_b in loaded:
        keys = set(arm_a) & set(arm_b)
        common = keys if common is None else common & keys
    if tasks is not None:
        common = {k for k in common or () if k[0] in tasks}
    if not common:
        raise ConfigError(
            "the quality points share no (task, seed) that every folder ran with both "
            f"{a} and {b}: evaluate every snapshot on the same seeds (split, seed_offset)"
        )
    ts = list(dict.fromkeys(t for t, _ in sorted(common)))
    out = []
    for pt, sha, arm_a, arm_b in sorted(loaded, key=lambda x: x[0]["step"]):
        sub_a = {k: arm_a[k] for k in common}
        sub_b = {k: arm_b[k] for k in common}
        comp = compare_arms(sub_a, sub_b, ts, n_boot=n_boot, seed=seed)
        quality, quality_ci = _mean_success(sub_b, ts, n_boot=n_boot, seed=seed)
        out.append(
            {
                "name": pt["name"],
                "step": int(pt["step"]),
                "folder": str(pt["folder"]),
                "checkpoint_sha256": sha,
                "quality_points": quality,
                "quality_ci95": quality_ci,
                **{k: comp[k] for k in ("pairs", "diff_points", "ci95", "p_mcnemar")},
                **{k: comp[k] for k in ("a_only", "b_only", "per_task")},
            }
        )
    return {"a": a, "b": b, "pairs_per_point": len(common), "tasks": ts, "points": out}


def plot_quality_curve(
    doc: Mapping[str, Any], path: str | os.PathLike, *, footnote: str = ""
) -> Path:
    """The gain ``a - b`` (points, bootstrap 95 % bars) against policy quality (``b``'s success,
    its interval as horizontal bars), one point per snapshot, labelled by its step."""
    plt = _pyplot()

    pts = doc["points"]
    x = np.array([p["quality_points"] for p in pts])
    y = np.array([p["diff_points"] for p in pts])
    xerr = np.abs(np.array([p["quality_ci95"] for p in pts]).T - x)
    yerr = np.abs(np.array([p["ci95"] for p in pts]).T - y)
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    ax.errorbar(x, y, xerr=xerr, yerr=yerr, fmt="o-", capsize=3, color="#1f77b4")
    for xi, yi, p in zip(x, y, pts):
        ax.annotate(f"step {p['step']}", (xi, yi), fontsize=7, xytext=(4, 4),
                    textcoords="offset points")  # fmt: skip
    ax.axhline(0.0, color="#7f7f7f", lw=0.8)
    ax.set_xlabel(f"policy quality: success of {doc['b']} (%)")
    ax.set_ylabel(f"{doc['a']} - {doc['b']} (points)")
    ax.set_title(
        f"Gain against policy quality ({doc['pairs_per_point']} pairs per point, "
        f"{len(doc['tasks'])} tasks)",
        fontsize=10,
    )
    return _save_figure(fig, path, footnote, bottom=0.03)


def label_offsets(
    x: Sequence[float],
    y: Sequence[float],
    names: Sequence[str],
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
) -> list[tuple[int, int, str]]:
    """Where each point's label goes (offset in points and alignment), so that labels of nearby
    points do not overlap: each takes the first of above-right, below-right, above-left and
    below-left whose box (estimated in fractions of the axes, ``xlim`` / ``ylim``, default the
    points' range, for a 4-inch panel at 7 pt) is clear of the labels placed before it, else the
    one that overlaps least.

    Examples:
        >>> label_offsets([0.0, 0.0, 1.0], [0.0, 0.0, 1.0], ["PullCube", "StackPyramid", "Pick"])
        [(3, 3, 'left'), (3, -9, 'left'), (3, 3, 'left')]
    """
    xs, ys = np.asarray(x, float), np.asarray(y, float)
    x0, x1 = xlim or (xs.min(), xs.max())
    y0, y1 = ylim or (ys.min(), ys.max())
    xn = (xs - x0) / max(float(x1 - x0), 1e-9)
    yn = (ys - y0) / max(float(y1 - y0), 1e-9)
    height = 0.05
    choices = [(3, 3, "left", 1, 1), (3, -9, "left", 1, -1), (-3, 3, "right", -1, 1),
               (-3, -9, "right", -1, -1)]  # fmt: skip
    placed: list[tuple[float, float, float, float]] = []
    out = []

    def overlap(b: tuple[float, float, float, float]) -> float:
        return sum(
            max(0.0, min(b[2], p[2]) - max(b[0], p[0]))
            * max(0.0, min(b[3], p[3]) - max(b[1], p[1]))
            for p in placed
        )

    for xi, yi, name in zip(xn, yn, names):
        width = 0.015 * len(name)
        boxes = {}
        for c in choices:
            left = xi if c[3] > 0 else xi - width
            bottom = yi if c[4] > 0 else yi - height
            boxes[c] = (left, bottom, left + width, bottom + height)
        best = min(choices, key=lambda c: overlap(boxes[c]))  # min keeps the first of equals
        placed.append(boxes[best])
        out.append(best[:3])
    return out


def gain_label(a: str, b: str, width: int = 36) -> str:
    """The gain axis' label ``"a - b (points)"``, broken before ``" - "`` when longer than
    ``width`` characters: a 4.2-inch axis holds about 36 (the second study's
    ``ua-calibrated@stale_calibration - greedy@stale_calibration`` ran off the figure).

    Examples:
        >>> gain_label("ua-calibrated", "greedy")
        'ua-calibrated - greedy (points)'
        >>> print(gain_label("ua-calibrated@stale_calibration", "greedy@stale_calibration"))
        ua-calibrated@stale_calibration
        - greedy@stale_calibration (points)
    """
    label = f"{a} - {b} (points)"
    return label if len(label) <= width else f"{a}\n- {b} (points)"


def plot_gain_per_task(
    doc: Mapping[str, Any],
    path: str | os.PathLike,
    *,
    a: str = "ua-calibrated",
    b: str = "greedy",
    temperatures: Mapping[str, float] | None = None,
    footnote: str = "",
) -> Path:
    """The gain ``a - b`` per task (points, bootstrap 95 % bars) against ``b``'s success, and
    (with ``temperatures``) against log T: one PNG with one or two panels."""
    plt = _pyplot()

    comp = next((c for c in doc["comparisons"] if (c["a"], c["b"]) == (a, b)), None)
    if comp is None:
        raise ValueError(f"the document has no comparison {a} vs {b}")
    tasks = list(comp["per_task"])
    gain = np.array([comp["per_task"][t]["diff_points"] for t in tasks])
    ci = np.array([comp["per_task"][t]["ci95"] for t in tasks])
    err = np.abs(ci.T - gain)
    base = np.array(
        [
            100.0 * doc["tasks"][t][b]["successes"] / max(doc["tasks"][t][b]["episodes"], 1)
            for t in tasks
        ]
    )
    panels = [("success of " + b + " (%)", base)]
    if temperatures:
        panels.append(
            ("log T (fitted temperature)", np.array([math.log(temperatures[t]) for t in tasks]))
        )
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False)
    for ax, (label, x) in zip(axes[0], panels):
        ax.errorbar(x, gain, yerr=err, fmt="o", capsize=3, color="#d62728")
        names = [t.replace("-v1", "") for t in tasks]
        where = label_offsets(x, gain, names, xlim=ax.get_xlim(), ylim=ax.get_ylim())
        for xi, yi, name, (dx, dy, ha) in zip(x, gain, names, where):
            ax.annotate(name, (xi, yi), fontsize=7, xytext=(dx, dy), ha=ha,
                        textcoords="offset points")  # fmt: skip
        ax.axhline(0.0, color="#7f7f7f", lw=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel(gain_label(a, b))
    fig.suptitle(f"Gain per task ({comp['pairs']} pairs)", fontsize=10)
    return _save_figure(fig, path, footnote, bottom=0.03)


def parse_variation(spec: str) -> tuple[str, float, str]:
    """``"name@magnitude=folder"`` -> ``(name, magnitude, folder)``.

    Examples:
        >>> parse_variation("distractors@0.5=outputs/var/d05")
        ('distractors', 0.5, 'outputs/var/d05')

    Raises:
        ConfigError: not of that form.
    """
    parsed = _parse_at(spec)
    if parsed is None:
        raise ConfigError(
            f"variation {spec!r} is not 'name@magnitude=<evaluate folder>', e.g. "
            "'distractors@1.0=outputs/var/distractors' or 'nominal@0=outputs/study'"
        )
    return parsed


def parse_quality_point(spec: str) -> tuple[str, int, str]:
    """``"name@step=folder"`` -> ``(name, step, folder)``: one policy snapshot's evaluation.

    Examples:
        >>> parse_quality_point("step1500@1500=outputs/quality/step1500")
        ('step1500', 1500, 'outputs/quality/step1500')

    Raises:
        ConfigError: not of that form, or a step that is not a whole number.
    """
    parsed = _parse_at(spec)
    if parsed is None or parsed[1] != int(parsed[1]):
        raise ConfigError(
            f"quality point {spec!r} is not 'name@step=<evaluate folder>', e.g. "
            "'step1500@1500=outputs/quality/step1500' or 'final@6000=outputs/study'"
        )
    return parsed[0], int(parsed[1]), parsed[2]


def _parse_at(spec: str) -> tuple[str, float, str] | None:
    head, sep, folder = spec.partition("=")
    name, at, num = head.partition("@")
    try:
        number = float(num)
    except ValueError:
        return None
    if not sep or not at or not name or not folder or not math.isfinite(number):
        return None
    return name, number, folder


def _run_config(folder: str | os.PathLike) -> dict[str, Any]:
    """An evaluation folder's settings (its ``run.json`` ``config``)."""
    path = Path(folder) / RUN_FILE
    if not path.is_file():
        raise ConfigError(f"{folder} holds no {RUN_FILE}: give a `uatorchrl evaluate` out folder")
    return json.loads(path.read_text())["config"]


def _write_json(path: str | os.PathLike, doc: Mapping[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, allow_nan=False))
    return path


def _profiles(path: str, tasks: list[str]) -> dict[str, Any]:
    """study.json's ``profiles``: per task, the deployment profile's selector and the evidence
    that chose it (``uatorchrl tune``'s calib counts, p-value, episodes per candidate).

    Raises:
        ConfigError: an unreadable profile, or one without an entry for a task of the study.
    """
    from uatorchrl.inputs import read_profile

    profile = read_profile(path, tasks)
    return {
        t: {
            "selector": dict(profile.tasks[t].selector),
            "temperature_mode": profile.tasks[t].temperature_mode,
            "evidence": dict(profile.tasks[t].evidence),
        }
        for t in tasks
    }


def study(cfg) -> dict[str, Any]:
    """``uatorchrl study``: write ``cfg.out`` (``study.json``) and ``gain_per_task.png`` beside it
    (the first comparison; ``cfg.gain_figures``: ``gain_per_task_<a>_vs_<b>.png`` for others);
    with ``cfg.variations``, ``cfg.variations_out`` (``variations.json``) too. An ``out`` named
    other than ``study.json`` prefixes its figures with its stem (``tuned_study.json``:
    ``tuned_study_gain_per_task.png``), so two studies can share a folder.

    Args:
        cfg: a :class:`~uatorchrl.config.StudyConfig`.

    Raises:
        ConfigError: a bad arm or comparison, see :func:`study_document`.
    """
    ws = getattr(cfg, "write_shipped", False)
    check_writable(cfg.out, "out", ws)
    if cfg.variations:
        check_writable(cfg.variations_out, "variations_out", ws)
    if cfg.quality:
        check_writable(cfg.quality_out, "quality_out", ws)
    arms = {}
    for spec in cfg.arms:
        name, folder, strategy = parse_arm(spec)
        if name in arms:
            raise ConfigError(f"arm {name!r} is given twice")
        arms[name] = (folder, strategy)
    doc = study_document(
        arms,
        primary=[parse_comparison(c) for c in cfg.primary],
        secondary=[parse_comparison(c) for c in cfg.secondary],
        secondary_seeds=cfg.secondary_seeds,
        tasks=cfg.tasks,
        n_boot=int(cfg.bootstrap),
        seed=int(cfg.seed),
        across_policies=bool(getattr(cfg, "across_policies", False)),
    )
    base = cfg.moves_baseline
    if base and (base in arms or base != "greedy"):
        # exploratory (the plan's "from keyframes.jsonl"): where each arm's selector moved
        if base not in arms and base != "greedy":  # the default is quietly absent
            raise ConfigError(
                f"moves_baseline {base!r} is not an arm; arms: {list(arms)} (null: no moves)"
            )
        baselines, moves, blocks = {}, {}, {}
        for name, (folder, strategy) in arms.items():
            # an arm "<name>@<condition>" (another study's run in this document) is paired with
            # "<base>@<condition>" where there is one: its seeds' scenes are that run's
            at = name.partition("@")[2]
            b = f"{base}@{at}" if at and f"{base}@{at}" in arms else base
            if name == b or not log_files(Path(folder) / KEYFRAMES_FILE):
                continue
            if b not in baselines:
                baselines[b] = load_arm(*arms[b])[0]
            # one read of each folder's keyframe log (the study's arms share one folder)
            key = Path(folder).resolve()
            if key not in blocks:
                blocks[key] = keyframe_blocks(Path(folder))
            moves[name] = selector_moves(
                folder, strategy, baselines[b], tasks=list(doc["tasks"]), blocks=blocks[key]
            )
        doc["selector_moves"] = moves
    if getattr(cfg, "profile", None):
        doc["profiles"] = _profiles(cfg.profile, list(doc["tasks"]))
    gain_figures = [parse_comparison(spec) for spec in cfg.gain_figures]
    for spec, (a, b) in zip(cfg.gain_figures, gain_figures):
        if not any((c["a"], c["b"]) == (a, b) for c in doc["comparisons"]):
            raise ConfigError(
                f"gain_figures: {spec!r} is not a comparison of the document; give one of "
                f"{[c['a'] + ' vs ' + c['b'] for c in doc['comparisons']]}"
            )  # before anything is written
    out = _write_json(cfg.out, doc)
    prefix = "" if out.name == "study.json" else f"{out.stem}_"
    footnote = machine_summary()  # every figure says the machine
    temps = None
    if cfg.temperatures:
        from uatorchrl.modules.temperature import TemperatureScaler

        scaler = TemperatureScaler.load(cfg.temperatures)
        temps = {}
        for t in doc["tasks"]:
            if t in scaler.tasks:
                tt = scaler.temperature(t)
                temps[t] = tt["translation"] if isinstance(tt, dict) else tt
    if doc["comparisons"]:
        first = doc["comparisons"][0]
        if temps is not None and not all(t in temps for t in first["per_task"]):
            temps = None  # the panel needs every task's T
        plot_gain_per_task(
            doc, out.parent / f"{prefix}gain_per_task.png", a=first["a"], b=first["b"],
            temperatures=temps, footnote=footnote,
        )  # fmt: skip
    for a, b in gain_figures:
        plot_gain_per_task(doc, out.parent / f"{prefix}gain_per_task_{a}_vs_{b}.png", a=a, b=b,
                           footnote=footnote)  # fmt: skip
    if cfg.variations:
        pairs = [parse_comparison(c) for c in cfg.variation_comparisons]
        names = sorted({x for p in pairs for x in p})
        entries = []
        for spec in cfg.variations:
            name, magnitude, folder = parse_variation(spec)
            ran = _run_config(folder).get("strategies", [])  # degradation: greedy alone
            here = [s for s in names if s in ran]
            if not here:
                raise ConfigError(
                    f"{folder} ran {ran}, none of the compared strategies {names}: check "
                    "variation_comparisons"
                )
            entries.append(
                {"name": name, "magnitude": magnitude, "arms": {s: (folder, s) for s in here}}
            )
        var = variations_document(
            entries,
            comparisons=pairs,
            tasks=cfg.tasks,
            n_boot=int(cfg.bootstrap),
            seed=int(cfg.seed),
        )
        vpath = _write_json(cfg.variations_out, var)
        if any(e["name"] != "nominal" for e in var["variations"]):
            plot_variations(var, vpath.parent / "success_vs_magnitude.png",
                            footnote=footnote)  # fmt: skip
        doc = {**doc, "variations_file": str(vpath)}
    if cfg.quality:
        points = []
        for spec in cfg.quality:
            name, step, folder = parse_quality_point(spec)
            points.append({"name": name, "step": step, "folder": folder})
        a, b = parse_comparison(cfg.quality_comparison)
        qdoc = quality_document(
            points, a=a, b=b, tasks=cfg.tasks, n_boot=int(cfg.bootstrap), seed=int(cfg.seed)
        )
        qpath = _write_json(cfg.quality_out, qdoc)
        plot_quality_curve(qdoc, qpath.parent / "gain_vs_quality.png", footnote=footnote)
        doc = {**doc, "quality_file": str(qpath)}
    return doc
