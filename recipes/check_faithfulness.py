"""Do recorded expert keyframes replay successfully through ManiSkillKeyframeEnv?

For each task and episode seed: run ManiSkill's motion-planning solution with the keyframe
recorder; if the expert succeeds, replay its keyframe actions through the env from the same
seed and count successes (:mod:`uatorchrl.data.faithfulness`). Prints (and with ``out=`` writes)
a markdown table per task: expert success, replay success among expert successes, keyframes per
episode, seconds per episode.

Usage (the same as ``uatorchrl faithfulness``; keys: ``--help``)::

    python recipes/check_faithfulness.py episodes=20 out=docs/faithfulness.md
    python recipes/check_faithfulness.py "tasks=[PickCube-v1,PushCube-v1]" episodes=5
"""

from __future__ import annotations

import sys

from uatorchrl.cli import parse, report_errors, run_faithfulness


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("faithfulness", argv)  # FaithfulnessConfig + overrides
    run_faithfulness(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
