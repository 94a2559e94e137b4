"""Typed configuration of every recipe and command: one schema each, one place for each default.

Each command (``uatorchrl <command>``, ``recipes/<command>.py``) reads an OmegaConf *structured
config*: a dataclass below gives the keys, their types and defaults; a YAML file (the command's
``recipes/configs/<command>.yaml``, or ``--config FILE``) and ``key=value`` overrides are merged
on top, in that order. Nested keys merge (``collector.workers=2`` changes one field), values are
parsed as YAML (``tasks=[PickCube-v1,PushCube-v1]``, ``tau=null``), and an unknown key or a value
of the wrong type is a :class:`~uatorchrl.errors.ConfigError` that names the key and the keys
that exist. These are TorchRL's recipes' configs (hydra's override syntax), usable with
``hydra`` too: ``ConfigStore.instance().store(name="evaluate", node=EvaluateConfig)``.

Examples:
    >>> cfg = load_config(EvaluateConfig, overrides=["episodes=3", "selector.tau=2"])
    >>> cfg.episodes, cfg.selector.tau, cfg.selector.method
    (3, 2.0, 'exact')
    >>> load_config(EvaluateConfig, overrides=["episods=3"])
    Traceback (most recent call last):
    ...
    uatorchrl.errors.ConfigError: unknown config key 'episods' (from the command line); the keys are: ...
"""

# No `from __future__ import annotations`: OmegaConf reads the field types at run time.

import dataclasses
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from uatorchrl.errors import ConfigError

# Kept free of torch and the modules (the command line parses and reports a bad key at once).
DEFAULT_TAU = 5.0
"""The selector's ``tau`` (voxels, ``"euclidean"``) when neither ``tau`` nor ``tau_cm`` is given
(the authors' released setting); :mod:`uatorchrl.modules.selector` reads it from here."""

__all__ = [
    "CONFIG_DIR",
    "DEFAULT_CHECKPOINT",
    "DEFAULT_DEMOS",
    "AbstainConfig",
    "CalibrateConfig",
    "CollectorConfig",
    "ConformalSetsConfig",
    "DemosConfig",
    "EvaluateConfig",
    "ExportTrajectoriesConfig",
    "FailureConfig",
    "FaithfulnessConfig",
    "ImportTrajectoriesConfig",
    "ModelConfig",
    "OnlineCheckConfig",
    "SelectorConfig",
    "StudyConfig",
    "SweepConfig",
    "TrainConfig",
    "VariationConfig",
    "config_help",
    "load_config",
]

DEFAULT_CHECKPOINT = "checkpoints/policy.pt"
"""The shipped policy checkpoint (relative to the repository root)."""
DEFAULT_DEMOS = "data/demos"
"""Where ``uatorchrl demos`` writes expert demonstrations and the others read them."""
CONFIG_DIR = Path(__file__).resolve().parents[1] / "recipes" / "configs"
"""The recipes' YAML files (in a source checkout)."""


def _help(text: str, default: Any = MISSING, factory: Any = None) -> Any:
    """A dataclass field with a help text (shown by ``uatorchrl <command> --help``)."""
    if factory is not None:
        return field(default_factory=factory, metadata={"help": text})
    return field(default=default, metadata={"help": text})


# ---------------------------------------------------------------------- shared groups
@dataclass
class SelectorConfig:
    """How the uncertainty-aware strategies choose the translation voxel."""

    method: str = _help(
        "exact: Algorithm 1 over the whole grid; sparse: Algorithm 2; restricted: Algorithm 1 "
        "over voxels with p >= beta * max p; region: most probable voxel of the heaviest region; "
        "level: restricted at the argmax's height",
        "exact",
    )
    tau: float = _help(
        "neighbourhood radius in voxels (5.0: the authors' released setting)", DEFAULT_TAU
    )
    distance: str = _help("euclidean: |a - a'| < tau; squared: |a - a'|^2 < tau", "euclidean")
    search_size: float | None = _help("Algorithm 2's search box side D (voxels)", None)
    search_step: int = _help("Algorithm 2's sampling step inside the box (released code: 2)", 1)
    alpha: float | None = _help(
        "Algorithm 2's probability threshold (null: 1/|A|, the paper; released code: 1e-6)", None
    )
    top_k: int = _help("Algorithm 2 keeps at most this many actions above alpha", 4000)
    center: str = _help(
        "Algorithm 2's box centre: mean of the kept voxels (paper) or trunc (released code)",
        "mean",
    )
    ties: str = _help(
        "Algorithm 2's ties: paper (greedy if among the best, else the first) or released "
        "(any tie: the most probable kept action)",
        "paper",
    )
    beta: float = _help(
        "restricted: score only voxels with p >= beta * max p (0: exact, 1: greedy)", 0.3
    )
    region_threshold: float = _help(
        "region: voxels with p >= region_threshold * max p form the connected regions", 0.05
    )
    connectivity: int = _help("region: voxel neighbours, 6 (faces), 18 or 26 (corners too)", 6)
    tau_cm: float | None = _help(
        "tau as a radius in cm (voxel size from the scene bounds); set: replaces tau", None
    )
    search_size_cm: float | None = _help("D in cm; set: replaces search_size", None)


