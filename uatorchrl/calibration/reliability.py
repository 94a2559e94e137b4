"""Reliability diagrams (before / after temperature scaling), written headless to PNG.

Uses :class:`matplotlib.figure.Figure` with the Agg canvas directly, so it never touches
pyplot's global state or the user's backend choice.

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from uatorchrl.metrics import calibration_bins
    >>> stats = calibration_bins(torch.tensor([0.3, 0.9, 0.95]), torch.tensor([False, True, True]), n_bins=10)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     out = plot_reliability_diagram(stats, None, Path(d) / "diagram.png", title="open_drawer")
    ...     out.read_bytes()[:4]
    b'\\x89PNG'
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from uatorchrl.metrics import BinStats

__all__ = ["plot_reliability_diagram"]

_BAR = "#3b75af"
_GAP = "#d62728"


def plot_reliability_diagram(
    before: BinStats,
    after: BinStats | None,
    path: str | os.PathLike,
    title: str,
    labels: Sequence[str] = ("uncalibrated", "calibrated"),
) -> Path:
    """Draw one reliability diagram per :class:`BinStats` side by side and save it as a PNG.

    Each panel shows the per-bin accuracy as bars, the diagonal of perfect calibration, the gap
    between accuracy and mean confidence shaded red, and below it the share of samples per bin
    (with the count written on each non-empty bin). The panel title carries the ECE.

    Args:
        before: bins of the uncalibrated model.
        after: bins after calibration, or ``None`` for a single panel.
        path: where to write the PNG; parent directories are created.
        title: figure title (e.g. the task name).
        labels: panel names for ``before`` and ``after``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: ``labels`` shorter than the number of panels.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> from uatorchrl.metrics import calibration_bins
        >>> conf, ok = torch.tensor([0.55, 0.95, 0.97]), torch.tensor([True, False, True])
        >>> raw, cal = calibration_bins(conf, ok, n_bins=10), calibration_bins(conf * 0.7, ok, n_bins=10)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_reliability_diagram(raw, cal, Path(d) / "sub" / "task.png", title="task")
        ...     out.name, out.stat().st_size > 0
        ('task.png', True)
    """
    # Imported here so that importing the metrics never pays for matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [before] if after is None else [before, after]
    labels = list(labels)
    if len(labels) < len(panels):
        raise ValueError(
            f"labels must name each of the {len(panels)} panel(s), got {labels!r}; "
            "pass e.g. labels=('uncalibrated', 'calibrated')"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    fig = Figure(figsize=(5.0 * len(panels), 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, len(panels), height_ratios=(3.0, 1.0))
    for col, (stats, label) in enumerate(zip(panels, labels[: len(panels)], strict=True)):
        ax = fig.add_subplot(grid[0, col])
        hist = fig.add_subplot(grid[1, col], sharex=ax)
        _draw_panel(ax, hist, stats, label, first=col == 0)
    fig.suptitle(title, fontsize=14, fontweight="bold")
    fig.savefig(path, format="png", dpi=120)
    return path


def _draw_panel(ax, hist, stats: BinStats, label: str, *, first: bool) -> None:
    edges = stats.edges.double().cpu().numpy()
    count = stats.count.cpu().numpy()
    acc = stats.accuracy.double().cpu().numpy()
    conf = stats.mean_confidence.double().cpu().numpy()
    left, width = edges[:-1], edges[1:] - edges[:-1]
    full = count > 0  # empty bins carry no evidence: draw nothing there

    ax.bar(
        left[full],
        acc[full],
        width=width[full],
        align="edge",
        color=_BAR,
        edgecolor="white",
        linewidth=0.8,
        label="accuracy",
    )
    # Gap: from the bin's accuracy to its mean confidence (the quantity ECE weights).
    lo = acc[full].clip(max=conf[full])
    ax.bar(
        left[full],
        abs(conf[full] - acc[full]),
        bottom=lo,
        width=width[full],
        align="edge",
        color=_GAP,
        alpha=0.3,
        edgecolor=_GAP,
        hatch="//",
        linewidth=0.8,
        label="gap to mean confidence",
    )
    ax.plot([0, 1], [0, 1], linestyle="--", color="0.3", linewidth=1.2, label="perfect calibration")
    ax.plot(conf[full], acc[full], "o", color="black", markersize=3, label="(mean conf., accuracy)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("accuracy" if first else "")
    ax.set_title(f"{label}: ECE = {stats.ece:.3f}, MCE = {stats.mce:.3f}", fontsize=11)
    ax.tick_params(labelbottom=False)
    ax.grid(alpha=0.25)
    if first:
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    share = count / max(stats.n, 1)
    hist.bar(left, share, width=width, align="edge", color="0.55", edgecolor="white", linewidth=0.8)
    for x, w, s, c in zip(left, width, share, count, strict=True):
        if c > 0:
            hist.annotate(
                str(int(c)),
                (x + w / 2, s),
                xytext=(0, 2),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=7,
            )
    hist.set_ylim(0, max(float(share.max()) * 1.3, 0.05))
    hist.set_xlabel("confidence")
    hist.set_ylabel("share of samples" if first else "")
    hist.set_title(f"n = {stats.n}", fontsize=9, loc="right")
    hist.grid(alpha=0.25)
