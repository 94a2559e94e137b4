"""The study loop's throughput: per-(task, strategy) collectors against branching, side by side.

Runs ``uatorchrl evaluate`` on the same tasks, strategies and test seeds, into fresh output
folders, once per arm:

* ``per_strategy``: as the study has run so far, one collector (and its worker processes) per
  task and strategy;
* ``branching``: ``collector.branching=true``, one worker pool for everything, the strategies of a
  seed sharing an episode until their actions differ, then branching off it;
* ``lockstep`` (only if asked with ``--arms``): ``collector.lockstep=true``.

Prints each arm's wall-clock time and episodes/min, the ratios to the first arm (the reference), how many
keyframes each strategy shared under branching, and checks that every seed's outcome (success,
keyframes, planning failures, digest) is identical across the arms. Then times where an episode's
time goes, in this process on the first task: each strategy alone in a keyframe env against the
same seeds branched through a :class:`~uatorchrl.envs.study_env.StudyEnv` (reset, replayed
keyframes, each policy stage, planning + execution, rendering, bookkeeping), and the start-up of
a worker (its first env: the first render in a process compiles the renderer's pipelines), which
``per_strategy`` pays twice per task and strategy and ``branching`` once per worker.

``--study`` takes the ten-task study's configuration (its checkpoint, selector, temperatures,
8 tasks and per-task cuts); ``--stages`` turns on the workers' stage clocks
(:mod:`uatorchrl.profiling`) and prints, per pooled arm, every stage's share of the pool's time
(workers x wall) with its seconds per strategy-episode, the event counts (forwards, decided and
replayed keyframes, simulated episodes) and each process's peak resident memory; the arm
``reference`` runs the code of another source tree (``--reference-tree``, e.g. a ``git
worktree`` of an earlier commit), so a change is measured against the loop before it. Every arm
runs in a fresh process.

Usage::

    python benchmarks/study_loop.py                                # 3 tasks x 3 strategies x 25
    python benchmarks/study_loop.py --tasks PickCube-v1 --episodes 4 --json out.json
    python benchmarks/study_loop.py --study --episodes 10 --arms branching --stages --breakdown-episodes 0
    git worktree add /tmp/ref HEAD~1 && python benchmarks/study_loop.py --study --episodes 25 \
        --arms reference branching --reference-tree /tmp/ref --stages --breakdown-episodes 0
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

from uatorchrl.checkpoint import load_actor
from uatorchrl.data.splits import split_seeds
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.envs.study_env import StudyEnv
from uatorchrl.envs.tasks import demo_cuts
from uatorchrl.evaluation.branching import BranchBook
from uatorchrl.evaluation.branching_policy import BranchingPolicy
from uatorchrl.evaluation.evaluate import resolve
from uatorchrl.evaluation.store import read_episodes
from uatorchrl.modules import TemperatureScaler
from uatorchrl.policy import BASE_STRATEGIES, make_policy
from uatorchrl.profiling import ENV_VAR, read_stage_clocks

SAME = ("success", "keyframes", "planning_failures", "digest")
ARMS = {
    "per_strategy": [],
    "branching": ["collector.branching=true"],
    "lockstep": ["collector.lockstep=true"],
    "reference": ["collector.branching=true"],
}
"""Each arm's overrides. ``reference``: branching with the code of ``--reference-tree`` (e.g. a
``git worktree`` of an earlier commit), to compare today's code with an earlier one."""
STUDY_CHECKPOINT = "checkpoints/ten_task/policy.pt"
STUDY_SELECTOR = "checkpoints/ten_task/calibration/selector.json"
STUDY_TEMPERATURES = "checkpoints/ten_task/calibration/temperatures.json"
STUDY_TASKS = [
    "PickCube-v1",
    "PushCube-v1",
    "PullCube-v1",
    "StackCube-v1",
    "LiftPegUpright-v1",
    "PlaceSphere-v1",
    "PullCubeTool-v1",
    "StackPyramid-v1",
]
"""The ten-task study's configuration (``docs/study-plan.md``): its checkpoint, selector and
temperatures, the eight tasks its screen kept; the cuts come from the demo manifest."""