@dataclass
class CollectorConfig:
    """How episodes are run: TorchRL collectors, locally or on a Ray cluster."""

    workers: int = _help("1: torchrl Collector; more: MultiSyncCollector (one env each)", 1)
    backend: str = _help("local, or ray (torchrl's Ray collector; pip install -e .[ray])", "local")
    ray_address: str | None = _help(
        "a running Ray cluster (e.g. ray://head:10001 or head:6379); null: a local one", None
    )
    max_keyframes: int | None = _help(
        "keyframes after which an episode is cut (the collector's max_frames_per_traj)", None
    )
    max_keyframes_per_task: dict[str, int] = _help(
        "per-task cuts overriding max_keyframes for the tasks named, e.g. "
        "{PickCube-v1: 6, StackPyramid-v1: 16}",
        factory=dict,
    )
    lockstep: bool = _help(
        "run the strategies in one episode while they choose greedy's action; re-run only "
        "the episodes where one chose otherwise (identical results, fewer episodes)",
        False,
    )
    branching: bool = _help(
        "one worker pool for every task and strategy; strategies share an episode until their "
        "actions differ, then branch off it (identical results, faster; local backend, no video)",
        False,
    )
    episode_timeout_s: float | None = _help(
        "branching: seconds an episode may run before its worker counts as hung (the run then "
        "stops, naming task and seed); null: no limit",
        1800.0,
    )


@dataclass
class ModelConfig:
    """The voxel actor: a named configuration, optionally with fields changed (null: keep)."""

    name: str = _help("cpu (48^3, conv decoder) or peract (100^3, PerAct's sizes)", "cpu")
    voxels: int | None = _help("voxels per grid side", None)
    patch: int | None = _help("patch side of the 3D patchify conv", None)
    feat_dim: int | None = _help("voxel feature channels", None)
    n_latents: int | None = _help("PerceiverIO latents", None)
    latent_dim: int | None = _help("latent width", None)
    depth: int | None = _help("self-attention layers", None)
    heads: int | None = _help("attention heads", None)
    head_hidden: int | None = _help("hidden width of the rotation/gripper/collision MLP", None)
    lang_dim: int | None = _help("instruction embedding width", None)
    decoder: str | None = _help("conv (PerAct's) or linear (pixel-shuffle, faster)", None)

    def overrides(self) -> dict[str, Any]:
        """The fields set here, as ``VoxelActorConfig.named(name, **overrides)`` takes them."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "name" and getattr(self, f.name) is not None
        }


@dataclass
class VariationConfig:
    """Deployment variation of the keyframe env (uatorchrl/envs/variations.py); off by default."""

    preset: str | None = _help(
        "null (off), distractors, camera_shift, stale_calibration or depth_noise; '+' combines "
        "them (e.g. distractors+depth_noise)",
        None,
    )
    magnitude: float = _help("scales the preset (1: its default strength)", 1.0)


# ---------------------------------------------------------------------- commands
@dataclass
class DemosConfig:
    """``uatorchrl demos``: record expert keyframe demonstrations (resumable)."""

    tasks: list[str] = _help('task names, or ["all"]', factory=lambda: ["all"])
    split: str = _help("train, calib or test (disjoint seed ranges)", "train")
    episodes: int = _help("successful episodes per task", 25)
    out: str = _help("demo root directory", DEFAULT_DEMOS)
    seed_start: int = _help("first seed offset inside the split", 0)
    max_attempts: int | None = _help("seeds tried per task at most (null: 4 * episodes + 10)", None)
    verify_replay: bool = _help(
        "keep an expert success only if its keyframes replay successfully", True
    )
    allow_version_mismatch: bool = _help(
        "add episodes to a split recorded with other package versions", False
    )
    progress: bool = _help("progress bars", True)
    reference_manifest: str | None = _help(
        "an earlier generation's manifest.json: its skipped seeds are not run again", None
    )
    variation: VariationConfig = _help(
        "what the keyframe env varies (distractors, cameras, depth)", factory=VariationConfig
    )


@dataclass
class FaithfulnessConfig:
    """``uatorchrl faithfulness``: do the experts' keyframes replay through the keyframe env?"""

    tasks: list[str] = _help('task names, or ["all"]', factory=lambda: ["all"])
    episodes: int = _help("expert episodes per task (seeds seed_start...)", 20)
    seed_start: int = _help("first seed", 0)
    out: str | None = _help("also write the markdown table here", None)
    json: str | None = _help("also write the rows as JSON here", None)
    progress: bool = _help("progress bars", True)


