"""Latency per decision of uncertainty-aware voxel selection on 100^3 grids.

Compares, side by side in one run on the same grids:

* ``exact``   — :func:`uatorchrl.modules.selector.select_voxel` ``method="exact"`` (Algorithm 1,
  bounded block search);
* ``conv3d``  — dense Algorithm 1: ``conv3d`` of the probability grid with the ball kernel, argmax;
* ``fft``     — dense Algorithm 1 by FFT convolution (``rfftn``), argmax;
* ``released-alg2`` — the authors' released Algorithm 2 re-expressed step by step (threshold,
  top-4000, truncated mean centre, box of side 20 shifted into the grid and sampled with step 2,
  Euclidean distance, pairwise scores over all kept actions, argmax fallback on ties; it also
  builds the full index grid per call, as the released code does);
* ``sparse``  — this library's Algorithm 2 (``method="sparse"``, step 2 like the released code);
* ``greedy``  — argmax, for scale.

Grids are PerAct-like logits: Gaussian blobs on a noisy floor (peaked, multimodal, diffuse), each
at temperatures 1, 4 and 8 (the released per-task PerAct temperatures are 2.6-6.9). Each case reports the
median over ``--repeats`` runs; ``exact`` is checked against the dense conv3d result (float64 on
the same quantised probabilities) so that a speed-up can never hide a wrong answer.

Usage::

    python benchmarks/selector.py                 # full run (~2-4 minutes on 2 cores)
    python benchmarks/selector.py --quick         # 2 repeats, batch 1 only
    python benchmarks/selector.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F
from _common import machine_line  # benchmarks/ is on sys.path when run as a script

from uatorchrl.modules.selector import (
    neighbourhood_offsets,
    probabilities,
    quantise,
    select_voxel,
)

V = 100


def make_grid(kind: str, temperature: float, seed: int) -> torch.Tensor:
    """PerAct-like translation logits ``[V, V, V]``: blobs over a noisy floor, divided by T."""
    g = torch.Generator().manual_seed(seed)
    ax = torch.arange(V, dtype=torch.float32)
    coords = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1)
    specs = {  # (number of blobs, sigma range in voxels, amplitude range, floor noise)
        "peaked": (1, (1.0, 2.0), (18.0, 22.0), 1.0),
        "multimodal": (3, (2.0, 4.0), (11.0, 14.0), 1.0),
        "diffuse": (2, (10.0, 15.0), (6.0, 8.0), 0.5),
    }
    n, (s0, s1), (a0, a1), noise = specs[kind]
    logits = torch.randn(V, V, V, generator=g) * noise
    for _ in range(n):
        c = 15 + torch.rand(3, generator=g) * (V - 30)
        sig = s0 + float(torch.rand(1, generator=g)) * (s1 - s0)
        amp = a0 + float(torch.rand(1, generator=g)) * (a1 - a0)
        logits += amp * torch.exp(-((coords - c) ** 2).sum(-1) / (2 * sig**2))
    return logits / temperature


def ball_kernel(tau: float, distance: str, dtype=torch.float32) -> torch.Tensor:
    off = neighbourhood_offsets(tau, distance)
    r = int(off.abs().max())
    k = torch.zeros(2 * r + 1, 2 * r + 1, 2 * r + 1, dtype=dtype)
    k[off[:, 0] + r, off[:, 1] + r, off[:, 2] + r] = 1
    return k


def conv3d_select(logits: torch.Tensor, tau: float, distance: str) -> torch.Tensor:
    """Dense Algorithm 1 with conv3d (float32), batch [B, V, V, V] -> [B] flat index."""
    k = ball_kernel(tau, distance)
    r = k.shape[0] // 2
    p = probabilities(logits)
    scores = F.conv3d(p[:, None], k[None, None], padding=r)
    return scores.reshape(len(p), -1).argmax(-1)


def fft_select(logits: torch.Tensor, tau: float, distance: str) -> torch.Tensor:
    """Dense Algorithm 1 by FFT convolution (float32; zero-padded, no wrap-around)."""
    k = ball_kernel(tau, distance)
    r = k.shape[0] // 2
    p = probabilities(logits)
    n = V + 2 * r
    size = (n, n, n)
    pf = torch.fft.rfftn(p, s=size, dim=(-3, -2, -1))
    kf = torch.fft.rfftn(k, s=size)
    full = torch.fft.irfftn(pf * kf, s=size, dim=(-3, -2, -1))
    scores = full[:, r : r + V, r : r + V, r : r + V]
    return scores.reshape(len(p), -1).argmax(-1)


def released_alg2(
    logits: torch.Tensor, tau=5.0, thresh=1e-6, top_k=4000, size=20, step=2
) -> torch.Tensor:
    """The released code's Algorithm 2, step by step, per grid of the batch (independent code)."""
    out = []
    for grid in logits:
        conf = torch.softmax(grid.reshape(-1), 0).reshape(V, V, V)
        rng = torch.arange(V)
        xx, yy, zz = torch.meshgrid(rng, rng, rng, indexing="ij")
        actions = torch.stack((xx.flatten(), yy.flatten(), zz.flatten()), dim=1)
        flat = conf.reshape(-1)
        mask = flat > thresh
        kept_p, kept_a = flat[mask], actions[mask]
        if kept_p.numel() > top_k:
            top = torch.topk(kept_p, top_k).indices
            kept_p, kept_a = kept_p[top], kept_a[top]
        centre = kept_a.float().mean(0).int()
        lo, hi = centre - size // 2, centre + size // 2
        for i in range(3):  # shift the box into the grid, as the released code does
            if lo[i] < 0:
                hi[i] -= lo[i]
                lo[i] = 0
            elif hi[i] > V - 1:
                lo[i] -= hi[i] - (V - 1)
                hi[i] = V - 1
        axes = [
            torch.linspace(int(lo[i]), int(hi[i]), int((hi[i] - lo[i]) / step) + 1).int()
            for i in range(3)
        ]
        box = torch.stack([m.reshape(-1) for m in torch.meshgrid(*axes, indexing="ij")], 1).long()
        dist = torch.norm((box.unsqueeze(1) - kept_a.unsqueeze(0)).float(), dim=-1)
        scores = (kept_p.repeat(len(box), 1) * (dist < tau)).sum(1)
        if int((scores == scores.max()).sum()) > 1:
            out.append(kept_a[kept_p.argmax()])
        else:
            out.append(box[scores.argmax()])
    return torch.stack(out)


