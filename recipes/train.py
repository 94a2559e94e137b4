"""Train the PerAct-style voxel actor by behaviour cloning on expert keyframe demos (resumable).

Loads the keyframes of every ``--tasks`` task from ``--demos/<task>/<split>/``, holds out a
fraction of the episodes (by episode seed) for validation, and trains a
:class:`~uatorchrl.modules.actor.VoxelActor` with PerAct's loss (sum of the heads'
cross-entropies) and SE(3) augmentation. Scalars go to a torchrl ``CSVLogger`` under
``<out>/logs/scalars/``; ``<out>/checkpoint.pt`` (model, optimizer, step, config, instruction
encoder vocabulary, RNG states, logger state) is written atomically every
``--checkpoint-every`` steps and at the end. ``--resume`` continues from it. At the end the
actor alone (float32 weights, config, vocabulary, tasks, metadata: data, steps, wall time, last
validation metrics) is exported to ``<out>/policy.pt`` (:func:`uatorchrl.checkpoint.export_policy`),
the file ``recipes/calibrate.py`` and ``recipes/evaluate.py`` read.

Examples:
    python recipes/train.py --tasks PickCube-v1 --steps 2000 --out runs/pick
    python recipes/train.py --tasks PickCube-v1 --steps 4000 --out runs/pick --resume
    python recipes/train.py --tasks all --config peract --bf16 --device cuda --out runs/all
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import LazyStackedTensorDict

from uatorchrl.checkpoint import CheckpointError, atomic_save, export_policy, read_checkpoint
from uatorchrl.data.demos import load_demos
from uatorchrl.machine import machine_summary
from uatorchrl.modules import VoxelActor, VoxelActorConfig, Voxelizer
from uatorchrl.modules.instruction import WordEmbeddingEncoder
from uatorchrl.training import bc_loss, head_metrics, instructions_of, prepare_batch

CHECKPOINT = "checkpoint.pt"
POLICY = "policy.pt"
CHECKPOINT_FORMAT = 1
OVERRIDES = (
    "voxels",
    "patch",
    "feat_dim",
    "n_latents",
    "latent_dim",
    "depth",
    "heads",
    "head_hidden",
    "lang_dim",
    "decoder",
)
"""Config fields settable from the command line (``--feat-dim`` etc.)."""


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of the recipe."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", default="data/demos", help="demo root directory")
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1"], help='task names, or "all"')
    p.add_argument("--split", default="train")
    p.add_argument("--config", default="cpu", choices=VoxelActorConfig.NAMES)
    p.add_argument("--steps", type=int, default=1000, help="total optimisation steps")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine"),
        default="constant",
        help="cosine: linear warm-up, then cosine decay to 0 at --steps (a resume with a "
        "different --steps re-times the decay from the current step on)",
    )
    p.add_argument("--warmup", type=int, default=0, help="linear warm-up steps (cosine only)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="episodes held out per task")
    p.add_argument("--val-every", type=int, default=100, help="validate every N steps")
    p.add_argument("--log-every", type=int, default=10, help="log training scalars every N steps")
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--out", default="runs/default", help="run directory")
    p.add_argument("--resume", action="store_true", help=f"continue from <out>/{CHECKPOINT}")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the forward pass")
    p.add_argument("--no-augment", action="store_true", help="disable the SE(3) augmentation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument(
        "--logger",
        choices=("csv", "tensorboard"),
        default="csv",
        help="torchrl logger (csv feeds learning_curve.png; tensorboard needs the package)",
    )
    p.add_argument(
        "--plot-only", action="store_true", help="only (re)draw <out>/learning_curve.png"
    )
    for name in OVERRIDES:
        kind = str if name == "decoder" else int
        p.add_argument(
            f"--{name.replace('_', '-')}", type=kind, default=None, help="config override"
        )
    return p


def make_config(args: argparse.Namespace) -> VoxelActorConfig:
    """The actor config: the named ``--config`` with the command-line overrides applied."""
    over = {k: getattr(args, k) for k in OVERRIDES if getattr(args, k, None) is not None}
    return VoxelActorConfig.named(args.config, **over)


def resolve_tasks(tasks: list[str]) -> list[str]:
    """``["all"]`` -> every keyframe task; otherwise the names as given."""
    if tasks == ["all"]:
        from uatorchrl.envs.tasks import task_names  # noqa: PLC0415

        return list(task_names())
    return list(tasks)


def split_episodes(
    seeds_per_task: dict[str, list[int]], fraction: float, seed: int
) -> dict[str, list[int]]:
    """Held-out episode seeds per task: ``round(fraction * n)`` episodes, at least one where
    ``fraction > 0`` and the task has two or more episodes, never all of them."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for task, seeds in sorted(seeds_per_task.items()):
        seeds = sorted(seeds)
        n = len(seeds)
        k = int(round(fraction * n))
        if fraction > 0 and n >= 2:
            k = max(k, 1)
        k = min(k, n - 1) if n else 0
        perm = torch.randperm(n, generator=g).tolist()
        out[task] = sorted(seeds[i] for i in perm[:k])
    return out


