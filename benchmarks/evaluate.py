"""Evaluation throughput: episodes/min with 1 and 2 collector workers, and per-keyframe policy latency.

Runs the same held-out seeds of one task with a torchrl ``Collector`` (1 worker) and a
``MultiSyncCollector`` (2 workers), side by side in one process, and prints the ratio; then
times the policy alone (voxelize + actor + temperature + selector + decoder) on real
observations, batch 1. The policy is the six-task checkpoint (``--checkpoint``) with the
``ua-calibrated`` strategy and its temperatures when they exist, else ``greedy``.

Usage::

    python benchmarks/evaluate.py
    python benchmarks/evaluate.py --task PushCube-v1 --episodes 8 --max-keyframes 8
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

from uatorchrl.checkpoint import load_actor
from uatorchrl.data.splits import split_seeds
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.evaluation import run_episodes
from uatorchrl.modules import TemperatureScaler
from uatorchrl.policy import make_policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # the six-task model, on which docs/performance.md's figures were measured (the default
    # checkpoint then); --checkpoint checkpoints/policy.pt for today's default
    p.add_argument("--checkpoint", default="checkpoints/six_task/policy.pt")
    p.add_argument("--task", default="PickCube-v1")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--max-keyframes", type=int, default=8)
    p.add_argument("--latency-keyframes", type=int, default=20)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    actor, _ = load_actor(args.checkpoint)
    temps = Path(args.checkpoint).parent / "calibration" / "temperatures.json"
    if temps.is_file():
        strategy, scaler = "ua-calibrated", TemperatureScaler.load(temps)
    else:
        strategy, scaler = "greedy", None
    policy = make_policy(actor, strategy, scaler=scaler)
    print(machine_line())
    print(f"policy: {args.checkpoint} ({strategy}), task {args.task}")
    seeds = list(split_seeds("test", 0, args.episodes))
    out: dict = {"machine": machine_line(), "task": args.task, "strategy": strategy}
    for workers in (1, 2):
        t0 = time.perf_counter()
        res = run_episodes(
            args.task, policy, seeds, workers=workers, max_keyframes=args.max_keyframes
        )
        wall = time.perf_counter() - t0
        kf = sum(r["keyframes"] for r in res)
        out[f"workers_{workers}"] = {
            "episodes": len(res),
            "keyframes": kf,
            "seconds": wall,
            "episodes_per_min": 60 * len(res) / wall,
            "successes": sum(r["success"] for r in res),
        }
        print(
            f"{workers} worker(s): {len(res)} episodes ({kf} keyframes) in {wall:.1f} s = "
            f"{60 * len(res) / wall:.2f} episodes/min (incl. collector and env start-up)"
        )
    ratio = out["workers_2"]["episodes_per_min"] / out["workers_1"]["episodes_per_min"]
    out["speedup_2_vs_1"] = ratio
    print(f"2 workers / 1 worker: {ratio:.2f}x")

    env = ManiSkillKeyframeEnv(args.task)
    td = env.reset()
    times = []
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        for i in range(args.latency_keyframes):
            t0 = time.perf_counter()
            td = policy(td)
            times.append(time.perf_counter() - t0)
            if i % 4 == 3:  # step now and then: a few different observations
                td = step_mdp(env.step(td))
                if td.get("done").any():
                    td = env.reset()
    env.close()
    times = times[1:]  # the first call pays one-off allocations
    out["policy_latency_ms"] = {
        "median": 1e3 * statistics.median(times),
        "max": 1e3 * max(times),
    }
    print(
        f"policy latency per keyframe (batch 1, 1 thread): median "
        f"{1e3 * statistics.median(times):.1f} ms, max {1e3 * max(times):.1f} ms"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