@dataclass
class ImportTrajectoriesConfig:
    """``uatorchrl import-trajectories``: ManiSkill .h5 demos -> faithful keyframe demos."""

    traj_path: str = _help("the ManiSkill .h5 file (its .json beside it)", MISSING)
    out: str = _help("demo root directory to add the episodes to", DEFAULT_DEMOS)
    split: str = _help("split to import into (its seed range must hold the file's seeds)", "train")
    task: str | None = _help("null: the file's env id", None)
    max_episodes: int | None = _help("examine only the file's first N episodes", None)
    check_split_seeds: bool = _help("refuse seeds outside the split's range", True)
    progress: bool = _help("progress bar", True)


@dataclass
class ExportTrajectoriesConfig:
    """``uatorchrl export-trajectories``: keyframe demos -> a ManiSkill .h5 + .json file."""

    task: str = _help("the task whose demos to export", MISSING)
    out: str = _help("the .h5 file to write (the .json is written beside it)", MISSING)
    demos: str = _help("demo root directory", DEFAULT_DEMOS)
    split: str = _help("demo split", "train")
    progress: bool = _help("progress bar", True)


@dataclass
class TrainConfig:
    """``uatorchrl train``: behaviour cloning of the voxel actor on expert keyframes."""

    demos: str = _help("demo root directory", DEFAULT_DEMOS)
    tasks: list[str] = _help('task names, or ["all"]', factory=lambda: ["PickCube-v1"])
    split: str = _help("demo split to train on", "train")
    model: ModelConfig = _help("the voxel actor", factory=ModelConfig)
    steps: int = _help(
        "total optimisation steps (a finished run resumed with more: a warm restart)", 1000
    )
    batch: int = _help("keyframes per step", 8)
    lr: float = _help("peak learning rate (Adam)", 5e-4)
    weight_decay: float = _help("Adam weight decay", 0.0)
    lr_schedule: str = _help("constant, or cosine (linear warm-up, cosine decay to 0)", "constant")
    warmup: int = _help("linear warm-up steps (cosine only)", 0)
    val_fraction: float = _help("episodes held out per task for validation", 0.1)
    val_every: int = _help("validate every N steps", 100)
    log_every: int = _help("log training scalars every N steps", 10)
    checkpoint_every: int = _help("write <out>/checkpoint.pt every N steps", 100)
    snapshots: list[float] = _help(
        "also export <out>/policy_<step>.pt at these fractions of steps (quality curve)",
        factory=list,
    )
    out: str = _help("run directory", "runs/default")
    resume: bool = _help("continue from <out>/checkpoint.pt", False)
    init: str | None = _help(
        "fine-tune: start from this policy or training checkpoint's weights, model config "
        "(it replaces model.*) and vocabulary, with a fresh optimiser and schedule; null: random",
        None,
    )
    episodes_per_task: int | None = _help(
        "train on the first N episodes per task (by seed) of those not held out; null: all", None
    )
    time_limit_minutes: float | None = _help(
        "stop (checkpointed, resumable) after this many minutes of this run; null: no limit", None
    )
    bf16: bool = _help("bfloat16 autocast for the forward pass", False)
    augment: bool = _help("SE(3) augmentation (PerAct's)", True)
    seed: int = _help("random seed", 0)
    device: str = _help("cpu or cuda", "cpu")
    threads: int | None = _help("torch CPU threads (null: torch's default)", None)
    logger: str = _help("csv, tensorboard, wandb or mlflow (torchrl loggers)", "csv")
    progress: bool = _help("progress bar", True)


