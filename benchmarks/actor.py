"""Voxel actor costs: voxelize + forward (+ temperature + selector) per decision, training samples/s.

Inputs are synthetic but shaped as the env's: a 32768-point merged cloud (two 128x128 cameras)
with 85 % valid points, PerAct's proprio and an instruction of the task suite. Reports, per
configuration, the median latency of one keyframe decision at batch 1 split into voxelize,
actor forward and uncertainty-aware selection (exact, tau 5), and the training throughput of
one Adam step on the summed cross-entropy of the four heads at batch 8 (fp32 and bf16 autocast).

Usage::

    python benchmarks/actor.py                    # the "cpu" configuration, conv vs linear decoder
    python benchmarks/actor.py --config cpu --decoders conv --repeats 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from _common import machine_line  # benchmarks/ is on sys.path when run as a script
from tensordict import TensorDict

from uatorchrl.envs.tasks import DEFAULT_SCENE_BOUNDS
from uatorchrl.modules import UncertaintyAwareSelector, VoxelActor, VoxelActorConfig, Voxelizer
from uatorchrl.training import bc_loss


def observation(batch: int, n_points: int = 32768, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor(DEFAULT_SCENE_BOUNDS[:3])
    hi = torch.tensor(DEFAULT_SCENE_BOUNDS[3:])
    xyz = lo + torch.rand(batch, n_points, 3, generator=g) * (hi - lo)
    xyz[..., 2] = xyz[..., 2].clamp(max=0.1)  # most points on or near the table
    td = TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": xyz,
                    "rgb": torch.randint(
                        0, 256, (batch, n_points, 3), generator=g, dtype=torch.uint8
                    ),
                    "valid": torch.rand(batch, n_points, generator=g) < 0.85,
                },
                "proprio": torch.rand(batch, 4, generator=g),
                "scene_bounds": torch.tensor(DEFAULT_SCENE_BOUNDS).expand(batch, 6),
            },
        },
        batch_size=[batch],
    )
    td.set_non_tensor(
        "language_instruction", "pick up the red cube and move it to the green target"
    )
    return td


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(cfg: VoxelActorConfig, batch_size: int, repeats: int) -> dict:
    """Decision latency (batch 1) and training throughput (batch ``batch_size``) of one config."""
    actor = VoxelActor.from_config(cfg)
    voxelizer = Voxelizer(voxels=cfg.voxels)
    selector = UncertaintyAwareSelector(method="exact", tau=5.0, logits_key="logits")
    one = observation(1)[0]
    actor.eval()
    with torch.no_grad():
        t_vox = median_time(lambda: voxelizer(one.clone()), repeats)
        grid = voxelizer(one.clone())
        t_fwd = median_time(lambda: actor(grid.clone()), repeats)
        logits = actor(grid.clone())
        t_sel = median_time(lambda: selector(logits.clone()), repeats)
    decision = t_vox + t_fwd + t_sel

    batch = voxelizer(observation(batch_size, seed=1))
    labels = {
        "translation": torch.randint(0, cfg.voxels, (batch_size, 3)),
        "rotation": torch.randint(0, cfg.rotation_bins, (batch_size, 3)),
        "gripper": torch.randint(0, 2, (batch_size,)),
        "collision": torch.randint(0, 2, (batch_size,)),
    }
    actor.train()
    opt = torch.optim.Adam(actor.parameters(), lr=1e-4)

    def step(bf16: bool) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = bc_loss(actor(batch.clone()), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()

    t_step = median_time(lambda: step(False), max(2, repeats // 2))
    t_step_bf16 = median_time(lambda: step(True), max(2, repeats // 2))
    return {
        "decoder": cfg.decoder,
        "parameters": actor.param_count(),
        "voxelize_ms": 1e3 * t_vox,
        "forward_ms": 1e3 * t_fwd,
        "select_ms": 1e3 * t_sel,
        "decision_ms": 1e3 * decision,
        "train_step_s": t_step,
        "train_samples_per_s": batch_size / t_step,
        "train_step_bf16_s": t_step_bf16,
        "train_samples_per_s_bf16": batch_size / t_step_bf16,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument(
        "--decoders", nargs="+", default=["conv", "linear"], help="translation decoders to compare"
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    print(machine_line())
    results = []
    for dec in args.decoders:
        cfg = VoxelActorConfig.named(args.config, decoder=dec)
        res = bench(cfg, args.batch, args.repeats)
        results.append(res)
        print(
            f"config {args.config}, decoder {dec}: V={cfg.voxels}, {res['parameters']:,} parameters"
        )
        print(
            f"  decision (batch 1): voxelize {res['voxelize_ms']:.1f} ms + forward "
            f"{res['forward_ms']:.1f} ms + select {res['select_ms']:.1f} ms = "
            f"{res['decision_ms']:.1f} ms (target <= 150 ms)"
        )
        print(
            f"  training (batch {args.batch}): fp32 {res['train_step_s']:.2f} s/step = "
            f"{res['train_samples_per_s']:.1f} samples/s; bf16 autocast "
            f"{res['train_step_bf16_s']:.2f} s/step = {res['train_samples_per_s_bf16']:.1f} "
            f"samples/s ({res['train_step_s'] / res['train_step_bf16_s']:.2f}x)"
        )
    if len(results) > 1:
        a, b = results[0], results[1]
        print(
            f"{a['decoder']} / {b['decoder']}: decision {a['decision_ms'] / b['decision_ms']:.2f}x, "
            f"bf16 train step {a['train_step_bf16_s'] / b['train_step_bf16_s']:.2f}x"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": args.config, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
