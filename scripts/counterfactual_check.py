"""The counterfactual one-keyframe score of the tuning's candidates, and whether it ranks them as
their online success on the tuning rollouts does (the third study's exploratory question).

Needs the calibration demos of the tasks (``bash scripts/run_study.sh calib_demos``) and a
finished tuning (``outputs/ten_task/tune/tune.json``). Writes ``<out>/counterfactual.json``,
the replays (``<out>/replays_<task>.jsonl``, resumed from), and ``docs/results/proxy_check.json``:
per task, the sweep's hit rate and the counterfactual score against online success (Spearman
across candidates, and whether each offline score's best is the rollouts' best).

Usage::

    python scripts/counterfactual_check.py [--episodes 10] [--workers 2] [--tasks T ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uatorchrl.machine import machine_summary
from uatorchrl.studies.counterfactual_check import counterfactual_check
from uatorchrl.studies.proxy_check import proxy_agreement

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/ten_task/policy.pt")
    p.add_argument("--temperatures", default="checkpoints/ten_task/calibration/temperatures.json")
    p.add_argument("--selector-file", default="checkpoints/ten_task/calibration/selector.json")
    p.add_argument("--demos", default="data/demos")
    p.add_argument("--tune", default="outputs/ten_task/tune")
    p.add_argument("--out", default="outputs/ten_task/counterfactual")
    p.add_argument("--results", default="docs/results/proxy_check.json")
    p.add_argument("--episodes", type=int, default=10, help="calib demos per task")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tasks", nargs="*", default=None,
                   help="only these of the tuning's tasks (default: all; the results say which)")  # fmt: skip
    a = p.parse_args()
    tune = json.loads((ROOT / a.tune / "tune.json").read_text())
    tasks = list(tune["tasks"])
    if a.tasks is not None:
        unknown = sorted(set(a.tasks) - set(tasks))
        if unknown:
            p.error(f"--tasks {unknown}: not tasks of the tuning ({tasks})")
        tasks = [t for t in tasks if t in a.tasks]
    doc = counterfactual_check(a.checkpoint, a.temperatures, a.demos, tasks, a.out,
                               episodes=a.episodes, candidates=list(tune["candidates"]),
                               workers=a.workers)  # fmt: skip
    counterfactual = {n: {t: r["candidates"][n]["score"] for t, r in doc["tasks"].items()}
                      for n in doc["candidates"]}  # fmt: skip
    result = {
        "hit_rate": proxy_agreement(a.tune, a.selector_file),
        "counterfactual": proxy_agreement(a.tune, offline=counterfactual),
        "counterfactual_episodes": a.episodes,
        "counterfactual_tasks": tasks,
        "machine": machine_summary(),
    }
    out = ROOT / a.results
    out.write_text(json.dumps(result, indent=1))
    for name in ("hit_rate", "counterfactual"):
        r = result[name]
        print(
            f"{name}: agrees with the rollouts' best on {r['agree_tasks']} of {len(r['tasks'])} "
            "tasks; Spearman " + ", ".join(f"{t} {v['spearman']}" for t, v in r["tasks"].items())
        )
    print(f"-> {out}")


if __name__ == "__main__":
    main()
