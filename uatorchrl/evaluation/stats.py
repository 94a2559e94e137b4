"""Success rates with standard errors and Wilson intervals, and paired comparisons of strategies.

Every strategy meets the same held-out seeds, so two strategies are compared *paired*: per
seed, the difference of their 0/1 outcomes. :func:`paired_bootstrap` resamples seeds within each
task (stratified), and averages tasks with equal weight as the paper's overall success rate
does; :func:`mcnemar_exact` is the exact test on the discordant pairs.

Examples:
    >>> import numpy as np
    >>> success_rate([1, 0, 1, 0])
    (0.5, 0.25)
    >>> [round(v, 4) for v in wilson_interval(16, 20)]  # 80 % of 20: SE 8.9 points
    [0.584, 0.9193]
    >>> a = {"t": np.array([1, 1, 0, 1, 0, 1])}
    >>> b = {"t": np.array([0, 1, 0, 0, 0, 1])}
    >>> res = paired_bootstrap(a, b, n_boot=2000, seed=0)
    >>> round(res["difference"], 4), res["ci_low"] <= res["difference"] <= res["ci_high"]
    (0.3333, True)
    >>> round(mcnemar_exact(a["t"], b["t"])["p_value"], 4)
    0.5
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["mcnemar_exact", "paired_bootstrap", "success_rate", "wilson_interval"]

Z_95 = 1.959963984540054
"""The standard normal's 97.5 % quantile: a two-sided 95 % interval."""


def success_rate(outcomes: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Mean and standard error ``sqrt(p (1 - p) / n)`` of 0/1 outcomes.

    The binomial standard error, as the paper reports; ``(nan, nan)`` for no outcomes.
    """
    x = np.asarray(outcomes, dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    p = float(x.mean())
    return p, float(np.sqrt(p * (1.0 - p) / x.size))


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default ``z``).

    Unlike the Wald interval ``p +- z SE`` it stays inside ``[0, 1]`` and does not collapse to a
    point when every episode succeeds or fails::

        centre = (p + z^2 / (2n)) / (1 + z^2 / n)
        half   = z sqrt(p (1 - p) / n + z^2 / (4 n^2)) / (1 + z^2 / n)

    Args:
        successes: successful episodes, ``0 <= successes <= n``.
        n: episodes; ``(nan, nan)`` for ``n == 0``.
        z: the normal quantile of the interval's two-sided coverage.

    Returns:
        ``(low, high)``; ``low`` is exactly 0 for no successes and ``high`` exactly 1 for all.

    Examples:
        >>> lo, hi = wilson_interval(0, 10)  # no successes: still a width of 28 points
        >>> lo, round(hi, 4)
        (0.0, 0.2775)
        >>> wilson_interval(0, 0)
        (nan, nan)
    """
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, float(centre - half))
    hi = 1.0 if successes == n else min(1.0, float(centre + half))
    return lo, hi


def paired_bootstrap(
    a: Mapping[str, np.ndarray],
    b: Mapping[str, np.ndarray],
    *,
    n_boot: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """Percentile-bootstrap CI of ``mean_task(mean(a) - mean(b))`` over paired seeds.

    Args:
        a, b: task -> 0/1 outcomes on the *same* seeds in the same order (``a[t][i]`` and
            ``b[t][i]`` are one seed).
        n_boot: bootstrap resamples.
        confidence: the interval's coverage.
        seed: the resampling RNG's seed.

    Returns:
        ``{"difference", "ci_low", "ci_high", "se", "n_tasks", "n_pairs"}``; the difference is
        the equal-weight mean over tasks of the per-task success difference.

    Raises:
        ValueError: different task sets, unpaired lengths, or no pairs.
    """
    if set(a) != set(b):
        raise ValueError(f"a and b must cover the same tasks, got {sorted(a)} vs {sorted(b)}")
    tasks = sorted(a)
    diffs = []
    for t in tasks:
        x, y = np.asarray(a[t], dtype=np.float64), np.asarray(b[t], dtype=np.float64)
        if x.shape != y.shape or x.ndim != 1:
            raise ValueError(f"task {t!r}: outcomes are not paired ({x.shape} vs {y.shape})")
        if x.size:
            diffs.append(x - y)
    if not diffs:
        raise ValueError("no paired outcomes")
    point = float(np.mean([d.mean() for d in diffs]))
    rng = np.random.default_rng(seed)
    boot = np.zeros(n_boot)
    for d in diffs:  # stratified: resample each task's seeds, then average the tasks
        idx = rng.integers(0, d.size, size=(n_boot, d.size))
        boot += d[idx].mean(axis=1)
    boot /= len(diffs)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
    return {
        "difference": point,
        "ci_low": float(lo),
        "ci_high": float(hi),
        "se": float(boot.std(ddof=1)),
        "n_tasks": len(diffs),
        "n_pairs": int(sum(d.size for d in diffs)),
    }


def mcnemar_exact(a: Sequence[int] | np.ndarray, b: Sequence[int] | np.ndarray) -> dict[str, float]:
    """Exact (binomial) McNemar test of paired 0/1 outcomes.

    Returns:
        ``{"a_only", "b_only", "p_value"}``: the discordant counts and the two-sided p-value
        (1.0 without discordant pairs).
    """
    from scipy.stats import binomtest  # noqa: PLC0415

    x, y = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if x.shape != y.shape:
        raise ValueError(f"outcomes are not paired ({x.shape} vs {y.shape})")
    a_only, b_only = int((x & ~y).sum()), int((~x & y).sum())
    n = a_only + b_only
    p = 1.0 if n == 0 else float(binomtest(a_only, n, 0.5).pvalue)
    return {"a_only": a_only, "b_only": b_only, "p_value": p}
