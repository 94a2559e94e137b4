"""ManiSkill's reward in the keyframe env: computed at every simulation step, or not at all.

A keyframe step plans a path and follows it with ManiSkill's motion-planning solver, one
``env.step`` per waypoint (hundreds per keyframe). Each of them computes the task's reward in its
default mode (``normalized_dense`` for most tasks: contact forces, grasp checks, pose
distances), which the keyframe env never reads: its reward is its own success flag. The env now
builds ManiSkill's task with ``reward_mode="none"``. This benchmark replays the experts' own
keyframes of the same seeds through two envs side by side, interleaved seed by seed (which goes
first alternates) so both see the same machine load: one with the task's default reward mode
restored, one as shipped. It times every keyframe step and checks that both end every keyframe
in the same simulator state (``get_state()``, bit for bit).

Usage::

    python benchmarks/reward_mode.py                              # 3 tasks x 3 seeds
    python benchmarks/reward_mode.py --tasks PullCubeTool-v1 --seeds 5 --json out.json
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


def _replay(env: ManiSkillKeyframeEnv, seed: int, keyframes) -> tuple[float, list[torch.Tensor]]:
    """Seconds spent in the keyframe steps, and the simulator state after each."""
    td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
    spent, states = 0.0, []
    for kf in keyframes:
        t0 = time.perf_counter()
        td = env.step(td.set("action", kf["action"]))
        spent += time.perf_counter() - t0
        states.append(env._env.unwrapped.get_state().clone())
        if bool(td["next", "done"]):
            break
        td = td["next"]
    return spent, states


def bench_task(task: str, seeds: int) -> dict:
    shipped = ManiSkillKeyframeEnv(task)
    dense = ManiSkillKeyframeEnv(task)
    base = dense._env.unwrapped
    default_mode = type(base).SUPPORTED_REWARD_MODES[0]
    base._reward_mode = default_mode  # the task's default, as before the change
    t_dense = t_none = 0.0
    steps, identical = 0, True
    for seed in range(seeds):
        ep = record_expert_episode(shipped, seed)
        if not ep.keyframes:
            continue
        if seed % 2:  # alternate which goes first: neither gets the warmer caches
            b, sb = _replay(shipped, seed, ep.keyframes)
            a, sa = _replay(dense, seed, ep.keyframes)
        else:
            a, sa = _replay(dense, seed, ep.keyframes)
            b, sb = _replay(shipped, seed, ep.keyframes)
        t_dense, t_none = t_dense + a, t_none + b
        steps += len(sa)
        identical &= len(sa) == len(sb) and all(torch.equal(x, y) for x, y in zip(sa, sb))
    shipped.close()
    dense.close()
    return {
        "task": task,
        "default_reward_mode": default_mode,
        "keyframe_steps": steps,
        "s_per_step_default_reward": t_dense / max(steps, 1),
        "s_per_step_no_reward": t_none / max(steps, 1),
        "speedup": t_dense / t_none if t_none else float("nan"),
        "identical_states": identical,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--tasks", nargs="+", default=["PullCubeTool-v1", "LiftPegUpright-v1", "PushCube-v1"]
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
            f"{task:20s} {r['keyframe_steps']:3d} keyframe steps: {r['default_reward_mode']} "
            f"{r['s_per_step_default_reward']:.2f} s/step, none {r['s_per_step_no_reward']:.2f} "
            f"s/step ({r['speedup']:.2f}x); identical states: {r['identical_states']}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine_line(), "rows": rows}, f, indent=1)
    if not all(r["identical_states"] for r in rows):
        raise SystemExit("the reward mode changed the simulation")


if __name__ == "__main__":
    main()
