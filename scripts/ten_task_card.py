"""The model card's ten-task blocks (summary, greedy success per task) from the study's episodes.

Reads the greedy episodes of ``outputs/ten_task/study`` (a task whose study arm is unfinished
falls back to the screen's 30 seeds, and says so) and of ``outputs/ten_task/screen``, and
rewrites the blocks between ``<!-- BEGIN TEN_TASK_SUMMARY ... -->`` / ``<!-- END ... -->`` (and
``TEN_TASK_SUCCESS``) of ``docs/model-card.md``. The shipped six-task model's per-task
successes on seeds 2,000,000-049 are its model card's table (its own study, every task cut at 10
keyframes; the six-task model is ``checkpoints/six_task/`` since the 12,000-step model became the
default). ``OVERCONFIDENT_SUCCESS``: the over-confident fine-tune's greedy success per task,
from the fourth study's greedy arm (``outputs/ten_task/overconfident/study``, test seeds
2,000,400-499; a task whose arm is unfinished is listed as such), beside the 6,000-step model's
greedy on the same seeds (``outputs/ten_task/long/base``). ``LONG_SUCCESS`` (:func:`long_block`):
the fifth study's 12,000-step model the same way, and the default-checkpoint rule's table and
verdict; an arm still running is listed as such.

Usage::

    python scripts/ten_task_card.py            # print the blocks
    python scripts/ten_task_card.py --write    # rewrite them in docs/model-card.md
"""

from __future__ import annotations

import argparse
import collections
import math
import re
from pathlib import Path

from uatorchrl.evaluation.stats import wilson_interval
from uatorchrl.evaluation.store import read_episodes

STUDY = Path("outputs/ten_task/study/episodes.jsonl")
SCREEN = Path("outputs/ten_task/screen/episodes.jsonl")
OC_STUDY = Path("outputs/ten_task/overconfident/study/episodes.jsonl")
OC_BASE = Path("outputs/ten_task/long/base/episodes.jsonl")  # the 6,000-step model's greedy
OC_FIRST, OC_SEEDS = 2_000_400, 100  # the fourth study's test seeds
LONG_STUDY = Path("outputs/ten_task/long/study/episodes.jsonl")  # the fifth study's arms
DEFAULT_RUNS = {  # greedy on the six-task model's test seeds, every task cut at 10 keyframes
    "12,000 steps": Path("outputs/ten_task/long/default/episodes.jsonl"),
    "6,000 steps": Path("outputs/ten_task/long/default_base/episodes.jsonl"),
    "the six-task model, played here": Path("outputs/ten_task/long/default_shipped/episodes.jsonl"),
}
CARD = Path("docs/model-card.md")
SEEDS = 150
# the shipped six-task model's study: test seeds 2,000,000-049, read from its own card section
SHIPPED_SECTION = "### Greedy success per task (held-out test seeds, `ManiSkillKeyframeEnv`)"
SHIPPED_SEEDS = 50
LEFT_OUT = ("PlugCharger-v1", "PegInsertionSide-v1")
CUTS = {"PickCube-v1": 6, "PushCube-v1": 6, "PullCube-v1": 6, "StackCube-v1": 8,
        "PlaceSphere-v1": 8, "LiftPegUpright-v1": 10, "PullCubeTool-v1": 12,
        "StackPyramid-v1": 16}  # fmt: skip


def shipped_successes(card: str) -> dict[str, int]:
    """The six-task model's greedy successes per task (of its 50 study seeds), from its card table.

    Examples:
        >>> shipped_successes(CARD.read_text())["PickCube-v1"]  # from the repository root
        36
    """
    start = card.find(SHIPPED_SECTION)
    if start < 0:
        raise SystemExit(f"{CARD} has no section {SHIPPED_SECTION!r} (the six-task model's table)")
    body = card[start + len(SHIPPED_SECTION) :].split("\n###", 1)[0]
    out = {}
    for task, pct in re.findall(r"^\| (\S+-v1) \| \*\*([\d.]+) %", body, flags=re.M):
        k = float(pct) * SHIPPED_SEEDS / 100
        if abs(k - round(k)) > 1e-6:
            raise SystemExit(f"{task}: {pct} % is not a count of {SHIPPED_SEEDS} seeds")
        out[task] = round(k)
    if len(out) != 6:
        raise SystemExit(f"{CARD}: expected the six tasks in {SHIPPED_SECTION!r}, found {out}")
    return out


