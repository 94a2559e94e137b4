"""An env built after the last one was closed: its cost with and without the held renderer.

``ManiSkillKeyframeEnv`` holds one SAPIEN render system per render device for the life of the
process (``uatorchrl.envs.keyframe_env._keep_renderer``): SAPIEN computes its BRDF lookup table
once per render context, which lives only while a render system on its device does, so without
it every env built after the last was closed computed the table again. Since scenes without an
environment map get a stand-in table (``_skip_brdf_lut``, ``benchmarks/brdf_table.py``) the two
columns should agree on these tasks. Two fresh processes, side by side: each builds, resets
(seeded) and closes envs in a row (PickCube-v1, StackCube-v1, PickCube-v1), one with the held
renderer, one with ``_keep_renderer`` replaced by a no-op. Prints the CPU-seconds of each env
(build + reset + close), the ratio of the later envs' costs, and whether the seeded reset
observations are bit-identical across the two (the held renderer must change no pixel).

Usage::

    python benchmarks/env_rebuild.py
    python benchmarks/env_rebuild.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from _common import machine_line  # benchmarks/ is on sys.path when run as a script

TASKS = ("PickCube-v1", "StackCube-v1", "PickCube-v1")

CHILD = """
import gc, hashlib, json, resource, sys
import torch
from tensordict import TensorDict
import uatorchrl.envs.keyframe_env as ke
if sys.argv[1] == "off":
    ke._keep_renderer = lambda device: None
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
torch.set_num_threads(1)
out = []
for task in sys.argv[2:]:
    c = cpu()
    env = ke.ManiSkillKeyframeEnv(task)
    td = env.reset(TensorDict(episode_seed=torch.tensor([7])))
    h = hashlib.sha256()
    for key in ("xyz", "rgb", "valid"):
        h.update(td["observation", "point_cloud", key].numpy().tobytes())
    env.close()
    del env
    gc.collect()
    out.append({"task": task, "cpu_s": cpu() - c, "digest": h.hexdigest()[:16]})
print(json.dumps(out))
"""


def run(mode: str) -> list[dict]:
    res = subprocess.run(
        [sys.executable, "-c", CHILD, mode, *TASKS], capture_output=True, text=True, check=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    print(machine_line())
    held, off = run("held"), run("off")
    print(f"{'env':<16}{'held (CPU s)':>14}{'not held':>12}")
    for h, o in zip(held, off):
        print(f"{h['task']:<16}{h['cpu_s']:>14.1f}{o['cpu_s']:>12.1f}")
    later_held = sum(h["cpu_s"] for h in held[1:])
    later_off = sum(o["cpu_s"] for o in off[1:])
    same = [h["digest"] == o["digest"] for h, o in zip(held, off)]
    print(f"envs after the first: {later_off / later_held:.1f}x less CPU with the held renderer")
    print(f"seeded reset observations bit-identical: {all(same)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"held": held, "not_held": off, "identical": all(same)}, f, indent=1)


if __name__ == "__main__":
    main()
