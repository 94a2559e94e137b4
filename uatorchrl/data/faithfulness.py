"""Do recorded expert keyframes replay successfully through the keyframe env? (faithfulness)

For each task and episode seed: run ManiSkill's motion-planning solution with the keyframe
recorder; if the expert succeeds, replay its keyframe actions through
:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` from the same seed and count the
successes. :func:`table` formats the rows as markdown (expert success, replay success among
expert successes, keyframes and seconds per episode).

Examples:
    >>> row = check_task("PickCube-v1", episodes=2, seed_start=0, progress=False)  # doctest: +SKIP
    >>> row["replay_success"] <= row["expert_success"]  # doctest: +SKIP
    True
    >>> print(table([{"task": "T", "episodes": 2, "expert_success": 2, "replay_success": 1,
    ...               "keyframes_mean": 3.0, "record_s": 1.0, "replay_s": 0.5}]).splitlines()[-1])
    | T | 2/2 | 1/2 (50 %) | 3.0 | 1.00 | 0.50 |
"""

from __future__ import annotations

import statistics
import time

import torch
from tqdm import tqdm

from uatorchrl.data.recorder import record_expert_episode, replay_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

__all__ = ["check_task", "table"]


def check_task(task: str, episodes: int, seed_start: int, progress: bool) -> dict:
    env = ManiSkillKeyframeEnv(task)
    expert_ok, replay_ok, keyframes, rec_s, rep_s, failed_replays = 0, 0, [], [], [], []
    for seed in tqdm(range(seed_start, seed_start + episodes), desc=task, disable=not progress):
        t0 = time.perf_counter()
        ep = record_expert_episode(env, seed)
        rec_s.append(time.perf_counter() - t0)
        if not ep.success:
            continue
        expert_ok += 1
        keyframes.append(len(ep.keyframes))
        actions = torch.stack([k["action"] for k in ep.keyframes])
        t0 = time.perf_counter()
        rollout = replay_episode(env, seed, actions)
        rep_s.append(time.perf_counter() - t0)
        if bool(rollout[-1]["next", "success"]):
            replay_ok += 1
        else:
            failed_replays.append(seed)
    env.close()
    return {
        "task": task,
        "episodes": episodes,
        "expert_success": expert_ok,
        "replay_success": replay_ok,
        "failed_replay_seeds": failed_replays,
        "keyframes_mean": statistics.fmean(keyframes) if keyframes else float("nan"),
        "record_s": statistics.fmean(rec_s),
        "replay_s": statistics.fmean(rep_s) if rep_s else float("nan"),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| task | expert success | replay success (of expert successes) | keyframes / episode | record s / ep | replay s / ep |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        rate = r["replay_success"] / r["expert_success"] if r["expert_success"] else float("nan")
        lines.append(
            f"| {r['task']} | {r['expert_success']}/{r['episodes']} | {r['replay_success']}/"
            f"{r['expert_success']} ({100 * rate:.0f} %) | {r['keyframes_mean']:.1f} | "
            f"{r['record_s']:.2f} | {r['replay_s']:.2f} |"
        )
    return "\n".join(lines)