def study_cuts(manifest: str = "checkpoints/ten_task/demos_manifest.json") -> dict[str, int]:
    """Each task's cut in the study (:func:`~uatorchrl.envs.tasks.demo_cuts` of its manifest)."""
    return demo_cuts(json.loads(Path(manifest).read_text()))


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
    if args.cuts:
        cuts = ", ".join(f"{t}: {c}" for t, c in args.cuts.items())
        argv.append(f"collector.max_keyframes_per_task={{{cuts}}}")
    if args.temperatures:
        argv.append(f"temperatures={args.temperatures}")
    return argv


def _evaluate(args, out: Path, arm: str, clocks: Path | None = None) -> tuple[float, list[dict]]:
    """One arm's ``uatorchrl evaluate``, in a fresh process (every arm pays its own imports);
    ``reference`` runs the code of ``--reference-tree``. With ``clocks``, the workers' stage
    clocks go there."""
    env = dict(os.environ)
    env.pop(ENV_VAR, None)
    if clocks is not None:
        env[ENV_VAR] = str(clocks)  # the spawned workers read it at import
    if arm == "reference":
        env["PYTHONPATH"] = os.pathsep.join(
            filter(None, [args.reference_tree, env.get("PYTHONPATH")])
        )
    cmd = [sys.executable, "-m", "uatorchrl.cli", "evaluate", *_argv(args, out), *ARMS[arm]]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"evaluate ({arm}) failed:\n{res.stderr[-3000:]}")
    return wall, read_episodes(out)


# ---------------------------------------------------------------------- the whole run's stages
_STAGE_ROWS = (
    ("worker start-up (spawn, interpreter, imports)", ("(start-up)",)),
    ("env build (a task's first env in a worker)", ("env build",)),
    ("wait for work (idle polls)", ("wait for work",)),
    ("reset: scene rebuild", ("reset/scene rebuild",)),
    ("reset: planner", ("reset/planner",)),
    ("reset: render", ("reset/render",)),
    ("reset: rest", ("reset",)),
    (
        "replay: plan + execute",
        (
            "replay/plan + execute",
            "replay/plan + execute/screw",
            "replay/plan + execute/screw/execute",
            "replay/plan + execute/RRTConnect",
            "replay/plan + execute/RRTConnect/execute",
            "replay/plan + execute/gripper",
        ),
    ),
    ("replay: render", ("replay/render",)),
    ("replay: success check, rest", ("replay/success check", "replay")),
    ("policy: voxelizer", ("policy: Voxelizer",)),
    ("policy: actor forward", ("policy: VoxelActor",)),
    (
        "policy: temperature, selector, signals, decoder",
        ("policy: temperature, selector, signals, decoder",),
    ),
    ("step: screw plan", ("step/plan + execute/screw",)),
    ("step: RRTConnect plan (after a failed screw plan)", ("step/plan + execute/RRTConnect",)),
    (
        "step: execute the plan (simulation)",
        (
            "step/plan + execute/screw/execute",
            "step/plan + execute/RRTConnect/execute",
        ),
    ),
    ("step: gripper, obstacles, rest", ("step/plan + execute/gripper", "step/plan + execute")),
    ("step: render", ("step/render",)),
    ("step: success check, rest", ("step/success check", "step")),
    ("collector, tensordict handling, transfers", ("(rest of the worker)",)),
    ("no worker alive (pool start, shutdown)", ("(no worker)",)),
)
"""The table's rows: a label and the stage-clock paths it sums (``uatorchrl/profiling.py``)."""


