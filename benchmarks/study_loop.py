"""The study loop's throughput: per-(task, strategy) collectors against branching, side by side.

Runs ``uatorchrl evaluate`` on the same tasks, strategies and test seeds, into fresh output
folders, once per arm:

* ``per_strategy``: as the study has run so far, one collector (and its worker processes) per
  task and strategy;
* ``branching``: ``collector.branching=true``, one worker pool for everything, the strategies of a
  seed sharing an episode until their actions differ, then branching off it;
* ``lockstep`` (only if asked with ``--arms``): ``collector.lockstep=true``.

Prints each arm's wall-clock time and episodes/min, the ratios to ``per_strategy``, how many
keyframes each strategy shared under branching, and checks that every seed's outcome (success,
keyframes, planning failures, digest) is identical across the arms. Then times where an episode's
time goes, in this process on the first task: each strategy alone in a keyframe env against the
same seeds branched through a :class:`~uatorchrl.envs.study_env.StudyEnv` (reset, replayed
keyframes, each policy stage, planning + execution, rendering, bookkeeping), and the start-up of
a worker (its first env: the first render in a process compiles the renderer's pipelines), which
``per_strategy`` pays twice per task and strategy and ``branching`` once per worker.

Usage::

    python benchmarks/study_loop.py                                # 3 tasks x 3 strategies x 25
    python benchmarks/study_loop.py --tasks PickCube-v1 --episodes 4 --json out.json
"""

from __future__ import annotations

import argparse
import collections
import json
import queue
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
from uatorchrl.envs.study_env import StudyEnv
from uatorchrl.evaluation.branching import BranchBook
from uatorchrl.evaluation.evaluate import resolve
from uatorchrl.evaluation.store import read_episodes
from uatorchrl.lockstep import BranchingPolicy
from uatorchrl.modules import TemperatureScaler
from uatorchrl.policy import BASE_STRATEGIES, make_policy

SAME = ("success", "keyframes", "planning_failures", "digest")
ARMS = {
    "per_strategy": [],
    "branching": ["collector.branching=true"],
    "lockstep": ["collector.lockstep=true"],
}


def _argv(args, out: Path) -> list[str]:
    argv = [
        f"checkpoint={args.checkpoint}",
        f"selector_file={args.selector_file}",
        f"tasks=[{','.join(args.tasks)}]",
        f"strategies=[{','.join(args.strategies)}]",
        f"episodes={args.episodes}",
        f"collector.workers={args.workers}",
        "progress=false",
        f"out={out}",
    ]
    if args.max_keyframes:
        argv.append(f"collector.max_keyframes={args.max_keyframes}")
    return argv


def _evaluate(args, out: Path, arm: str) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    if run("evaluate", _argv(args, out) + ARMS[arm]) != 0:
        raise SystemExit(f"evaluate ({arm}) failed")
    return time.perf_counter() - t0, read_episodes(out)


# ---------------------------------------------------------------------- the breakdown
class _Clock:
    """Seconds per named stage; a stage inside a timed stage counts for the outer one."""

    def __init__(self) -> None:
        self.spent: dict[str, float] = collections.defaultdict(float)
        self._depth = 0

    def wrap(self, name: str, fn):
        def timed(*a, **k):
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self._depth -= 1
                if self._depth == 0:
                    self.spent[name] += time.perf_counter() - t0

        return timed

    def time_env(self, env: ManiSkillKeyframeEnv, replays: bool = False) -> None:
        env._reset = self.wrap("reset (scene rebuild, planner, render)", env._reset)
        if replays:  # StudyEnv replays through the env's public step, steps through _step
            env.step = self.wrap("replayed keyframes (plan, execute, render)", env.step)
        env._move = self.wrap("planning + execution", env._move)
        env.observe = self.wrap("render observation (after a step)", env.observe)

    def time_policy(self, modules) -> None:
        seen = set()
        for m in modules:
            if id(m) not in seen:
                seen.add(id(m))
                m.forward = self.wrap(f"policy: {type(m).__name__}", m.forward)


def _policies(args, run_cfg: dict, actor, scaler) -> dict:
    extra = dict(run_cfg["selector_extra"] or {})
    kwargs = {"search_size": run_cfg["search_size"]} if run_cfg["search_size"] else {}
    return {
        s: make_policy(
            actor,
            s,
            scaler=scaler,
            tau=None if "tau_cm" in extra else run_cfg["tau"],
            distance=run_cfg["distance"],
            selection=run_cfg["selection"],
            **kwargs,
            **extra,
        )
        for s in args.strategies
    }