@dataclass
class CalibrateConfig:
    """``uatorchrl calibrate``: fit per-task temperatures on the calibration demonstrations."""

    checkpoint: str = _help("policy or training checkpoint", DEFAULT_CHECKPOINT)
    demos: str = _help("demo root directory", DEFAULT_DEMOS)
    tasks: list[str] | None = _help("null: the checkpoint's tasks", None)
    split: str = _help("demo split to calibrate on", "calib")
    episodes: int = _help("calibration episodes per task (the paper's 25)", 25)
    per_head: bool = _help("one temperature per head instead of the paper's shared one", False)
    bins: int = _help("reliability-diagram / ECE bins", 15)
    folds: int = _help(
        "episode folds for the cross-validated held-out NLL (shared, per-head, T=1); 0: off", 5
    )
    bootstrap: int = _help(
        "episode-bootstrap resamples for the 95% intervals (translation ECE; translation and "
        "joint NLL); 0: off",
        2000,
    )
    batch: int = _help("keyframes per forward pass", 8)
    plots: bool = _help("reliability diagrams under <out>/reliability (false: tables only)", True)
    compare_temperatures: str | None = _help(
        "another temperatures.json (e.g. the nominal one) to report on these demos too", None
    )
    out: str | None = _help("null: <checkpoint dir>/calibration", None)
    write_shipped: bool = _help(
        "allow writing into the repository's shipped checkpoints/ and docs/ (off: an error)",
        False,
    )
    threads: int | None = _help("torch CPU threads", None)


@dataclass
class SweepConfig:
    """``uatorchrl sweep``: choose tau (and D) by cross-validation on the calibration split."""

    checkpoint: str = _help("policy or training checkpoint", DEFAULT_CHECKPOINT)
    demos: str = _help("demo root directory", DEFAULT_DEMOS)
    tasks: list[str] | None = _help("null: the checkpoint's tasks", None)
    split: str = _help("demo split", "calib")
    episodes: int = _help("calibration episodes per task", 25)
    folds: int = _help("cross-validation folds (split by episode)", 5)
    taus: list[float] = _help(
        "neighbourhood radii to try (voxels)", factory=lambda: [1.5, 2.0, 3.0, 4.0, 5.0, 7.0]
    )
    distances: list[str] = _help("euclidean and/or squared", factory=lambda: ["euclidean"])
    search_sizes: list[float] = _help("Algorithm 2's D values to try as well", factory=list)
    betas: list[float] = _help(
        "restricted (Algorithm 1 over p >= beta max p): beta values to try, crossed with taus",
        factory=list,
    )
    region_thresholds: list[float] = _help(
        "region (most probable voxel of the heaviest region): thresholds to try", factory=list
    )
    released: bool = _help(
        "also try the authors' released setting (Algorithm 2: alpha 1e-6, top 4000, D 20 step "
        "2, truncated centre, their tie rule, tau 5 Euclidean)",
        False,
    )
    tolerance: float = _help("a hit: the chosen voxel within this many voxels of the expert's", 2.0)
    calibrated: bool = _help("select on temperature-scaled logits (fitted per fold)", True)
    temperature_modes: list[str] = _help(
        "T for the translation logits, per fold: shared (all heads, the paper) and/or per_head "
        "(translation's own T); candidates are crossed with these",
        factory=lambda: ["shared"],
    )
    batch: int = _help("keyframes per forward pass", 8)
    out: str | None = _help("null: <checkpoint dir>/calibration/selector.json", None)
    write_shipped: bool = _help(
        "allow writing into the repository's shipped checkpoints/ and docs/ (off: an error)",
        False,
    )
    threads: int | None = _help("torch CPU threads", None)


@dataclass
class AbstainConfig:
    """The help request of the ``<strategy>+abstain`` strategies (``uatorchrl failure``'s output)."""

    report: str | None = _help(
        "uncertainty.json of `uatorchrl failure` on calib rollouts (threshold, rule, model)", None
    )
    epsilon: float = _help("whose certified threshold: the failure rate allowed when accepted", 0.2)
    model: str | None = _help("success_model.json (null: the one beside the report)", None)
    threshold: float | None = _help("a risk threshold instead of the report's (uncertified)", None)
    rule: str | None = _help("first or max (null: the report's selective_risk)", None)


@dataclass
class EvaluateConfig:
    """``uatorchrl evaluate``: deployment strategies on held-out seeds, paired, resumable."""

    checkpoint: str = _help("policy checkpoint", DEFAULT_CHECKPOINT)
    temperatures: str | None = _help(
        "temperature file (null: <checkpoint dir>/calibration/temperatures.json)", None
    )
    selector_file: str | None = _help(
        "uatorchrl sweep's selector.json; its choice replaces selector.* (command line wins)",
        None,
    )
    profile: str | None = _help(
        "a deployment profile (uatorchrl tune): each task's own selector for the ua-* "
        "strategies, in place of selector.* and selector_file",
        None,
    )
    tasks: list[str] | None = _help("null: the tasks the checkpoint was trained on", None)
    strategies: list[str] = _help(
        "greedy, ua-uncalibrated, ua-calibrated; any of them +abstain (needs abstain.*)",
        factory=lambda: ["greedy", "ua-uncalibrated", "ua-calibrated"],
    )
    episodes: int = _help("test seeds per task (the same seeds for every strategy)", 50)
    split: str = _help("seed split", "test")
    seed_offset: int = _help("first seed inside the split", 0)
    selector: SelectorConfig = _help("the uncertainty-aware selector", factory=SelectorConfig)
    abstain: AbstainConfig = _help(
        "the help request of the +abstain strategies", factory=AbstainConfig
    )
    collector: CollectorConfig = _help("how episodes run", factory=CollectorConfig)
    cameras: str = _help("camera set of the keyframe env", "default")
    variation: VariationConfig = _help(
        "what the keyframe env varies (distractors, cameras, depth)", factory=VariationConfig
    )
    video: int = _help("write an mp4 of the first N episodes per task and strategy", 0)
    out: str = _help("results directory (resumes what is there)", "outputs/evaluate")
    threads: int = _help("torch threads of the main process", 1)
    bootstrap: int = _help("paired-bootstrap resamples for the CI", 10000)
    logger: str | None = _help("also log the success table to csv/tensorboard/wandb/mlflow", None)
    progress: bool = _help("progress bar", True)


