"""Where the tau-5 ball moves the executed voxel on PushCube, PullCube and PickCube.

Reads the ten-task study's released arm (the authors' setting, first 100 test seeds per task,
``outputs/ten_task/released``) against its greedy arm on the same seeds
(``outputs/ten_task/study``), splits every move into up / towards the cube / sideways
(:mod:`uatorchrl.studies.move_directions`; the cube's position from resetting each seed's
scene) and writes ``docs/results/move_directions.json`` (the per-group means; ``--moves``: every
move too) and ``docs/figures/move_directions.png``.

Usage::

    python scripts/move_directions.py [--folder outputs/ten_task/released --strategy ua-calibrated]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uatorchrl.machine import machine_summary
from uatorchrl.studies.move_directions import move_directions, plot_moves

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--folder", default="outputs/ten_task/released")
    p.add_argument("--strategy", default="ua-calibrated")
    p.add_argument("--baseline", default="outputs/ten_task/study:greedy")
    p.add_argument("--out", default="docs/results/move_directions.json")
    p.add_argument("--figure", default="docs/figures/move_directions.png")
    p.add_argument("--moves", action="store_true", help="keep every move in the JSON")
    args = p.parse_args()
    folder, strategy = args.baseline.rsplit(":", 1)
    doc = move_directions(args.folder, args.strategy, baseline=(folder, strategy))
    plot_moves(doc, args.figure, footnote=machine_summary())
    if not args.moves:
        for t in doc["tasks"].values():
            t.pop("moves")
    doc["source"] = {"folder": args.folder, "strategy": args.strategy, "baseline": args.baseline}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    for task, t in doc["tasks"].items():
        for key, s in t["summary"].items():
            print(f"{task:>12} {key:<12} moves {s['moves']:>4} in {s['episodes']:>3} episodes: "
                  f"up {s['up']:+.2f} (median {s['up_median']:+.2f}), towards {s['towards']:+.2f} "
                  f"(median {s['towards_median']:+.2f}), side {s['side']:.2f} cm; >10 cm down "
                  f"{s['down_10cm']:.2f}, up {s['up_10cm']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
