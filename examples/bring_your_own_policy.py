"""Bring your own policy: calibrate a voxel policy that is not ours and deploy it with the selector.

The policy here is a small torch model of another design than ``uatorchrl``'s PerceiverIO actor:
it makes its own 24^3 occupancy grid from the point cloud, runs two 3-D convolutions for the
translation heatmap and a linear head on pooled features for rotation, gripper and collision.
It is untrained (random weights, seed 0): the point is the plumbing, not the success rate. What
it must honour is ``uatorchrl.policy.POLICY_CONTRACT``: write ``("logits", head)`` for the four
heads, the translation logits over the observation's scene box cut into ``V`` voxels per axis.

The example then does what a user does with their own model:

1. records ``--demos`` calibration demonstrations of the task with the expert (skipped when
   they are on disk), runs the model on their keyframes and fits its temperature on its own
   logits (``TemperatureScaler.fit``; labels from ``encode_action`` at the model's grid);
2. deploys it greedy and uncertainty-aware (``make_policy``: scaler, selector, decoder around
   it) and evaluates both for ``--episodes`` held-out seeds through TorchRL collectors
   (``run_episodes``), paired.

Usage::

    python examples/bring_your_own_policy.py [--task PickCube-v1 --demos 2 --episodes 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from uatorchrl.data.demos import first_episodes, generate_demos, load_demos
from uatorchrl.data.splits import split_seeds
from uatorchrl.evaluation.rollout import run_episodes
from uatorchrl.heads import HEADS
from uatorchrl.modules import TemperatureScaler
from uatorchrl.modules.decoder import encode_action
from uatorchrl.policy import make_policy

XYZ = ("observation", "point_cloud", "xyz")
VALID = ("observation", "point_cloud", "valid")
BOUNDS = ("observation", "scene_bounds")


class OccupancyPolicy(TensorDictModuleBase):
    """A foreign voxel policy: occupancy grid -> conv heatmap; pooled features -> other heads."""

    in_keys = [XYZ, VALID, BOUNDS]
    out_keys = [("logits", h) for h in HEADS]

    def __init__(self, voxels: int = 24, rotation_bins: int = 72, width: int = 8):
        super().__init__()
        self.voxels, self.rotation_bins = voxels, rotation_bins
        self.encode = torch.nn.Sequential(
            torch.nn.Conv3d(1, width, 3, padding=1), torch.nn.ReLU(),
        )  # fmt: skip
        self.heatmap = torch.nn.Conv3d(width, 1, 3, padding=1)
        self.heads = torch.nn.Linear(width, 3 * rotation_bins + 4)

    def occupancy(self, xyz, valid, bounds) -> torch.Tensor:
        """``[B, 1, V, V, V]``: log(1 + points per voxel) of the valid points inside the box."""
        v = self.voxels
        lo, hi = bounds[:, None, :3], bounds[:, None, 3:]
        idx = torch.floor((xyz - lo) / (hi - lo) * v).long()
        inside = valid & ((idx >= 0) & (idx < v)).all(-1)
        flat = (idx[..., 0] * v + idx[..., 1]) * v + idx[..., 2]
        grid = torch.zeros(xyz.shape[0], v**3)
        grid.scatter_add_(1, flat.clamp(0, v**3 - 1), inside.float())
        return torch.log1p(grid).reshape(-1, 1, v, v, v)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        xyz, valid, bounds = td.get(XYZ).float(), td.get(VALID), td.get(BOUNDS).float()
        unbatched = xyz.dim() == 2  # an env's rollout hands one observation at a time
        if unbatched:
            xyz, valid, bounds = xyz[None], valid[None], bounds[None]
        feats = self.encode(self.occupancy(xyz, valid, bounds))
        translation = self.heatmap(feats)[:, 0]  # [B, V, V, V]
        rest = self.heads(feats.mean(dim=(2, 3, 4)))
        r = self.rotation_bins
        out = {
            "translation": translation,
            "rotation": rest[:, : 3 * r].reshape(-1, 3, r),
            "gripper": rest[:, 3 * r : 3 * r + 2],
            "collision": rest[:, 3 * r + 2 :],
        }
        for head, value in out.items():
            td.set(("logits", head), value[0] if unbatched else value)
        return td


def calibrate(model: OccupancyPolicy, root: Path, task: str, episodes: int) -> TemperatureScaler:
    """The model's temperature for ``task``, fitted on its logits over the calib demos."""
    kf, seeds = first_episodes(load_demos(root, task, "calib"), episodes)
    td = TensorDict({"observation": {"point_cloud": {"xyz": kf.get(XYZ), "valid": kf.get(VALID)},
                                     "scene_bounds": kf.get(BOUNDS)}},
                    batch_size=kf.batch_size)  # fmt: skip
    with torch.no_grad():
        model.eval()(td)
    logits = {h: td.get(("logits", h)) for h in HEADS}
    labels = encode_action(
        kf.get("action").float(), kf.get(BOUNDS).float(), model.voxels, model.rotation_bins
    )
    scaler = TemperatureScaler()
    fit = scaler.fit(task, logits, labels)
    print(f"{task}: T = {fit.temperature:.3f} on {kf.batch_size[0]} keyframes of {len(seeds)} "
          f"calib demos (NLL {fit.nll_before:.3f} -> {fit.nll_after:.3f})")  # fmt: skip
    return scaler


def main(argv: list[str] | None = None) -> dict[str, list[bool]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PickCube-v1")
    p.add_argument("--demos", type=int, default=2, help="calibration demos (the paper: 25)")
    p.add_argument("--demo-root", default="outputs/byo_demos")
    p.add_argument("--episodes", type=int, default=2, help="held-out test seeds per strategy")
    p.add_argument("--max-keyframes", type=int, default=3)
    args = p.parse_args(argv)
    torch.manual_seed(0)
    model = OccupancyPolicy()
    root = Path(args.demo_root)
    generate_demos(root, args.task, "calib", args.demos, progress=False)  # resumes what is there
    scaler = calibrate(model, root, args.task, args.demos)
    seeds = list(split_seeds("test", 0, args.episodes))
    success = {}
    for strategy in ("greedy", "ua-calibrated"):
        policy = make_policy(model, strategy, scaler=scaler, tau=2.0)
        rows = run_episodes(args.task, policy, seeds, max_keyframes=args.max_keyframes)
        success[strategy] = [r["success"] for r in sorted(rows, key=lambda r: r["seed"])]
        moved = sum(r.get("changed", 0) for r in rows)
        print(f"{strategy:>14}: success {sum(success[strategy])}/{len(seeds)}, keyframes where "
              f"the selector moved the voxel: {moved}")  # fmt: skip
    return success


if __name__ == "__main__":
    main()
