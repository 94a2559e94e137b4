"""A worker's first env with and without SAPIEN's BRDF table: the start-up every process pays.

SAPIEN computes a BRDF lookup table (512 x 512 texels, 1,024 samples each) on the render device
at a process's first picture unless the camera supplies its own; ``ManiSkillKeyframeEnv`` gives
cameras of scenes without an environment map a 1 x 1 stand-in, because against a black map no
pixel reads the table (``uatorchrl.envs.keyframe_env._skip_brdf_lut``). Every collector worker,
Ray actor and CLI process builds its first env, so this is a cost per process, not per episode.

Fresh processes side by side, alternating (``--repeats`` pairs): each imports the package,
builds a task's keyframe env, resets it (seeded) and builds and resets a second task's, one
with the stand-in, one with SAPIEN's table (``_STANDIN_BRDF_LUT = False``). Prints the
CPU-seconds of the imports, the first env and the second, the ratio of the first envs' medians,
and whether the seeded reset observations are bit-identical across the two.

Usage::

    python benchmarks/brdf_table.py
    python benchmarks/brdf_table.py --repeats 3 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

from _common import machine_line  # benchmarks/ is on sys.path when run as a script

TASKS = ("PickCube-v1", "StackPyramid-v1")

CHILD = """
import hashlib, json, resource, sys
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
import torch
from tensordict import TensorDict
import uatorchrl.envs.keyframe_env as ke
out = {"imports_s": cpu()}
ke._STANDIN_BRDF_LUT = sys.argv[1] == "standin"
torch.set_num_threads(1)
h = hashlib.sha256()
for i, task in enumerate(sys.argv[2:]):
    c = cpu()
    env = ke.ManiSkillKeyframeEnv(task)
    td = env.reset(TensorDict(episode_seed=torch.tensor([7])))
    out[f"env{i}_s"] = cpu() - c
    for key in ("xyz", "rgb", "valid"):
        h.update(td["observation", "point_cloud", key].numpy().tobytes())
    env.close()
out["digest"] = h.hexdigest()[:16]
print(json.dumps(out))
"""


def run(mode: str) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", CHILD, mode, *TASKS], capture_output=True, text=True, check=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="pairs of fresh processes")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    print(machine_line())
    runs: dict[str, list[dict]] = {"standin": [], "sapien": []}
    for _ in range(args.repeats):
        for mode in runs:
            runs[mode].append(run(mode))
    med = {
        m: {k: statistics.median(r[k] for r in rs) for k in rs[0] if k.endswith("_s")}
        for m, rs in runs.items()
    }
    print(f"{'CPU-seconds (median)':<30}{'stand-in':>10}{'SAPIEN':>10}")
    for key, label in (
        ("imports_s", "imports"),
        ("env0_s", f"first env ({TASKS[0]})"),
        ("env1_s", f"second env ({TASKS[1]})"),
    ):
        print(f"{label:<30}{med['standin'][key]:>10.1f}{med['sapien'][key]:>10.1f}")
    ratio = med["sapien"]["env0_s"] / med["standin"]["env0_s"]
    whole = sum(med["sapien"].values()) / sum(med["standin"].values())
    print(f"first env: {ratio:.1f}x less CPU with the stand-in; whole process: {whole:.1f}x")
    digests = {r["digest"] for rs in runs.values() for r in rs}
    print(f"seeded reset observations bit-identical: {len(digests) == 1}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"runs": runs, "median": med, "identical": len(digests) == 1}, f, indent=1)


if __name__ == "__main__":
    main()
