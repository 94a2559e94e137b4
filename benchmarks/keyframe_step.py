"""A keyframe step's simulation steps without the work nobody reads: ManiSkill's reward, the
per-step task evaluation and the per-step state observation.

A keyframe step plans a path and follows it with ManiSkill's motion-planning solver, one
``env.step`` per waypoint (hundreds per keyframe). Each ``env.step`` evaluates the task (grasp
checks, contact forces, pose distances), builds a state observation and computes the reward in
the task's default mode (``normalized_dense`` for most tasks); the keyframe env reads none of
them: it asks ``success()`` once the keyframe is done and renders its own observation, and its
reward is its success flag. The env now builds the task with ``reward_mode="none"`` and follows
a path inside ``_quiet_steps`` (``obs_mode="none"``, no ``evaluate``).

This benchmark replays the experts' own keyframes of the same seeds through three envs side by
side, interleaved seed by seed (the order rotates) so all see the same machine load: *before*
(the task's default reward mode, every step evaluated and observed), *no reward* (the first
change alone) and *shipped*. It times every keyframe step and checks that all three end every
keyframe in the same simulator state (``get_state()``, bit for bit) with the same success flag.

Usage::

    python benchmarks/keyframe_step.py                            # 3 tasks x 3 seeds
    python benchmarks/keyframe_step.py --tasks PullCubeTool-v1 --seeds 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict import TensorDict

from uatorchrl.data.recorder import record_expert_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

ARMS = ("before", "no reward", "shipped")


def _env(task: str, arm: str) -> ManiSkillKeyframeEnv:
    env = ManiSkillKeyframeEnv(task)
    base = env._env.unwrapped
    if arm == "before":
        base._reward_mode = type(base).SUPPORTED_REWARD_MODES[0]  # the task's default
    if arm in ("before", "no reward"):
        env.quiet_paths = False  # every simulation step evaluated and observed
    return env


def _replay(env: ManiSkillKeyframeEnv, seed: int, keyframes) -> tuple[float, list]:
    """Seconds spent in the keyframe steps, and (simulator state, success) after each."""
    td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    spent, states = 0.0, []
    for kf in keyframes:
        t0 = time.perf_counter()
        td = env.step(td.set("action", kf["action"]))
        spent += time.perf_counter() - t0
        states.append((env._env.unwrapped.get_state().clone(), bool(td["next", "success"])))
        if bool(td["next", "done"]):
            break
        td = td["next"]
    return spent, states


def bench_task(task: str, seeds: int) -> dict:
    envs = {arm: _env(task, arm) for arm in ARMS}
    spent = dict.fromkeys(ARMS, 0.0)
    steps, identical = 0, True
    for seed in range(seeds):
        ep = record_expert_episode(envs["shipped"], seed)
        if not ep.keyframes:
            continue
        order = ARMS[seed % 3 :] + ARMS[: seed % 3]  # rotate: no arm always gets warm caches
        states = {}
        for arm in order:
            s, states[arm] = _replay(envs[arm], seed, ep.keyframes)
            spent[arm] += s
        steps += len(states["shipped"])
        ref = states["before"]
        for arm in ARMS[1:]:
            identical &= len(states[arm]) == len(ref) and all(
                torch.equal(a[0], b[0]) and a[1] == b[1] for a, b in zip(states[arm], ref)
            )
    default_mode = type(envs["before"]._env.unwrapped).SUPPORTED_REWARD_MODES[0]
    for env in envs.values():
        env.close()
    per = {arm: spent[arm] / max(steps, 1) for arm in ARMS}
    return {
        "task": task,
        "default_reward_mode": default_mode,
        "keyframe_steps": steps,
        "s_per_step": per,
        "speedup_vs_before": {arm: spent["before"] / spent[arm] for arm in ARMS if spent[arm]},
        "identical_states": identical,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--tasks", nargs="+", default=["PullCubeTool-v1", "LiftPegUpright-v1", "StackPyramid-v1"]
    )
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(machine_line())
    rows = []
    for task in args.tasks:
        r = bench_task(task, args.seeds)
        rows.append(r)
        print(
            f"{task:20s} {r['keyframe_steps']:3d} keyframe steps ({r['default_reward_mode']}): "
            + ", ".join(
                f"{arm} {r['s_per_step'][arm]:.2f} s/step ({r['speedup_vs_before'][arm]:.2f}x)"
                for arm in ARMS
            )
            + f"; identical states: {r['identical_states']}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine_line(), "rows": rows}, f, indent=1)
    if not all(r["identical_states"] for r in rows):
        raise SystemExit("a change altered the simulation")


if __name__ == "__main__":
    main()
