"""Evaluate several deployment strategies in one episode while they agree.

Paired strategies share the voxelizer and the actor, and an episode is a deterministic function
of its seed and the executed actions (the scene is rebuilt from the seed, every plan is seeded
per keyframe: :mod:`uatorchrl.envs.planner_seed`). So while a strategy's discrete action equals
the *lead* strategy's at every keyframe, its episode *is* the lead's episode, bit for bit.
:class:`LockstepPolicy` runs the voxelizer and actor once per keyframe, then every strategy's
own stages (temperature scaling, selection, signals, decoding) on the same logits, executes the
lead's action, and writes each other strategy's outputs under ``("lockstep", strategy)``. An
episode in which a strategy agreed with the lead at every keyframe needs no episode of its own;
only the episodes where it chose another action somewhere are run again with that strategy
alone (:func:`uatorchrl.evaluation.evaluate.evaluate` with ``collector.lockstep=true``).

:class:`~uatorchrl.evaluation.branching_policy.BranchingPolicy` is the same forward pass for a
branching evaluation (:func:`uatorchrl.evaluation.branching.run_branching`), in the evaluation
package since only that uses it (``uatorchrl.lockstep.BranchingPolicy`` still imports it, with a
``DeprecationWarning``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uatorchrl.modules import VoxelActor, VoxelActorConfig
    >>> from uatorchrl.policy import make_policy
    >>> actor = VoxelActor.from_config(VoxelActorConfig(voxels=8, patch=4, feat_dim=8,
    ...     n_latents=4, latent_dim=16, depth=1, heads=2))
    >>> lp = LockstepPolicy({s: make_policy(actor, s) for s in ("greedy", "ua-uncalibrated")})
    >>> obs = TensorDict({"observation": {"point_cloud": {"xyz": torch.rand(1, 64, 3),
    ...     "rgb": torch.zeros(1, 64, 3, dtype=torch.uint8), "valid": torch.ones(1, 64, dtype=torch.bool)},
    ...     "proprio": torch.zeros(1, 4), "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]])},
    ...     "language_instruction": ["pick"], "task": ["PickCube-v1"]}, batch_size=[1])
    >>> out = lp(obs)
    >>> out["action"].shape, out["lockstep", "ua-uncalibrated", "action"].shape
    (torch.Size([1, 9]), torch.Size([1, 9]))
    >>> bool(agrees(out, "ua-uncalibrated").all()) == bool(
    ...     (out["lockstep", "ua-uncalibrated", "action_index", "translation"]
    ...      == out["action_index", "translation"]).all())
    True
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from uatorchrl.envs.keyframe_env import HELP_KEY

__all__ = ["LOCKSTEP_KEY", "LockstepPolicy", "agrees"]

LOCKSTEP_KEY = "lockstep"
_SHARED = ("observation", "task", "language_instruction", "logits", "voxel_grid", "keyframe")
_OUTPUTS = (
    "action",
    "action_index",
    "neighbourhood_score",
    "signals",
    HELP_KEY,
    "risk",
    "success_probability",
)
_DISCRETE = ("translation", "rotation", "gripper", "collision")


def _outputs(sub: TensorDictBase) -> TensorDictBase:
    """A strategy's outputs; ``"asked_for_help"`` is false for a policy that never asks (so every
    strategy's outputs can be compared, and stacked, on it)."""
    out = sub.select(*[k for k in _OUTPUTS if k in sub.keys()])
    if HELP_KEY not in out.keys():
        out.set(HELP_KEY, torch.zeros(*sub.batch_size, 1, dtype=torch.bool))
    return out


class LockstepPolicy(TensorDictModuleBase):
    """Several deployment policies of one actor on one forward pass; the lead's action runs.

    Args:
        policies: strategy -> :func:`uatorchrl.policy.make_policy` output, all of the *same*
            actor (their first two stages, voxelizer and actor, are run once, from the lead's).
        lead: the strategy whose action is executed (default: ``"greedy"`` if present, else the
            first).

    The lead's outputs are written where a single policy writes them; every other strategy's
    ``"action"``, ``"action_index"``, ``"neighbourhood_score"`` and ``"signals"`` go under
    ``("lockstep", strategy)``.
    """

    def __init__(self, policies: Mapping[str, TensorDictSequential], lead: str | None = None):
        super().__init__()
        if not policies:
            raise ValueError("LockstepPolicy needs at least one policy")
        lead = (
            lead
            if lead is not None
            else ("greedy" if "greedy" in policies else next(iter(policies)))
        )
        if lead not in policies:
            raise ValueError(f"lead {lead!r} is not one of the strategies {list(policies)}")
        # the leading stages every strategy shares (make_policy: voxelizer + our actor, or a
        # policy module of your own alone)
        n = {getattr(p, "shared_stages", 2) for p in policies.values()}
        actors = {id(p.module[k - 1]) for p in policies.values() for k in n}
        if len(actors) != 1 or len(n) != 1:
            raise ValueError("every policy of a LockstepPolicy must wrap the same actor")
        (n,) = n
        self.lead = lead
        self.strategies = list(policies)
        base = policies[lead]
        self.shared = TensorDictSequential(*base.module[:n])
        # a list in strategy order: names are free text ("restricted-1.5"), module keys are not
        self.stages = torch.nn.ModuleList(
            [TensorDictSequential(*p.module[n:]) for p in policies.values()]
        )
        self.in_keys = list(self.shared.in_keys)
        self.out_keys = list(base.out_keys) + [LOCKSTEP_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.shared(tensordict)
        keys = set(tensordict.keys())
        shared = tensordict.select(*[k for k in _SHARED if k in keys])
        outs = {}
        for s, stage in zip(self.strategies, self.stages):
            outs[s] = _outputs(stage(shared.copy()))  # shallow: logits not copied
        tensordict.update(outs[self.lead])
        others = {s: o for s, o in outs.items() if s != self.lead}
        if others:
            tensordict.set(LOCKSTEP_KEY, tensordict.empty().update(others))
        return tensordict


def agrees(tensordict: TensorDictBase, strategy: str) -> torch.Tensor:
    """``[*B]`` bool: did ``strategy`` choose the lead's discrete action (every head) and the
    same ``"asked_for_help"`` (a policy without one never asks)?"""
    batch = tensordict.batch_size
    no = torch.zeros(*batch, 1, dtype=torch.bool)
    mine = tensordict.get((LOCKSTEP_KEY, strategy, HELP_KEY), no)
    out = (mine.reshape(*batch, -1) == tensordict.get(HELP_KEY, no).reshape(*batch, -1)).all(-1)
    for h in _DISCRETE:
        mine = tensordict.get((LOCKSTEP_KEY, strategy, "action_index", h))
        lead = tensordict.get(("action_index", h))
        same = mine == lead
        out &= same.reshape(*tensordict.batch_size, -1).all(-1)
    return out


def __getattr__(name: str) -> Any:
    # BranchingPolicy moved to uatorchrl.evaluation.branching_policy (2026-12-23)
    if name == "BranchingPolicy":
        import warnings  # noqa: PLC0415

        from uatorchrl.evaluation.branching_policy import BranchingPolicy  # noqa: PLC0415

        warnings.warn(
            "uatorchrl.lockstep.BranchingPolicy moved to "
            "uatorchrl.evaluation.branching_policy.BranchingPolicy; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return BranchingPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