@dataclass
class OnlineCheckConfig:
    """``uatorchrl online-check``: the sweep's best candidates vs greedy on calib-split seeds."""

    checkpoint: str = _help("policy checkpoint", DEFAULT_CHECKPOINT)
    selector_file: str = _help(
        "the sweep's selector.json (read for its candidates, updated with the winner)",
        "checkpoints/calibration/selector.json",
    )
    temperatures: str | None = _help(
        "shared temperatures (uatorchrl calibrate)", "checkpoints/calibration/temperatures.json"
    )
    per_head_temperatures: str | None = _help(
        "per-head temperatures, for per_head candidates (uatorchrl calibrate per_head=true)", None
    )
    top: int = _help("how many of the best offline candidates run online", 4)
    include_released: bool = _help(
        "also run the authors' released setting (sweep RELEASED, shared T), whatever its "
        "offline rank",
        False,
    )
    tasks: list[str] | None = _help("null: the checkpoint's tasks", None)
    split: str = _help("seed split (calib only: test seeds never choose)", "calib")
    seed_offset: int = _help("first seed inside the split (past the calibration demos')", 500)
    episodes: int = _help("seeds per task", 20)
    tie_episodes: float = _help(
        "candidates within this many episodes per task of the best are tied", 1.0
    )
    workers: int = _help("collector worker processes (branching)", 2)
    episode_timeout_s: float | None = _help(
        "seconds an episode may run before its worker counts as hung (null: no limit)", 1800.0
    )
    max_keyframes: int | None = _help("keyframes after which an episode is cut", None)
    max_keyframes_per_task: dict[str, int] = _help(
        "per-task cuts overriding max_keyframes for the tasks named", factory=dict
    )
    variation: VariationConfig = _help(
        "the deployment variation to choose under (its calib seeds; off: the nominal env)",
        factory=VariationConfig,
    )
    out: str = _help("where the episodes go (resumes what is there)", "outputs/online_check")
    write_shipped: bool = _help(
        "allow writing into the repository's shipped checkpoints/ and docs/ (off: an error)",
        False,
    )
    threads: int = _help("torch threads of the main process", 1)


@dataclass
class TuneConfig:
    """``uatorchrl tune``: each task's selector chosen by rollouts on calib-split seeds."""

    checkpoint: str = _help("policy checkpoint", DEFAULT_CHECKPOINT)
    temperatures: str = _help(
        "shared temperatures the candidates run on (uatorchrl calibrate)",
        "checkpoints/calibration/temperatures.json",
    )
    candidates: list[str] = _help(
        "candidate selectors (uatorchrl/evaluation/tune.py CANDIDATES), in tie order",
        factory=lambda: [
            "restricted-1.5",
            "exact-2",
            "exact-3",
            "exact-5",
            "released",
            "region",
            "level-5",
        ],  # fmt: skip
    )
    tasks: list[str] | None = _help("null: the checkpoint's tasks", None)
    seed_offset: int = _help(
        "first calib-split seed offset (past every seed an earlier stage used)", 2000
    )
    looks: list[int] = _help(
        "seeds per policy at each look of the elimination; the last is the cap",
        factory=lambda: [20, 40, 60, 80],
    )
    alpha: float = _help("per task, P(the best candidate is eliminated) <= alpha", 0.10)
    guard_alpha: float = _help(
        "the guard: the winner replaces greedy only if its one-sided McNemar p < this", 0.05
    )
    workers: int = _help("collector worker processes (branching)", 2)
    episode_timeout_s: float | None = _help(
        "seconds an episode may run before its worker counts as hung (null: no limit)", 1800.0
    )
    max_keyframes: int | None = _help("keyframes after which an episode is cut", None)
    max_keyframes_per_task: dict[str, int] = _help(
        "per-task cuts overriding max_keyframes for the tasks named", factory=dict
    )
    out: str = _help("where the episodes and tune.json go (resumes what is there)", "outputs/tune")
    profile: str | None = _help("the deployment profile written (null: <out>/profile.json)", None)
    write_shipped: bool = _help(
        "allow writing into the repository's shipped checkpoints/ and docs/ (off: an error)",
        False,
    )
    threads: int = _help("torch threads of the main process", 1)


