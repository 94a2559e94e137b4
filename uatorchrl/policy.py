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

**Your own policy.** ``make_policy`` takes any TensorDict module in place of our
:class:`~uatorchrl.modules.actor.VoxelActor` if it honours :data:`POLICY_CONTRACT`: it reads the
keyframe env's observation (whatever keys it needs, e.g. ``("observation", "point_cloud",
"xyz")``) and writes float logits ``("logits", "translation")`` ``[*B, V, V, V]`` over the
observation's ``("observation", "scene_bounds")`` box cut into ``V`` voxels per axis (dims x, y,
z), ``("logits", "rotation")`` ``[*B, 3, R]`` (``R`` bins of ``360 / R`` degrees per euler axis),
``("logits", "gripper")`` ``[*B, 2]`` and ``("logits", "collision")`` ``[*B, 2]``; ``V`` and ``R``
come from ``voxels=`` / ``rotation_bins=`` or the module's attributes of those names. No voxelizer
is prepended: the module makes its own grid.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from tensordict.nn import TensorDictModuleBase, TensorDictSequential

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
    "POLICY_CONTRACT",
    "STRATEGIES",
    "Strategy",
    "base_strategy",
    "is_abstain",
    "make_policy",
]

POLICY_CONTRACT: tuple[tuple[str, str], ...] = (
    ("logits", "translation"),
    ("logits", "rotation"),
    ("logits", "gripper"),
    ("logits", "collision"),
)
"""The keys a policy module must write for the scaler, the selector and the decoder (see the
module docstring for their shapes)."""


def _policy_stages(actor, voxels: int | None, rotation_bins: int | None):
    """``(leading modules, V, R)`` of our actor (voxelizer + actor) or of a foreign module."""
    if isinstance(actor, VoxelActor):
        cfg = actor.config
        return [Voxelizer(voxels=cfg.voxels), actor], cfg.voxels, cfg.rotation_bins
    if not isinstance(actor, TensorDictModuleBase):
        raise TypeError(
            f"make_policy needs a VoxelActor or a TensorDict module writing {list(POLICY_CONTRACT)}"
            f", got {type(actor).__name__}: wrap your model in tensordict.nn.TensorDictModule"
        )
    written = {k if isinstance(k, tuple) else (k,) for k in actor.out_keys}
    missing = [k for k in POLICY_CONTRACT if k not in written]
    if missing:
        raise ValueError(
            f"the policy module writes {sorted(map(str, written))}, not {missing}: a policy "
            "module must write the four heads' logits (uatorchrl.policy.POLICY_CONTRACT)"
        )
    v = voxels if voxels is not None else getattr(actor, "voxels", None)
    r = rotation_bins if rotation_bins is not None else getattr(actor, "rotation_bins", None)
    if not (isinstance(v, int) and v > 0 and isinstance(r, int) and r > 0):
        raise ValueError(
            f"a policy module of your own needs its grid size and rotation bins: pass "
            f"voxels=<V> and rotation_bins=<R> (or set them as its attributes), got {v!r}, {r!r}"
        )
    return [actor], v, r


def make_policy(
    actor: VoxelActor | TensorDictModuleBase,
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
    voxels: int | None = None,
    rotation_bins: int | None = None,
    **selector_kwargs,
) -> TensorDictSequential:
    """Build the deployed policy for one strategy.

    Args:
        actor: a (pre-trained) :class:`~uatorchrl.modules.actor.VoxelActor`, or a TensorDict
            module of your own that honours :data:`POLICY_CONTRACT` (module docstring); put in
            eval mode.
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
        voxels, rotation_bins: a policy module of your own: its grid size ``V`` and rotation
            bins ``R`` (default: its attributes ``voxels`` / ``rotation_bins``); ignored for a
            :class:`~uatorchrl.modules.actor.VoxelActor` (its config has them).
        **selector_kwargs: passed to :class:`~uatorchrl.modules.selector.UncertaintyAwareSelector`:
            Algorithm 2's ``search_size``, ``search_step``, ...; ``beta``; ``region_threshold``,
            ``connectivity``; ``tau_cm``, ``search_size_cm`` (the voxel size then comes from
            ``("observation", "scene_bounds")``, as the voxelizer's box).

    Raises:
        ValueError: an unknown strategy, ``"ua-calibrated"`` without a scaler, an ``"+abstain"``
            strategy without a model or threshold (or a model on calibrated signals without a
            scaler), a policy module that does not write the contract's keys or lacks ``V`` /
            ``R``.
        TypeError: an ``actor`` that is not a TensorDict module.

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
    modules, n_voxels, n_bins = _policy_stages(actor, voxels, rotation_bins)
    actor.eval()
    shared = len(modules)  # what every strategy of one actor computes alike (LockstepPolicy)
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
                per_task, grid_size=n_voxels, logits_key=logits_key, missing=missing_task
            )
        )
    else:
        modules.append(
            UncertaintyAwareSelector(
                method=method,
                tau=tau,
                distance=distance,
                grid_size=n_voxels,
                logits_key=logits_key,
                **selector_kwargs,
            )
        )
    if signals:
        modules.append(UncertaintySignals())
    if abstain:
        modules.append(SuccessPredictor(success_model, keyframe_key="keyframe"))
        modules.append(HelpRequest(help_threshold, rule=help_rule))
    modules.append(KeyframeActionDecoder(n_voxels, n_bins))
    policy = TensorDictSequential(*modules)
    policy.shared_stages = shared
    return policy
