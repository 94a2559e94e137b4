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

:class:`BranchingPolicy` is the same forward pass for a branching evaluation
(:func:`uatorchrl.evaluation.branching.run_branching`): the executed strategy is chosen per batch
element, by the observation's ``("study", "lead")`` index, and every strategy's outputs (the
executed one's too) go under ``("lockstep", strategy)``, so each frame says what every strategy
would have done there.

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
from uatorchrl.envs.study_env import ITEM_KEY, LEAD_KEY, report_error
from uatorchrl.profiling import CLOCK

__all__ = ["LOCKSTEP_KEY", "BranchingPolicy", "LockstepPolicy", "agrees"]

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


class BranchingPolicy(LockstepPolicy):
    """Several deployment policies of one actor on one forward pass; each batch element executes
    the strategy its ``("study", "lead")`` names.

    Args:
        policies: strategy -> :func:`uatorchrl.policy.make_policy` output, all of the same
            actor; their order is the one ``("study", "lead")`` indexes (:attr:`strategies`).

    Writes every strategy's ``"action"``, ``"action_index"``, ``"neighbourhood_score"`` and
    ``"signals"`` under ``("lockstep", strategy)``, and the executed strategy's where a single
    policy writes them. The voxel grid and the logits stay out of the input tensordict (a
    collector would copy ~5 MB of them per frame). An observation without a lead key executes
    the first strategy; one whose ``("study", "item")`` is negative (a
    :class:`~uatorchrl.envs.study_env.StudyEnv` waiting for work) gets zeros, without a forward
    pass, once one forward pass has shown the outputs' shapes.

    Examples:
        >>> from tensordict import TensorDict
        >>> from uatorchrl.modules import VoxelActor, VoxelActorConfig
        >>> from uatorchrl.policy import make_policy
        >>> actor = VoxelActor.from_config(VoxelActorConfig(voxels=8, patch=4, feat_dim=8,
        ...     n_latents=4, latent_dim=16, depth=1, heads=2))
        >>> bp = BranchingPolicy({s: make_policy(actor, s) for s in ("greedy", "ua-uncalibrated")})
        >>> obs = TensorDict({"observation": {"point_cloud": {"xyz": torch.rand(2, 64, 3),
        ...     "rgb": torch.zeros(2, 64, 3, dtype=torch.uint8),
        ...     "valid": torch.ones(2, 64, dtype=torch.bool)},
        ...     "proprio": torch.zeros(2, 4), "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]] * 2)},
        ...     "language_instruction": ["pick"] * 2, "task": ["PickCube-v1"] * 2,
        ...     "study": {"lead": torch.tensor([[0], [1]]), "item": torch.tensor([[3], [4]])}},
        ...     batch_size=[2])
        >>> out = bp(obs)
        >>> torch.equal(out["action"][1], out["lockstep", "ua-uncalibrated", "action"][1])
        True
        >>> "logits" in out.keys()
        False
    """

    def __init__(self, policies: Mapping[str, TensorDictSequential]):
        super().__init__(policies, lead=next(iter(policies), None))
        self.in_keys = list(self.shared.in_keys) + [LEAD_KEY]
        self._blank: TensorDictBase | None = None
        # a queue (a manager's) on which an exception of the forward pass is reported before
        # it ends the worker (run_branching sets it; the main process quotes the report)
        self.errors: Any = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return self._forward(tensordict)
        except Exception as err:
            task = tensordict["task"] if "task" in tensordict.keys() else "?"  # str(s), not data
            report_error(self.errors, err, f"the policy's forward pass on {task}")
            raise

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        item = tensordict.get(ITEM_KEY, None)
        idle = item is not None and bool((item < 0).all())
        if idle and self._blank is not None and self._blank.batch_size == batch:
            return tensordict.update(self._blank.clone())
        CLOCK.count("forwards")
        work = tensordict.copy()  # shallow: grid and logits land in the copy only
        for module in self.shared.module:  # as self.shared(work), each stage timed
            with CLOCK.stage(f"policy: {type(module).__name__}"):
                work = module(work)
        keys = set(work.keys())
        shared = work.select(*[k for k in _SHARED if k in keys])
        with CLOCK.stage("policy: temperature, selector, signals, decoder"):
            outs = [_outputs(stage(shared.copy())) for stage in self.stages]
        lead = tensordict.get(LEAD_KEY, None)
        n = batch.numel()
        if lead is None:
            idx = torch.zeros(n, dtype=torch.long)
        else:
            idx = lead.reshape(n).long()
            if bool(((idx < 0) | (idx >= len(outs))).any()):
                raise ValueError(
                    f"{LEAD_KEY} holds {idx.tolist()}, not indices of the strategies "
                    f"{self.strategies}"
                )
        # the keys every strategy writes (a help request's risk is only under its own key)
        common = set.intersection(
            *(set(o.keys(include_nested=True, leaves_only=True)) for o in outs)
        )
        stacked = torch.stack([o.select(*common) for o in outs], 0)
        executed = stacked.reshape(len(outs), n)[idx, torch.arange(n)]
        result = executed.reshape(batch)
        result.set(LOCKSTEP_KEY, tensordict.empty().update(dict(zip(self.strategies, outs))))
        if self._blank is None:
            self._blank = result.clone().zero_()
        return tensordict.update(result)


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