@dataclass
class StudyConfig:
    """``uatorchrl study``: study.json (paired comparisons, Holm) from evaluation folders."""

    arms: list[str] = _help(
        'arms "name=<evaluate folder>[:<strategy>]" (strategy defaults to the name)',
        factory=lambda: [
            "greedy=outputs/study",
            "ua-calibrated=outputs/study",
            "ua-uncalibrated=outputs/study",
        ],
    )
    primary: list[str] = _help(
        'the primary comparison(s), "a vs b"', factory=lambda: ["ua-calibrated vs greedy"]
    )
    secondary: list[str] = _help(
        'secondary comparisons "a vs b" (Holm-corrected together)',
        factory=lambda: ["ua-uncalibrated vs greedy", "ua-calibrated vs ua-uncalibrated"],
    )
    secondary_seeds: int | None = _help(
        "secondary comparisons on the first this many seeds per task both arms ran (the plan: "
        "100); null: every shared seed",
        None,
    )
    tasks: list[str] | None = _help("null: every task an arm ran", None)
    across_policies: bool = _help(
        "arms may come from different checkpoints (policies compared on the same seeds; each "
        "arm records its checkpoint_sha256); off: refused",
        False,
    )
    moves_baseline: str | None = _help(
        "the arm the selector moves are paired with (study.json's selector_moves: every other "
        "arm with a keyframe log); null: none",
        "greedy",
    )
    temperatures: str | None = _help("temperatures.json for the gain-vs-log-T panel", None)
    gain_figures: list[str] = _help(
        'further comparisons "a vs b" of study.json drawn like the first one, each as '
        "gain_per_task_<a>_vs_<b>.png beside it (no log-T panel); empty: none",
        factory=list,
    )
    variations: list[str] = _help(
        'deployment variations "name@magnitude=<evaluate folder>" (one run per variation and '
        "magnitude, every strategy in it; nominal@0=<folder> for the unvaried env); empty: none",
        factory=list,
    )
    variation_comparisons: list[str] = _help(
        'comparisons per variation, "a vs b" (strategies of its folder)',
        factory=lambda: ["ua-calibrated vs greedy", "ua-uncalibrated vs greedy"],
    )
    variations_out: str = _help("where variations.json goes", "outputs/report/variations.json")
    quality: list[str] = _help(
        'policy snapshots "name@step=<evaluate folder>" (both strategies of quality_comparison '
        "in each; the final policy's study folder too): the gain against policy quality, on "
        "the seeds every folder ran; empty: none",
        factory=list,
    )
    quality_comparison: str = _help(
        "the quality curve's comparison, \"a vs b\" (quality: b's success)",
        "ua-calibrated vs greedy",
    )
    quality_out: str = _help(
        "where quality.json goes (gain_vs_quality.png beside it)", "outputs/report/quality.json"
    )
    profile: str | None = _help(
        "the deployment profile a tuned arm deployed (study.json's profiles: each task's "
        "selector and the evidence that chose it); null: none",
        None,
    )
    bootstrap: int = _help("paired-bootstrap resamples", 10000)
    seed: int = _help("bootstrap seed", 0)
    out: str = _help("where study.json goes (the figure beside it)", "outputs/report/study.json")
    write_shipped: bool = _help(
        "allow writing into the repository's shipped checkpoints/ and docs/ (off: an error)",
        False,
    )


@dataclass
class ConformalSetsConfig:
    """The conformal voxel sets of ``uatorchrl failure`` (expert keyframes of the demos)."""

    checkpoint: str | None = _help(
        "policy checkpoint whose translation logits are scored; null: no conformal sets", None
    )
    temperatures: str | None = _help(
        "temperature file (null: <checkpoint dir>/calibration/temperatures.json)", None
    )
    calib_demos: str = _help("demo root holding <task>/calib (fits the quantile)", DEFAULT_DEMOS)
    test_demos: str = _help(
        "demo root holding <task>/test (measures coverage; `uatorchrl demos split=test`)",
        DEFAULT_DEMOS,
    )
    tasks: list[str] | None = _help("null: the checkpoint's tasks", None)
    epsilons: list[float] = _help("miscoverage levels", factory=lambda: [0.05, 0.1, 0.2])
    calib_episodes: int | None = _help(
        "calib demos per task (25: those the temperatures were fitted on; null: all)", 25
    )
    test_episodes: int | None = _help("test demos per task (null: all)", None)
    calibrated: bool = _help("temperature-scaled logits (false: raw, T = 1)", True)
    batch: int = _help("keyframes per forward pass", 8)


