"""The grid's ceiling: can the best actions a voxel policy can output solve a task at all?

Each expert demo's keyframes are encoded to the policy's labels (voxel, rotation bins) and decoded
back (:func:`~uatorchrl.modules.decoder.encode_action` / ``decode_action``), then replayed
through the keyframe env from the demo's seed; also with only the translation or only the
rotation quantised. A task whose quantised experts fail cannot be solved by any policy on that
grid, however well trained.

Usage::

    python scripts/quantisation_ceiling.py --tasks PlugCharger-v1 PegInsertionSide-v1 \\
        --split calib --demos 10 --voxels 48 --rotation-bins 72 [--json out.json]
"""

from __future__ import annotations

import argparse
import json

import torch

from uatorchrl.config import DEFAULT_DEMOS
from uatorchrl.data.demos import load_episodes
from uatorchrl.data.recorder import replay_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.modules.decoder import decode_action, encode_action


def ceiling(task: str, root: str, split: str, demos: int, voxels: int, bins: int) -> dict:
    """Replay successes of ``task``'s first ``demos`` demos: raw, quantised, and each half."""
    env = ManiSkillKeyframeEnv(task)
    counts = {"raw": 0, "quantised": 0, "translation_only": 0, "rotation_only": 0}
    episodes = load_episodes(root, task, split)[:demos]
    try:
        for ep in episodes:
            raw, bounds = ep["action"], ep["observation", "scene_bounds"]
            lab = encode_action(raw, bounds, voxels, bins)
            dec = decode_action(
                lab["translation"], lab["rotation"], lab["gripper"], lab["collision"],
                bounds, voxels, bins,
            )  # fmt: skip
            t_only, r_only = raw.clone(), dec.clone()
            t_only[:, :3], r_only[:, :3] = dec[:, :3], raw[:, :3]
            seed = int(ep["episode_seed"][0])
            for key, actions in zip(counts, (raw, dec, t_only, r_only)):
                counts[key] += bool(replay_episode(env, seed, actions)["next", "success"][-1])
    finally:
        env.close()
    return {"demos": len(episodes), **counts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", required=True)
    ap.add_argument("--root", default=DEFAULT_DEMOS)
    ap.add_argument("--split", default="calib")
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--voxels", type=int, default=48)
    ap.add_argument("--rotation-bins", type=int, default=72)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    out = {}
    for task in args.tasks:
        out[task] = ceiling(
            task, args.root, args.split, args.demos, args.voxels, args.rotation_bins
        )
        print(task, out[task], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
