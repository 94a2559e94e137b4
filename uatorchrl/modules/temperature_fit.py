"""Temperature scaling (Guo et al. 2017) fitted exactly, fast, at 10^6 classes.

The paper's calibration step finds the ``T`` that minimises the cross-entropy of ``logits / T``
on a small calibration set from the target task. This module solves that 1-D problem exactly:

* It is parametrised by ``beta = 1 / T`` (``T > 0`` by construction). The NLL is convex in
  ``beta``: per categorical row, ``CE(beta) = log sum_k exp(beta z_k) - beta z_y`` with
  ``CE' = E_beta[z] - z_y`` and ``CE'' = Var_beta(z) >= 0``.
* A safeguarded Newton method on ``f'(beta) = 0``: the bracket grows geometrically until ``f'``
  changes sign, and a step that leaves the bracket (or shrinks too slowly) is replaced by
  bisection. It stops when the Newton step is below ``rtol`` relative in ``T``, and reports
  ``converged=False`` when it does not get there (or when the optimum is at ``T -> 0`` or
  ``T -> inf``). The usual gpleiss/temperature_scaling recipe (LBFGS, lr 0.01, 50 iterations)
  stops far from the optimum (T 1.72 instead of 2.5 on a synthetic case).
* Each iteration streams the rows in cache-sized blocks (no ``[M, C]`` temporaries): per row it
  accumulates ``Z = sum w``, ``S1 = sum w d`` and ``S2 = sum w d^2`` with ``d = z - max z`` and
  ``w = exp(beta d)``. Block sums are float32 cascade sums (float64 for small heads and float64
  input), accumulated across blocks in float64. ``beta d`` is clamped at -60 before ``exp``:
  float32 ``exp`` of arguments below ~-87 is 50-100x slower (subnormal results), and the clamp
  changes ``Z >= 1`` by at most ``C e^-60``. 128 samples x 100^3 logits take ~0.1 s per
  iteration on 2 idle CPU cores; fp16/bf16 logits are upcast per block.

Shared mode (the paper and the authors' code) fits one ``T`` for all heads, with the loss summed
over heads (rotation: its 3 axis CEs) and averaged over samples; per-head mode fits one
independent ``T`` per head.

Examples:
    >>> import torch
    >>> from uatorchrl.modules.temperature_fit import fit_temperature
    >>> g = torch.Generator().manual_seed(0)
    >>> z = 4 * torch.randn(20000, 2, generator=g)
    >>> y = torch.multinomial(torch.softmax(z / 2.0, -1), 1, generator=g).squeeze(-1)  # T0 = 2
    >>> fit = fit_temperature({"gripper": z}, {"gripper": y})
    >>> fit.converged, round(fit.temperature, 1), fit.ece_after["gripper"] < fit.ece_before["gripper"]
    (True, 2.0, True)
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from uatorchrl.heads import (
    EVENT_DIMS,
    HEADS,
    LOGITS_KEY,
    SUB_DISTRIBUTIONS,
    TARGET_KEY,
    check_head,
    flat_translation_index,
    flatten_head,
    select_heads,
)

__all__ = ["LogitCache", "TemperatureFit", "collect_logits", "fit_temperature"]

# Elements per working block: 2**18 float32 = 1 MiB per buffer, so the two block buffers stay
# in L2 (2 MiB per core) while ~10 elementwise passes run over them. Measured per exact pass
# over 128 x 10^6 float32 on the 2-core CPU: 2**15 -> 0.33 s, 2**17 -> 0.12 s, 2**18 -> 0.10 s,
# 2**20 -> 0.14 s.
_BLOCK = 1 << 18
# Heads up to this many elements are copied to float64 once: exact, and cheap for them.
_SMALL = 1 << 22
# exp() of float32 below ~-87 leaves the vectorised path and runs ~50-100x slower (subnormal
# results), which a peaked 10^6-way heatmap hits for most voxels. Clamping beta*d at -60 changes
# Z (>= 1, the max contributes exp(0)) by at most C * exp(-60) ~ 1e-20 relative.
_EXP_FLOOR = -60.0
# beta = 1/T is searched in [1 / T_max, 1 / T_min].
_T_BOUNDS = (1e-4, 1e4)
_EXPAND = 8.0


@dataclass
class TemperatureFit:
    """Result of :func:`fit_temperature`.

    Attributes:
        temperature: the fitted ``T`` (shared mode), or ``{head: T}`` (per-head mode).
        converged: ``True`` when the Newton step fell below ``rtol`` relative in ``T`` (every
            head, in per-head mode); ``False`` when ``max_iter`` was hit or the optimum lies at
            a search bound (see ``message``).
        iterations: loss-derivative evaluations (each one exact pass over the logits); summed
            over heads in per-head mode.
        nll_before: mean over samples of the summed-over-heads NLL at ``T = 1``.
        nll_after: the same at the fitted temperature(s).
        ece_before: ``{head: top-label ECE, ..., "joint": ECE}`` at ``T = 1`` (empty when
            ``compute_ece=False``); same definitions as
            :func:`uatorchrl.metrics.calibration_report`.
        ece_after: the same at the fitted temperature(s).
        n_samples: number of calibration samples ``N``.
        seconds: wall time of the whole call (validation, fit and metrics).
        heads: the heads used, in :data:`~uatorchrl.heads.HEADS` order.
        per_head: whether one temperature per head was fitted.
        head_nll_before: ``{head: mean NLL at T = 1}``.
        head_nll_after: ``{head: mean NLL at the fitted temperature}``.
        message: why the fit stopped, in words.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[2.0, 0.0], [2.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
        >>> fit = fit_temperature({"collision": z}, {"collision": torch.tensor([0, 0, 1, 1])})
        >>> fit.converged, round(fit.temperature, 4), fit.n_samples  # sigmoid(2 / T) = 3/4
        (True, 1.8205, 4)
        >>> fit.nll_after < fit.nll_before, sorted(fit.ece_after)
        (True, ['collision', 'joint'])
    """

    temperature: float | dict[str, float]
    converged: bool
    iterations: int
    nll_before: float
    nll_after: float
    ece_before: dict[str, float]
    ece_after: dict[str, float]
    n_samples: int
    seconds: float
    heads: tuple[str, ...] = ()
    per_head: bool = False
    head_nll_before: dict[str, float] = field(default_factory=dict)
    head_nll_after: dict[str, float] = field(default_factory=dict)
    message: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable plain-Python copy."""
        out = asdict(self)
        out["heads"] = list(self.heads)
        return out


# ---------------------------------------------------------------------------------------------
# Per-head preparation and the exact streamed evaluation
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class _Rows:
    """One head's categorical rows, prepared once for repeated exact evaluations."""

    head: str
    rows: torch.Tensor  # [M, C] (float64 copy for small heads, else the caller's storage)
    work: torch.dtype  # dtype of the block buffers
    row_max: torch.Tensor  # [M, 1] in ``work``
    margin: torch.Tensor  # [M] float64, max z - z_y >= 0
    correct: torch.Tensor  # [M] bool, argmax == target
    sub: int  # categorical rows per sample


@dataclass(eq=False)
class _Eval:
    beta: float
    f: float  # mean NLL
    g: float  # f'(beta)
    h: float  # f''(beta)
    log_z: dict[str, torch.Tensor]  # head -> [M] float64, log sum exp(beta d); -log_z = log p_max
    head_f: dict[str, float]


def _eval_rows(part: _Rows, beta: float, derivs: bool) -> tuple[torch.Tensor, ...]:
    """Per-row ``(log Z, S1/Z, S2/Z - (S1/Z)^2)`` at ``beta``, streamed in blocks."""
    rows = part.rows
    m, c = rows.shape
    rows_per = max(1, _BLOCK // c)
    cols_per = min(c, _BLOCK)
    n_col_blocks = -(-c // cols_per)
    work = part.work
    dev = rows.device
    # One partial sum per (column block, row); reduced in float64 after the pass.
    sums = torch.zeros((3 if derivs else 1), n_col_blocks, m, dtype=work, device=dev)
    cap = min(m, rows_per) * cols_per
    dbuf = torch.empty(cap, dtype=work, device=dev)
    wbuf = torch.empty(cap, dtype=work, device=dev)
    floor = _EXP_FLOOR
    with torch.no_grad():
        for r0 in range(0, m, rows_per):
            r1 = min(m, r0 + rows_per)
            mx = part.row_max[r0:r1]
            for j, c0 in enumerate(range(0, c, cols_per)):
                seg = rows[r0:r1, c0 : c0 + cols_per]
                shape = seg.shape
                d = dbuf[: seg.numel()].view(shape)
                w = wbuf[: seg.numel()].view(shape)
                torch.sub(seg, mx, out=d)  # upcasts fp16/bf16 into the work buffer
                torch.mul(d, beta, out=w)
                w.clamp_(min=floor).exp_()
                torch.sum(w, dim=1, out=sums[0, j, r0:r1])
                if derivs:
                    w.mul_(d)
                    torch.sum(w, dim=1, out=sums[1, j, r0:r1])
                    w.mul_(d)
                    torch.sum(w, dim=1, out=sums[2, j, r0:r1])
    tot = sums.to(torch.float64).sum(dim=1)
    z = tot[0]
    log_z = z.log()
    if not derivs:
        return (log_z,)
    mean_d = tot[1] / z
    var = (tot[2] / z - mean_d.square()).clamp(min=0.0)
    return log_z, mean_d, var


def _evaluate(parts: Sequence[_Rows], beta: float, n: int, derivs: bool = True) -> _Eval:
    f = g = h = 0.0
    log_zs: dict[str, torch.Tensor] = {}
    head_f: dict[str, float] = {}
    for part in parts:
        out = _eval_rows(part, beta, derivs)
        log_zs[part.head] = out[0]
        fh = float((out[0] + beta * part.margin).sum()) / n
        head_f[part.head] = fh
        f += fh
        if derivs:
            g += float((part.margin + out[1]).sum()) / n
            h += float(out[2].sum()) / n
    return _Eval(beta, f, g, h, log_zs, head_f)


def _batch_shape(head: str, logits: torch.Tensor) -> tuple[int, ...]:
    ev = EVENT_DIMS[head] + (1 if head == "rotation" else 0)
    return tuple(logits.shape[:-ev]) if logits.dim() >= ev else ()


def _prepare(logits: Any, target: Any, heads: Sequence[str] | None) -> tuple[list[_Rows], int]:
    for name, obj in (("logits", logits), ("target", target)):
        if not hasattr(obj, "keys") or not hasattr(obj, "__getitem__"):
            raise ValueError(
                f"{name} must be a mapping head -> tensor (a dict or a TensorDict), got "
                f"{type(obj).__name__}"
            )
    chosen = select_heads(logits.keys(), target.keys(), heads, purpose="fit")

    batch: dict[str, tuple[int, ...]] = {}
    for h in chosen:
        x = logits[h]
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(
                f"{h} logits must be a floating-point tensor, got "
                f"{getattr(x, 'dtype', type(x).__name__)}"
            )
        batch[h] = _batch_shape(h, x)
    if len(set(batch.values())) != 1:
        raise ValueError(
            f"heads disagree on the batch shape of the calibration set {batch}; every head's "
            f"logits must hold the same samples in the same order"
        )
    n = math.prod(next(iter(batch.values())))
    if n == 0:
        raise ValueError(
            "the calibration set is empty (0 samples); collect at least one demonstration "
            "keyframe of the target task before fitting a temperature"
        )

    parts = []
    for h in chosen:
        x = logits[h].detach()
        rows, y = flatten_head(h, x, torch.as_tensor(target[h]).detach())
        y = y.to(rows.device)
        top, arg = rows.max(dim=1)
        low = rows.amin(dim=1)
        # max/amin propagate NaN and expose +-inf, so this costs two reductions, not a mask.
        if not (bool(torch.isfinite(top).all()) and bool(torch.isfinite(low).all())):
            bad = int((~(torch.isfinite(top) & torch.isfinite(low))).nonzero()[0, 0])
            raise ValueError(
                f"{h} logits contain NaN or inf (first in categorical row {bad}, sample "
                f"{bad // SUB_DISTRIBUTIONS[h]}); check the model output, and mask classes with "
                "a large finite negative value (e.g. -1e4) rather than -inf"
            )
        small = rows.numel() <= _SMALL or rows.dtype == torch.float64
        if small:
            rows = rows.to(torch.float64)
        work = torch.float64 if small else torch.float32
        zy = rows.gather(1, y[:, None]).squeeze(1).to(torch.float64)
        parts.append(
            _Rows(
                head=h,
                rows=rows,
                work=work,
                row_max=top.to(work)[:, None],
                margin=(top.to(torch.float64) - zy).clamp(min=0.0),
                correct=arg == y,
                sub=SUB_DISTRIBUTIONS[h],
            )
        )
    return parts, n


# ---------------------------------------------------------------------------------------------
# Safeguarded Newton in beta
# ---------------------------------------------------------------------------------------------


def _solve(
    parts: Sequence[_Rows], n: int, beta0: float, rtol: float, max_iter: int
) -> tuple[_Eval, _Eval, bool, int, str]:
    """Root of ``f'(beta)``; returns ``(first eval, final eval, converged, iterations, message)``."""
    beta_min, beta_max = 1.0 / _T_BOUNDS[1], 1.0 / _T_BOUNDS[0]
    lo, hi = 0.0, math.inf  # f' < 0 at lo (or lo unknown = 0), f' > 0 at hi (or inf)
    b = beta0
    dx_old = math.inf
    # Every target is an argmax (zero margin): f'(beta) -> 0 from below as beta -> inf, so the
    # NLL decreases all the way to T -> 0 (unless the rows are constant and f' = 0).
    separable = all(not bool((p.margin > 0).any()) for p in parts)
    first: _Eval | None = None
    e: _Eval | None = None
    for it in range(1, max_iter + 1):
        e = _evaluate(parts, b, n)
        first = first or e
        g, h = e.g, e.h
        # Newton step in beta is g/h; the relative step in T = 1/beta is ~ (g/h)/beta.
        if g == 0.0 or (h > 0.0 and abs(g) <= rtol * b * h):
            return first, e, True, it, f"converged: Newton step below rtol={rtol:g} in T"
        if g < 0.0:
            lo = b
        else:
            hi = b
        if 0.0 < lo and hi < math.inf and hi - lo <= rtol * b:
            return first, e, True, it, f"converged: bracket narrower than rtol={rtol:g}"
        cand = b - g / h if h > 0.0 else math.nan
        if hi == math.inf:  # f' < 0 everywhere so far: the root lies at larger beta
            if b >= beta_max:
                return (
                    first,
                    e,
                    False,
                    it,
                    (
                        f"the NLL still decreases at T = {_T_BOUNDS[0]:g} (the lower bound): the "
                        "calibration set is (nearly) separable, every target is the argmax with a "
                        "margin; there is no finite optimum. Collect more or harder demonstrations."
                    ),
                )
            if separable:  # f' -> mean(margin) = 0 from below: no finite root, go to the bound
                nb = beta_max
            elif math.isfinite(cand) and b < cand <= b * _EXPAND:
                # Accept Newton while its steps shrink; a flat f' (near-separable data) makes
                # Newton crawl with constant steps, so then at least double.
                nb = cand if abs(cand - b) <= 0.5 * abs(dx_old) else max(cand, 2.0 * b)
            else:
                nb = b * _EXPAND
            nb = min(nb, beta_max)
        elif lo == 0.0:  # f' > 0 everywhere so far: the root lies at smaller beta
            if b <= beta_min:
                return (
                    first,
                    e,
                    False,
                    it,
                    (
                        f"the NLL still decreases at T = {_T_BOUNDS[1]:g} (the upper bound): the "
                        "targets are no more likely than average under the model; check that the "
                        "labels match the logits (wrong task or misaligned targets?)"
                    ),
                )
            if math.isfinite(cand) and b / _EXPAND <= cand < b:
                nb = cand if abs(cand - b) <= 0.5 * abs(dx_old) else min(cand, 0.5 * b)
            else:
                nb = b / _EXPAND
            nb = max(nb, beta_min)
        else:
            if math.isfinite(cand) and lo < cand < hi and abs(cand - b) <= 0.5 * abs(dx_old):
                nb = cand
            else:  # bisection; geometric while the bracket spans a wide range of scales
                nb = math.sqrt(lo * hi) if hi > 4.0 * lo else 0.5 * (lo + hi)
        dx_old = nb - b
        b = nb
    assert first is not None and e is not None
    return (
        first,
        e,
        False,
        max_iter,
        (
            f"not converged: max_iter={max_iter} reached with |f'| = {abs(e.g):.3g}; "
            "raise max_iter or check the logits"
        ),
    )


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def _confidence(parts: Sequence[_Rows], ev: Mapping[str, _Eval]) -> dict[str, tuple]:
    out = {}
    for p in parts:
        # p_max = exp(beta m - logsumexp(beta z)) = 1 / Z, so log p_max = -log Z; the
        # product over a sample's rows (rotation's 3 axes) is a sum of logs.
        log_conf = -ev[p.head].log_z[p.head].reshape(-1, p.sub).sum(dim=1)
        out[p.head] = (log_conf.exp().clamp(max=1.0), p.correct.reshape(-1, p.sub).all(dim=1))
    return out


def _eces(conf: Mapping[str, tuple], n_bins: int) -> dict[str, float]:
    from uatorchrl.metrics import expected_calibration_error

    out = {h: expected_calibration_error(c, k, n_bins) for h, (c, k) in conf.items()}
    joint_c = torch.stack([c for c, _ in conf.values()]).prod(dim=0)
    joint_k = torch.stack([k for _, k in conf.values()]).all(dim=0)
    out["joint"] = expected_calibration_error(joint_c, joint_k, n_bins)
    return out


def fit_temperature(
    logits: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    per_head: bool = False,
    *,
    heads: Sequence[str] | None = None,
    init_temperature: float = 1.0,
    rtol: float = 1e-7,
    max_iter: int = 100,
    compute_ece: bool = True,
    n_bins: int = 15,
    num_threads: int | None = 1,
) -> TemperatureFit:
    """Fit the temperature ``T`` minimising the NLL of ``logits / T`` on a calibration set.

    Args:
        logits: head name -> raw logits shaped as in :mod:`uatorchrl.heads` (any float dtype,
            e.g. a float16 translation cache; any device). A ``TensorDict`` works too.
        target: head name -> labels (translation: ``[*B, 3]`` voxel index or ``[*B]`` flat).
        per_head: ``False`` (the paper): one ``T`` shared by all heads, fitted on the summed
            loss. ``True``: one independent ``T`` per head.
        heads: the heads to fit; ``None`` = every head in ``logits`` (each needs a target).
        init_temperature: starting point of the search (``T = 1`` also gives the "before"
            figures for free).
        rtol: stop when the Newton step is below ``rtol`` relative in ``T``.
        max_iter: most loss evaluations per fitted temperature.
        compute_ece: also report the ECE before / after (cheap: from the same pass).
        n_bins: reliability bins for the ECE.
        num_threads: torch intra-op threads during the fit (restored afterwards); ``None``
            keeps the current setting. The default 1 is robust on a busy CPU: each pass runs
            ~5000 short parallel regions, and with other processes running each one waits for
            a descheduled worker. Measured for 128 x 100^3 (8 passes) on the 2-core CPU: idle,
            1 thread 1.8 s vs 2 threads 0.9 s; next to one busy process 1.8 s vs 4.3-5.5 s;
            next to two, 3.0 s vs 3.1-26 s. Pass ``None`` on an idle or many-core machine.

    Returns:
        A :class:`TemperatureFit`. The ``T`` in it is the last exactly-evaluated point.

    Raises:
        ValueError: no heads; a head in ``target`` with no logits or in ``logits`` with no
            target; unknown head; non-float logits; heads with different batch shapes; an empty
            calibration set; NaN/inf logits (naming the head); labels of the wrong shape or out
            of range; a non-positive ``init_temperature``, ``rtol`` or ``max_iter``.

    Examples:
        >>> import torch
        >>> _ = torch.manual_seed(0)  # sample() draws from the global generator
        >>> z = 3 * torch.randn(4000, 3, 12)
        >>> y = torch.distributions.Categorical(logits=z / 2.5).sample()  # drawn at T0 = 2.5
        >>> fit = fit_temperature({"rotation": z}, {"rotation": y}, compute_ece=False)
        >>> fit.converged, abs(fit.temperature - 2.5) < 0.1
        (True, True)
        >>> yg = torch.distributions.Categorical(logits=z[:, 0, :2] / 0.5).sample()  # T0 = 0.5
        >>> per = fit_temperature({"rotation": z, "gripper": z[:, 0, :2]},
        ...                       {"rotation": y, "gripper": yg}, per_head=True)
        >>> t = per.temperature
        >>> abs(t["rotation"] - 2.5) < 0.1, abs(t["gripper"] - 0.5) < 0.1, sorted(per.ece_after)
        (True, True, ['gripper', 'joint', 'rotation'])
    """
    t0 = time.perf_counter()
    for name, v in (("init_temperature", init_temperature), ("rtol", rtol)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < math.inf):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if num_threads is not None and (
        isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
    ):
        raise ValueError(f"num_threads must be None or an integer >= 1, got {num_threads!r}")
    with _threads(num_threads):
        return _fit(
            logits,
            target,
            per_head,
            heads,
            init_temperature,
            rtol,
            max_iter,
            compute_ece,
            n_bins,
            t0,
        )


@contextlib.contextmanager
def _threads(n: int | None):
    if n is None:
        yield
        return
    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def _fit(
    logits: Any,
    target: Any,
    per_head: bool,
    heads: Sequence[str] | None,
    init_temperature: float,
    rtol: float,
    max_iter: int,
    compute_ece: bool,
    n_bins: int,
    t0: float,
) -> TemperatureFit:
    parts, n = _prepare(logits, target, heads)
    beta0 = 1.0 / float(init_temperature)

    groups = [[p] for p in parts] if per_head else [parts]
    before: dict[str, _Eval] = {}
    after: dict[str, _Eval] = {}
    temps: dict[str, float] = {}
    converged, iterations, messages = True, 0, []
    for group in groups:
        first, last, ok, it, msg = _solve(group, n, beta0, rtol, max_iter)
        if beta0 != 1.0:
            first = _evaluate(group, 1.0, n, derivs=False)
        for p in group:
            before[p.head], after[p.head] = first, last
            temps[p.head] = 1.0 / last.beta
        converged &= ok
        iterations += it
        messages.append(msg if not per_head else f"{group[0].head}: {msg}")
        if not ok:
            warnings.warn(
                f"fit_temperature: {messages[-1]}",
                RuntimeWarning,
                stacklevel=4,
            )

    head_before = {p.head: before[p.head].head_f[p.head] for p in parts}
    head_after = {p.head: after[p.head].head_f[p.head] for p in parts}
    ece_before: dict[str, float] = {}
    ece_after: dict[str, float] = {}
    if compute_ece:
        ece_before = _eces(_confidence(parts, before), n_bins)
        ece_after = _eces(_confidence(parts, after), n_bins)
    return TemperatureFit(
        temperature=dict(temps) if per_head else temps[parts[0].head],
        converged=converged,
        iterations=iterations,
        nll_before=math.fsum(head_before.values()),
        nll_after=math.fsum(head_after.values()),
        ece_before=ece_before,
        ece_after=ece_after,
        n_samples=n,
        seconds=time.perf_counter() - t0,
        heads=tuple(p.head for p in parts),
        per_head=per_head,
        head_nll_before=head_before,
        head_nll_after=head_after,
        message="; ".join(messages),
    )


# ---------------------------------------------------------------------------------------------
# Collecting logits from a model
# ---------------------------------------------------------------------------------------------


@dataclass
class LogitCache:
    """Logits and labels of a calibration set, concatenated over demonstrations.

    Attributes:
        logits: head -> ``[N, ...]`` logits (on the storage device, usually CPU).
        target: head -> ``[N]`` (translation: flat voxel index) or ``[N, 3]`` (rotation) labels.

    Examples:
        >>> import torch
        >>> cache = LogitCache({"gripper": torch.zeros(3, 2)}, {"gripper": torch.tensor([0, 1, 1])})
        >>> cache.n_samples, cache.heads, cache.nbytes
        (3, ('gripper',), 48)
    """

    logits: dict[str, torch.Tensor]
    target: dict[str, torch.Tensor]

    @property
    def heads(self) -> tuple[str, ...]:
        """The cached heads, in :data:`~uatorchrl.heads.HEADS` order."""
        return tuple(h for h in HEADS if h in self.logits)

    @property
    def n_samples(self) -> int:
        """Number of cached samples."""
        return int(next(iter(self.logits.values())).shape[0]) if self.logits else 0

    @property
    def nbytes(self) -> int:
        """Bytes held by the cached logits and labels."""
        tensors = list(self.logits.values()) + list(self.target.values())
        return sum(t.numel() * t.element_size() for t in tensors)

    def fit(self, per_head: bool = False, **kwargs: Any) -> TemperatureFit:
        """:func:`fit_temperature` on the cached logits."""
        return fit_temperature(self.logits, self.target, per_head=per_head, **kwargs)


def _model_device(model: torch.nn.Module) -> torch.device:
    for t in list(model.parameters()) + list(model.buffers()):
        return t.device
    return torch.device("cpu")


def _lookup(td: Any, src: Any, key: tuple[str, str], what: str) -> torch.Tensor:
    for candidate in (td, src):
        if candidate is not None and key in candidate.keys(include_nested=True):
            return candidate.get(key)
    raise KeyError(f"{key!r} is missing: {what}")


def collect_logits(
    model: torch.nn.Module,
    demos: Iterable[Any],
    heads: Sequence[str] = HEADS,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    translation_dtype: torch.dtype | None = None,
    storage_device: torch.device | str = "cpu",
) -> LogitCache:
    """Run ``model`` over calibration demonstrations and cache its logits and the labels.

    The model runs under ``torch.no_grad()``, in ``eval()`` mode (dropout off; its previous
    mode is restored afterwards) and with
    ``tensordict.nn.set_interaction_type(InteractionType.DETERMINISTIC)`` (torchrl's
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` is the same object).

    Args:
        model: a TensorDict module writing ``("logits", head)`` for every head.
        demos: TensorDicts (batched ``[B]`` or unbatched) holding the model's inputs and
            ``("target", head)`` labels; a label may also be written by the model.
        heads: the heads to cache.
        device: where the model runs (default: the device of its first parameter, else CPU).
        dtype: float dtype of the cached logits.
        translation_dtype: dtype for the (large) translation logits, e.g. ``torch.float16`` to
            halve the cache; default ``dtype``. :func:`fit_temperature` upcasts per block.
        storage_device: where the cache lives.

    Returns:
        A :class:`LogitCache` (translation labels stored as flat voxel indices).

    Raises:
        KeyError: the model output lacks ``("logits", head)`` or no ``("target", head)`` is
            found (the message names the key and what must provide it).
        ValueError: no demos, inconsistent shapes, or logits that overflow ``translation_dtype``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> model = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["obs"], out_keys=[("logits", "gripper")])
        >>> demos = [TensorDict(obs=torch.randn(5, 4), target=TensorDict(gripper=torch.zeros(5, dtype=torch.long), batch_size=[5]), batch_size=[5]) for _ in range(2)]
        >>> cache = collect_logits(model, demos, heads=["gripper"])
        >>> cache.logits["gripper"].shape, cache.target["gripper"].shape
        (torch.Size([10, 2]), torch.Size([10]))
    """
    from tensordict.nn import InteractionType, set_interaction_type

    if isinstance(heads, str):
        heads = [heads]
    heads = list(dict.fromkeys(heads))
    for h in heads:
        check_head(h)
    if not heads:
        raise ValueError(f"heads is empty; pass at least one of {HEADS}")
    run_device = torch.device(device) if device is not None else _model_device(model)
    store = torch.device(storage_device)
    out_logits: dict[str, list[torch.Tensor]] = {h: [] for h in heads}
    out_target: dict[str, list[torch.Tensor]] = {h: [] for h in heads}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
            for i, td in enumerate(demos):
                if not hasattr(td, "batch_size"):
                    raise ValueError(
                        f"demo {i} is a {type(td).__name__}; demos must be TensorDicts"
                    )
                inp = td.to(run_device)
                if inp is td:  # the model writes its outputs in place: keep the demos clean
                    inp = td.clone(recurse=False)
                out = model(inp)
                out = inp if out is None else out
                for h in heads:
                    lk, tk = (LOGITS_KEY, h), (TARGET_KEY, h)
                    z = _lookup(
                        out,
                        None,
                        lk,
                        f"the model must write the raw logits of head {h!r} under {lk!r} "
                        f"(demo {i}); or drop {h!r} from heads",
                    )
                    y = _lookup(
                        out,
                        td,
                        tk,
                        f"each demo (or the model) must provide the labels of head {h!r} under "
                        f"{tk!r} (demo {i}); or drop {h!r} from heads",
                    )
                    z, y = _flatten_batch(h, z, y, i)
                    want = (translation_dtype or dtype) if h == "translation" else dtype
                    zc = z.to(device=store, dtype=want)
                    overflow = want in (torch.float16, torch.bfloat16) and (
                        bool(torch.isfinite(z).all()) and not bool(torch.isfinite(zc).all())
                    )
                    if overflow:
                        raise ValueError(
                            f"{h} logits of demo {i} overflow {want} (|z| up to "
                            f"{float(z.abs().max()):.3g}); cache them as torch.float32 or "
                            "torch.bfloat16"
                        )
                    out_logits[h].append(zc)
                    out_target[h].append(y.to(store))
    finally:
        model.train(was_training)
    if not out_logits[heads[0]]:
        raise ValueError("demos is empty; pass at least one calibration TensorDict")
    cache_logits, cache_target = {}, {}
    for h in heads:
        shapes = {tuple(t.shape[1:]) for t in out_logits[h]}
        if len(shapes) != 1:
            raise ValueError(f"{h} logits change shape across demos: {sorted(shapes)}")
        cache_logits[h] = torch.cat(out_logits[h])
        cache_target[h] = torch.cat(out_target[h])
    return LogitCache(cache_logits, cache_target)


def _flatten_batch(
    head: str, z: torch.Tensor, y: torch.Tensor, i: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Leading batch dims -> one sample dim (unbatched -> 1); translation labels -> flat."""
    if not isinstance(z, torch.Tensor):
        raise ValueError(f"{head} logits of demo {i} must be a tensor, got {type(z).__name__}")
    ev = EVENT_DIMS[head] + (1 if head == "rotation" else 0)
    if z.dim() < ev:
        raise ValueError(f"{head} logits of demo {i} have too few dims: {tuple(z.shape)}")
    batch = tuple(z.shape[:-ev])
    y = torch.as_tensor(y)
    flat_z = z.reshape(-1, *z.shape[-ev:])
    nb = flat_z.shape[0]
    if head == "translation":
        grid = tuple(z.shape[-3:])
        if tuple(y.shape) == batch + (3,):
            _, _ = flatten_head(head, z, y)  # range check with the library's message
            y = flat_translation_index(y, grid)
        elif tuple(y.shape) != batch:
            raise ValueError(
                f"translation target of demo {i} must be shaped {batch + (3,)} or {batch} for "
                f"logits {tuple(z.shape)}, got {tuple(y.shape)}"
            )
        return flat_z, y.reshape(nb).long()
    tail = (3,) if head == "rotation" else ()
    if tuple(y.shape) != batch + tail:
        raise ValueError(
            f"{head} target of demo {i} must be shaped {batch + tail} for logits "
            f"{tuple(z.shape)}, got {tuple(y.shape)}"
        )
    return flat_z, y.reshape(nb, *tail).long()
