"""Where a voxel lay on a distractor, who won: paired outcomes of two strategies on the seeds
split by which episode touched a distractor, for ``docs/results.md``.

The study plan's exploratory split calls a seed *lured* when greedy's argmax lay on a distractor
at some keyframe of greedy's episode (``results.json["distractors"]``). That split is chosen by
greedy's own episode, and an episode that aimed at a distractor tends to fail whatever the
strategy, so the other strategy looks better on those seeds even if it is no better. The
symmetric control splits by the other strategy's episode (its argmax, and its executed voxel);
the seeds lured in only one of the two episodes show the asymmetry directly.

Reads an evaluation folder (``uatorchrl evaluate variation.preset=distractors``): its episodes
and keyframe log (``argmax_on_distractor`` / ``chosen_on_distractor``), both strategies on the
same seeds; pooled over tasks, with the exact McNemar p of each group (exploratory, no
correction).

Usage::

    python scripts/distractor_split.py outputs/ten_task/variations/distractors/study \\
        --a ua-calibrated --b greedy
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uatorchrl.evaluation.report import distractor_seeds
from uatorchrl.evaluation.stats import mcnemar_exact
from uatorchrl.evaluation.store import current_rows, read_episodes, read_keyframes


def split_rows(folder: str | Path, a: str, b: str) -> list[dict]:
    """One row per split: ``{"group", "seeds", "b_successes", "a_successes", "a_only",
    "b_only", "p_mcnemar"}`` (``a_only``: seeds ``a`` solved and ``b`` did not)."""
    folder = Path(folder)
    run = json.loads((folder / "run.json").read_text())["config"]
    rows = current_rows(run, read_episodes(folder))
    ok = {(r["strategy"], r["task"], int(r["seed"])): bool(r["success"]) for r in rows}
    keyframes = read_keyframes(folder, rows)
    if not any(k.get("argmax_on_distractor") is not None for k in keyframes):
        raise SystemExit(f"{folder}: no distractor columns in the keyframe log (no distractors?)")
    pairs = sorted({(t, x) for s, t, x in ok if s == a} & {(t, x) for s, t, x in ok if s == b})
    by_b = distractor_seeds(keyframes, b)
    by_a_argmax = distractor_seeds(keyframes, a)
    by_a_chosen = distractor_seeds(keyframes, a, "chosen_on_distractor")
    groups = {
        "all seeds": set(pairs),
        f"{b}'s argmax on a distractor (the registered split)": by_b,
        f"not so ({b}'s argmax never on one)": set(pairs) - by_b,
        f"{a}'s argmax on a distractor": by_a_argmax,
        f"{a}'s executed voxel on a distractor": by_a_chosen,
        f"{b}'s argmax only (not {a}'s executed voxel)": by_b - by_a_chosen,
        f"{a}'s executed voxel only (not {b}'s argmax)": by_a_chosen - by_b,
        "both": by_b & by_a_chosen,
    }
    out = []
    for name, seeds in groups.items():
        keys = [k for k in pairs if k in seeds]
        xa = [ok[(a, *k)] for k in keys]
        xb = [ok[(b, *k)] for k in keys]
        m = mcnemar_exact(xa, xb)
        out.append({"group": name, "seeds": len(keys), "b_successes": sum(xb),
                    "a_successes": sum(xa), "a_only": m["a_only"], "b_only": m["b_only"],
                    "p_mcnemar": m["p_value"]})  # fmt: skip
    return out


def split_table(rows: list[dict], a: str, b: str) -> str:
    """The rows as a markdown table."""
    lines = [
        f"| seeds | n | {b} successes | {a} successes | {a} won / lost | McNemar p |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['group']} | {r['seeds']} | {r['b_successes']} | {r['a_successes']} | "
            f"{r['a_only']} / {r['b_only']} | {r['p_mcnemar']:.2g} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="an evaluation folder of a distractor run")
    ap.add_argument("--a", default="ua-calibrated", help="the strategy compared")
    ap.add_argument("--b", default="greedy", help="the baseline (the registered split's)")
    args = ap.parse_args(argv)
    print(split_table(split_rows(args.folder, args.a, args.b), args.a, args.b))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
