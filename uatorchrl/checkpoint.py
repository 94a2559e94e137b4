"""Policy checkpoints: export a trained actor to a small file, and load it back with clear errors.

Two kinds of file hold an actor:

* a *training* checkpoint (``uatorchrl train``'s ``<out>/checkpoint.pt``: model, optimizer, RNG
  states, logger state, ...), and
* a *policy* checkpoint (:func:`export_policy`): the model weights in float32, the actor
  configuration, the instruction encoder's vocabulary, the tasks it was trained on and free-form
  metadata (training data, steps, validation metrics). This is what the repository ships.

:func:`load_actor` reads either and rebuilds the :class:`~uatorchrl.modules.actor.VoxelActor`.

Examples:
    >>> import tempfile, os, torch
    >>> from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig
    >>> from uatorchrl.modules.instruction import WordEmbeddingEncoder
    >>> cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16,
    ...                        depth=1, heads=2, lang_dim=8)
    >>> actor = VoxelActor(cfg, encoder=WordEmbeddingEncoder(dim=8, max_tokens=16))
    >>> path = os.path.join(tempfile.mkdtemp(), "policy.pt")
    >>> _ = export_policy(actor, path, tasks=["PickCube-v1"], metadata={"steps": 0})
    >>> loaded, info = load_actor(path)
    >>> info["tasks"], loaded.config == cfg
    (['PickCube-v1'], True)
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from uatorchrl.errors import TaskNotInCheckpointError, UatorchrlError
from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig
from uatorchrl.modules.instruction import WordEmbeddingEncoder

__all__ = [
    "CheckpointError",
    "atomic_save",
    "check_tasks",
    "encoder_state",
    "export_policy",
    "load_actor",
    "load_training_checkpoint",
    "read_checkpoint",
]

POLICY_FORMAT = 1
"""Version of the policy-checkpoint layout written by :func:`export_policy`."""
RUN_POLICY = "policy.pt"
"""The policy file a training run exports into its run directory."""
RUN_CHECKPOINT = "checkpoint.pt"
"""The training checkpoint a run keeps in its run directory (what ``resume`` reads)."""
TRAINING_FORMAT = 1
"""Version of the training-checkpoint layout (:func:`load_training_checkpoint`)."""
TRAINING_KEYS = ("format", "model", "optimizer", "step", "config", "encoder", "rng")
"""What a training checkpoint holds at least (also: wall_seconds, tasks, held_out, args, logger)."""


class CheckpointError(UatorchrlError, RuntimeError):
    """A checkpoint that cannot be read, or that does not fit what it is loaded into."""


def check_tasks(trained: list[str], tasks: list[str], path: str | os.PathLike) -> None:
    """Refuse tasks a checkpoint was not trained on (the one check every command makes).

    Args:
        trained: the checkpoint's tasks (empty: unknown, nothing is refused).
        tasks: the tasks asked for.
        path: the checkpoint, named in the message.

    Raises:
        TaskNotInCheckpointError: some of ``tasks`` are not in ``trained``.

    Examples:
        >>> check_tasks(["PickCube-v1"], ["PickCube-v1"], "policy.pt")
        >>> check_tasks(["PickCube-v1"], ["StackCube-v1"], "policy.pt")
        Traceback (most recent call last):
        ...
        uatorchrl.errors.TaskNotInCheckpointError: the checkpoint policy.pt was trained on ['PickCube-v1'], not on ['StackCube-v1']; drop them from tasks=[...] or use a checkpoint trained on them
    """
    untrained = [t for t in tasks if trained and t not in trained]
    if untrained:
        raise TaskNotInCheckpointError(
            f"the checkpoint {path} was trained on {list(trained)}, not on {untrained}; drop "
            "them from tasks=[...] or use a checkpoint trained on them"
        )


def encoder_state(encoder: WordEmbeddingEncoder) -> dict[str, Any]:
    """What rebuilds a :class:`WordEmbeddingEncoder` (its weights live in the actor's state)."""
    return {
        "dim": int(encoder.dim),
        "max_tokens": int(encoder.max_tokens),
        "n_hash": int(encoder.n_hash),
        "vocabulary": list(encoder.vocabulary),
    }


def atomic_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, then rename: never a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def export_policy(
    actor: VoxelActor,
    path: str | os.PathLike,
    *,
    tasks: list[str],
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write a policy checkpoint (float32 weights + config + encoder + tasks + metadata).

    Args:
        actor: a :class:`VoxelActor` with the default :class:`WordEmbeddingEncoder`.
        path: the file to write (atomically).
        tasks: the tasks the actor was trained on.
        metadata: JSON-like facts to keep with the weights (data, steps, metrics).

    Returns:
        The written path.
    """
    if not isinstance(actor.encoder, WordEmbeddingEncoder):
        raise TypeError(
            "export_policy stores the default WordEmbeddingEncoder's vocabulary; for a custom "
            f"encoder ({type(actor.encoder).__name__}) save the state dict yourself"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().float().cpu().clone() for k, v in actor.state_dict().items()}
    atomic_save(
        {
            "format": "uatorchrl-policy",
            "version": POLICY_FORMAT,
            "model": state,
            "config": dataclasses.asdict(actor.config),
            "encoder": encoder_state(actor.encoder),
            "tasks": list(tasks),
            "metadata": dict(metadata or {}),
        },
        path,
    )
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a training or policy checkpoint as a dict, checking that it holds an actor.

    Raises:
        CheckpointError: the file is missing, unreadable, or not an actor checkpoint (the
            message says which and what to do).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"no checkpoint at {path}; train one with `uatorchrl train` or use the shipped "
            "checkpoints/policy.pt"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise CheckpointError(
            f"cannot read checkpoint {path}: {type(exc).__name__}: {exc} (truncated or not a "
            "torch file? re-download or re-export it)"
        ) from exc
    need = ("model", "config", "encoder")
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in need):
        got = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(
            f"{path} is not an actor checkpoint (expected keys {list(need)}, got {got})"
        )
    if ckpt.get("format") == "uatorchrl-policy" and ckpt.get("version") != POLICY_FORMAT:
        raise CheckpointError(
            f"{path} is a policy checkpoint of version {ckpt.get('version')}; this uatorchrl "
            f"reads version {POLICY_FORMAT}"
        )
    return ckpt


def load_actor(
    path: str | os.PathLike, device: torch.device | str = "cpu"
) -> tuple[VoxelActor, dict[str, Any]]:
    """Rebuild the actor stored in a training or policy checkpoint, in eval mode.

    Args:
        path: a ``checkpoint.pt`` from ``uatorchrl train`` or a file from :func:`export_policy`.
        device: where the actor goes.

    Returns:
        ``(actor, info)`` with ``info = {"tasks", "metadata", "step", "path"}``.

    Raises:
        CheckpointError: unreadable file, or weights that do not fit the stored config.
    """
    ckpt = read_checkpoint(path)
    try:
        cfg = VoxelActorConfig(**ckpt["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path} holds an invalid actor config: {exc}") from exc
    enc = ckpt["encoder"]
    encoder = WordEmbeddingEncoder(
        dim=enc["dim"],
        max_tokens=enc["max_tokens"],
        n_hash=enc["n_hash"],
        vocabulary=enc["vocabulary"],
    )
    actor = VoxelActor(cfg, encoder=encoder)
    try:
        actor.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{path}: the weights do not fit its config: {exc}") from exc
    actor.to(device).eval()
    info = {
        "tasks": list(ckpt.get("tasks", [])),
        "metadata": dict(ckpt.get("metadata", {})),
        "step": ckpt.get("step", ckpt.get("metadata", {}).get("steps")),
        "path": str(path),
    }
    return actor, info


def load_training_checkpoint(
    path: str | os.PathLike, config: VoxelActorConfig, tasks: list[str]
) -> dict[str, Any]:
    """Read a training checkpoint to resume, checking it fits this run.

    Raises:
        CheckpointError: the file is unreadable or not a training checkpoint, or its actor
            config or tasks differ from this run's (the differing fields are named).
    """
    path = Path(path)
    ckpt = read_checkpoint(path)
    if any(k not in ckpt for k in TRAINING_KEYS):
        raise CheckpointError(
            f"{path} is not a training checkpoint (expected keys {list(TRAINING_KEYS)}, got "
            f"{sorted(ckpt)}); resume from <out>/checkpoint.pt of a training run"
        )
    if ckpt["format"] != TRAINING_FORMAT:
        raise CheckpointError(
            f"{path} has training-checkpoint format {ckpt['format']}, this uatorchrl reads "
            f"{TRAINING_FORMAT}; start a new run (another out=)"
        )
    now = dataclasses.asdict(config)
    diff = {k: (ckpt["config"].get(k), v) for k, v in now.items() if ckpt["config"].get(k) != v}
    if diff:
        text = ", ".join(f"{k}: checkpoint {a!r}, now {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(
            f"config differs from the checkpoint's ({path}): {text}; resume with the same "
            "model.* settings or use another out="
        )
    if sorted(ckpt.get("tasks", tasks)) != sorted(tasks):
        raise CheckpointError(
            f"tasks differ from the checkpoint's ({path}): checkpoint {ckpt.get('tasks')}, now "
            f"{tasks}; resume with the same tasks or use another out="
        )
    return ckpt
