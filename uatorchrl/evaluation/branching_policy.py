"""Several deployment strategies of one actor on one forward pass, each batch element executing
its own: the policy of a branching evaluation.

:class:`BranchingPolicy` is :class:`~uatorchrl.lockstep.LockstepPolicy`'s forward pass for
:func:`uatorchrl.evaluation.branching.run_branching`: the executed strategy is chosen per batch
element, by the observation's ``("study", "lead")`` index, and every strategy's outputs (the
executed one's too) go under ``("lockstep", strategy)``, so each frame says what every strategy
would have done there.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from uatorchrl.envs.study_env import ITEM_KEY, LEAD_KEY, report_error
from uatorchrl.lockstep import _SHARED, LOCKSTEP_KEY, LockstepPolicy, _outputs
from uatorchrl.profiling import CLOCK

__all__ = ["BranchingPolicy"]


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
        >>> import torch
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