@dataclass
class FailureConfig:
    """``uatorchrl failure``: failure prediction, selective deployment and conformal sets."""

    calib: str = _help(
        "`uatorchrl evaluate split=calib out=...` folder (fit and thresholds)", "outputs/calib"
    )
    test: str | None = _help(
        "`uatorchrl evaluate` folder of the test split (every reported number); null: fit and "
        "certify the thresholds only (before the test episodes, for a +abstain strategy)",
        "outputs/evaluate",
    )
    out: str = _help("report directory (uncertainty.json, uncertainty.md, PNGs)", "outputs/failure")
    strategy: str = _help(
        "whose episodes to read (greedy, ua-uncalibrated, ua-calibrated)", "ua-calibrated"
    )
    features: list[str] | None = _help(
        "success-predictor features, keyframe-log columns (null: calibrated max_prob and "
        "entropy, neighbourhood_score, keyframe)",
        None,
    )
    epsilons: list[float] = _help(
        "failure rates allowed among accepted episodes", factory=lambda: [0.1, 0.2, 0.3]
    )
    delta: float = _help("Learn then Test: allowed probability of a wrong certificate", 0.1)
    bootstrap: int = _help("episode-bootstrap resamples of the AUROC intervals; 0: off", 2000)
    bins: int = _help("reliability bins of P(success)", 10)
    C: float = _help("inverse L2 strength of the logistic regression", 1.0)
    isotonic: bool = _help("recalibrate its probabilities by isotonic regression", False)
    weighting: str = _help(
        "row weights of the fit: keyframe (each row, a sample of the episodes still running at "
        "its keyframe) or episode (each episode 1, spread over its rows)",
        "keyframe",
    )
    cv_folds: int = _help(
        "k >= 2: choose C and weighting from cv_C x cv_weightings by k-fold cross-validation "
        "over the calib fit episodes (first-keyframe log loss); 0: C and weighting as given",
        0,
    )
    cv_C: list[float] = _help(
        "the C values cross-validation tries", factory=lambda: [0.1, 1.0, 10.0]
    )
    cv_weightings: list[str] = _help(
        "the weightings cross-validation tries", factory=lambda: ["keyframe", "episode"]
    )
    ltt_holdout: float = _help(
        "share of calib episodes kept out of the fit for the thresholds (0: in-sample)", 0.5
    )
    selective_risk: str = _help(
        "first: decide before acting (first keyframe's risk); max: stop at the first alarm",
        "first",
    )
    bound: str = _help("Learn then Test p-value: binomial or hoeffding_bentkus", "binomial")
    min_accepted: int | None = _help("where the test sequence starts (null: its default)", None)
    seed: int = _help("seed of the held-out draw and the bootstraps", 0)
    conformal: ConformalSetsConfig = _help(
        "conformal voxel sets of the expert keyframes", factory=ConformalSetsConfig
    )
    first_keyframe: str | None = _help(
        "folder of the same episodes' regenerated first keyframes (scripts/first_keyframe.py): "
        "adds the epistemic and privileged first-keyframe predictors and help before the first "
        "move; null: off",
        None,
    )
    threads: int | None = _help("torch CPU threads", None)


C = TypeVar("C")


# ---------------------------------------------------------------------- loading
def _key_of(err: OmegaConfBaseException) -> str:
    key = getattr(err, "full_key", None) or getattr(err, "key", None)
    if key:
        return str(key)
    m = re.search(r"[Kk]ey '([^']+)'", str(err))
    return m.group(1) if m else "?"


def _leaf_keys(schema: type) -> list[str]:
    out = []
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(f.type):
            out.extend(f"{f.name}.{k}" for k in _leaf_keys(f.type))
        else:
            out.append(f.name)
    return out


def _open_mappings(node: DictConfig, schema: type) -> None:
    """Let the ``dict`` fields take keys of their own (struct mode, which refuses unknown keys,
    reaches into them otherwise); their value types are still checked."""
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(f.type):
            _open_mappings(node[f.name], f.type)
        elif getattr(f.type, "__origin__", None) is dict:
            OmegaConf.set_struct(node[f.name], False)


