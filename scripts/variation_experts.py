"""Expert success and replay faithfulness of the keyframe tasks under each deployment variation.

For each task, variation (``nominal`` = none) and episode seed: run the task's motion-planning
expert through :func:`~uatorchrl.data.recorder.record_expert_episode` in a
:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` with that variation, and if it
succeeds replay its keyframes from the same seed (:func:`~uatorchrl.data.recorder.replay_episode`,
what ``uatorchrl demos`` keeps an episode by). Prints one markdown table (task x variation):

* expert success, replay success among expert successes;
* ``obs reproduced``: the replay's first observation equals the recorded one bit for bit (the
  variation is reproducible from the seed);
* with distractors: distractors placed / drawn, and the episodes in which the expert moved one
  by more than 1 cm (it plans without obstacles);
* seconds per episode (record + replay).

Usage::

    .venv/bin/python scripts/variation_experts.py                       # 4 tasks x 3 presets, 3 seeds
    .venv/bin/python scripts/variation_experts.py --seeds 20 --json out.json
    .venv/bin/python scripts/variation_experts.py --tasks PickCube-v1 --variations distractors \\
        --magnitude 2
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a source checkout without installing

from uatorchrl.data.recorder import record_expert_episode, replay_episode  # noqa: E402
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv  # noqa: E402
from uatorchrl.envs.tasks import resolve_tasks  # noqa: E402
from uatorchrl.envs.variations import get_variation, variation_names  # noqa: E402

TASKS = ["PickCube-v1", "StackCube-v1", "PushCube-v1", "PegInsertionSide-v1"]
VARIATIONS = ["nominal", "distractors", "camera_shift", "depth_noise"]
_CLOUD = ("observation", "point_cloud")


def _distractor_positions(env: ManiSkillKeyframeEnv) -> list[torch.Tensor]:
    return [a.pose.p.reshape(-1).clone() for _, a in getattr(env.unwrapped, "_uat_distractors", [])]


def run_condition(env: ManiSkillKeyframeEnv, variation: str, seeds: list[int], magnitude: float):
    """One task under one variation: the row of the table (and the per-seed details)."""
    env.set_variation(None if variation == "nominal" else get_variation(variation, magnitude))
    row = {
        "task": env.spec_task.env_id,
        "variation": variation if variation == "nominal" else f"{variation}@{magnitude:g}",
        "episodes": len(seeds),
        "expert_success": 0,
        "replay_success": 0,
        "obs_reproduced": 0,
        "distractors_drawn": 0,
        "distractors_placed": 0,
        "distractors_moved_episodes": 0,
        "seconds": 0.0,
        "seeds": {},
    }
    for seed in seeds:
        t0 = time.perf_counter()
        ep = record_expert_episode(env, seed)
        info = ep.variation or {}
        placed = [d for d in info.get("distractors", []) if d["placed"]]
        moved = False
        if placed:
            start = {d["name"]: torch.tensor(d["pose"][:3]) for d in placed}
            names = [a.name for _, a in env.unwrapped._uat_distractors]
            for name, p in zip(names, _distractor_positions(env)):
                if name in start and float((p.double() - start[name].double()).norm()) > 0.01:
                    moved = True
        row["distractors_drawn"] += len(info.get("distractors", []))
        row["distractors_placed"] += len(placed)
        row["distractors_moved_episodes"] += int(moved)
        detail = {"expert": ep.success, "keyframes": len(ep.keyframes), "moved": moved}
        if ep.success:
            row["expert_success"] += 1
            actions = torch.stack([k["action"] for k in ep.keyframes])
            rollout = replay_episode(env, seed, actions)
            ok = bool(rollout[-1]["next", "success"])
            row["replay_success"] += int(ok)
            same = all(
                torch.equal(ep.keyframes[0][(*_CLOUD, k)], rollout[0][(*_CLOUD, k)])
                for k in ("xyz", "rgb", "valid")
            )
            row["obs_reproduced"] += int(same)
            detail.update(replay=ok, obs_reproduced=same)
        row["seconds"] += time.perf_counter() - t0
        row["seeds"][seed] = detail
    row["seconds"] /= max(1, len(seeds))
    return row


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = [
        "| task | variation | expert success | replay success (of expert) | obs reproduced | "
        "distractors placed / drawn | expert moved a distractor | s / episode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n, e = r["episodes"], r["expert_success"]
        dist = (
            f"{r['distractors_placed']}/{r['distractors_drawn']}" if r["distractors_drawn"] else "-"
        )
        moved = f"{r['distractors_moved_episodes']}/{n}" if r["distractors_drawn"] else "-"
        lines.append(
            f"| {r['task']} | {r['variation']} | {e}/{n} | {r['replay_success']}/{e} | "
            f"{r['obs_reproduced']}/{e} | {dist} | {moved} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=TASKS, help="task names, or all")
    parser.add_argument(
        "--variations",
        nargs="+",
        default=VARIATIONS,
        help=f"nominal and/or presets ({', '.join(variation_names())}; '+' combines)",
    )
    parser.add_argument("--magnitude", type=float, default=1.0, help="preset magnitude")
    parser.add_argument("--seeds", type=int, default=3, help="episode seeds per task")
    parser.add_argument("--seed-start", type=int, default=0, help="first episode seed")
    parser.add_argument("--json", default=None, help="also write the rows (with per-seed details)")
    args = parser.parse_args(argv)
    for v in args.variations:
        if v != "nominal":
            get_variation(v, args.magnitude)  # an unknown preset fails before any env is built
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    rows, t0 = [], time.perf_counter()
    for task in resolve_tasks(args.tasks):
        env = ManiSkillKeyframeEnv(task)
        try:
            for v in args.variations:
                rows.append(run_condition(env, v, seeds, args.magnitude))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
        finally:
            env.close()
    print(
        f"\nSeeds {seeds[0]}..{seeds[-1]} per task; {platform.machine()} CPU, 1 torch thread; "
        f"wall time {time.perf_counter() - t0:.0f} s.\n"
    )
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
