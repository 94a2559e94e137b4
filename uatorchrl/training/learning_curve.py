r"""A training run's logged scalars and its learning curve (``<out>/learning_curve.png``).

Reads what the CSV logger (:func:`uatorchrl.loggers.make_logger`) wrote under
``<out>/logs/scalars/`` during :func:`uatorchrl.training.trainer.train`.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> out = Path(tempfile.mkdtemp())
    >>> (out / "logs/scalars/train").mkdir(parents=True)
    >>> _ = (out / "logs/scalars/train/loss.csv").write_text("1,5.0\n2,4.0\n")
    >>> read_scalars(out)["train/loss"]
    [(1, 5.0), (2, 4.0)]
    >>> plot_learning_curve(out).name
    'learning_curve.png'
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from uatorchrl.checkpoint import RUN_POLICY

__all__ = ["plot_learning_curve", "read_scalars"]


def read_scalars(out: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """The run's logged scalars, ``{"train/loss": [(step, value), ...], ...}`` (per-task ones as
    ``"val_task/<task>/<metric>"``), one value per step (a resumed run may have logged a step
    twice; the later value wins)."""
    root = Path(out) / "logs" / "scalars"
    series: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(root.rglob("*.csv")):
        by_step: dict[int, float] = {}
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) == 2:
                by_step[int(float(parts[0]))] = float(parts[1])
        series[path.relative_to(root).with_suffix("").as_posix()] = sorted(by_step.items())
    return series


def plot_learning_curve(out: str | os.PathLike, title: str = "") -> Path:
    """``<out>/learning_curve.png``: training and held-out loss, held-out translation error (cm)
    and per-head accuracies against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = read_scalars(out)
    if not title:
        meta = {}
        policy = Path(out) / RUN_POLICY
        if policy.is_file():
            meta = torch.load(policy, map_location="cpu", weights_only=False).get("metadata", {})
        title = f"{Path(out).name}: {meta.get('steps', '?')} steps, batch {meta.get('batch', '?')}"
        if meta.get("machine"):
            title += f"; trained on {meta['machine']}"
        if meta.get("wall_seconds"):
            title += f", {meta['wall_seconds'] / 60:.0f} min"
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    if "train/loss" in s:
        steps, vals = zip(*s["train/loss"])
        k = max(1, len(vals) // 100)  # a running mean over ~1 % of the run
        smooth = [
            sum(vals[max(0, i - k) : i + 1]) / len(vals[max(0, i - k) : i + 1])
            for i in range(len(vals))
        ]
        axes[0].plot(steps, vals, color="#bbbbbb", lw=0.6, label="train (per step)")
        axes[0].plot(steps, smooth, color="#1f77b4", label="train (running mean)")
    if "val/loss" in s:
        axes[0].plot(*zip(*s["val/loss"]), "o-", color="#d62728", label="held-out")
    axes[0].set(xlabel="step", ylabel="loss (sum of head CEs)", title="loss")
    if "val/translation_error_cm" in s:
        axes[1].plot(*zip(*s["val/translation_error_cm"]), "o-", color="#2ca02c", label="all tasks")
    per_task = sorted(
        k for k in s if k.startswith("val_task/") and k.endswith("/translation_error_cm")
    )
    for key in per_task:  # thin, so that a task the mean hides shows
        axes[1].plot(*zip(*s[key]), ".-", lw=0.7, ms=3, label=key.split("/")[1].replace("-v1", ""))
    axes[1].set(xlabel="step", ylabel="cm", title="held-out translation error")
    for key, label in [
        ("val/translation_acc", "translation (exact voxel)"),
        ("val/rotation_axis_acc", "rotation (per axis)"),
        ("val/gripper_acc", "gripper"),
        ("val/collision_acc", "collision"),
    ]:
        if key in s:
            axes[2].plot(*zip(*s[key]), "o-", label=label, ms=3)
    axes[2].set(xlabel="step", ylabel="accuracy", title="held-out accuracy", ylim=(0, 1.02))
    legends = ({}, {"fontsize": 6, "ncol": 2}, {"fontsize": 8})
    for ax, kw in zip(axes, legends):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a run without held-out episodes has no curves
            ax.legend(frameon=False, **kw)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(out) / "learning_curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
