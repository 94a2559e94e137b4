"""Benchmark: exact temperature fit at PerAct scale (128 samples x 100^3 translation logits).

Builds over-confident, PerAct-like calibration logits (a peaked blob per sample on a
``V^3`` grid, plus rotation / gripper / collision heads), draws every label from
``softmax(logits / T0)`` (so the model is over-confident by ``T0``), computes the exact optimum
``T*`` with an independent float64 search (``F.cross_entropy`` on a dense log-T grid, then golden
section), then times :func:`uatorchrl.modules.temperature_fit.fit_temperature`.

Run::

    .venv/bin/python benchmarks/temperature.py --samples 128 --voxels 100 --repeats 3 --json out.json

Targets: fit <= 5 s on the 2-core CPU, ``|T - T*| <= 1e-3``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from _common import cpu_model  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from uatorchrl.heads import HEADS, SUB_DISTRIBUTIONS, flatten_head
from uatorchrl.modules.temperature_fit import fit_temperature


def make_data(n: int, v: int, t0: float, seed: int):
    """PerAct-like logits and labels drawn at temperature ``t0``."""
    g = torch.Generator().manual_seed(seed)
    trans = torch.empty(n, v, v, v)
    flat_t = torch.empty(n, dtype=torch.long)
    ax = torch.arange(v, dtype=torch.float32)
    for i in range(n):
        c = torch.rand(3, generator=g) * (v - 1)
        width = 1.5 + 2.0 * float(torch.rand((), generator=g))  # blob radius in voxels
        gx, gy, gz = (torch.exp(-((ax - c[k]) ** 2) / (2 * width**2)) for k in range(3))
        blob = gx[:, None, None] * gy[None, :, None] * gz[None, None, :]
        peak = 20.0 + 10.0 * float(torch.rand((), generator=g))
        z = trans[i]
        z.copy_(blob).mul_(peak).sub_(8.0)
        z.add_(torch.randn(v, v, v, generator=g), alpha=1.5)  # heatmap noise
        p = torch.softmax(z.reshape(-1).double() / t0, dim=0)
        flat_t[i] = torch.multinomial(p, 1, generator=g)[0]
    bins = torch.arange(72, dtype=torch.float32)
    centre = torch.randint(0, 72, (n, 3, 1), generator=g).float()
    circ = torch.remainder(bins - centre + 36, 72) - 36
    rot = 15 * torch.exp(-(circ**2) / 8) + torch.randn(n, 3, 72, generator=g)
    grip = 6 * torch.randn(n, 2, generator=g)
    coll = 4 * torch.randn(n, 2, generator=g)

    def draw(zz):
        rows = zz.reshape(-1, zz.shape[-1]).double() / t0
        return torch.multinomial(torch.softmax(rows, -1), 1, generator=g).reshape(zz.shape[:-1])

    logits = {"translation": trans, "rotation": rot, "gripper": grip, "collision": coll}
    target = {
        "translation": flat_t,
        "rotation": draw(rot),
        "gripper": draw(grip),
        "collision": draw(coll),
    }
    return logits, target


def reference_nll(logits, target, t: float, chunk: int = 8) -> float:
    """Exact mean (over samples) summed-over-heads CE of logits / t, float64, via F.cross_entropy."""
    total = 0.0
    n = None
    for h in HEADS:
        rows, y = flatten_head(h, logits[h], target[h])
        n = rows.shape[0] // SUB_DISTRIBUTIONS[h]
        for s in range(0, rows.shape[0], chunk):
            x = rows[s : s + chunk].double().div_(t)
            total += float(F.cross_entropy(x, y[s : s + chunk], reduction="sum"))
    return total / n


def reference_temperature(logits, target, lo=0.5, hi=20.0, points=12, tol=1e-8):
    """argmin_T reference_nll: dense grid over log T, then golden section on the best cell."""
    evals = 0

    def f(u):
        nonlocal evals
        evals += 1
        return reference_nll(logits, target, math.exp(u))

    grid = [math.log(lo) + (math.log(hi) - math.log(lo)) * k / (points - 1) for k in range(points)]
    vals = [f(u) for u in grid]
    i = min(range(points), key=vals.__getitem__)
    if i in (0, points - 1):
        raise RuntimeError(f"T* lies at the edge of [{lo}, {hi}]; widen the search")
    a, b = grid[i - 1], grid[i + 1]
    invphi = (math.sqrt(5) - 1) / 2
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = f(d)
    return math.exp((a + b) / 2), evals


def peak_rss_mib() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return kb / 1024.0


def _status_kib(field: str) -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) so that the next peak is the fit's own (Linux)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def window_peak_mib() -> float | None:
    kib = _status_kib("VmHWM")
    return None if kib is None else kib / 1024.0


def current_rss_mib() -> float | None:
    kib = _status_kib("VmRSS")
    return None if kib is None else kib / 1024.0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--voxels", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--t0", type=float, default=3.0, help="temperature the labels are drawn at")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads outside the fit (default: torch's)"
    )
    ap.add_argument("--json", type=str, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    t = time.perf_counter()
    logits, target = make_data(args.samples, args.voxels, args.t0, args.seed)
    gen_s = time.perf_counter() - t
    trans_mib = logits["translation"].numel() * 4 / 2**20
    rss_data = peak_rss_mib()

    def timed(lg, num_threads=1):
        runs = []
        for _ in range(args.repeats):
            t1 = time.perf_counter()
            fit = fit_temperature(lg, target, num_threads=num_threads)
            runs.append((time.perf_counter() - t1, fit))
        return runs

    rss_before_fit = current_rss_mib()
    can_reset = reset_peak_rss()
    runs32 = timed(logits)
    rss_fit = peak_rss_mib()
    fit_window_peak = window_peak_mib() if can_reset else None
    half = dict(logits, translation=logits["translation"].half())
    runs16 = timed(half)
    del half
    runs32_torch = timed(logits, num_threads=None)  # torch's own thread setting

    t = time.perf_counter()
    t_star, ref_evals = reference_temperature(logits, target)
    ref_s = time.perf_counter() - t
    nll_star = reference_nll(logits, target, t_star)

    def row(runs, label, threads):
        secs = [s for s, _ in runs]
        fit = runs[-1][1]
        return {
            "cache": label,
            "fit_threads": threads,
            "fit_seconds_median": statistics.median(secs),
            "fit_seconds_min": min(secs),
            "fit_seconds_max": max(secs),
            "temperature": fit.temperature,
            "abs_error_vs_reference": abs(fit.temperature - t_star),
            "nll_after_minus_reference": fit.nll_after - nll_star,
            "iterations": fit.iterations,
            "converged": fit.converged,
            "nll_before": fit.nll_before,
            "nll_after": fit.nll_after,
            "ece_translation_before": fit.ece_before["translation"],
            "ece_translation_after": fit.ece_after["translation"],
            "ece_joint_before": fit.ece_before["joint"],
            "ece_joint_after": fit.ece_after["joint"],
        }

    torch_threads = torch.get_num_threads()
    rows = [
        row(runs32, "float32", 1),
        row(runs16, "float16", 1),
        row(runs32_torch, "float32", torch_threads),
    ]
    result = {
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "cpu_model": cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "python": sys.version.split()[0],
            "loadavg_1min_at_end": os.getloadavg()[0],
        },
        "problem": {
            "samples": args.samples,
            "voxels": args.voxels,
            "classes_translation": args.voxels**3,
            "heads": list(HEADS),
            "labels_drawn_at_T0": args.t0,
            "translation_logits_MiB_float32": trans_mib,
            "generation_seconds": gen_s,
        },
        "reference": {
            "T_star": t_star,
            "nll_at_T_star": nll_star,
            "evaluations": ref_evals,
            "seconds": ref_s,
            "method": "float64 F.cross_entropy; 12-point log-T grid on [0.5, 20] + golden section to 1e-8 in log T",
        },
        "peak_rss_MiB": {
            "after_data": rss_data,
            "after_float32_fits_or_since_reset": rss_fit,
            "end": peak_rss_mib(),
            "rss_before_float32_fits": rss_before_fit,
            "peak_during_float32_fits": fit_window_peak,
        },
        "fits": rows,
        "repeats": args.repeats,
    }

    m = result["machine"]
    print(
        f"machine: {m['cpu_model']} ({m['processor']}), {m['cpu_count']} CPUs, torch {m['torch']} with {m['torch_threads']} threads, load avg {m['loadavg_1min_at_end']:.2f}"
    )
    print(
        f"problem: {args.samples} samples x {args.voxels}^3 translation logits ({trans_mib:.0f} MiB float32) "
        f"+ rotation 3x72 + gripper + collision; labels drawn at T0 = {args.t0}"
    )
    print(
        f"reference T* = {t_star:.8f} (float64 grid + golden section, {ref_evals} exact NLL evaluations, {ref_s:.1f} s)"
    )
    print()
    hdr = "| cache | fit threads | fit s (median of {r}) | min / max s | T | abs(T - T*) | iterations | converged | NLL before -> after | ECE transl. before -> after | ECE joint before -> after |"
    print(hdr.format(r=args.repeats))
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['cache']} | {r['fit_threads']} | {r['fit_seconds_median']:.3f} | {r['fit_seconds_min']:.3f} / {r['fit_seconds_max']:.3f} "
            f"| {r['temperature']:.6f} | {r['abs_error_vs_reference']:.1e} | {r['iterations']} | {r['converged']} "
            f"| {r['nll_before']:.4f} -> {r['nll_after']:.4f} "
            f"| {r['ece_translation_before']:.4f} -> {r['ece_translation_after']:.4f} "
            f"| {r['ece_joint_before']:.4f} -> {r['ece_joint_after']:.4f} |"
        )
    pr = result["peak_rss_MiB"]
    print()
    print(f"peak RSS while building the data (getrusage ru_maxrss): {pr['after_data']:.0f} MiB")
    if pr["peak_during_float32_fits"] is not None and pr["rss_before_float32_fits"] is not None:
        # clear_refs resets the kernel's high-water mark, which ru_maxrss also reads.
        extra = pr["peak_during_float32_fits"] - pr["rss_before_float32_fits"]
        print(
            f"float32 fits (peak mark reset just before them): RSS {pr['rss_before_float32_fits']:.0f} MiB "
            f"before (data + torch), peak {pr['peak_during_float32_fits']:.0f} MiB during: "
            f"the fit adds {extra:.0f} MiB"
        )
        print(
            f"peak RSS after the reset, incl. the float16 copy and the float64 reference: {pr['end']:.0f} MiB"
        )
    else:
        print(f"peak RSS at the end (incl. the float64 reference): {pr['end']:.0f} MiB")
    ok_time = rows[0]["fit_seconds_median"] <= 5.0  # the default (num_threads=1)
    ok_err = rows[0]["abs_error_vs_reference"] <= 1e-3  # float16 changes the problem itself
    print(
        f"targets: fit <= 5 s: {'PASS' if ok_time else 'FAIL'}; |T - T*| <= 1e-3: {'PASS' if ok_err else 'FAIL'}"
    )
    result["targets"] = {"fit_le_5s": ok_time, "abs_error_le_1e-3": ok_err}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