def _greedy(path: Path) -> dict[str, list[dict]]:
    out = collections.defaultdict(list)
    for r in read_episodes(path.parent):  # plain or compressed
        if r["strategy"] == "greedy":
            out[r["task"]].append(r)
    return out


def _rate(rows: list[dict]) -> float:
    return sum(bool(r["success"]) for r in rows) / len(rows)


def _mean(g: dict[str, list[dict]], tasks, first: int | None = None) -> tuple[float, float]:
    """Equal-weight mean (points) and its SE, sqrt(sum p(1-p)/n) / tasks."""
    ps, vs = [], []
    for t in tasks:
        rows = [r for r in g[t] if first is None or r["seed"] < 2_000_000 + first]
        p = _rate(rows)
        ps.append(p)
        vs.append(p * (1 - p) / len(rows))
    return 100 * sum(ps) / len(ps), 100 * math.sqrt(sum(vs)) / len(ps)


def blocks() -> dict[str, str]:
    SHIPPED = shipped_successes(CARD.read_text())  # noqa: N806 (a table, read once)
    study, screen = _greedy(STUDY), _greedy(SCREEN)
    g, pending = {}, []
    for t in CUTS:
        if len(study.get(t, [])) >= SEEDS:
            g[t] = study[t]
        else:  # the study's greedy arm is unfinished: the screen's 30 seeds
            g[t], pending = screen[t], pending + [t]
    lines = [
        "| task | greedy success, 150 test seeds | Wilson 95 % | the first 50 seeds | shipped "
        "six-task model, the same 50 seeds | keyframe limit | mean keyframes | planning failures "
        "(keyframes) |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for t, rows in g.items():
        k, n = sum(bool(r["success"]) for r in rows), len(rows)
        lo, hi = wilson_interval(k, n)
        f50 = [r for r in rows if r["seed"] < 2_000_050]
        k50 = sum(bool(r["success"]) for r in f50)
        label = (
            f"{t} (the screen's 30 seeds: the study's arm is still running)" if t in pending else t
        )
        shipped = (
            f"{SHIPPED[t]}/{SHIPPED_SEEDS} = {100 * SHIPPED[t] / SHIPPED_SEEDS:.0f} %"
            if t in SHIPPED
            else "—"
        )
        lines.append(
            f"| {label} | {k}/{n} = **{100 * k / n:.1f} %** | {100 * lo:.1f}-{100 * hi:.1f} % | "
            f"{k50}/{len(f50)} = {100 * k50 / len(f50):.0f} % | {shipped} | {CUTS[t]} | "
            f"{sum(r['keyframes'] for r in rows) / n:.1f} | "
            f"{sum(r['planning_failures'] for r in rows)} |"
        )
    for t in LEFT_OUT:
        k, n = sum(bool(r["success"]) for r in screen[t]), len(screen[t])
        lo, hi = wilson_interval(k, n)
        lines.append(
            f"| {t} (left out) | {k}/{n} (the screen) | {100 * lo:.1f}-{100 * hi:.1f} % | | — | | | |"
        )
    a8, a6, a6_50 = _mean(g, list(g)), _mean(g, SHIPPED), _mean(g, SHIPPED, 50)
    ps = [v / SHIPPED_SEEDS for v in SHIPPED.values()]
    sh = (100 * sum(ps) / 6, 100 * math.sqrt(sum(p * (1 - p) / SHIPPED_SEEDS for p in ps)) / 6)
    lines.append(
        f"| **mean of the eight (equal weight)** | **{a8[0]:.1f} % ± {a8[1]:.1f}** | | | | | | |"
    )
    lines.append(
        f"| **mean of the six old tasks** | **{a6[0]:.1f} % ± {a6[1]:.1f}** | | "
        f"{a6_50[0]:.1f} % ± {a6_50[1]:.1f} | **{sh[0]:.1f} % ± {sh[1]:.1f}** | | | |"
    )
    table = "\n".join(lines)

    def d50(t: str) -> float:
        first = [r for r in g[t] if r["seed"] < 2_000_000 + SHIPPED_SEEDS]
        return 100 * _rate(first) - 100 * SHIPPED[t] / SHIPPED_SEEDS

    def listed(ts) -> str:
        return ", ".join(
            f"{t.removesuffix('-v1')} ({d50(t):+.0f})" for t in sorted(ts, key=d50, reverse=True)
        )

    better = " and ".join(t.removesuffix("-v1") for t in SHIPPED if d50(t) >= 0) or "none"
    order = sorted(g, key=lambda t: _rate(g[t]), reverse=True)
    per = ", ".join(f"{t.removesuffix('-v1')} {100 * _rate(g[t]):.0f} %" for t in order)
    diff, cse = a6[0] - sh[0], math.hypot(a6[1], sh[1])
    note = (
        "; "
        + ", ".join(t.removesuffix("-v1") for t in pending)
        + ": the screen's 30 until the study has run it"
        if pending
        else ""
    )
    summary = f"""**What it is.** The six-task model's `cpu` actor (1.27 M parameters, 48^3 grid, conv
decoder), trained by behaviour cloning on all ten registry tasks (800 train demos, 80 per task)
for 6,000 steps, twice the six-task model's, with its 25 % and 50 % snapshots kept for the
quality curve (`policy_step1500.pt`, `policy_step3000.pt`). It is the checkpoint of the
pre-registered study (`docs/results.md`).

**Greedy success** (the study's greedy arm, 150 held-out test seeds per task{note}; table
below): {per}; PlugCharger and PegInsertionSide 0/30 in the screen, so left out of the study:
even the experts' own keyframes, quantised to this grid, solve them 1/10 and 0/10 times (below).
Mean of the eight: {a8[0]:.1f} % ± {a8[1]:.1f}.

**Against the shipped six-task model**, on the six tasks both were trained on: {a6[0]:.1f} % ±
{a6[1]:.1f} against {sh[0]:.1f} % ± {sh[1]:.1f}, i.e. **{-diff:.1f} points worse, {-diff / cse:.1f} combined
standard errors** (the issue's bar, "not worse by more than one standard error", is **not
met**). Per task, on the 50 seeds both ran (points): better on {listed(t for t in SHIPPED if d50(t) > 0)},
worse on {listed(t for t in SHIPPED if d50(t) < 0)}. The push/pull tasks lose most; they saw about as
many samples by the end as in the six-task run (~3,000 against ~3,270), so the diagnosis below
points to interference with PullCubeTool, which shares their cube and their "pull"
instructions, more than to exposure.

**Decision: beside, not instead of, the six-task model** (then `checkpoints/policy.pt`, now
`checkpoints/six_task/`). The default checkpoint stayed the six-task model: it is the better
policy on every task it knows except {better}. (The 12,000-step model below, this run trained
on, replaced it as the default.)
The ten-task checkpoint ships in `checkpoints/ten_task/` with its calibration
(`checkpoints/ten_task/calibration/`: temperatures shared and per head, reliability diagrams,
the sweep's `selector.json`), its snapshots and this card; every recipe takes it with
`checkpoint=checkpoints/ten_task/policy.pt` (e.g. `make evaluate
EVAL_ARGS="checkpoint=checkpoints/ten_task/policy.pt
selector_file=checkpoints/ten_task/calibration/selector.json out=outputs/ten_task_eval"`,
checked from a fresh clone). It is the study's checkpoint because it has the harder tasks and
more headroom for selection (offline, its argmax lands within 2 voxels of the expert's on 63 %
of the calib keyframes of its ten tasks; the six-task model's, on its six, 85 %), not because
it is the better policy. What would make it the better one: more steps or more push/pull data
(the loss was still falling slowly), and a finer grid for the insertions. A lead, exploratory:
its fine-tune on 10 demos per task without augmentation (the over-confident policy below) is
10.8 points better greedy on the same 800 test seeds (LiftPegUpright +52, PullCube +44,
PullCubeTool +22, PickCube -21); the fifth study trains this run longer as it was trained."""
    success = f"""### Greedy success per task (held-out test seeds)

The study's greedy arm (`bash scripts/run_study.sh study`, `outputs/ten_task/study`; test seeds
2,000,000-2,000,149, never seen in training or calibration), each task cut at twice its
longest expert demo (the plan's rule), 2 workers; the AMD EPYC 2-core VMs of 2026-12-20/21.
The two tasks the screen left out: its 30 seeds. Wilson 95 % score intervals; the means weigh
tasks equally (± the SE of that mean, `sqrt(sum p(1-p)/n) / tasks`). The six-task model's
column is its own study (seeds 2,000,000-2,000,049, every task cut at 10 keyframes): the same
scenes, a looser cut for PickCube, PushCube and PullCube (6 here; the six-task model's
successful episodes took 3-5 keyframes, so the cut costs it little).

{table}

**Left out, and why**: no task of the eight is at 0 %; PlugCharger and PegInsertionSide are
(0/30 each) and were dropped by the plan's rule before any uncertainty-aware episode. The
issue allowed "at least eight tasks, saying why": the grid (next section)."""
    return {"TEN_TASK_SUMMARY": summary, "TEN_TASK_SUCCESS": success,
            "OVERCONFIDENT_SUCCESS": overconfident_block(), "LONG_SUCCESS": long_block()}  # fmt: skip


def _beside(
    study: Path, base: Path, base_label: str, tasks, first: int, seeds: int
) -> tuple[str, dict]:
    """Per task: a study's greedy success on ``seeds`` test seeds from ``first`` (Wilson 95 %),
    beside the greedy of ``base`` on the same seeds, and the equal-weight means of the tasks
    done. A task whose arm is unfinished is listed as such. Returns (table, done rows)."""
    got = _greedy(study) if study.parent.is_dir() else {}
    ref_got = _greedy(base) if base.parent.is_dir() else {}
    lines = [
        f"| task | greedy success, {seeds} test seeds | Wilson 95 % | {base_label} | mean "
        "keyframes | planning failures (keyframes) |",
        "|---|---:|---|---:|---:|---:|",
    ]
    done = {}
    for t in tasks:
        rows = [r for r in got.get(t, []) if first <= r["seed"] < first + seeds]
        ref = [r for r in ref_got.get(t, []) if first <= r["seed"] < first + seeds]
        ref_cell = f"{100 * _rate(ref):.1f} %" if len(ref) == seeds else "(not run yet)"
        if len(rows) < seeds:
            lines.append(f"| {t} | (the study's greedy arm: {len(rows)} of {seeds} so far) | "
                         f"| {ref_cell} | | |")  # fmt: skip
            continue
        done[t] = (rows, ref)
        k, n = sum(bool(r["success"]) for r in rows), len(rows)
        lo, hi = wilson_interval(k, n)
        lines.append(
            f"| {t} | {k}/{n} = **{100 * k / n:.1f} %** | {100 * lo:.1f}-{100 * hi:.1f} % | "
            f"{ref_cell} | {sum(r['keyframes'] for r in rows) / n:.1f} | "
            f"{sum(r['planning_failures'] for r in rows)} |"
        )
    if done:
        mean = [_mean({t: rows for t, (rows, _) in done.items()}, list(done))]
        if all(len(ref) == seeds for _, ref in done.values()):
            mean.append(_mean({t: ref for t, (_, ref) in done.items()}, list(done)))
        cells = [f"{m:.1f} % ± {se:.1f}" for m, se in mean] + ["—"]
        lines.append(f"| **mean of the {len(done)} (equal weight)** | **{cells[0]}** | | "
                     f"{cells[1]} | | |")  # fmt: skip
    return "\n".join(lines), done


def overconfident_block() -> str:
    """The over-confident fine-tune's greedy success per task on the fourth study's seeds, beside
    the ten-task model it was fine-tuned from on the same seeds (the fifth study's base arm)."""
    table, _ = _beside(OC_STUDY, OC_BASE, "the ten-task model, the same seeds", CUTS, OC_FIRST,
                       OC_SEEDS)  # fmt: skip
    return f"""**Greedy success per task** (the fourth study's greedy arm, `bash scripts/run_study.sh
oc_study`: test seeds 2,000,400-2,000,499, each task cut at twice its longest expert demo, 2
workers, the AMD EPYC 2-core VM of 2026-12-24). Wilson 95 % score intervals; the mean weighs
tasks equally (± `sqrt(sum p(1-p)/n) / tasks`). The ten-task column is the 6,000-step model it
was fine-tuned from, greedy on the same seeds (`bash scripts/run_study.sh long_base`, the fifth
study's arm); the paired difference, +10.8 points [+6.8, +14.8], is in
`docs/results/overconfident_vs_base.json` ([the study page](studies/overconfident.md)).

{table}"""


def long_block() -> str:
    """The 12,000-step model's greedy success per task on the fifth study's seeds (beside the
    6,000-step model's), and the default-checkpoint rule: its greedy on the six-task model's six
    tasks and seeds against that model's recorded 66.0 % (and beside it, both played here)."""
    table, _ = _beside(LONG_STUDY, OC_BASE, "the 6,000-step model, the same seeds", CUTS,
                       OC_FIRST, OC_SEEDS)  # fmt: skip
    shipped = shipped_successes(CARD.read_text())
    runs = {k: _greedy(p) if p.parent.is_dir() else {} for k, p in DEFAULT_RUNS.items()}
    lines = ["| task | " + " | ".join(runs) + " | the six-task model's record |",
             "|---|" + "---:|" * (len(runs) + 1)]  # fmt: skip
    complete = {k: True for k in runs}
    for t in shipped:
        cells = []
        for k, g in runs.items():
            rows = [r for r in g.get(t, []) if r["seed"] < 2_000_000 + SHIPPED_SEEDS]
            if len(rows) < SHIPPED_SEEDS:
                complete[k] = False
                cells.append(f"({len(rows)} of {SHIPPED_SEEDS} so far)")
            else:
                cells.append(f"{sum(bool(r['success']) for r in rows)}/{SHIPPED_SEEDS}")
        lines.append(f"| {t} | " + " | ".join(cells) + f" | {shipped[t]}/{SHIPPED_SEEDS} |")
    ps = [v / SHIPPED_SEEDS for v in shipped.values()]
    record = (100 * sum(ps) / len(ps),
              100 * math.sqrt(sum(p * (1 - p) / SHIPPED_SEEDS for p in ps)) / len(ps))  # fmt: skip
    means = {
        k: _mean({t: [r for r in g[t] if r["seed"] < 2_000_000 + SHIPPED_SEEDS] for t in shipped},
                 list(shipped)) if complete[k] else None
        for k, g in runs.items()
    }  # fmt: skip
    cells = [("—" if m is None else f"{m[0]:.1f} % ± {m[1]:.1f}") for m in means.values()]
    lines.append("| **mean of the six (equal weight)** | **" + "** | **".join(cells) +
                 f"** | **{record[0]:.1f} % ± {record[1]:.1f}** |")  # fmt: skip
    rule = means["12,000 steps"]
    if rule is None:
        verdict = "The rule is decided once the 12,000-step model's run is complete."
    elif rule[0] >= record[0] - 1e-9:  # both are counts of 300: reaching means >= 198
        verdict = (f"**It reaches the record** ({rule[0]:.1f} % against {record[0]:.1f} %): by the "
                   "registered rule it became `checkpoints/policy.pt`, the default (the six-task "
                   "model moved to `checkpoints/six_task/`).")  # fmt: skip
    else:
        verdict = (f"**It falls short of the record by {record[0] - rule[0]:.1f} points** "
                   f"({rule[0]:.1f} % against {record[0]:.1f} %): by the registered rule the "
                   "default stays the six-task model.")  # fmt: skip
    return f"""**Greedy success per task** (the fifth study's greedy arm, `bash scripts/run_study.sh
long_study`: test seeds 2,000,400-2,000,499, each task cut at twice its longest expert demo, 2
workers, the AMD EPYC 2-core VM). Wilson 95 % score intervals; the mean weighs tasks equally (±
`sqrt(sum p(1-p)/n) / tasks`). Beside it, the 6,000-step model it was extended from, greedy on
the same seeds (`long_base`); the paired comparisons are in `docs/results/long_study.json`.

{table}

**The default checkpoint** (the plan's rule: greedy on the six-task model's six tasks and its
test seeds 2,000,000-2,000,049, every task cut at 10 keyframes, `long_default`, against that
model's recorded 66.0 %; beside it, the 6,000-step model and the six-task model played on the
same machine, `long_default_base` and `long_default_shipped`; successes of 50 seeds per task,
paired in `docs/results/long_default.json`). {verdict}

{chr(10).join(lines)}"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--write", action="store_true", help="rewrite the blocks in the card")
    args = p.parse_args()
    out = blocks()
    if not args.write:
        print("\n\n".join(out.values()))
        return
    card = CARD.read_text()
    for name, text in out.items():
        block = f"<!-- BEGIN {name} (scripts/ten_task_card.py) -->\n{text}\n<!-- END {name} -->"
        card, n = re.subn(
            rf"<!-- BEGIN {name} .*?<!-- END {name} -->", lambda _, b=block: b, card, flags=re.S
        )
        if n != 1:
            raise SystemExit(f"{CARD} has no (or more than one) {name} block")
    CARD.write_text(card)


if __name__ == "__main__":
    main()
