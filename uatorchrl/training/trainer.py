"""Train the PerAct-style voxel actor by behaviour cloning on expert keyframes (resumable).

:func:`train` loads the keyframes of every task of a :class:`~uatorchrl.config.TrainConfig`
from ``<demos>/<task>/<split>/``, holds out a fraction of the episodes (by episode seed) for
validation, and trains a :class:`~uatorchrl.modules.actor.VoxelActor` with PerAct's loss (the sum
of the heads' cross-entropies, :func:`~uatorchrl.training.bc_loss`) and SE(3) augmentation.
Scalars go to a torchrl logger (:func:`uatorchrl.loggers.make_logger`) under ``<out>/logs``;
``<out>/checkpoint.pt`` (model, optimizer, step, configs, vocabulary, RNG states, logger state)
is written atomically every ``checkpoint_every`` steps and at the end, and ``resume=true``
continues from it exactly (3 + 2 steps give the same weights as 5); a finished cosine run
resumed with more ``steps`` is extended by a warm restart (a new warm-up and cosine cycle,
:func:`~uatorchrl.training.lr_cycle_rate`). At the end the actor alone
is exported to ``<out>/policy.pt`` (:func:`~uatorchrl.checkpoint.export_policy`); ``snapshots``
also exports ``<out>/policy_step<N>.pt`` along the way (a quality curve).

Examples:
    >>> from uatorchrl.config import TrainConfig, load_config
    >>> cfg = load_config(TrainConfig, overrides=["tasks=[PickCube-v1]", "steps=2000"])
    >>> result = train(cfg)  # doctest: +SKIP
    >>> result["policy"]  # doctest: +SKIP
    PosixPath('runs/default/policy.pt')
"""

from __future__ import annotations

import dataclasses
import math
import random
import sys
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import LazyStackedTensorDict

from uatorchrl.checkpoint import (
    RUN_CHECKPOINT,
    RUN_POLICY,
    TRAINING_FORMAT,
    CheckpointError,
    atomic_save,
    export_policy,
    load_training_checkpoint,
    read_checkpoint,
)
from uatorchrl.config import TrainConfig
from uatorchrl.data.demos import load_demos
from uatorchrl.envs.tasks import resolve_tasks
from uatorchrl.errors import ConfigError
from uatorchrl.loggers import make_logger
from uatorchrl.machine import machine_summary
from uatorchrl.modules import VoxelActor, VoxelActorConfig, Voxelizer
from uatorchrl.modules.instruction import WordEmbeddingEncoder
from uatorchrl.training import (
    bc_loss,
    head_metrics,
    instructions_of,
    lr_cycle_rate,
    prepare_batch,
    split_episodes,
)

__all__ = ["CHECKPOINT", "POLICY", "load_keyframes", "model_config", "snapshot_steps", "train"]

CHECKPOINT = RUN_CHECKPOINT
POLICY = RUN_POLICY


def model_config(cfg: TrainConfig) -> VoxelActorConfig:
    """The actor config: the named ``model.name`` with the ``model.*`` fields that are set."""
    try:
        return VoxelActorConfig.named(cfg.model.name, **cfg.model.overrides())
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bad model config: {exc}") from exc


def snapshot_steps(fractions: list[float], steps: int) -> list[int]:
    """The steps at which ``snapshots`` fractions export intermediate policies.

    Examples:
        >>> snapshot_steps([0.25, 0.5, 1.0], 6000)
        [1500, 3000, 6000]
    """
    bad = [f for f in fractions if not 0 < f <= 1]
    if bad:
        raise ConfigError(f"snapshots must be fractions in (0, 1], got {bad}")
    return sorted({max(1, round(f * steps)) for f in fractions})


