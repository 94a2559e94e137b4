"""uatorchrl: uncertainty-aware deployment of pre-trained voxel policies with TorchRL.

The main names are importable from the package itself; each is loaded when first used (so
``import uatorchrl`` stays light, and a worker process that only needs the selector never
imports ManiSkill):

Examples:
    >>> import uatorchrl
    >>> from uatorchrl import TemperatureScaler, UncertaintyAwareSelector
    >>> UncertaintyAwareSelector(method="exact", tau=5.0).method
    'exact'
    >>> sorted(uatorchrl.__all__)[:3]
    ['DeploymentProfile', 'KeyframeActionDecoder', 'ManiSkillKeyframeEnv']
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    "TemperatureScaler": "uatorchrl.modules.temperature",
    "UncertaintyAwareSelector": "uatorchrl.modules.selector",
    "PerTaskSelector": "uatorchrl.modules.per_task_selector",
    "select_voxel": "uatorchrl.modules.selector",
    "VoxelActor": "uatorchrl.modules.actor",
    "VoxelActorConfig": "uatorchrl.modules.actor",
    "Voxelizer": "uatorchrl.modules.voxelizer",
    "KeyframeActionDecoder": "uatorchrl.modules.decoder",
    "make_policy": "uatorchrl.policy",
    "POLICY_CONTRACT": "uatorchrl.policy",
    "load_actor": "uatorchrl.checkpoint",
    "ManiSkillKeyframeEnv": "uatorchrl.envs.keyframe_env",
    "run_episodes": "uatorchrl.evaluation.rollout",
    "DeploymentProfile": "uatorchrl.deployment_profile",
    "load_profile": "uatorchrl.deployment_profile",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this hook
        return value
    raise AttributeError(f"module 'uatorchrl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