def timed(fn, repeats: int) -> tuple[float, object]:
    result = fn()  # warm-up (and the answer)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def check_exact(logits: torch.Tensor, index: torch.Tensor, tau: float, distance: str) -> None:
    """The chosen voxel's score equals the best score of a float64 conv3d on the quantised
    probabilities (integers below 2**53, so the conv is exact too)."""
    k = ball_kernel(tau, distance, torch.float64)
    r = k.shape[0] // 2
    for grid, idx in zip(logits, index):  # one grid at a time: float64 conv3d unfolds its input
        q = quantise(probabilities(grid))
        s = F.conv3d(q[None, None], k[None, None], padding=r).reshape(-1)
        flat = (idx[0] * V + idx[1]) * V + idx[2]
        if s[flat] != s.max():
            raise AssertionError("exact mode disagrees with the dense float64 reference")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--tau", type=float, default=5.0)
    ap.add_argument("--distance", default="euclidean", choices=["euclidean", "squared"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.quick:
        args.repeats, args.batches = 2, [1]
    tau, dist = args.tau, args.distance
    print(machine_line())
    print(f"grid {V}^3, tau={tau} ({dist}), median of {args.repeats} runs, ms per decision")
    methods = {
        "exact": lambda x: select_voxel(x, "exact", tau, dist),
        "conv3d": lambda x: conv3d_select(x, tau, dist),
        "fft": lambda x: fft_select(x, tau, dist),
        "released-alg2": lambda x: released_alg2(x, tau=tau) if dist == "euclidean" else None,
        "sparse": lambda x: select_voxel(x, "sparse", tau, dist, search_step=2),
        "greedy": lambda x: select_voxel(x, "greedy", tau, dist),
    }
    header = (
        f"{'case':<22}{'B':>3}"
        + "".join(f"{m:>15}" for m in methods)
        + f"{'conv/exact':>12}{'alg2/exact':>12}"
    )
    print(header)
    rows = []
    for batch in args.batches:
        for kind in ("peaked", "multimodal", "diffuse"):
            for temperature in (1.0, 4.0, 8.0):
                x = torch.stack(
                    [make_grid(kind, temperature, seed=1000 * i + 7) for i in range(batch)]
                )
                row = {"case": f"{kind} T={temperature:g}", "batch": batch}
                for name, fn in methods.items():
                    sec, res = timed(lambda fn=fn, x=x: fn(x), args.repeats)
                    row[name] = 1e3 * sec / batch
                    if name == "exact":
                        check_exact(x, res.index, tau, dist)
                row["conv3d/exact"] = row["conv3d"] / row["exact"]
                row["alg2/exact"] = row["released-alg2"] / row["exact"]
                rows.append(row)
                print(
                    f"{row['case']:<22}{batch:>3}"
                    + "".join(f"{row[m]:>15.1f}" for m in methods)
                    + f"{row['conv3d/exact']:>11.1f}x{row['alg2/exact']:>11.1f}x"
                )
    med_conv = statistics.median(r["conv3d/exact"] for r in rows)
    med_alg2 = statistics.median(r["alg2/exact"] for r in rows)
    print(
        f"median speed-up of exact: {med_conv:.1f}x over conv3d, {med_alg2:.1f}x over released Alg 2"
    )
    print("exact scores matched the float64 conv3d reference on every grid")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "rows": rows,
                    "median_conv3d_over_exact": med_conv,
                    "median_alg2_over_exact": med_alg2,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