def load_keyframes(
    cfg: TrainConfig, tasks: list[str], held_out: dict[str, list[int]] | None = None
):
    """(train keyframes, val keyframes, held-out seeds, instructions, each val keyframe's task)
    over all tasks.

    ``held_out``: a resumed run's held-out seeds (its checkpoint's). They stay held out, so an
    episode validated on before is never trained on after (recorded demos can differ in a few
    seeds from the first recording: an expert that succeeded once may fail when re-run); a held-out
    seed missing from the demos is dropped, and a task the checkpoint has none for is split anew.
    """
    per_task = {t: load_demos(cfg.demos, t, cfg.split) for t in tasks}
    seeds = {
        t: sorted({int(s) for s in d["episode_seed"].flatten().tolist()})
        for t, d in per_task.items()
    }
    held = split_episodes(seeds, cfg.val_fraction, cfg.seed)
    if held_out:
        for t in held:
            if t in held_out:
                held[t] = [int(x) for x in held_out[t] if int(x) in set(seeds[t])]
    kept = {t: [s for s in seeds[t] if s not in set(held[t])] for t in seeds}  # sorted by seed
    if cfg.episodes_per_task is not None:
        n = cfg.episodes_per_task
        if n < 1:
            raise ConfigError(f"episodes_per_task must be >= 1 (or null: all), got {n}")
        short = {t: len(v) for t, v in kept.items() if len(v) < n}
        if short:
            raise ConfigError(
                f"episodes_per_task={n}, but {cfg.demos} has fewer train episodes (not held "
                f"out) for {short}; record more demos (uatorchrl demos split={cfg.split}) or "
                "lower episodes_per_task"
            )
        kept = {t: v[:n] for t, v in kept.items()}
    train, val, val_tasks = [], [], []
    for t, d in per_task.items():
        ep = d["episode_seed"].flatten().tolist()
        held_t, kept_t = set(held[t]), set(kept[t])  # one set per task, not per keyframe
        for i, s in enumerate(ep):
            if int(s) in held_t:
                val.append(d[i])
                val_tasks.append(t)
            elif int(s) in kept_t:
                train.append(d[i])
    if not train:
        raise ConfigError(
            f"no training keyframes in {cfg.demos} for tasks {tasks}: every episode is held "
            "out; lower val_fraction or record more demos"
        )
    stack = LazyStackedTensorDict.lazy_stack
    instructions = sorted({s for d in per_task.values() for s in instructions_of(d)})
    return stack(train, 0), (stack(val, 0) if val else None), held, instructions, val_tasks


def _batches(td, size: int):
    for i in range(0, td.batch_size[0], size):
        yield td[i : i + size]


@torch.no_grad()
def validate(
    actor,
    val,
    voxelizer,
    model_cfg: VoxelActorConfig,
    cfg: TrainConfig,
    task_of: list[str] | None = None,
) -> dict:
    """Mean held-out loss and :func:`~uatorchrl.training.head_metrics` (weighted by batch size).

    With ``task_of`` (each val keyframe's task, as :func:`load_keyframes` returns it) the
    batches are formed within a task, and ``"per_task"`` holds the same metrics per task (the
    overall ones are their keyframe-weighted mean): a task the model has not learnt shows there
    even when the mean over tasks falls.
    """
    actor.eval()
    groups: dict[str, list[int]] = {}
    for i, t in enumerate(task_of or ["*"] * val.batch_size[0]):
        groups.setdefault(t, []).append(i)
    sums: dict[str, dict[str, float]] = {}
    counts: dict[str, int] = {}
    for task, idx in groups.items():
        part = val if len(groups) == 1 else val[torch.tensor(idx)]
        for kb in _batches(part, cfg.batch):
            td, labels = prepare_batch(kb, voxelizer, model_cfg, augment=False, device=cfg.device)
            with torch.autocast(torch.device(cfg.device).type, torch.bfloat16, enabled=cfg.bf16):
                out = actor(td)
            loss, _ = bc_loss(out, labels)
            m = head_metrics(out, labels, td["observation", "scene_bounds"], model_cfg.voxels)
            m["loss"] = loss.item()
            b = kb.batch_size[0]
            acc = sums.setdefault(task, {})
            for k, v in m.items():
                acc[k] = acc.get(k, 0.0) + v * b
            counts[task] = counts.get(task, 0) + b
    actor.train()
    n = sum(counts.values())
    keys = next(iter(sums.values()))
    result: dict[str, Any] = {k: sum(sums[t][k] for t in sums) / n for k in keys}
    if task_of is not None:
        result["per_task"] = {t: {k: v / counts[t] for k, v in sums[t].items()} for t in sums}
    return result


