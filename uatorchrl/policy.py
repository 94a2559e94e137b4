"""The uncertainty-aware keyframe policy: one ``TensorDictSequential`` from observation to action.

``voxelizer -> voxel actor -> [TemperatureScaler] -> UncertaintyAwareSelector -> decoder``, for the
paper's three deployment strategies:

* ``"greedy"`` — argmax of every head (the pre-trained policy as is);
* ``"ua-uncalibrated"`` — Algorithm 1 on the raw logits (T = 1);
* ``"ua-calibrated"`` — Algorithm 1 on ``logits / T[task]`` (a fitted ``TemperatureScaler``);
* ``"<strategy>+abstain"`` (``"ua-calibrated+abstain"``, ...) — the same policy followed by an
  episode-success predictor and a help request: it hands the episode over (``"asked_for_help"``)
  instead of acting when the predicted risk of failure crosses a certified threshold
  (:class:`~uatorchrl.modules.success_predictor.SuccessPredictor`,
  :class:`~uatorchrl.modules.help_request.HelpRequest`); an episode it accepts executes exactly
  the actions of ``<strategy>``.

The policy reads the env's observation keys (point cloud, proprio, scene bounds, instruction,
task) and writes ``"action"`` (and the intermediate keys: ``"voxel_grid"``, ``("logits", h)``,
``("scaled_logits", h)``, ``("action_index", h)``, ``"neighbourhood_score"``, ``("signals", ...)``).
Every stage is deterministic.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from tensordict.nn import TensorDictSequential

from uatorchrl.modules.actor import VoxelActor
from uatorchrl.modules.decoder import KeyframeActionDecoder
from uatorchrl.modules.help_request import HelpRequest
from uatorchrl.modules.per_task_selector import PerTaskSelector
from uatorchrl.modules.selector import UncertaintyAwareSelector
from uatorchrl.modules.signals import UncertaintySignals
from uatorchrl.modules.success_predictor import SuccessModel, SuccessPredictor
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.modules.voxelizer import Voxelizer
from uatorchrl.strategies import (
    ABSTAIN,
    BASE_STRATEGIES,
    STRATEGIES,
    Strategy,
    base_strategy,
    is_abstain,
)

# the strategy names live in uatorchrl.strategies (no imports: the reports read them); the
# policy re-exports them, as its callers import them from here
__all__ = [
    "ABSTAIN",
    "BASE_STRATEGIES",
    "STRATEGIES",
    "Strategy",
    "base_strategy",
    "is_abstain",
    "make_policy",
]


def make_policy(
    actor: VoxelActor,
    strategy: Strategy = "ua-calibrated",
    *,
    scaler: TemperatureScaler | None = None,
    signals: bool = True,
    tau: float | None = None,
    distance: str = "euclidean",
    selection: Literal["exact", "sparse", "restricted", "region", "level"] = "exact",
    success_model: SuccessModel | None = None,
    help_threshold: float | None = None,
    help_rule: Literal["first", "max"] = "max",
    per_task: Mapping[str, Mapping[str, Any]] | None = None,
    missing_task: Literal["error", "greedy"] = "error",
    **selector_kwargs,
) -> TensorDictSequential:
    """Build the deployed policy for one strategy.

    Args:
        actor: a (pre-trained) :class:`~uatorchrl.modules.actor.VoxelActor`; put in eval mode.
        strategy: ``"greedy"``, ``"ua-uncalibrated"``, ``"ua-calibrated"``, or one of them with
            ``"+abstain"`` (then ``success_model`` and ``help_threshold`` are required).
        scaler: the fitted temperatures; required for ``"ua-calibrated"`` (it is made strict, so
            a task without a temperature is an error rather than a silent T = 1). Given to the
            other strategies, it changes no action: it only feeds the calibrated signals.
        signals: append :class:`~uatorchrl.modules.signals.UncertaintySignals` (the per-keyframe
            log's ``("signals", ...)`` keys) after the selector.
        tau, distance: the neighbourhood (see :func:`~uatorchrl.modules.selector.select_voxel`);
            ``tau=None``: 5.0 voxels, or ``tau_cm=`` in ``selector_kwargs``.
        selection: ``"exact"`` (Algorithm 1), ``"sparse"`` (Algorithm 2), ``"restricted"``
            (Algorithm 1 over the voxels with ``p >= beta * max p``), ``"region"`` (the most
            probable voxel of the heaviest connected region) or ``"level"`` (``"restricted"`` at
            the argmax's height: the gripper's height is never changed).
        success_model, help_threshold, help_rule: an ``"+abstain"`` strategy's fitted
            :class:`~uatorchrl.modules.success_predictor.SuccessModel` (features read from the
            signals, the keyframe index from the env's ``"keyframe"``), its certified risk
            threshold and the rule it was certified for (``"first"`` or ``"max"``,
            :class:`~uatorchrl.modules.help_request.HelpRequest`).
        per_task: per-task selector settings ``{task: UncertaintyAwareSelector keyword
            arguments}`` (``method``, ``tau``, ``beta``, ...): an uncertainty-aware strategy then
            deploys each task's own neighbourhood
            (:class:`~uatorchrl.modules.per_task_selector.PerTaskSelector`, routed by the
            observation's ``"task"``) instead of ``tau`` / ``distance`` / ``selection`` /
            ``selector_kwargs``; greedy ignores it.
        missing_task: what a task outside ``per_task`` gets: ``"error"`` (default) or
            ``"greedy"`` (with a warning).
        **selector_kwargs: passed to :class:`~uatorchrl.modules.selector.UncertaintyAwareSelector`:
            Algorithm 2's ``search_size``, ``search_step``, ...; ``beta``; ``region_threshold``,
            ``connectivity``; ``tau_cm``, ``search_size_cm`` (the voxel size then comes from
            ``("observation", "scene_bounds")``, as the voxelizer's box).

    Raises:
        ValueError: an unknown strategy, ``"ua-calibrated"`` without a scaler, an ``"+abstain"``
            strategy without a model or threshold (or a model on calibrated signals without a
            scaler).

    Examples:
        >>> from uatorchrl.modules.actor import VoxelActorConfig
        >>> actor = VoxelActor.from_config(VoxelActorConfig(voxels=8, patch=4, feat_dim=8,
        ...     n_latents=4, latent_dim=16, depth=1, heads=2))
        >>> [type(m).__name__ for m in make_policy(actor, "greedy").module]
        ['Voxelizer', 'VoxelActor', 'UncertaintyAwareSelector', 'UncertaintySignals', 'KeyframeActionDecoder']
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {STRATEGIES}")
    abstain = is_abstain(strategy)
    if abstain:
        if success_model is None or help_threshold is None:
            raise ValueError(
                f"strategy {strategy!r} needs success_model= (load_success_model('<"
                "success_model.json>'), `uatorchrl failure` writes it) and help_threshold= (its "
                "certified threshold in uncertainty.json)"
            )
        if scaler is None and any(f.startswith("calibrated/") for f in success_model.features):
            raise ValueError(
                f"the success model reads calibrated signals {success_model.features}: pass "
                "scaler= (the temperatures it was fitted with)"
            )
        signals = True  # the predictor reads them
    strategy = base_strategy(strategy)
    cfg = actor.config
    actor.eval()
    modules = [Voxelizer(voxels=cfg.voxels), actor]
    logits_key = "logits"
    if strategy == "ua-calibrated":
        if scaler is None:
            raise ValueError(
                "strategy 'ua-calibrated' needs the fitted temperatures: pass scaler="
                "TemperatureScaler.load('<temperatures.json>') (`uatorchrl calibrate` writes it)"
            )
        logits_key = "scaled_logits"
    if scaler is not None:
        scaler.strict = True
        modules.append(scaler)  # the other strategies select on the raw logits
    method = "greedy" if strategy == "greedy" else selection
    if per_task is not None and strategy != "greedy":
        modules.append(
            PerTaskSelector.from_table(
                per_task, grid_size=cfg.voxels, logits_key=logits_key, missing=missing_task
            )
        )
    else:
        modules.append(
            UncertaintyAwareSelector(
                method=method,
                tau=tau,
                distance=distance,
                grid_size=cfg.voxels,
                logits_key=logits_key,
                **selector_kwargs,
            )
        )
    if signals:
        modules.append(UncertaintySignals())
    if abstain:
        modules.append(SuccessPredictor(success_model, keyframe_key="keyframe"))
        modules.append(HelpRequest(help_threshold, rule=help_rule))
    modules.append(KeyframeActionDecoder(cfg.voxels, cfg.rotation_bins))
    return TensorDictSequential(*modules)
