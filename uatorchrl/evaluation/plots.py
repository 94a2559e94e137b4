"""Figure-2-style bar chart: success per task and strategy with standard-error bars.

Examples:
    >>> import os, tempfile
    >>> table = {"PickCube-v1": {"greedy": (0.4, 0.07), "ua-calibrated": (0.5, 0.07)}}
    >>> path = plot_success_bars(table, os.path.join(tempfile.mkdtemp(), "fig.png"))
    >>> path.stat().st_size > 0
    True
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from uatorchrl.strategies import base_strategy

__all__ = ["plot_success_bars"]

_COLOURS = {"greedy": "#7f7f7f", "ua-uncalibrated": "#1f77b4", "ua-calibrated": "#d62728"}
# for strategies without a colour of their own (tab10 less the three above)
_SPARE = ("#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#bcbd22", "#17becf")


def _bar_styles(strategies: Sequence[str]) -> dict[str, dict[str, str | None]]:
    """A distinct ``color`` / ``hatch`` per strategy: ``<s>+abstain`` takes ``<s>``'s colour,
    hatched (it is ``<s>`` with a help request); any other strategy the next spare colour.

    Examples:
        >>> st = _bar_styles(["greedy", "ua-calibrated", "ua-calibrated+abstain", "released"])
        >>> st["ua-calibrated+abstain"], st["released"]["color"]
        ({'color': '#d62728', 'hatch': '//'}, '#2ca02c')
    """
    spare = itertools.cycle(_SPARE)
    colour_of: dict[str, str] = {}
    styles: dict[str, dict[str, str | None]] = {}
    for s in strategies:
        base = base_strategy(s)
        if base not in colour_of:
            colour_of[base] = _COLOURS.get(base) or next(spare)
        styles[s] = {"color": colour_of[base], "hatch": "//" if s != base else None}
    return styles


def plot_success_bars(
    table: Mapping[str, Mapping[str, tuple[float, float]]],
    path: str | os.PathLike,
    *,
    strategies: Sequence[str] | None = None,
    title: str = "Success rate per task (± 1 standard error)",
    footnote: str = "",
) -> Path:
    """Grouped bars of success (in %) per task, one bar per strategy, with SE error bars.

    Args:
        table: task -> strategy -> ``(success, standard_error)`` as fractions; a row named
            ``"average"`` is drawn last, set apart.
        path: the PNG to write (parents created).
        strategies: bar order (default: the order of the first row).
        title: the figure title.
        footnote: small text under the axes (e.g. machine and episode counts).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    tasks = [t for t in table if t != "average"] + (["average"] if "average" in table else [])
    if not tasks:
        raise ValueError("table is empty")
    strategies = list(strategies or next(iter(table.values())).keys())
    width = 0.8 / len(strategies)
    x = np.arange(len(tasks), dtype=float)
    if "average" in table:
        x[-1] += 0.5
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(tasks) + 2), 4.2))
    styles = _bar_styles(strategies)
    for i, s in enumerate(strategies):
        vals = [100 * table[t].get(s, (np.nan, np.nan))[0] for t in tasks]
        errs = [100 * table[t].get(s, (np.nan, np.nan))[1] for t in tasks]
        ax.bar(
            x + (i - (len(strategies) - 1) / 2) * width,
            vals,
            width,
            yerr=errs,
            capsize=3,
            label=s,
            color=styles[s]["color"],
            hatch=styles[s]["hatch"],
            edgecolor="white" if styles[s]["hatch"] else None,
        )
    ax.set_xticks(x)
    ax.set_xticklabels([t.removesuffix("-v1") for t in tasks], rotation=25, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 118)  # headroom for the legend above the 100 % line
    ax.set_yticks(range(0, 101, 20))
    ax.set_title(title)
    ax.legend(frameon=False, ncol=len(strategies), loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    if footnote:
        fig.text(0.01, 0.01, footnote, fontsize=7, color="#555555")
    fig.tight_layout(rect=(0, 0.04 if footnote else 0, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