def _log_validation(logger, metrics: dict, step: int) -> None:
    """``val/<metric>`` for the mean over tasks, ``val_task/<task>/<metric>`` per task."""
    for k, v in metrics.items():
        if k == "per_task":
            for task, per in v.items():
                for kk, vv in per.items():
                    logger.log_scalar(f"val_task/{task}/{kk}", vv, step)
        else:
            logger.log_scalar(f"val/{k}", v, step)


def _lr_cycles(ckpt: dict[str, Any] | None, cfg: TrainConfig) -> tuple[list[dict], bool]:
    """The run's learning-rate cycles (:func:`~uatorchrl.training.lr_cycle_rate`) and whether
    this call starts a new one.

    A resumed run keeps its schedule: a cosine run's ``steps``, ``lr`` and ``warmup`` (a
    constant run's ``lr``) cannot change before it has finished, since its learning rate would
    jump. A finished run resumed with more ``steps`` is extended by a warm restart: a new
    cycle from its last step to ``steps``, with this call's ``lr``, ``lr_schedule`` and
    ``warmup``.

    Raises:
        CheckpointError: the schedule changes mid-run, or ``steps`` does not exceed the step of
            a finished run whose schedule changes.
    """
    now = {"lr": cfg.lr, "schedule": cfg.lr_schedule, "warmup": cfg.warmup}
    if ckpt is None:
        return [{"start": 0, "end": cfg.steps, **now}], False
    step = int(ckpt["step"])
    args = ckpt.get("args", {})
    cycles = [dict(c) for c in ckpt.get("lr_cycles", [])] or [
        {
            "start": 0,
            "end": int(args.get("steps", cfg.steps)),
            "lr": args.get("lr", cfg.lr),
            "schedule": args.get("lr_schedule", cfg.lr_schedule),
            "warmup": args.get("warmup", cfg.warmup),
        }
    ]
    last = cycles[-1]
    same_rate = last["lr"] == cfg.lr and last["schedule"] == cfg.lr_schedule
    if same_rate and cfg.lr_schedule == "constant":
        last["end"] = cfg.steps  # a constant rate has no end to keep
        return cycles, False
    if same_rate and (last["end"], last["warmup"]) == (cfg.steps, cfg.warmup):
        return cycles, False
    was = f"steps={last['end']} lr={last['lr']} lr_schedule={last['schedule']} warmup={last['warmup']}"
    if step < last["end"]:
        raise CheckpointError(
            f"the run in {cfg.out} is at step {step} of a schedule with {was}; changing it "
            f"mid-run would make the learning rate jump: resume with those settings, and once "
            f"it has finished, resume with more steps to extend it by a warm restart"
        )
    if cfg.steps <= step:
        raise CheckpointError(
            f"the run in {cfg.out} has finished at step {step} ({was}); to extend it by a warm "
            f"restart set steps above {step}"
        )
    cycles.append({"start": step, "end": cfg.steps, **now})
    return cycles, True