def _per_episode(clock: _Clock, total: float, episodes: int) -> dict[str, float]:
    out = {k: v / episodes for k, v in sorted(clock.spent.items())}
    out["other (collector-free loop, decoding, bookkeeping)"] = total / episodes - sum(out.values())
    out["total"] = total / episodes
    return out


_START_UP = """
import time, torch
torch.set_num_threads(1)
t0 = time.perf_counter()
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
t1 = time.perf_counter()
first = ManiSkillKeyframeEnv({first!r})
t2 = time.perf_counter()
second = ManiSkillKeyframeEnv({second!r})  # while the first lives, as in a StudyEnv
print(t1 - t0, t2 - t1, time.perf_counter() - t2)
"""


def _start_up(first: str, second: str) -> dict[str, float]:
    """A fresh process's import, first env and second env, in seconds (a collector worker's
    start-up, less its process spawn and torch import)."""
    import subprocess
    import sys

    code = _START_UP.format(first=first, second=second)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    imp, env1, env2 = map(float, res.stdout.split()[-3:])
    return {"import": imp, "first env (incl. first render)": env1, "another env": env2}


def _breakdown(args) -> dict:
    """Seconds per strategy-episode in each stage, in this process, on the first task: every
    strategy alone, then the same seeds branched (no collector in either)."""
    from uatorchrl.config import EvaluateConfig, load_config

    task = args.tasks[0]
    run_cfg = resolve(load_config(EvaluateConfig, None, _argv(args, Path(tempfile.gettempdir()))))
    seeds = list(split_seeds("test", 0, args.breakdown_episodes))
    mk = args.max_keyframes
    out: dict = {"task": task, "seeds": len(seeds)}
    out["worker_start_up_s"] = _start_up(task, args.tasks[-1])

    # every strategy alone, as run_episodes runs it
    actor, _ = load_actor(args.checkpoint)
    scaler = TemperatureScaler.load(run_cfg["temperatures"])
    policies = _policies(args, run_cfg, actor, scaler)
    env = ManiSkillKeyframeEnv(task)
    clock = _Clock()
    clock.time_env(env)
    clock.time_policy([m for p in policies.values() for m in p.module])
    t_all = time.perf_counter()
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        for policy in policies.values():
            for seed in seeds:
                td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
                for _ in range(mk or env.keyframe_budget):
                    td = env.step(policy(td))
                    if td["next", "done"].any():
                        break
                    td = step_mdp(td)
    n_alone = len(seeds) * len(policies)
    out["per_strategy"] = _per_episode(clock, time.perf_counter() - t_all, n_alone)
    env.close()

    # the same seeds branched: one StudyEnv fed from a queue, as a worker runs it
    actor, _ = load_actor(args.checkpoint)
    scaler = TemperatureScaler.load(run_cfg["temperatures"])
    policy = BranchingPolicy(_policies(args, run_cfg, actor, scaler))
    work: queue.Queue = queue.Queue()
    study = StudyEnv(work, [task], max_keyframes=mk, poll_seconds=0.0)
    clock = _Clock()
    clock.time_env(study.envs[task], replays=True)
    clock.time_policy(list(policy.shared.module) + [m for s in policy.stages.values() for m in s])
    book = BranchBook({(task, s): seeds for s in policy.strategies}, policy.strategies)
    add = clock.wrap("bookkeeping (BranchBook)", book.add)
    episodes = 0
    t_all = time.perf_counter()
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        while (item := book.next_item()) is not None:
            work.put(item)
            td = study.reset()
            episodes += 1
            while True:
                td = study.step(policy(td))
                add(td.unsqueeze(0))
                if td["next", "done"].any():
                    break
                td = step_mdp(td)
    study.close()
    out["branching"] = _per_episode(clock, time.perf_counter() - t_all, n_alone)
    out["branching_episodes_simulated"] = episodes
    out["strategy_episodes"] = n_alone
    return out