def stage_table(clocks: list[dict], wall: float, workers: int, episodes: int) -> dict:
    """Seconds, share of the pool's time (``workers x wall``) and seconds per strategy-episode
    per stage, summed over the workers' clocks; plus their event counts."""
    spent: dict[str, float] = collections.defaultdict(float)
    counts: dict[str, int] = collections.defaultdict(int)
    alive = 0.0
    main = [c for c in clocks if c.get("role") == "main"]
    clocks = [c for c in clocks if c.get("role") != "main"]
    memory = {
        "worker_peak_rss_mb": [round(c.get("max_rss_mb", 0.0)) for c in clocks],
        "main_peak_rss_mb": round(main[0]["max_rss_mb"]) if main else None,
    }
    memory["pool_peak_rss_mb"] = sum(memory["worker_peak_rss_mb"]) + (
        memory["main_peak_rss_mb"] or 0
    )
    for c in clocks:
        for k, v in c["spent"].items():
            spent[k] += v
        for k, v in c["counts"].items():
            counts[k] += v
        spent["(start-up)"] += c.get("start_up_s", 0.0)
        spent["(rest of the worker)"] += c["alive_s"] - sum(c["spent"].values())
        spent["(rest of the worker)"] -= c.get("start_up_s", 0.0)
        alive += c["alive_s"]
    spent["(no worker)"] = max(0.0, workers * wall - alive)
    budget = workers * wall
    rows, seen = {}, set()
    for label, paths in _STAGE_ROWS:
        sec = sum(spent.get(p, 0.0) for p in paths)
        seen.update(paths)
        rows[label] = {"s": sec, "share": sec / budget, "s_per_episode": sec / episodes}
    other = sum(v for k, v in spent.items() if k not in seen)
    if other > 1e-9:
        rows["other stages"] = {
            "s": other,
            "share": other / budget,
            "s_per_episode": other / episodes,
        }
    return {
        "rows": rows,
        "counts": dict(counts),
        "pool_s": budget,
        "processes": len(clocks),
        "memory": memory,
    }