def load_keyframes(args: argparse.Namespace, tasks: list[str]):
    """(train keyframes, val keyframes, held-out seeds, instructions) over all tasks."""
    per_task = {t: load_demos(args.demos, t, args.split) for t in tasks}
    seeds = {
        t: sorted({int(s) for s in d["episode_seed"].flatten().tolist()})
        for t, d in per_task.items()
    }
    held = split_episodes(seeds, args.val_fraction, args.seed)
    train, val = [], []
    for t, d in per_task.items():
        ep = d["episode_seed"].flatten().tolist()
        for i, s in enumerate(ep):
            (val if int(s) in held[t] else train).append(d[i])
    if not train:
        raise ValueError(f"no training keyframes in {args.demos} for tasks {tasks}")
    stack = LazyStackedTensorDict.lazy_stack
    instructions = sorted({s for d in per_task.values() for s in instructions_of(d)})
    return stack(train, 0), (stack(val, 0) if val else None), held, instructions


def load_checkpoint(path: Path, config: VoxelActorConfig, tasks: list[str]) -> dict[str, Any]:
    """Read and check a checkpoint.

    Raises:
        CheckpointError: the file is unreadable / not a checkpoint, or its config or tasks
            differ from this run's (the differing fields are named).
    """
    ckpt = read_checkpoint(path)  # unreadable / not an actor checkpoint: CheckpointError
    need = ("format", "model", "optimizer", "step", "config", "encoder", "rng")
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in need):
        got = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(
            f"{path} is not a training checkpoint (expected keys {need}, got {got})"
        )
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} has checkpoint format {ckpt['format']}, expected {CHECKPOINT_FORMAT}"
        )
    now = dataclasses.asdict(config)
    diff = {k: (ckpt["config"].get(k), v) for k, v in now.items() if ckpt["config"].get(k) != v}
    if diff:
        text = ", ".join(f"{k}: checkpoint {a!r}, now {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(
            f"config differs from the checkpoint's ({path}): {text}; resume with the same "
            "--config / overrides or use another --out"
        )
    if sorted(ckpt.get("tasks", tasks)) != sorted(tasks):
        raise CheckpointError(
            f"tasks differ from the checkpoint's ({path}): checkpoint {ckpt.get('tasks')}, now {tasks}"
        )
    return ckpt


def make_logger(kind: str, out: Path):
    """A torchrl logger writing under ``<out>/logs``: ``"csv"`` (``logs/scalars/<name>.csv``,
    what :func:`read_scalars` and the learning curve read) or ``"tensorboard"``."""
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger  # noqa: PLC0415

        return CSVLogger(exp_name="logs", log_dir=str(out))
    import importlib.util  # noqa: PLC0415

    if importlib.util.find_spec("tensorboard") is None:
        raise ValueError(
            "--logger tensorboard needs the tensorboard package: pip install tensorboard==2.20.0 "
            "(or use the default --logger csv)"
        )
    from torchrl.record.loggers.tensorboard import TensorboardLogger  # noqa: PLC0415

    return TensorboardLogger(exp_name="logs", log_dir=str(out / "tensorboard"))


def read_scalars(out: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """The run's logged scalars, ``{"train/loss": [(step, value), ...], ...}``, one value per
    step (a resumed run may have logged a step twice; the later value wins)."""
    root = Path(out) / "logs" / "scalars"
    series: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(root.glob("*/*.csv")):
        by_step: dict[int, float] = {}
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) == 2:
                by_step[int(float(parts[0]))] = float(parts[1])
        series[f"{path.parent.name}/{path.stem}"] = sorted(by_step.items())
    return series