def _print_breakdown(bd: dict, blocks: int, workers: int, n: int) -> None:
    up = bd["worker_start_up_s"]
    start = up["import"] + up["first env (incl. first render)"]
    print(
        f"where a strategy-episode's time goes ({bd['task']}, {bd['seeds']} seeds x "
        f"{bd['strategy_episodes'] // bd['seeds']} strategies, in one process; branching "
        f"simulated {bd['branching_episodes_simulated']} episodes for "
        f"{bd['strategy_episodes']}), seconds per strategy-episode:"
    )
    keys = list(dict.fromkeys([*bd["per_strategy"], *bd["branching"]]))
    keys = [k for k in keys if k != "total"] + ["total"]
    print(f"  {'stage':52s} {'per (task, strategy)':>20s} {'branching':>10s}")
    for k in keys:
        a, b = bd["per_strategy"].get(k, 0.0), bd["branching"].get(k, 0.0)
        print(f"  {k:52s} {a:20.3f} {b:10.3f}")
    print(
        f"  worker start-up: import {up['import']:.1f} s + first env of the process (its first "
        f"render) {up['first env (incl. first render)']:.1f} s; another env in that process "
        f"{up['another env']:.1f} s. Paid {blocks * workers}x by per-(task, strategy) "
        f"collectors, {workers}x by branching (+ one env per further task): "
        f"{blocks * workers * start / n:.2f} vs {workers * start / n:.2f} s per episode"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/policy.pt")
    p.add_argument(
        "--selector-file",
        default="checkpoints/calibration/selector.json",
        help="the sweep's choice (the study's selector); null: the default selector",
    )
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "PushCube-v1", "StackCube-v1"])
    p.add_argument("--strategies", nargs="+", default=list(BASE_STRATEGIES))
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-keyframes", type=int, default=10)
    p.add_argument("--arms", nargs="+", default=["per_strategy", "branching"], choices=list(ARMS))
    p.add_argument("--breakdown-episodes", type=int, default=5, help="0: no breakdown")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.arms[0] != "per_strategy":
        args.arms = ["per_strategy"] + [a for a in args.arms if a != "per_strategy"]
    torch.set_num_threads(1)
    print(machine_line())
    root = Path(tempfile.mkdtemp(prefix="study_loop_"))
    out: dict = {"machine": machine_line(), "tasks": args.tasks, "episodes": args.episodes}
    walls, rows = {}, {}
    try:
        for arm in args.arms:
            walls[arm], rows[arm] = _evaluate(args, root / arm, arm)
            print(f"{arm}: {len(rows[arm])} episodes in {walls[arm]:.0f} s", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    key = lambda r: (r["task"], r["strategy"], r["seed"])  # noqa: E731
    outcome = {arm: {key(r): tuple(r.get(k) for k in SAME) for r in rs} for arm, rs in rows.items()}
    base = outcome["per_strategy"]
    n = len(base)
    identical = {arm: o == base for arm, o in outcome.items() if arm != "per_strategy"}
    out["seconds"] = walls
    out["episodes_per_min"] = {arm: 60 * n / w for arm, w in walls.items()}
    out["speedup"] = {arm: walls["per_strategy"] / w for arm, w in walls.items()}
    out["identical_outcomes"] = identical
    for arm, w in walls.items():
        print(
            f"{arm:13s} {n} episodes in {w:6.0f} s = {60 * n / w:5.1f} episodes/min "
            f"({walls['per_strategy'] / w:.2f}x)"
        )
    if "branching" in rows:
        shared = collections.defaultdict(lambda: [0, 0])
        for r in rows["branching"]:
            shared[r["strategy"]][0] += r.get("branch", 0)
            shared[r["strategy"]][1] += r["keyframes"]
        out["shared_keyframes"] = {s: {"shared": a, "of": b} for s, (a, b) in shared.items()}
        print(
            "branching: keyframes shared with another strategy: "
            + ", ".join(f"{s} {a}/{b} ({a / max(b, 1):.0%})" for s, (a, b) in shared.items())
        )
    if "lockstep" in rows:
        out["lockstep_shared_episodes"] = dict(
            collections.Counter(r["strategy"] for r in rows["lockstep"] if r.get("lockstep"))
        )
    for arm, same in identical.items():
        print(f"identical per-seed outcomes ({', '.join(SAME)}), {arm}: {same}")
    if args.breakdown_episodes:
        bd = _breakdown(args)
        out["breakdown"] = bd
        _print_breakdown(bd, len(args.tasks) * len(args.strategies), args.workers, n)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if not all(identical.values()):
        raise SystemExit("a per-seed outcome differs between the arms")


if __name__ == "__main__":
    main()