def _merge(base: DictConfig, layer: Any, where: str, schema: type) -> DictConfig:
    try:
        return OmegaConf.merge(base, layer)
    except OmegaConfBaseException as err:
        key = _key_of(err)
        msg = str(err).splitlines()[0]
        if "not in struct" in msg or "Key '" in msg and "not" in msg:
            raise ConfigError(
                f"unknown config key {key!r} (from {where}); the keys are: "
                + ", ".join(_leaf_keys(schema))
            ) from None
        raise ConfigError(f"bad value for config key {key!r} (from {where}): {msg}") from None


def parse_overrides(overrides: Sequence[str]) -> DictConfig:
    """``["a=1", "b.c=[x,y]"]`` as an OmegaConf node (values parsed as YAML).

    Raises:
        ConfigError: an item is not ``key=value``.
    """
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise ConfigError(
                f"override {item!r} is not key=value (e.g. episodes=10 or selector.tau=2)"
            )
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as err:
        raise ConfigError(f"cannot parse overrides {list(overrides)}: {err}") from None


def load_config(
    schema: type[C],
    path: str | os.PathLike | None = None,
    overrides: Sequence[str] = (),
) -> C:
    """The schema's defaults, then the YAML file at ``path``, then the ``key=value`` overrides.

    Args:
        schema: one of the ``*Config`` dataclasses.
        path: a YAML file, or ``None``.
        overrides: ``key=value`` strings (hydra's syntax; nested keys with dots).

    Returns:
        An instance of ``schema``, type-checked; its ``_overrides`` attribute lists the keys
        given on the command line (they win over a selector file, for example).

    Raises:
        ConfigError: a missing file, an unknown key, a value of the wrong type.
    """
    base = OmegaConf.structured(schema)
    OmegaConf.set_struct(base, True)
    _open_mappings(base, schema)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} not found (the recipes' configs: {CONFIG_DIR})")
        try:
            layer = OmegaConf.load(p)
        except Exception as err:  # noqa: BLE001 - any YAML error is a bad file
            raise ConfigError(f"cannot read config file {p}: {err}") from None
        base = _merge(base, layer, str(p), schema)
    cli = parse_overrides(overrides)
    base = _merge(base, cli, "the command line", schema)
    try:
        obj = OmegaConf.to_object(base)
    except OmegaConfBaseException as err:
        key = _key_of(err)
        raise ConfigError(f"config key {key!r} is required: set {key}=...") from None
    _check_counts(obj)
    explicit = sorted(item.split("=", 1)[0].strip() for item in overrides)
    _check_magnitude(obj, explicit)
    object.__setattr__(obj, "_overrides", explicit)
    return obj


# keys that count something and can never be negative, wherever a schema has them
_COUNTS = {"threads": "torch threads (0 or null: torch's default)", "workers": "worker processes"}


def _check_counts(obj: Any, prefix: str = "") -> None:
    """A negative ``threads`` or a ``workers`` below 1 is a config error naming the key (before,
    torch or the collector raised deep inside the run)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_counts(value, f"{prefix}{f.name}.")
        elif f.name in _COUNTS and isinstance(value, int) and not isinstance(value, bool):
            low = 0 if f.name == "threads" else 1
            if value < low:
                raise ConfigError(
                    f"{prefix}{f.name} must be >= {low} ({_COUNTS[f.name]}), got {value}: set "
                    f"{prefix}{f.name}=N"
                )


def _check_magnitude(obj: Any, explicit: Sequence[str]) -> None:
    """``variation.magnitude`` set on the command line without a preset would scale nothing: the
    run would be the unvaried env while its command line says otherwise."""
    variation = getattr(obj, "variation", None)
    if "variation.magnitude" in explicit and variation is not None and variation.preset is None:
        raise ConfigError(
            f"variation.magnitude={variation.magnitude} scales a preset, but no preset is set: "
            "add variation.preset=<distractors, camera_shift, stale_calibration or depth_noise>, "
            "or drop variation.magnitude"
        )


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config as plain JSON-able data (for run files and fingerprints)."""
    return dataclasses.asdict(cfg)


def config_help(schema: type, prefix: str = "") -> str:
    """One line per key: ``name (type, default): help`` (what ``--help`` prints)."""
    lines = []
    for f in dataclasses.fields(schema):
        name = prefix + f.name
        if dataclasses.is_dataclass(f.type):
            lines.append(f"  {name}.*: {f.metadata.get('help', '')}")
            lines.append(config_help(f.type, prefix=name + "."))
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "required"
        typ = str(f.type).replace("typing.", "") if hasattr(f.type, "__args__") else f.type.__name__
        lines.append(f"  {name} ({typ}, default {default!r}): {f.metadata.get('help', '')}")
    return "\n".join(lines)
