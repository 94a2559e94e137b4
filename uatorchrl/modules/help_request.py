"""Ask for help instead of acting: the selective-deployment rule as a TensorDict module.

:class:`HelpRequest` runs after :class:`~uatorchrl.modules.success_predictor.SuccessPredictor`
and turns its ``"risk"`` into ``"asked_for_help"`` (``[*B, 1]`` bool): the keyframe env then
ends the episode without executing the action
(:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` reads the key), and the evaluation
records that the policy handed over.

The rule is the one Learn then Test certifies (:func:`uatorchrl.calibration.selective.
learn_then_test` on :func:`~uatorchrl.modules.success_predictor.episode_risk` of calibration
rollouts): an episode is *accepted* iff its episode risk is ``<= threshold``, so the module asks
when ``risk > threshold``

* ``rule="first"``: at the first keyframe only (a decision before the robot moves; the episode
  risk is the first keyframe's);
* ``rule="max"``: at the first keyframe whose risk exceeds the threshold (the episode risk is
  the running maximum: stopping at the first alarm accepts exactly the episodes whose maximum
  stays below it).

Either way the accepted episodes are those the certificate speaks of, and an accepted episode
executes exactly the actions the same policy without the module executes.

The env reads the request from the tensordict it steps with, so the policy must run beside the
env: a ``Collector``, the evaluation's ``MultiSyncCollector`` and Ray workers (each holds its
env and a policy copy) pass it on; a ``ParallelEnv`` forwards only its action spec's keys to
its workers and would drop it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"risk": torch.tensor([0.2, 0.7, 0.7]),
    ...                  "keyframe": torch.tensor([[0], [0], [3]])}, batch_size=[3])
    >>> HelpRequest(0.5, rule="max")(td.clone())["asked_for_help"].reshape(-1).tolist()
    [False, True, True]
    >>> HelpRequest(0.5, rule="first")(td.clone())["asked_for_help"].reshape(-1).tolist()
    [False, True, False]
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

__all__ = ["HELP_KEY", "HELP_RULES", "HelpRequest"]

HELP_KEY = "asked_for_help"
"""``[*B, 1]`` bool: the policy hands the episode over instead of acting at this keyframe."""
HELP_RULES = ("first", "max")
"""The values of ``rule`` (the failure report's ``selective_risk``)."""


class HelpRequest(TensorDictModuleBase):
    """Writes ``"asked_for_help"`` = ``risk > threshold`` (at the first keyframe only, or at any).

    Args:
        threshold: the certified risk threshold (``uncertainty.json``'s ``selective[i].threshold``);
            ``inf`` never asks, a negative one always does.
        rule: ``"first"`` or ``"max"`` (module docstring); must be the ``selective_risk`` the
            threshold was certified for.
        risk_key: where the predicted P(failure) is read (``[*B]`` or ``[*B, 1]``).
        keyframe_key: the keyframe index, 0 at the first keyframe (the keyframe env's
            ``"keyframe"``).
        out_key: where the request goes.

    Raises:
        ValueError: a NaN threshold or an unknown rule.
    """

    def __init__(
        self,
        threshold: float,
        *,
        rule: Literal["first", "max"] = "max",
        risk_key: NestedKey = "risk",
        keyframe_key: NestedKey = "keyframe",
        out_key: NestedKey = HELP_KEY,
    ) -> None:
        super().__init__()
        threshold = float(threshold)
        if math.isnan(threshold):
            raise ValueError("threshold is NaN: give the certified risk threshold (a number)")
        if rule not in HELP_RULES:
            raise ValueError(f"rule must be one of {HELP_RULES}, got {rule!r}")
        self.threshold, self.rule = threshold, rule
        self.in_keys = [unravel_key(risk_key)] + (
            [unravel_key(keyframe_key)] if rule == "first" else []
        )
        self.out_keys = [unravel_key(out_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tuple(tensordict.batch_size)
        risk = tensordict.get(self.in_keys[0]).reshape(*batch, 1)
        ask = risk > self.threshold
        if self.rule == "first":
            ask &= tensordict.get(self.in_keys[1]).reshape(*batch, 1) == 0
        tensordict.set(self.out_keys[0], ask.to(torch.bool))
        return tensordict

    def extra_repr(self) -> str:
        return f"threshold={self.threshold:g}, rule={self.rule!r}"
