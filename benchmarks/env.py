"""Keyframe environment costs on this machine: creation, reset, keyframe step, demo generation.

Per task: env creation time (the first env in a process also pays the Vulkan start-up), reset
(scene rebuild + render), and the time of each keyframe step split into plan + execute and
render, measured while replaying the task's expert keyframes (the realistic workload); and expert
demonstration generation in episodes per minute.

Usage::

    python benchmarks/env.py                       # all registered tasks, 3 episodes each
    python benchmarks/env.py --tasks PickCube-v1 --episodes 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script

from uatorchrl.data.recorder import record_expert_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.envs.tasks import task_names


def bench_task(task: str, episodes: int) -> dict:
    t0 = time.perf_counter()
    env = ManiSkillKeyframeEnv(task)
    create_s = time.perf_counter() - t0
    # time the render part of a step on its own
    render_times, step_times, record_times, resets = [], [], [], []
    kept = 0
    for seed in range(episodes):
        t0 = time.perf_counter()
        ep = record_expert_episode(env, seed)
        record_times.append(time.perf_counter() - t0)
        if not ep.success:
            continue
        kept += 1
        t0 = time.perf_counter()
        td = env.reset(_seed_td(seed))
        resets.append(time.perf_counter() - t0)
        for kf in ep.keyframes:
            t0 = time.perf_counter()
            td = env.step(td.set("action", kf["action"]))
            step_times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            env.observe()
            render_times.append(time.perf_counter() - t0)
            if bool(td["next", "done"]):
                break
            td = td["next"]
    env.close()
    mean = lambda xs: statistics.fmean(xs) if xs else float("nan")  # noqa: E731
    return {
        "task": task,
        "create_s": create_s,
        "reset_s": mean(resets),
        "step_s": mean(step_times),
        "step_max_s": max(step_times) if step_times else float("nan"),
        "render_s": mean(render_times),
        "expert_kept": f"{kept}/{episodes}",
        "episodes_per_min": 60.0 * len(record_times) / sum(record_times),
    }


def _seed_td(seed: int):
    from tensordict import TensorDict

    return TensorDict(episode_seed=torch.tensor([seed]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=None)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)  # torch threads compete with the software renderer
    print(machine_line())
    tasks = args.tasks or list(task_names())
    rows = []
    print(
        f"{'task':<22}{'create s':>9}{'reset s':>9}{'step s':>8}{'max s':>7}{'render s':>9}"
        f"{'expert':>8}{'demos/min':>10}"
    )
    for task in tasks:
        r = bench_task(task, args.episodes)
        rows.append(r)
        print(
            f"{task:<22}{r['create_s']:>9.2f}{r['reset_s']:>9.2f}{r['step_s']:>8.2f}"
            f"{r['step_max_s']:>7.2f}{r['render_s']:>9.2f}{r['expert_kept']:>8}"
            f"{r['episodes_per_min']:>10.1f}"
        )
    steps = [r["step_s"] for r in rows if r["step_s"] == r["step_s"]]
    print(f"mean keyframe step over tasks: {statistics.fmean(steps):.2f} s (target <= 1.0 s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