def _print_stage_table(arm: str, table: dict, n: int) -> None:
    print(
        f"{arm}: where the pool's time went ({table['processes']} worker processes, "
        f"{table['pool_s']:.0f} worker-seconds = workers x wall, {n} strategy-episodes):"
    )
    print(f"  {'stage':52s} {'s':>8s} {'share':>7s} {'s/episode':>10s}")
    for label, r in table["rows"].items():
        print(f"  {label:52s} {r['s']:8.1f} {r['share']:7.1%} {r['s_per_episode']:10.3f}")
    c = table["counts"]
    print(
        "  counts: "
        + ", ".join(f"{k} {v}" for k, v in sorted(c.items()))
        + f" (for {n} strategy-episodes)"
    )
    m = table["memory"]
    print(
        f"  peak resident memory: workers {m['worker_peak_rss_mb']} MB, main process "
        f"{m['main_peak_rss_mb']} MB; all together at most {m['pool_peak_rss_mb']} MB"
    )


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
    p.add_argument(
        "--study",
        action="store_true",
        help="the ten-task study's configuration: its checkpoint, selector, temperatures, "
        "8 tasks and per-task cuts (overrides --checkpoint, --selector-file, --tasks, "
        "--max-keyframes)",
    )
    # the six-task model (the default checkpoint when docs/performance.md's figures were
    # measured): its figures stay reproducible with the defaults
    p.add_argument("--checkpoint", default="checkpoints/six_task/policy.pt")
    p.add_argument(
        "--selector-file",
        default="checkpoints/six_task/calibration/selector.json",
        help="the sweep's choice (the study's selector); null: the default selector",
    )
    p.add_argument("--temperatures", default=None, help="default: the checkpoint's calibration")
    p.add_argument(
        "--tasks", nargs="+", default=None, help="default: PickCube, PushCube, StackCube"
    )
    p.add_argument("--strategies", nargs="+", default=list(BASE_STRATEGIES))
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-keyframes", type=int, default=10)
    p.add_argument(
        "--arms",
        nargs="+",
        default=["per_strategy", "branching"],
        choices=list(ARMS),
        help="the first is the reference the others are compared with",
    )
    p.add_argument(
        "--reference-tree",
        default=None,
        help="the source tree the reference arm imports uatorchrl from (PYTHONPATH)",
    )
    p.add_argument(
        "--stages",
        action="store_true",
        help="time every stage in the workers of the pooled arms (uatorchrl/profiling.py)",
    )
    p.add_argument("--breakdown-episodes", type=int, default=5, help="0: no breakdown")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    args.cuts = {}
    if args.study:
        args.checkpoint, args.selector_file = STUDY_CHECKPOINT, STUDY_SELECTOR
        args.temperatures = STUDY_TEMPERATURES
        args.tasks = args.tasks or list(STUDY_TASKS)
        args.max_keyframes = None
        args.cuts = {t: c for t, c in study_cuts().items() if t in args.tasks}
    args.tasks = args.tasks or ["PickCube-v1", "PushCube-v1", "StackCube-v1"]
    if "reference" in args.arms and not args.reference_tree:
        p.error(
            "the reference arm needs --reference-tree (e.g. git worktree add /tmp/ref <commit>)"
        )
    torch.set_num_threads(1)
    print(machine_line())
    root = Path(tempfile.mkdtemp(prefix="study_loop_"))
    out: dict = {
        "machine": machine_line(),
        "tasks": args.tasks,
        "episodes": args.episodes,
        "cuts": args.cuts or args.max_keyframes,
        "arms": {a: ARMS[a] for a in args.arms},
    }
    walls, rows, tables = {}, {}, {}
    try:
        for arm in args.arms:
            # the reference tree may predate the stage clock
            timed = arm not in ("per_strategy", "reference")
            clocks = root / f"{arm}_clocks" if args.stages and timed else None
            walls[arm], rows[arm] = _evaluate(args, root / arm, arm, clocks)
            print(f"{arm}: {len(rows[arm])} episodes in {walls[arm]:.0f} s", flush=True)
            if clocks is not None:
                tables[arm] = stage_table(
                    read_stage_clocks(clocks), walls[arm], args.workers, len(rows[arm])
                )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    key = lambda r: (r["task"], r["strategy"], r["seed"])  # noqa: E731
    outcome = {arm: {key(r): tuple(r.get(k) for k in SAME) for r in rs} for arm, rs in rows.items()}
    ref = args.arms[0]
    base = outcome[ref]
    n = len(base)
    identical = {arm: o == base for arm, o in outcome.items() if arm != ref}
    out["reference"] = ref
    out["seconds"] = walls
    out["episodes_per_min"] = {arm: 60 * n / w for arm, w in walls.items()}
    out["speedup"] = {arm: walls[ref] / w for arm, w in walls.items()}
    out["identical_outcomes"] = identical
    for arm, w in walls.items():
        print(
            f"{arm:13s} {n} episodes in {w:6.0f} s = {60 * n / w:5.1f} episodes/min "
            f"({walls[ref] / w:.2f}x against {ref})"
        )
    for arm in rows:
        if arm == "per_strategy":
            continue
        shared = collections.defaultdict(lambda: [0, 0])
        for r in rows[arm]:
            shared[r["strategy"]][0] += r.get("branch", 0)
            shared[r["strategy"]][1] += r["keyframes"]
        out.setdefault("shared_keyframes", {})[arm] = {
            s: {"shared": a, "of": b} for s, (a, b) in shared.items()
        }
        print(
            f"{arm}: keyframes shared with another strategy: "
            + ", ".join(f"{s} {a}/{b} ({a / max(b, 1):.0%})" for s, (a, b) in shared.items())
        )
    if "lockstep" in rows:
        out["lockstep_shared_episodes"] = dict(
            collections.Counter(r["strategy"] for r in rows["lockstep"] if r.get("lockstep"))
        )
    for arm, same in identical.items():
        print(f"identical per-seed outcomes ({', '.join(SAME)}), {arm} vs {ref}: {same}")
    for arm, table in tables.items():
        out.setdefault("stages", {})[arm] = table
        _print_stage_table(arm, table, len(rows[arm]))
    if args.breakdown_episodes:
        bd = _breakdown(args)
        out["breakdown"] = bd
        _print_breakdown(bd, len(args.tasks) * len(args.strategies), args.workers, n)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if not all(identical.values()):
        raise SystemExit(f"a per-seed outcome differs from the reference arm ({ref})")


if __name__ == "__main__":
    main()
