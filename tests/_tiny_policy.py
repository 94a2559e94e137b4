"""A small untrained voxel actor exported as a checkpoint, with per-task temperatures: the
files the choosing commands (online check, tune) read, without a trained model."""

from __future__ import annotations

from pathlib import Path

import torch

from uatorchrl.checkpoint import export_policy
from uatorchrl.modules import TemperatureScaler, VoxelActor, VoxelActorConfig

CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)
TASKS = ["PickCube-v1", "PushCube-v1"]


def tiny_policy_files(folder: Path) -> tuple[Path, Path]:
    """``(policy.pt, temperatures.json)`` in ``folder``: the actor of :data:`CFG` (seed 0) on
    :data:`TASKS`, T = 2 and 3."""
    torch.manual_seed(0)
    ckpt = folder / "policy.pt"
    export_policy(VoxelActor.from_config(CFG), ckpt, tasks=TASKS)
    temps = folder / "temperatures.json"
    TemperatureScaler(temperatures={"PickCube-v1": 2.0, "PushCube-v1": 3.0}).save(temps)
    return ckpt, temps
