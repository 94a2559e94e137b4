"""Do recorded expert keyframes replay successfully through ManiSkillKeyframeEnv?

For each task and episode seed: run ManiSkill's motion-planning solution with the keyframe
recorder; if the expert succeeds, replay its keyframe actions through the env from the same
seed and count successes. Prints (and with ``--out`` writes) a markdown table per task: expert
success, replay success among expert successes, keyframes per episode, seconds per episode.

Usage::

    python recipes/check_faithfulness.py --episodes 20 --out docs/faithfulness.md
    python recipes/check_faithfulness.py --tasks PickCube-v1 PushCube-v1 --episodes 5
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from uatorchrl.data.recorder import record_expert_episode, replay_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.envs.tasks import task_names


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=None, help="task names (default: all registered)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)  # torch threads compete with the software renderer
    rows = []
    t0 = time.perf_counter()
    for task in args.tasks or list(task_names()):
        rows.append(check_task(task, args.episodes, args.seed_start, not args.no_progress))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = (
        f"Seeds {args.seed_start}..{args.seed_start + args.episodes - 1} per task; machine: "
        f"{platform.machine()} CPU, {torch.get_num_threads()} torch thread; "
        f"wall time {time.perf_counter() - t0:.0f} s.\n\n" + table(rows) + "\n"
    )
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
