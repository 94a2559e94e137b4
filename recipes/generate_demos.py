"""Generate expert keyframe demonstrations for the keyframe tasks (resumable).

Records successful motion-planning expert episodes per task into
``<out>/<task>/<split>/<seed:08d>/`` (memory-mapped TensorDicts) with a ``<out>/manifest.json``
index; see :mod:`uatorchrl.data.demos`. Re-running the same command after an interruption
continues where it stopped; asking for more episodes adds only the missing ones.

Examples:
    python recipes/generate_demos.py --tasks PickCube-v1 --split calib --episodes 25
    python recipes/generate_demos.py --tasks all --split train --episodes 100 --no-progress
"""

from __future__ import annotations

import argparse
import sys

import torch

from uatorchrl.data.demos import DemoGenerationError, generate_demos
from uatorchrl.data.splits import CALIB_EPISODES, SPLITS


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["all"], help='task names, or "all"')
    p.add_argument(
        "--episodes",
        type=int,
        default=CALIB_EPISODES,
        help=f"successful episodes per task (default {CALIB_EPISODES})",
    )
    p.add_argument("--split", choices=SPLITS, default="train")
    p.add_argument("--out", default="data/demos", help="demo root directory")
    p.add_argument("--seed-start", type=int, default=0, help="first seed offset inside the split")
    p.add_argument("--max-attempts", type=int, default=None, help="seeds tried per task at most")
    p.add_argument(
        "--allow-version-mismatch",
        action="store_true",
        help="add episodes to a split recorded with other package versions",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    from uatorchrl.envs.tasks import task_names

    known = list(task_names())
    tasks = known if args.tasks == ["all"] else args.tasks
    unknown = [t for t in tasks if t not in known]
    if unknown:
        print(f"unknown tasks {unknown}; known: {', '.join(known)}", file=sys.stderr)
        return 2
    failed = []
    for task in tasks:
        # generate_demos builds one env for the task (only if something needs recording) and
        # reuses it for all the task's episodes.
        try:
            summary = generate_demos(
                args.out,
                task,
                args.split,
                args.episodes,
                start=args.seed_start,
                max_attempts=args.max_attempts,
                allow_version_mismatch=args.allow_version_mismatch,
                progress=not args.no_progress,
            )
        except (DemoGenerationError, RuntimeError, ValueError) as err:
            # the episodes recorded so far are kept: re-running the command resumes
            cause = f" (caused by {err.__cause__!r})" if err.__cause__ is not None else ""
            print(f"{task}: FAILED: {err}{cause}", file=sys.stderr)
            failed.append(task)
            continue
        print(summary, flush=True)
    if failed:
        print(f"incomplete: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
