"""Would reusing the scene at a reset keep episodes bit-identical? (It does not, on most tasks.)

``ManiSkillKeyframeEnv`` rebuilds the ManiSkill scene at every reset (``reconfigure=True``,
~0.3 s of a ~0.4 s reset on the 2-core CPU); a reset that reuses the scene costs ~6 ms. This
script runs the ten-task checkpoint's greedy policy on the same test seeds in two envs side by
side: one that rebuilds at every reset (as shipped) and one that builds its scene once and then
only resets it, with the previous seed's episode played in it before (as a worker would). It
prints, per task, on how many seeds the initial state (``get_state()`` and the rendered cloud)
and the whole episode (executed actions, clouds and TCP poses after each keyframe) are
identical, and the time of each env's episodes.

Usage::

    python benchmarks/scene_reuse.py --tasks PickCube-v1 StackCube-v1 --seeds 8
"""

from __future__ import annotations

import argparse
import hashlib
import time

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

from uatorchrl.checkpoint import load_actor
from uatorchrl.data.splits import split_seeds
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.policy import make_policy

CLOUD = (("observation", "point_cloud", "xyz"), ("observation", "point_cloud", "rgb"))


class _ReusedScene(ManiSkillKeyframeEnv):
    """Builds its scene at the first reset, then only resets it (``reconfigure=False``)."""

    def _reset(self, tensordict=None, **kwargs):
        inner, built = self._env.reset, getattr(self, "_built", False)
        self._env.reset = lambda seed=None, options=None: inner(
            seed=seed, options=dict(reconfigure=not built)
        )
        try:
            return super()._reset(tensordict, **kwargs)
        finally:
            self._env.reset, self._built = inner, True


def _episode(env, policy, seed: int, cut: int) -> tuple[str, str, float]:
    """(initial-state hash, episode hash, seconds) of the policy's episode on ``seed``."""
    t0 = time.perf_counter()
    h = hashlib.sha256()
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        td = env.reset(TensorDict(episode_seed=torch.tensor([seed])))
        start = hashlib.sha256(env.unwrapped.get_state().numpy().tobytes())
        for k in CLOUD:
            start.update(td.get(k).numpy().tobytes())
        for _ in range(cut):
            td = env.step(policy(td))
            h.update(td["action"].numpy().tobytes())
            for k in (*CLOUD, ("observation", "tcp_pose")):
                h.update(td.get(("next", *k)).numpy().tobytes())
            if td["next", "done"].any():
                break
            td = step_mdp(td)
    return start.hexdigest(), h.hexdigest(), time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/ten_task/policy.pt")
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1"])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--max-keyframes", type=int, default=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(machine_line())
    actor, _ = load_actor(args.checkpoint)
    policy = make_policy(actor, "greedy")
    seeds = list(split_seeds("test", 0, args.seeds))
    print(
        f"{'task':20s} {'same start':>10s} {'same episode':>12s} {'rebuild s':>10s} {'reuse s':>8s}"
    )
    for task in args.tasks:
        rebuild, reuse = ManiSkillKeyframeEnv(task), _ReusedScene(task)
        same_start = same_episode = 0
        t_rebuild = t_reuse = 0.0
        for seed in seeds:
            a, b = (
                _episode(rebuild, policy, seed, args.max_keyframes),
                _episode(reuse, policy, seed, args.max_keyframes),
            )
            same_start += a[0] == b[0]
            same_episode += a[1] == b[1]
            t_rebuild, t_reuse = t_rebuild + a[2], t_reuse + b[2]
        rebuild.close()
        reuse.close()
        print(
            f"{task:20s} {same_start:>6d}/{len(seeds):<3d} {same_episode:>8d}/{len(seeds):<3d} "
            f"{t_rebuild:10.1f} {t_reuse:8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
