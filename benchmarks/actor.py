"""Voxel actor costs: voxelize + forward (+ temperature + selector) per decision, training samples/s.

Inputs are synthetic but shaped as the env's: a 32768-point merged cloud (two 128x128 cameras)
with 85 % valid points, PerAct's proprio and an instruction of the task suite. Reports, per
configuration, the median latency of one keyframe decision at batch 1 split into voxelize,
actor forward and uncertainty-aware selection (exact, tau 5), and the training throughput of
one Adam step on the summed cross-entropy of the four heads at batch 8 (fp32 and bf16 autocast).

Variants are ``decoder/layout[/feats]``: the layout of the Conv3d weights, ``channels_last`` (the
actor's default) or ``contiguous`` (the layout before it: the old path), and optionally the
layout the V^3 input features are kept in, ``channels_last`` (the default since 2026-12-24) or
``contiguous`` (before: each conv that read them reordered them itself), so the speed-up of a
change is measured side by side in one run, the training steps interleaved. ``--feats-layouts``
compares the two feature layouts in float32 and checks that their logits and gradients are
bit-identical.

Usage::

    python benchmarks/actor.py          # cpu config: conv contiguous (old) vs conv channels-last vs linear
    python benchmarks/actor.py --variants conv/contiguous conv/channels_last --threads 1 --json out.json
    python benchmarks/actor.py --feats-layouts --threads 1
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


LAYOUTS = {"channels_last": torch.channels_last_3d, "contiguous": torch.contiguous_format}
"""Conv-weight memory formats: channels_last is the actor's default since it measured faster;
contiguous is the layout before that change (the old path)."""


def make_variant(
    config: str, decoder: str, layout: str, batch_size: int, feats: str = "channels_last"
) -> dict:
    """An actor of one decoder, weight and feature layout, its optimiser and a fixed batch."""
    cfg = VoxelActorConfig.named(config, decoder=decoder)
    torch.manual_seed(0)
    actor = VoxelActor.from_config(cfg).to(memory_format=LAYOUTS[layout])
    actor._feats_format = LAYOUTS[feats]
    voxelizer = Voxelizer(voxels=cfg.voxels)
    batch = voxelizer(observation(batch_size, seed=1))
    labels = {
        "translation": torch.randint(0, cfg.voxels, (batch_size, 3)),
        "rotation": torch.randint(0, cfg.rotation_bins, (batch_size, 3)),
        "gripper": torch.randint(0, 2, (batch_size,)),
        "collision": torch.randint(0, 2, (batch_size,)),
    }
    opt = torch.optim.Adam(actor.parameters(), lr=1e-4)
    return {
        "name": f"{decoder}/{layout}" + ("" if feats == "channels_last" else f"/{feats}"),
        "cfg": cfg,
        "actor": actor,
        "voxelizer": voxelizer,
        "batch": batch,
        "labels": labels,
        "opt": opt,
    }


def train_step(v: dict, bf16: bool) -> float:
    """Seconds of one Adam step on the summed cross-entropy of the four heads."""
    actor, opt = v["actor"], v["opt"]
    actor.train()
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loss, _ = bc_loss(actor(v["batch"].clone()), v["labels"])
    opt.zero_grad()
    loss.backward()
    opt.step()
    return time.perf_counter() - t0


def decision(v: dict, repeats: int) -> dict:
    """Median voxelize / forward / select latency of one decision at batch 1 (ms)."""
    actor, voxelizer = v["actor"], v["voxelizer"]
    selector = UncertaintyAwareSelector(method="exact", tau=5.0, logits_key="logits")
    one = observation(1)[0]
    actor.eval()
    with torch.no_grad():
        t_vox = median_time(lambda: voxelizer(one.clone()), repeats)
        grid = voxelizer(one.clone())
        t_fwd = median_time(lambda: actor(grid.clone()), repeats)
        logits = actor(grid.clone())
        t_sel = median_time(lambda: selector(logits.clone()), repeats)
    return {
        "voxelize_ms": 1e3 * t_vox,
        "forward_ms": 1e3 * t_fwd,
        "select_ms": 1e3 * t_sel,
        "decision_ms": 1e3 * (t_vox + t_fwd + t_sel),
    }


def same_function(a: dict, b: dict) -> bool:
    """Whether two variants built from the same seed give bit-identical logits and gradients on
    their training batch (before any optimiser step)."""
    out = []
    for v in (a, b):
        actor = v["actor"]
        actor.train()
        actor.zero_grad()
        loss, _ = bc_loss(td := actor(v["batch"].clone()), v["labels"])
        loss.backward()
        grads = [p.grad.clone() for p in actor.parameters()]
        out.append(([td[k].detach().clone() for k in actor.out_keys], grads))
        actor.zero_grad()
    return all(torch.equal(x, y) for x, y in zip(out[0][0] + out[0][1], out[1][0] + out[1][1]))


def bench(
    variants: list[dict], batch_size: int, repeats: int, bf16s: tuple[bool, ...] = (True, False)
) -> list[dict]:
    """Decision latency and training throughput of every variant; the training steps of the
    variants are interleaved round by round, so background load hits them alike."""
    steps = {(v["name"], bf16): [] for v in variants for bf16 in bf16s}
    for v in variants:  # warm-up (oneDNN primitive creation)
        train_step(v, bf16s[0])
    for _ in range(max(2, repeats // 2)):
        for v in variants:
            for bf16 in bf16s:
                steps[v["name"], bf16].append(train_step(v, bf16))
    results = []
    nan = float("nan")
    for v in variants:
        t_step = statistics.median(steps[v["name"], False])
        t_bf16 = statistics.median(steps[v["name"], True]) if True in bf16s else nan
        results.append(
            {
                "variant": v["name"],
                "decoder": v["cfg"].decoder,
                "parameters": v["actor"].param_count(),
                **decision(v, repeats),
                "train_step_s": t_step,
                "train_samples_per_s": batch_size / t_step,
                "train_step_bf16_s": t_bf16,
                "train_samples_per_s_bf16": batch_size / t_bf16,
                "train_steps_per_s_bf16": 1.0 / t_bf16,
            }
        )
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["conv/contiguous", "conv/channels_last", "linear/channels_last"],
        help="decoder/layout pairs (layouts: channels_last, the default, or contiguous, the old)",
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--feats-layouts",
        action="store_true",
        help="conv/channels_last with contiguous V^3 features (before) against channels-last "
        "ones (now), float32 only, and whether both compute the same logits and gradients",
    )
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine_line())
    if args.feats_layouts:
        args.variants = ["conv/channels_last/contiguous", "conv/channels_last"]
    variants = [
        make_variant(args.config, *name.split("/")[:2], batch_size=args.batch,
                     feats=(name.split("/") + ["channels_last"])[2])
        for name in args.variants
    ]  # fmt: skip
    if args.feats_layouts:
        print(f"same logits and gradients, bit for bit: {same_function(*variants)}")
    bf16s = (False,) if args.feats_layouts else (True, False)
    results = bench(variants, args.batch, args.repeats, bf16s)
    for res in results:
        print(f"config {args.config}, {res['variant']}: {res['parameters']:,} parameters")
        print(
            f"  decision (batch 1): voxelize {res['voxelize_ms']:.1f} ms + forward "
            f"{res['forward_ms']:.1f} ms + select {res['select_ms']:.1f} ms = "
            f"{res['decision_ms']:.1f} ms (target <= 150 ms)"
        )
        bf16 = (
            ""
            if res["train_step_bf16_s"] != res["train_step_bf16_s"]  # not measured (NaN)
            else f"; bf16 autocast {res['train_step_bf16_s']:.2f} s/step = "
            f"{res['train_steps_per_s_bf16']:.2f} steps/s = "
            f"{res['train_samples_per_s_bf16']:.1f} samples/s"
        )
        print(f"  training (batch {args.batch}): fp32 {res['train_step_s']:.2f} s/step{bf16}")
    base = results[0]
    for res in results[1:]:
        bf16 = (
            ""
            if res["train_step_bf16_s"] != res["train_step_bf16_s"]
            else f"bf16 train step {base['train_step_bf16_s'] / res['train_step_bf16_s']:.2f}x "
            "faster, "
        )
        print(
            f"{res['variant']} vs {base['variant']}: {bf16}fp32 train step "
            f"{base['train_step_s'] / res['train_step_s']:.2f}x faster, decision "
            f"{base['decision_ms'] / res['decision_ms']:.2f}x"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": args.config, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
