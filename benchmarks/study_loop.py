"""The study loop's throughput: per-(task, strategy) collectors against lockstep, side by side.

Runs ``uatorchrl evaluate`` twice on the same tasks, strategies and test seeds, into two fresh
output folders: once as the study has run so far (one collector per task and strategy), once
with ``collector.lockstep=true`` (one episode behind greedy per seed; a strategy re-runs only
the seeds where it chose another action). Prints both wall-clock times, episodes/min, the
ratio, how many episodes each strategy could share, and checks that the per-seed outcomes
(success, keyframes, digest) are identical. Then times where one episode's time goes in a
single in-process env (reset, policy forward, planning + execution, observation rendering).

Usage::

    python benchmarks/study_loop.py                                # 3 tasks x 3 strategies x 25
    python benchmarks/study_loop.py --tasks PickCube-v1 --episodes 4 --json out.json
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

from uatorchrl.checkpoint import load_actor
from uatorchrl.cli import run
from uatorchrl.data.splits import split_seeds
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.evaluation.store import read_episodes
from uatorchrl.modules import TemperatureScaler
from uatorchrl.policy import make_policy

SAME = ("success", "keyframes", "planning_failures", "digest")


def _evaluate(args, out: Path, lockstep: bool) -> tuple[float, list[dict]]:
    argv = [
        f"checkpoint={args.checkpoint}",
        f"selector_file={args.selector_file}",
        f"tasks=[{','.join(args.tasks)}]",
        f"episodes={args.episodes}",
        f"collector.workers={args.workers}",
        f"collector.lockstep={str(lockstep).lower()}",
        "progress=false",
        f"out={out}",
    ]
    if args.max_keyframes:
        argv.append(f"collector.max_keyframes={args.max_keyframes}")
    t0 = time.perf_counter()
    if run("evaluate", argv) != 0:
        raise SystemExit("evaluate failed")
    return time.perf_counter() - t0, read_episodes(out)


def _breakdown(args) -> dict[str, float]:
    """Seconds per episode in each stage, one env in this process, greedy policy."""
    actor, _ = load_actor(args.checkpoint)
    temps = Path(args.checkpoint).parent / "calibration" / "temperatures.json"
    scaler = TemperatureScaler.load(temps) if temps.is_file() else None
    policy = make_policy(actor, "greedy", scaler=scaler)
    env = ManiSkillKeyframeEnv(args.tasks[0])
    spent: dict[str, float] = collections.defaultdict(float)
    in_reset = [False]

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                if not in_reset[0]:  # a reset's render is part of the reset
                    spent[name] += time.perf_counter() - t0

        return wrapper

    env._move = timed("planning + execution", env._move)
    env.observe = timed("render observation (after a step)", env.observe)
    stages = [type(m).__name__ for m in policy.module]
    for m, name in zip(policy.module, stages):
        m.forward = timed(f"policy: {name}", m.forward)
    seeds = list(split_seeds("test", 0, args.breakdown_episodes))
    t_all = time.perf_counter()
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        for seed in seeds:
            t0 = time.perf_counter()
            in_reset[0] = True
            td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
            in_reset[0] = False
            spent["reset (scene rebuild, planner, render)"] += time.perf_counter() - t0
            for _ in range(args.max_keyframes or env.keyframe_budget):
                td = env.step(policy(td))
                if td["next", "done"].any():
                    break
                td = step_mdp(td)
    total = time.perf_counter() - t_all
    env.close()
    per_ep = {k: v / len(seeds) for k, v in spent.items()}
    per_ep["other (gripper, step bookkeeping)"] = total / len(seeds) - sum(per_ep.values())
    per_ep["total"] = total / len(seeds)
    return per_ep


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/policy.pt")
    p.add_argument(
        "--selector-file",
        default="checkpoints/calibration/selector.json",
        help="the sweep's choice (the study's selector); null: the default selector",
    )
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "PushCube-v1", "StackCube-v1"])
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-keyframes", type=int, default=10)
    p.add_argument("--breakdown-episodes", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(machine_line())
    root = Path(tempfile.mkdtemp(prefix="study_loop_"))
    out: dict = {"machine": machine_line(), "tasks": args.tasks, "episodes": args.episodes}
    try:
        t_old, old = _evaluate(args, root / "per_strategy", lockstep=False)
        t_new, new = _evaluate(args, root / "lockstep", lockstep=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    key = lambda r: (r["task"], r["strategy"], r["seed"])  # noqa: E731
    a = {key(r): tuple(r.get(k) for k in SAME) for r in old}
    b = {key(r): tuple(r.get(k) for k in SAME) for r in new}
    identical = a == b
    n = len(a)
    shared = collections.Counter(r["strategy"] for r in new if r.get("lockstep"))
    out.update(
        per_strategy_seconds=t_old,
        lockstep_seconds=t_new,
        episodes_per_min={"per_strategy": 60 * n / t_old, "lockstep": 60 * n / t_new},
        speedup=t_old / t_new,
        shared_episodes=dict(shared),
        identical_outcomes=identical,
    )
    print(
        f"per-(task, strategy) collectors: {n} episodes in {t_old:.0f} s = {60 * n / t_old:.1f}/min"
    )
    print(
        f"lockstep:                        {n} episodes in {t_new:.0f} s = {60 * n / t_new:.1f}/min"
    )
    print(f"speed-up: {t_old / t_new:.2f}x; episodes shared with greedy: {dict(shared)}")
    print(f"identical per-seed outcomes (success, keyframes, failures, digest): {identical}")
    out["breakdown_seconds_per_episode"] = _breakdown(args)
    for k, v in out["breakdown_seconds_per_episode"].items():
        print(f"  {k:40s} {v:7.2f} s/episode")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if not identical:
        raise SystemExit("lockstep changed a per-seed outcome")


if __name__ == "__main__":
    main()
