"""Behaviour cloning of the voxel actor: the loss and batches (:mod:`.behaviour_cloning`), the
learning-rate schedule (:mod:`.schedule`), the resumable training loop (:mod:`.trainer`) and the
learning curve of a run (:mod:`.learning_curve`).

``from uatorchrl.training import bc_loss, prepare_batch, learning_rate, ...`` reads the loss,
batch and schedule functions from here; :func:`uatorchrl.training.trainer.train` is the loop.
"""

from __future__ import annotations

from uatorchrl.training.behaviour_cloning import (
    INSTRUCTION_KEY,
    PROPRIO_KEY,
    RGB_KEY,
    bc_loss,
    head_metrics,
    instructions_of,
    labelled_batches,
    prepare_batch,
    split_episodes,
)
from uatorchrl.training.schedule import learning_rate, lr_cycle_rate

__all__ = [
    "INSTRUCTION_KEY",
    "PROPRIO_KEY",
    "RGB_KEY",
    "bc_loss",
    "head_metrics",
    "instructions_of",
    "labelled_batches",
    "learning_rate",
    "lr_cycle_rate",
    "prepare_batch",
    "split_episodes",
]