def _read_init(cfg: TrainConfig, tasks: list[str]) -> dict[str, Any] | None:
    """The checkpoint a fine-tuning run starts from (``init``), checked to know every task."""
    if not cfg.init:
        return None
    init = read_checkpoint(cfg.init)
    try:
        VoxelActorConfig(**init["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{cfg.init} holds an invalid actor config: {exc}") from exc
    unknown = [t for t in tasks if init.get("tasks") and t not in init["tasks"]]
    if unknown:
        raise ConfigError(
            f"init={cfg.init} was trained on {init['tasks']}, not on {unknown}: its vocabulary "
            "may lack their instructions; fine-tune on its tasks or train from scratch (init=null)"
        )
    return init


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) the training run a config describes.

    Returns:
        ``{"step", "checkpoint", "policy", "snapshots", "val"}``: the final step, the
        checkpoint and policy paths, the exported snapshots and the last validation metrics.
        With ``time_limit_minutes``, a run can stop before ``steps``: its policy then holds the
        weights of the step it stopped at (``metadata["steps"] < metadata["of_steps"]``).

    Raises:
        CheckpointError: a checkpoint exists in ``out`` and ``resume`` is false, or it is
            corrupt or does not fit this run.
        ConfigError: bad settings; DemosNotFoundError: no demos.
    """
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.lr_schedule not in ("constant", "cosine"):
        raise ConfigError(f"lr_schedule must be constant or cosine, got {cfg.lr_schedule!r}")
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT
    model_cfg = model_config(cfg)
    tasks = resolve_tasks(cfg.tasks)
    init = _read_init(cfg, tasks)
    if init is not None:
        model_cfg = VoxelActorConfig(**init["config"])
    snaps = snapshot_steps(list(cfg.snapshots), cfg.steps)
    ckpt = None
    if ckpt_path.exists():
        if not cfg.resume:
            raise CheckpointError(
                f"{ckpt_path} exists; set resume=true to continue it or choose another out="
            )
        ckpt = load_training_checkpoint(ckpt_path, model_cfg, tasks)
    cycles, extending = _lr_cycles(ckpt, cfg)
    logger = make_logger(cfg.logger, out)  # a missing logger package fails before any work
    out.mkdir(parents=True, exist_ok=True)

    train_kf, val_kf, held, instructions, val_tasks = load_keyframes(
        cfg, tasks, ckpt.get("held_out") if ckpt is not None else None
    )
    if ckpt is not None:
        enc_state = ckpt["encoder"]
    elif init is not None:
        enc_state = init["encoder"]
    else:
        enc_state = {
            "dim": model_cfg.lang_dim,
            "max_tokens": model_cfg.max_tokens,
            "n_hash": 64,
            "vocabulary": list(WordEmbeddingEncoder(extra_vocabulary=instructions).vocabulary),
        }
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    encoder = WordEmbeddingEncoder(
        dim=enc_state["dim"],
        max_tokens=enc_state["max_tokens"],
        n_hash=enc_state["n_hash"],
        vocabulary=enc_state["vocabulary"],
    )
    actor = VoxelActor(model_cfg, encoder=encoder).to(cfg.device)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if ckpt is None and init is not None:
        try:
            actor.load_state_dict(init["model"])
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{cfg.init}: the weights do not fit its config: {exc}") from exc
    gen = torch.Generator().manual_seed(cfg.seed)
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
        if "logger" in ckpt and ckpt.get("logger_type", "csv") == cfg.logger:
            logger.load_state_dict(ckpt["logger"])
        if ckpt.get("held_out") != held:
            print(
                f"warning: held-out episodes missing from the demos: the checkpoint's "
                f"{ckpt.get('held_out')}, kept {held}; the demos changed?",
                file=sys.stderr,
            )

    run_settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "resume"}

    def save() -> None:
        atomic_save(
            {
                "format": TRAINING_FORMAT,
                "model": actor.state_dict(),
                "optimizer": opt.state_dict(),
                "step": step,
                "wall_seconds": wall + time.perf_counter() - t_start,
                "config": dataclasses.asdict(model_cfg),
                "encoder": enc_state,
                "tasks": tasks,
                "held_out": held,
                "args": run_settings,
                "rng": {
                    "generator": gen.get_state(),
                    "torch": torch.get_rng_state(),
                    "python": random.getstate(),
                },
                "logger": logger.state_dict(),
                "logger_type": cfg.logger,
                "lr_cycles": cycles,
            },
            ckpt_path,
        )

    def export(path: Path) -> Path:
        from uatorchrl.evaluation.store import sha256_file

        return export_policy(
            actor,
            path,
            tasks=tasks,
            metadata={
                "steps": step,
                "of_steps": cfg.steps,
                "batch": cfg.batch,
                "lr": cfg.lr,
                "lr_schedule": cfg.lr_schedule,
                "warmup": cfg.warmup,
                "lr_cycles": cycles,
                "bf16": cfg.bf16,
                "augment": cfg.augment,
                "init": None
                if init is None
                else {"path": str(cfg.init), "sha256": sha256_file(cfg.init)},
                "episodes_per_task": cfg.episodes_per_task,
                "demos": str(cfg.demos),
                "split": cfg.split,
                "train_keyframes": int(n_train),
                "val_keyframes": int(val_kf.batch_size[0]) if val_kf is not None else 0,
                "held_out_seeds": held,
                "wall_seconds": round(wall + time.perf_counter() - t_start, 1),
                "device": str(cfg.device),
                "threads": torch.get_num_threads(),
                "machine": machine_summary(),
                "val": val_metrics,
            },
        )

    t_start = time.perf_counter()
    voxelizer = Voxelizer(model_cfg.voxels).to(cfg.device)
    n_train = train_kf.batch_size[0]
    dev_type = torch.device(cfg.device).type
    val_metrics: dict[str, Any] = {}
    exported: list[Path] = []
    bar = tqdm(total=cfg.steps, initial=step, disable=not cfg.progress, desc="train")
    deadline = None if cfg.time_limit_minutes is None else t_start + 60 * cfg.time_limit_minutes
    if extending:
        # the finished run's end is a point of the quality curve: keep it before the restart
        if val_kf is not None:
            val_metrics = validate(actor, val_kf, voxelizer, model_cfg, cfg, val_tasks)
        exported.append(export(out / f"policy_step{step}.pt"))
    actor.train()
    while step < cfg.steps:
        if deadline is not None and time.perf_counter() >= deadline:
            # out of time: validate and checkpoint here; resume=true continues the same run
            if val_kf is not None:
                val_metrics = validate(actor, val_kf, voxelizer, model_cfg, cfg, val_tasks)
                _log_validation(logger, val_metrics, step)
            save()
            break
        idx = torch.randint(n_train, (cfg.batch,), generator=gen)
        td, labels = prepare_batch(
            train_kf[idx],
            voxelizer,
            model_cfg,
            augment=cfg.augment,
            generator=gen,
            device=cfg.device,
        )
        with torch.autocast(dev_type, torch.bfloat16, enabled=cfg.bf16):
            outputs = actor(td)
        loss, parts = bc_loss(outputs, labels)
        lr = lr_cycle_rate(step, cycles)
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
        if step % cfg.log_every == 0 or step == cfg.steps:
            logger.log_scalar("train/loss", loss.item(), step)
            logger.log_scalar("train/lr", lr, step)
            for head, v in parts.items():
                logger.log_scalar(f"train/loss_{head}", v.item(), step)
        is_snapshot = step in snaps and step < cfg.steps
        if val_kf is not None and (step % cfg.val_every == 0 or step == cfg.steps or is_snapshot):
            val_metrics = validate(actor, val_kf, voxelizer, model_cfg, cfg, val_tasks)
            _log_validation(logger, val_metrics, step)
        if is_snapshot:
            exported.append(export(out / f"policy_step{step}.pt"))
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or is_snapshot:
            save()
    bar.close()
    if ckpt is not None and step == int(ckpt["step"]):
        save()
    policy_path = export(out / POLICY)
    return {
        "step": step,
        "checkpoint": ckpt_path,
        "policy": policy_path,
        "snapshots": exported,
        "val": val_metrics,
    }
