"""Record the reference episodes that ``tests/test_study_digests.py`` holds evaluation to.

Runs ``uatorchrl evaluate`` in the ten-task study's configuration (its checkpoint, selector and
temperatures, the study's per-task cuts, branching on 2 workers) on a small set -- by default
PickCube-v1 and StackCube-v1 x greedy and ua-calibrated x the first 3 test seeds -- and writes
every episode's success, keyframes, planning failures and digest, with the exact overrides, to
``tests/data/study_digests.json``. Where the committed study episodes
(``outputs/ten_task/study/episodes.jsonl``) hold the same seeds, it checks that they agree.

Record with the code whose episodes are the reference (the reference file of 2026-12-22 was
recorded from the commit before the evaluation speed-up of that day), then let the test hold
later code to it::

    git worktree add /tmp/ref <commit> && PYTHONPATH=/tmp/ref python scripts/record_study_digests.py
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import uatorchrl
from uatorchrl.cli import run
from uatorchrl.envs.tasks import demo_cuts
from uatorchrl.evaluation.store import log_files, read_episodes

SAME = ("success", "keyframes", "planning_failures", "digest")
ROOT = Path(__file__).resolve().parent.parent


def study_argv(tasks: list[str], strategies: list[str], episodes: int) -> list[str]:
    """The study's ``uatorchrl evaluate`` overrides for these tasks, strategies and seeds."""
    manifest = json.loads((ROOT / "checkpoints/ten_task/demos_manifest.json").read_text())
    cuts = {t: c for t, c in demo_cuts(manifest).items() if t in tasks}
    return [
        "checkpoint=checkpoints/ten_task/policy.pt",
        "selector_file=checkpoints/ten_task/calibration/selector.json",
        "temperatures=checkpoints/ten_task/calibration/temperatures.json",
        f"tasks=[{','.join(tasks)}]",
        f"strategies=[{','.join(strategies)}]",
        f"episodes={episodes}",
        "collector.branching=true",
        "collector.workers=2",
        "collector.max_keyframes_per_task={"
        + ", ".join(f"{t}: {c}" for t, c in cuts.items())
        + "}",
        "progress=false",
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1"])
    p.add_argument("--strategies", nargs="+", default=["greedy", "ua-calibrated"])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--out", default=str(ROOT / "tests/data/study_digests.json"))
    args = p.parse_args()
    argv = study_argv(args.tasks, args.strategies, args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        if run("evaluate", argv + [f"out={tmp}"]) != 0:
            raise SystemExit("evaluate failed")
        rows = read_episodes(tmp)
    episodes = [
        {"task": r["task"], "strategy": r["strategy"], "seed": r["seed"]} | {k: r[k] for k in SAME}
        for r in sorted(rows, key=lambda r: (r["task"], r["strategy"], r["seed"]))
    ]
    # the commit of the code that ran (PYTHONPATH may point at another worktree)
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
        cwd=Path(uatorchrl.__file__).parent,
    ).stdout.strip()
    study = ROOT / "outputs/ten_task/study/episodes.jsonl"
    if log_files(study):
        old = {(r["task"], r["strategy"], r["seed"]): r for r in read_episodes(study.parent)}
        same = [
            all(old[r["task"], r["strategy"], r["seed"]][k] == r[k] for k in SAME)
            for r in episodes
            if (r["task"], r["strategy"], r["seed"]) in old
        ]
        print(f"the committed study's episodes agree on {sum(same)} of {len(same)} shared rows")
        if not all(same):
            raise SystemExit("these episodes differ from the study's: not a reference")
    out = {"recorded_with_commit": commit, "argv": argv, "same": list(SAME), "episodes": episodes}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"{len(episodes)} episodes -> {args.out}")


if __name__ == "__main__":
    main()
