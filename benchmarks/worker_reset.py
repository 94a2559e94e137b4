"""A worker's reset with and without its imports frozen out of the garbage collector's walks.

ManiSkill rebuilds the scene at every reset of a keyframe env and calls ``gc.collect()`` there.
Collector workers now freeze what they imported (``gc.freeze``,
:func:`uatorchrl.envs.keyframe_env.freeze_worker_heap`) before building their envs. This script
starts fresh worker-like processes alternately with and without the freeze (the same tasks,
seeds and order; one env per task, all alive, as in a study worker), and prints the mean reset, the time of one ``gc.collect()`` and the objects it
walks, the peak resident memory, and whether the resets' observations are bit-identical.

Usage::

    python benchmarks/worker_reset.py --tasks PickCube-v1 StackCube-v1 --resets 6 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

from _common import machine_line  # benchmarks/ is on sys.path when run as a script

_WORKER = """
import gc, hashlib, json, resource, time, torch
torch.set_num_threads(1)
from tensordict import TensorDict
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv, freeze_worker_heap
from uatorchrl.checkpoint import load_actor
load_actor("checkpoints/ten_task/policy.pt")  # a worker holds its policy too
if {freeze}:
    freeze_worker_heap(main_too=True)  # as a collector worker does
envs = [ManiSkillKeyframeEnv(t) for t in {tasks!r}]  # a worker keeps one env per task
for env in envs:
    env.reset(TensorDict(episode_seed=torch.tensor([1])))
t0 = time.perf_counter(); gc.collect(); t_gc = time.perf_counter() - t0
h = hashlib.sha256()
t0 = time.perf_counter()
for s in range(2000000, 2000000 + {resets}):
    for env in envs:
        td = env.reset(TensorDict(episode_seed=torch.tensor([s])))
        h.update(td["observation", "point_cloud", "xyz"].numpy().tobytes())
t_reset = (time.perf_counter() - t0) / ({resets} * len(envs))
print(json.dumps(dict(reset_s=t_reset, gc_s=t_gc, objects=len(gc.get_objects()),
                      rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      observations=h.hexdigest()[:16])))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--tasks",
        nargs="+",
        default=["PickCube-v1", "StackCube-v1"],
        help="one env each, all alive (a study worker keeps one per task); resets go round them",
    )
    p.add_argument("--resets", type=int, default=6)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    print(machine_line())
    runs: dict[bool, list[dict]] = {False: [], True: []}
    for _ in range(args.rounds):
        for freeze in (False, True):
            code = _WORKER.format(freeze=freeze, tasks=args.tasks, resets=args.resets)
            res = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True
            )
            runs[freeze].append(json.loads(res.stdout.strip().splitlines()[-1]))
    for freeze, rs in runs.items():
        print(
            f"{'frozen imports' if freeze else 'as before':15s} reset "
            f"{1e3 * statistics.mean(r['reset_s'] for r in rs):6.1f} ms, gc.collect "
            f"{1e3 * statistics.mean(r['gc_s'] for r in rs):6.1f} ms over "
            f"{rs[0]['objects']:,} objects, peak RSS {max(r['rss_mb'] for r in rs):.0f} MB"
        )
    before = statistics.mean(r["reset_s"] for r in runs[False])
    now = statistics.mean(r["reset_s"] for r in runs[True])
    same = len({r["observations"] for rs in runs.values() for r in rs}) == 1
    print(f"reset {before / now:.2f}x faster; identical observations: {same}")


if __name__ == "__main__":
    main()