def plot_learning_curve(out: str | os.PathLike, title: str = "") -> Path:
    """``<out>/learning_curve.png``: training and held-out loss, held-out translation error (cm)
    and per-head accuracies against the step."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    s = read_scalars(out)
    if not title:
        meta = {}
        policy = Path(out) / POLICY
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
    axes[0].legend(frameon=False)
    if "val/translation_error_cm" in s:
        axes[1].plot(*zip(*s["val/translation_error_cm"]), "o-", color="#2ca02c")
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
    axes[2].legend(frameon=False, fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(out) / "learning_curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def learning_rate(step: int, args: argparse.Namespace) -> float:
    """The learning rate of optimisation step ``step + 1`` (0-based ``step`` done so far).

    Stateless (a function of the step), so a resumed run continues the same schedule.

    Examples:
        >>> a = argparse.Namespace(lr=1.0, lr_schedule="cosine", warmup=10, steps=110)
        >>> learning_rate(0, a), learning_rate(9, a), round(learning_rate(60, a), 3)
        (0.1, 1.0, 0.5)
    """
    if args.lr_schedule == "constant":
        return args.lr
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    span = max(args.steps - args.warmup, 1)
    t = min(max(step - args.warmup, 0) / span, 1.0)
    return args.lr * 0.5 * (1.0 + math.cos(math.pi * t))


def _batches(td, size: int):
    for i in range(0, td.batch_size[0], size):
        yield td[i : i + size]


@torch.no_grad()
def validate(actor, val, voxelizer, cfg, args) -> dict[str, float]:
    """Mean held-out loss and :func:`~uatorchrl.training.head_metrics` (weighted by batch size)."""
    actor.eval()
    sums: dict[str, float] = {}
    n = 0
    for kb in _batches(val, args.batch):
        td, labels = prepare_batch(kb, voxelizer, cfg, augment=False, device=args.device)
        with torch.autocast(torch.device(args.device).type, torch.bfloat16, enabled=args.bf16):
            out = actor(td)
        loss, _ = bc_loss(out, labels)
        m = head_metrics(out, labels, td["observation", "scene_bounds"], cfg.voxels)
        m["loss"] = loss.item()
        b = kb.batch_size[0]
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v * b
        n += b
    actor.train()
    return {k: v / n for k, v in sums.items()}


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Run (or resume) a training run described by the parsed ``args``.

    Returns:
        ``{"step", "checkpoint", "val"}``: the final step, the checkpoint path and the last
        validation metrics (empty without held-out episodes).

    Raises:
        CheckpointError: ``--resume`` with a corrupt or mismatched checkpoint.
        FileExistsError: a checkpoint exists in ``--out`` and ``--resume`` was not given.
    """
    from tqdm import tqdm  # noqa: PLC0415

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    ckpt_path = out / CHECKPOINT
    cfg = make_config(args)
    tasks = resolve_tasks(args.tasks)
    ckpt = None
    if ckpt_path.exists():
        if not args.resume:
            raise FileExistsError(
                f"{ckpt_path} exists; pass --resume to continue it or choose another --out"
            )
        ckpt = load_checkpoint(ckpt_path, cfg, tasks)
    out.mkdir(parents=True, exist_ok=True)

    train_kf, val_kf, held, instructions = load_keyframes(args, tasks)
    if ckpt is not None:
        enc_state = ckpt["encoder"]
    else:
        enc_state = {
            "dim": cfg.lang_dim,
            "max_tokens": cfg.max_tokens,
            "n_hash": 64,
            "vocabulary": list(WordEmbeddingEncoder(extra_vocabulary=instructions).vocabulary),
        }
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    encoder = WordEmbeddingEncoder(
        dim=enc_state["dim"],
        max_tokens=enc_state["max_tokens"],
        n_hash=enc_state["n_hash"],
        vocabulary=enc_state["vocabulary"],
    )
    actor = VoxelActor(cfg, encoder=encoder).to(args.device)
    opt = torch.optim.Adam(actor.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    gen = torch.Generator().manual_seed(args.seed)
    logger = make_logger(args.logger, out)
    step = 0
    wall = 0.0  # training seconds summed over resumed segments
    if ckpt is not None:
        try:
            actor.load_state_dict(ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{ckpt_path} does not fit this model: {exc}") from exc
        step = int(ckpt["step"])
        wall = float(ckpt.get("wall_seconds", 0.0))
        gen.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        random.setstate(ckpt["rng"]["python"])
        if "logger" in ckpt:
            if ckpt.get("logger_type", "csv") == args.logger:
                logger.load_state_dict(ckpt["logger"])
        if ckpt.get("held_out") != held:
            print(
                f"warning: held-out episodes differ from the checkpoint's "
                f"({ckpt.get('held_out')} vs {held}); the demos changed?",
                file=sys.stderr,
            )

    def save() -> None:
        atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "model": actor.state_dict(),
                "optimizer": opt.state_dict(),
                "step": step,
                "wall_seconds": wall + time.perf_counter() - t_start,
                "config": dataclasses.asdict(cfg),
                "encoder": enc_state,
                "tasks": tasks,
                "held_out": held,
                "args": {k: v for k, v in vars(args).items() if k != "resume"},
                "rng": {
                    "generator": gen.get_state(),
                    "torch": torch.get_rng_state(),
                    "python": random.getstate(),
                },
                "logger": logger.state_dict(),
                "logger_type": args.logger,
            },
            ckpt_path,
        )

    t_start = time.perf_counter()
    voxelizer = Voxelizer(cfg.voxels).to(args.device)
    n_train = train_kf.batch_size[0]
    dev_type = torch.device(args.device).type
    val_metrics: dict[str, float] = {}
    bar = tqdm(total=args.steps, initial=step, disable=args.no_progress, desc="train")
    actor.train()
    while step < args.steps:
        idx = torch.randint(n_train, (args.batch,), generator=gen)
        td, labels = prepare_batch(
            train_kf[idx],
            voxelizer,
            cfg,
            augment=not args.no_augment,
            generator=gen,
            device=args.device,
        )
        with torch.autocast(dev_type, torch.bfloat16, enabled=args.bf16):
            outputs = actor(td)
        loss, parts = bc_loss(outputs, labels)
        lr = learning_rate(step, args)
        for group in opt.param_groups:
            group["lr"] = lr
        if not math.isfinite(loss.item()):
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {step + 1}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        if step % args.log_every == 0 or step == args.steps:
            logger.log_scalar("train/loss", loss.item(), step)
            logger.log_scalar("train/lr", lr, step)
            for head, v in parts.items():
                logger.log_scalar(f"train/loss_{head}", v.item(), step)
        if val_kf is not None and (step % args.val_every == 0 or step == args.steps):
            val_metrics = validate(actor, val_kf, voxelizer, cfg, args)
            for k, v in val_metrics.items():
                logger.log_scalar(f"val/{k}", v, step)
        if step % args.checkpoint_every == 0 or step == args.steps:
            save()
    bar.close()
    if ckpt is not None and step == int(ckpt["step"]):
        save()
    policy_path = export_policy(
        actor,
        out / POLICY,
        tasks=tasks,
        metadata={
            "steps": step,
            "batch": args.batch,
            "lr": args.lr,
            "lr_schedule": args.lr_schedule,
            "warmup": args.warmup,
            "bf16": args.bf16,
            "augment": not args.no_augment,
            "demos": str(args.demos),
            "split": args.split,
            "train_keyframes": int(n_train),
            "val_keyframes": int(val_kf.batch_size[0]) if val_kf is not None else 0,
            "held_out_seeds": held,
            "wall_seconds": round(wall + time.perf_counter() - t_start, 1),
            "device": str(args.device),
            "threads": torch.get_num_threads(),
            "machine": machine_summary(),
            "val": val_metrics,
        },
    )
    return {"step": step, "checkpoint": ckpt_path, "policy": policy_path, "val": val_metrics}


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    args = build_parser().parse_args(argv)
    if args.plot_only:
        print(plot_learning_curve(args.out))
        return 0
    try:
        result = train(args)
    except (CheckpointError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"step {result['step']}; checkpoint {result['checkpoint']}; val {result['val']}")
    print(f"learning curve: {plot_learning_curve(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
