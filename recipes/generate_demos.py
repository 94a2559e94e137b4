"""Generate expert keyframe demonstrations for the keyframe tasks (resumable).

Runs ManiSkill's motion-planning solutions with a keyframe recorder, keeps the episodes whose
expert succeeds and whose keyframes replay successfully through the keyframe env, and writes
them to ``<out>/<task>/<split>/<seed:08d>/`` (memory-mapped TensorDicts) with a
``<out>/manifest.json`` index (seeds kept and skipped, with reasons, timings, versions). Run the
same command again after an interruption and it continues; ask for more episodes and it adds
only the missing ones.

Usage (the same as ``uatorchrl demos``; keys: ``--help``)::

    python recipes/generate_demos.py "tasks=[PickCube-v1]" split=calib episodes=25
    python recipes/generate_demos.py                       # recipes/configs/demos.yaml: ten tasks, train
"""

from __future__ import annotations

import sys

from uatorchrl.cli import parse, report_errors, run_demos


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("demos", argv)  # DemosConfig: recipes/configs/demos.yaml + overrides
    run_demos(cfg)  # one generate_demos call per task; prints a summary line each
    return 0


if __name__ == "__main__":
    sys.exit(main())
