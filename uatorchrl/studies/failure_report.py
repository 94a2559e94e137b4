"""The failure-prediction report: how well the policy knows, before and while acting, that it fails.

:func:`failure_report` reads two folders written by ``uatorchrl evaluate``: rollouts on the
``calib`` seed split (the only data anything is fitted on) and on the ``test`` split (the only
data anything is judged on). It

* fits the success predictor (:func:`~uatorchrl.modules.success_predictor.fit_success_predictor`,
  features :data:`DEFAULT_FEATURES` unless told otherwise) on the calibration episodes set aside
  for fitting, and writes it to ``<out>/success_model.json``;
* reports on the test episodes the AUROC of the failure risk at the first keyframe and over the
  episode (the largest risk over its keyframes), each with an episode-bootstrap 95 % interval,
  the AUROC at every keyframe ``k`` among the episodes still running at ``k`` (the max risk
  of a long failing episode can rank it by its length alone: these compare episodes of one
  length), the ECE and the reliability diagram of P(success) at the first keyframe, the same
  AUROCs for an ablation grid (max probability vs entropy vs neighbourhood score; raw vs
  calibrated; translation only vs all heads; two references, the keyframe index alone and the
  default signals without it; and the task's success rate on the fit episodes, alone and added
  to the default) and per task;
* chooses, for every ``epsilon``, the Learn-then-Test risk threshold
  (:func:`~uatorchrl.calibration.selective.learn_then_test`) on the calibration episodes *held
  out from the fit*, and measures on the test episodes the failure rate among the accepted ones
  and the accepted share (plus a risk-coverage PNG per ``epsilon``);
* adds the conformal voxel sets' rows when given (:func:`conformal_report`).

Why a held-out part of the calibration split: Learn then Test certifies a threshold only if the
risk scores it reads come from a model that did not see those episodes. Scored in-sample, the
calibration episodes look better separated than new ones and the certificate is void. So
``ltt_holdout`` (default one half) of the calibration episodes of each task, drawn at random
with ``seed``, are kept out of the fit and used for the threshold alone; ``ltt_holdout=0`` uses
every episode for both (the report then says the certificate is in-sample).

Writes under ``out``: ``uncertainty.json`` (the schema below), ``uncertainty.md`` (tables),
``success_model.json``, ``reliability_success.png`` and ``risk_coverage_eps<epsilon>.png``.

``uncertainty.json``::

    {"auroc_first_keyframe": {"value", "ci95"}, "auroc_episode": {"value", "ci95"},
     "auroc_by_keyframe": [{"keyframe", "value", "ci95", "n", "n_failed"}],
     "success_ece", "selective": [{"epsilon", "delta", "threshold",
     "test_failure_rate_accepted", "test_accepted_share", ...}],
     "conformal_sets": [{"task", "epsilon", "coverage", "n", "mean_set_voxels", ...}],
     "ablation": [...], "per_task": {...}, "counts": {...}, "inputs": {...}, "settings": {...}}

:func:`conformal_report` computes the conformal voxel sets
(:mod:`uatorchrl.calibration.conformal_sets`) of the expert keyframes: the actor's
temperature-scaled translation logits on the ``calib`` demonstrations fix the split-conformal
quantile of each task, the ``test`` demonstrations measure the coverage and the set sizes.
:func:`conformal_rows` is that computation on logits already in hand (any source).

Examples:
    >>> import torch
    >>> logits = torch.zeros(20, 2, 2, 2)
    >>> logits[:, 0, 0, 0] = 3.0  # p = 0.742 at voxel 0, 0.037 elsewhere
    >>> target = torch.tensor([0] * 16 + [7] * 4)  # the expert is at voxel 0 in 16 of 20
    >>> demos = TranslationLogits(logits, target, episode_seed=torch.arange(20))
    >>> row = conformal_rows("PickCube-v1", demos, demos, epsilons=[0.3])[0]
    >>> row["coverage"], row["mean_set_voxels"], row["target_in_ci95"]  # {voxel 0} covers 80 %
    (0.8, 1.0, True)
    >>> failure_report("outputs/calib", "outputs/test", "outputs/failure")  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    FINGERPRINT_KEYS,
    KEYFRAMES_FILE,
    OPTIONAL_FINGERPRINT_KEYS,
    RUN_FILE,
    current_rows,
    log_files,
    log_lines,
    read_episodes,
    read_keyframes,
)
from uatorchrl.heads import HEADS

if TYPE_CHECKING:  # the config is read by `failure` only; the library does not need it
    from uatorchrl.config import FailureConfig

__all__ = [
    "ABLATIONS",
    "DEFAULT_FEATURES",
    "REPORT_FILE",
    "Rollouts",
    "TranslationLogits",
    "binomial_interval",
    "conformal_report",
    "conformal_rows",
    "demo_translation_logits",
    "failure",
    "failure_report",
    "first_keyframe_part",
    "load_rollouts",
]

REPORT_FILE = "uncertainty.json"
TABLES_FILE = "uncertainty.md"
MODEL_FILE = "success_model.json"
RELIABILITY_FILE = "reliability_success.png"

DEFAULT_FEATURES: tuple[str, ...] = (
    "calibrated/max_prob",
    "calibrated/entropy",
    "neighbourhood_score",
    "keyframe",
)
"""The success predictor's features unless ``features`` is given: the temperature-scaled
translation heatmap's max probability and entropy, the selector's neighbourhood score of the
chosen voxel, and the keyframe index (keyframe-log column names)."""

ABLATIONS: tuple[tuple[str, bool, tuple[str, ...]], ...] = tuple(
    (signal, calibrated, heads)
    for signal in ("max_prob", "entropy", "neighbourhood_score")
    for calibrated in (False, True)
    for heads in (("translation",), HEADS)
    # the neighbourhood score has one version only: translation-only "calibrated" repeats "raw"
    if not (signal == "neighbourhood_score" and calibrated and heads == ("translation",))
)
"""The ablation grid ``(signal, calibrated, heads)`` of
:func:`~uatorchrl.modules.success_predictor.feature_set` (each with the keyframe index)."""

SELECTIVE_RISKS = ("first", "max")

KEYFRAME_ONLY = "keyframe index only"
WITHOUT_KEYFRAME = "default without the keyframe index"
TASK_PRIOR = "task_prior"
"""The ablation's extra column: the task's success rate ``(k + 1) / (n + 2)`` on the calibration
episodes the predictor is fitted on (what a deployer knows before the first keyframe)."""
TASK_PRIOR_ONLY = "task prior only"
WITH_TASK_PRIOR = "default + task prior"
OTHER_WEIGHTING = "default, the other weighting"  # name prefix; the row says which


class _AblationSpec(NamedTuple):
    """One row of the ablation: a name, the features it fits on and how it came about."""

    name: str
    features: tuple[str, ...]
    signal: str | None = None  # the ABLATIONS grid's rows: which signal, raw or calibrated, heads
    calibrated: bool | None = None
    heads: tuple[str, ...] | None = None
    weighting: str | None = None  # None: the report's own weighting


# ---------------------------------------------------------------------------------------------
# Inputs: evaluation folders of the calib and test splits
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Rollouts:
    """One strategy's episodes and keyframe rows of an evaluation folder (:func:`load_rollouts`).

    Attributes:
        folder: the evaluation folder.
        split: its seed split (``run.json``'s ``config.split``).
        strategy: the strategy read.
        run: the run's settings (``run.json``'s ``config``).
        episodes: the run's episode rows of ``strategy`` that have keyframe rows.
        keyframes: their keyframe rows.
        dropped: episodes left out because the keyframe log holds none of their keyframes.
        sha256: SHA-256 of ``run.json``, ``episodes.jsonl`` and ``keyframes.jsonl``.
    """

    folder: Path
    split: str
    strategy: str
    run: dict[str, Any]
    episodes: list[dict[str, Any]]
    keyframes: list[dict[str, Any]]
    dropped: int
    sha256: dict[str, str | None]


def _sha256(path: Path) -> str | None:
    """SHA-256 of a file, or of a log's files in order (plain, then compressed: log_files)."""
    files = [path] if path.is_file() and path.name == RUN_FILE else log_files(path)
    if not files:
        return None
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()


def load_rollouts(folder: str | os.PathLike, split: str, strategy: str) -> Rollouts:
    """Read ``strategy``'s episodes and keyframes of an evaluation folder, checking its split.

    The rows are the run's own (:func:`~uatorchrl.evaluation.store.current_rows` against
    ``run.json``): rows an earlier run of other settings left in the folder are not read.

    Args:
        folder: a folder written by ``uatorchrl evaluate``.
        split: the seed split the folder must hold (``"calib"`` or ``"test"``).
        strategy: the strategy whose episodes to read.

    Raises:
        ConfigError: no ``run.json``, a run of another split, a strategy the run lacks, no
            episode with keyframe rows (each message names the fix).

    Examples:
        >>> import tempfile
        >>> from uatorchrl.evaluation.store import write_run_file
        >>> d = Path(tempfile.mkdtemp())
        >>> write_run_file(d, {"split": "test", "strategies": ["greedy"], "tasks": [], "seeds": []})
        >>> load_rollouts(d, "calib", "greedy")
        Traceback (most recent call last):
        ...
        uatorchrl.errors.ConfigError: .../run.json says split='test', but the success predictor is fitted on calib rollouts; ...
    """
    folder = Path(folder)
    run_file = folder / RUN_FILE
    if not run_file.is_file():
        raise ConfigError(
            f"no {RUN_FILE} in {folder}: not an evaluation folder; write one with `uatorchrl "
            f"evaluate split={split} strategies=[{strategy}] out={folder}`"
        )
    try:
        run = json.loads(run_file.read_text())["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ConfigError(
            f"{run_file} is not a run file of `uatorchrl evaluate` ({err}); run the evaluation "
            "again to rewrite it"
        ) from None
    got = run.get("split")
    if got != split:
        role = (
            "the success predictor is fitted on calib rollouts"
            if split == "calib"
            else "the report is judged on test rollouts"
        )
        arg = "calib" if split == "calib" else "test"
        raise ConfigError(
            f"{run_file} says split={got!r}, but {role}; evaluate the {split} seeds with "
            f"`uatorchrl evaluate split={split} strategies=[{strategy}] out=<dir>` and pass "
            f"{arg}=<dir>"
        )
    if strategy not in run.get("strategies", []):
        raise ConfigError(
            f"{folder} holds no {strategy!r} episodes (its strategies: {run.get('strategies')}); "
            f"set strategy=<one of them> or evaluate with strategies=[{strategy}]"
        )
    rows = [r for r in current_rows(run, read_episodes(folder)) if r["strategy"] == strategy]
    keyframes = read_keyframes(folder, rows)
    have = {(k["task"], k["seed"]) for k in keyframes}
    episodes = [r for r in rows if (r["task"], r["seed"]) in have]
    if not episodes:
        raise ConfigError(
            f"{folder} has no {strategy!r} episode with keyframe rows ({len(rows)} episodes of "
            f"this run in {EPISODES_FILE}, none in {KEYFRAMES_FILE}); run `uatorchrl evaluate "
            f"split={split} out={folder}` to finish the evaluation"
        )
    return Rollouts(
        folder=folder,
        split=split,
        strategy=strategy,
        run=run,
        episodes=episodes,
        keyframes=keyframes,
        dropped=len(rows) - len(episodes),
        sha256={name: _sha256(folder / name) for name in (RUN_FILE, EPISODES_FILE, KEYFRAMES_FILE)},
    )


def _check_same_policy(calib: Rollouts, test: Rollouts) -> None:
    """The two folders must run the same policy: checkpoint, temperatures, selector settings.

    The split and the env's variation may differ (a predictor fitted on nominal rollouts may be
    judged under a variation; the report records both)."""
    keys = [
        k
        for k in (*FINGERPRINT_KEYS[calib.strategy], *OPTIONAL_FINGERPRINT_KEYS[calib.strategy])
        if k not in ("split", "variation")
    ]
    keys.append("signal_temperatures_sha256")
    diff = [k for k in keys if calib.run.get(k) != test.run.get(k)]
    if diff:
        raise ConfigError(
            f"the calib rollouts ({calib.folder}) and the test rollouts ({test.folder}) differ "
            f"in {diff}: a predictor fitted on one policy's signals cannot judge another's; "
            "evaluate both splits with the same checkpoint, temperatures and selector settings"
        )


def _ltt_holdout(episodes: list[dict[str, Any]], share: float, seed: int) -> np.ndarray:
    """``[E]`` bool: the episodes set aside for Learn then Test, ``round(share * n)`` per task."""
    if not (isinstance(share, (int, float)) and 0.0 <= share < 1.0):
        raise ConfigError(f"ltt_holdout must be a share in [0, 1), got {share!r}")
    rng = np.random.default_rng(seed)
    held = np.zeros(len(episodes), dtype=bool)
    for task in sorted({e["task"] for e in episodes}):
        idx = [i for i, e in enumerate(episodes) if e["task"] == task]
        idx.sort(key=lambda i: episodes[i]["seed"])
        n_hold = int(round(share * len(idx)))
        held[np.asarray(idx)[rng.permutation(len(idx))[:n_hold]]] = True
    return held


# ---------------------------------------------------------------------------------------------
# Small statistics
# ---------------------------------------------------------------------------------------------


def binomial_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float] | None:
    """The exact (Clopper-Pearson) interval of a proportion ``k / n``; ``None`` when ``n == 0``.

    Examples:
        >>> lo, hi = binomial_interval(18, 20)
        >>> round(lo, 4), round(hi, 4)
        (0.683, 0.9877)
        >>> binomial_interval(0, 0) is None
        True
    """
    from scipy.stats import binomtest

    if n == 0:
        return None
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def _num(x: Any) -> float | None:
    """A JSON number, ``None`` for NaN / inf."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _auroc_entry(risk: np.ndarray, failed: np.ndarray, n_boot: int, seed: int) -> dict[str, Any]:
    """``{"value", "ci95", "n", "n_failed"}`` of the AUROC of ``risk`` for ``failed`` (one row
    per episode; the bootstrap resamples episodes); ``value`` is ``None`` with one class only."""
    from uatorchrl.modules.success_predictor import auroc

    entry: dict[str, Any] = {"n": int(failed.size), "n_failed": int(failed.sum())}
    if failed.all() or not failed.any():
        return {"value": None, "ci95": None, **entry, "note": "one outcome only: AUROC undefined"}
    res = auroc(risk, failed, n_boot=n_boot, seed=seed)
    ci = [_num(res.lo), _num(res.hi)] if n_boot else None
    return {"value": res.auroc, "ci95": ci if ci and None not in ci else None, **entry}


def tpr_at_fpr(risk: Any, failed: Any, fpr: float = 0.10) -> float | None:
    """The share of failures flagged when at most ``fpr`` of the successes are.

    An episode is flagged when its risk is at or above a threshold; of the thresholds whose
    false-alarm rate (flagged successes over successes) is at most ``fpr``, the one that flags
    the most failures. ``None`` with one outcome only.

    Examples:
        >>> risk, failed = [0.9, 0.8, 0.7, 0.3, 0.2], [True, True, False, True, False]
        >>> tpr_at_fpr(risk, failed, fpr=0.0), tpr_at_fpr(risk, failed, fpr=0.5)
        (0.6666666666666666, 1.0)
    """
    r = np.asarray(risk, dtype=np.float64)
    f = np.asarray(failed, dtype=bool)
    n_pos, n_neg = int(f.sum()), int((~f).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(-r, kind="stable")
    r, f = r[order], f[order]
    tp, fp = np.cumsum(f), np.cumsum(~f)
    last = np.r_[r[1:] != r[:-1], True]  # a threshold flags every tie at once
    ok = last & (fp <= fpr * n_neg + 1e-12)
    return float(tp[ok].max() / n_pos) if ok.any() else 0.0


def help_keyframes(
    sequences: Sequence[tuple[np.ndarray, np.ndarray]], threshold: float, rule: str = "max"
) -> np.ndarray:
    """Per episode, the keyframe at which a help request with ``threshold`` hands over
    (``-1``: accepted). ``"max"``: the first keyframe whose risk exceeds the threshold (the
    episode is accepted iff its largest risk is at most it); ``"first"``: keyframe 0's risk
    decides at keyframe 0.

    Examples:
        >>> seqs = [(np.array([0.1, 0.5, 0.2]), np.array([0, 1, 2])),
        ...         (np.array([0.6]), np.array([0]))]
        >>> help_keyframes(seqs, 0.3).tolist(), help_keyframes(seqs, 0.3, "first").tolist()
        ([1, 0], [-1, 0])
    """
    out = np.full(len(sequences), -1, dtype=np.int64)
    for i, (risk, frames) in enumerate(sequences):
        over = np.flatnonzero(risk[:1] > threshold if rule == "first" else risk > threshold)
        if over.size:
            out[i] = int(frames[over[0]])
    return out


def _help_part(sc: _Scored, threshold: float | None, rule: str) -> dict[str, Any]:
    """When the certified threshold hands over on the test episodes: the median keyframe, and
    the share of the handed-over failures flagged at keyframe 0 or 1."""
    if threshold is None or not np.isfinite(threshold) or not sc.sequences:
        return {"test_help_keyframe_median": None, "test_help_early_share_of_failures": None}
    at = help_keyframes(sc.sequences, threshold, rule)
    handed = at >= 0
    failed = handed & sc.failed
    return {
        "test_help_keyframe_median": float(np.median(at[handed])) if handed.any() else None,
        "test_help_early_share_of_failures": float((at[failed] <= 1).mean())
        if failed.any()
        else None,
    }


def _task_prior(episodes: Sequence[Mapping[str, Any]]) -> dict[str | None, float]:
    """Per task, its success rate ``(k + 1) / (n + 2)`` over ``episodes``; ``None``: over all
    (for a task the episodes lack)."""
    by: dict[str | None, list[bool]] = {None: []}
    for e in episodes:
        by.setdefault(e["task"], []).append(bool(e["success"]))
        by[None].append(bool(e["success"]))
    return {t: (sum(v) + 1) / (len(v) + 2) for t, v in by.items()}


def _still_running_mean(sc: _Scored) -> float | None:
    """The mean over keyframes ``k >= 1`` of the AUROC among the episodes still running at ``k``
    (keyframes with both outcomes only): the risk's ranking with episode length held fixed."""
    from uatorchrl.modules.success_predictor import auroc

    vals = [
        auroc(r, f, n_boot=0).auroc
        for k, (r, f) in sorted(sc.by_keyframe.items())
        if k >= 1 and f.any() and not f.all()
    ]
    return float(np.mean(vals)) if vals else None


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Scored:
    """Per-episode risks of one model on one set of episodes."""

    first: np.ndarray  # [E] risk at the first keyframe
    max: np.ndarray  # [E] largest risk over the keyframes
    failed: np.ndarray  # [E] bool
    tasks: list[str]
    # keyframe k -> (risk at k, failed) of the episodes that reached keyframe k
    by_keyframe: dict[int, tuple[np.ndarray, np.ndarray]]
    # per episode, its risks in keyframe order and their keyframe indices
    sequences: tuple[tuple[np.ndarray, np.ndarray], ...] = ()


def _score(model, rollouts: Rollouts, keep: np.ndarray | None = None) -> _Scored:
    from uatorchrl.modules.success_predictor import episode_risk, success_dataset

    eps = rollouts.episodes if keep is None else [e for e, k in zip(rollouts.episodes, keep) if k]
    data = success_dataset(_rows_of(rollouts, eps), eps, model.features)
    risk = 1.0 - model.success_probability(data.X)
    failed = data.episode_success == 0
    frames = np.asarray(data.keyframe)
    by_keyframe = {}
    for k in np.unique(frames):
        at = frames == k  # one row per episode and keyframe
        by_keyframe[int(k)] = (risk[at], failed[np.asarray(data.groups)[at]])
    groups = np.asarray(data.groups)
    sequences = []
    for g in range(len(data.episodes)):
        at = np.flatnonzero(groups == g)
        order = at[np.argsort(frames[at], kind="stable")]
        sequences.append((risk[order], frames[order]))
    return _Scored(
        first=episode_risk(risk, data.groups, data.keyframe, how="first"),
        max=episode_risk(risk, data.groups, data.keyframe, how="max"),
        failed=failed,
        tasks=[e[0] for e in data.episodes],
        by_keyframe=by_keyframe,
        sequences=tuple(sequences),
    )


def _rows_of(rollouts: Rollouts, episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    ids = {(e["task"], e["seed"]) for e in episodes}
    return [k for k in rollouts.keyframes if (k["task"], k["seed"]) in ids]


def _fit(
    rollouts: Rollouts,
    keep: np.ndarray,
    features: Sequence[str],
    C: float,
    isotonic: bool,
    weighting: str = "keyframe",
):
    from uatorchrl.modules.success_predictor import fit_success_predictor, success_dataset

    eps = [e for e, k in zip(rollouts.episodes, keep) if k]
    data = success_dataset(_rows_of(rollouts, eps), eps, features)
    return fit_success_predictor(data, C=C, isotonic=isotonic, weighting=weighting)


def choose_fit_by_cv(
    calib: Rollouts,
    fit_part: np.ndarray,
    features: Sequence[str],
    *,
    folds: int,
    Cs: Sequence[float],
    weightings: Sequence[str],
    isotonic: bool = False,
    bins: int = 10,
) -> dict[str, Any]:
    """Choose the success predictor's ``C`` and ``weighting`` by cross-validation on calib data.

    The fit part's episodes are split into ``folds`` folds (sorted ``(task, seed)`` ids, fold
    ``i`` holds ``ids[i::folds]``, so every task is spread over the folds); each candidate is
    fitted on the other folds and scored on the held-out one. The criterion is the pooled
    out-of-fold log loss of P(success) at the first keyframe (a proper scoring rule, on the
    decision made before acting); the out-of-fold first-keyframe ECE is reported beside it.
    Ties keep the earlier candidate. No test episode is read.

    Args:
        calib: the calib rollouts.
        fit_part: ``[E]`` bool, the episodes the predictor is fitted on.
        features: its features.
        folds: ``>= 2``.
        Cs, weightings: the grid (every pair is a candidate, in this order).
        isotonic: as the final fit.
        bins: reliability bins of the reported ECE.

    Returns:
        ``{"folds", "criterion", "candidates": [{"C", "weighting", "log_loss_first",
        "ece_first", "episodes"}], "chosen": {"C", "weighting"}}``.

    Raises:
        ConfigError: fewer fit episodes than folds, a bad grid, one outcome only in a fold's
            training episodes.
    """
    from uatorchrl.modules.success_predictor import success_reliability

    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ConfigError(f"cv_folds must be 0 (off) or an integer >= 2, got {folds!r}")
    bad = [w for w in weightings if w not in ("keyframe", "episode")]
    if not Cs or not weightings or bad or not all(float(c) > 0 for c in Cs):
        raise ConfigError(
            f"cv_C must be a non-empty list of numbers > 0 and cv_weightings a non-empty list of "
            f"keyframe/episode, got cv_C={list(Cs)}, cv_weightings={list(weightings)}"
        )
    idx = np.flatnonzero(fit_part)
    if idx.size < folds:
        raise ConfigError(
            f"cv_folds={folds} needs at least {folds} fit episodes, the calib folder has "
            f"{idx.size}: lower cv_folds or add calib rollouts"
        )
    order = sorted(idx, key=lambda i: (calib.episodes[i]["task"], calib.episodes[i]["seed"]))
    fold_of = np.full(len(calib.episodes), -1)
    for j, i in enumerate(order):
        fold_of[i] = j % folds
    rows = []
    for C in Cs:
        for w in weightings:
            risk, failed = [], []
            for f in range(folds):
                train = fit_part & (fold_of != f)
                try:
                    model = _fit(calib, train, features, float(C), isotonic, w)
                except ValueError as err:
                    raise ConfigError(
                        f"cross-validation cannot fit fold {f + 1} of {folds} ({err}); lower "
                        "cv_folds or add calib rollouts"
                    ) from None
                sc = _score(model, calib, fold_of == f)
                risk.append(sc.first)
                failed.append(sc.failed)
            r, y = np.concatenate(risk), np.concatenate(failed)
            p_fail = np.clip(r, 1e-12, 1 - 1e-12)
            log_loss = float(-np.mean(np.where(y, np.log(p_fail), np.log1p(-p_fail))))
            ece = success_reliability(1.0 - r, ~y, n_bins=bins).ece
            rows.append({"C": float(C), "weighting": w, "log_loss_first": log_loss,
                         "ece_first": float(ece), "episodes": int(y.size)})  # fmt: skip
    best = min(range(len(rows)), key=lambda i: (rows[i]["log_loss_first"], i))
    return {
        "folds": folds,
        "criterion": "pooled out-of-fold log loss of P(success) at the first keyframe",
        "candidates": rows,
        "chosen": {"C": rows[best]["C"], "weighting": rows[best]["weighting"]},
    }


def failure_report(
    calib_dir: str | os.PathLike,
    test_dir: str | os.PathLike | None,
    out: str | os.PathLike,
    *,
    strategy: str = "ua-calibrated",
    features: Sequence[str] | None = None,
    epsilons: Sequence[float] = (0.1, 0.2, 0.3),
    delta: float = 0.1,
    bootstrap: int = 2000,
    bins: int = 10,
    C: float = 1.0,
    isotonic: bool = False,
    weighting: str = "keyframe",
    ltt_holdout: float = 0.5,
    selective_risk: str = "first",
    bound: str = "binomial",
    min_accepted: int | None = None,
    seed: int = 0,
    figures: bool = True,
    conformal_sets: Sequence[Mapping[str, Any]] | None = None,
    conformal_inputs: Mapping[str, Any] | None = None,
    cv_folds: int = 0,
    cv_C: Sequence[float] = (0.1, 1.0, 10.0),
    cv_weightings: Sequence[str] = ("keyframe", "episode"),
    first_keyframe: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Fit the success predictor on calib rollouts, judge it on test rollouts, write the report.

    Args:
        calib_dir: ``uatorchrl evaluate`` folder of the ``calib`` split (fit and threshold).
        test_dir: ``uatorchrl evaluate`` folder of the ``test`` split (every reported number);
            ``None``: fit and certify only (the model and the thresholds an ``+abstain``
            strategy deploys, chosen before any test episode runs; every test number is
            ``None`` and the ablation empty).
        out: where ``uncertainty.json``, ``uncertainty.md``, the model and the PNGs go.
        strategy: whose episodes to read (the same in both folders).
        features: the predictor's features (keyframe-log columns); default
            :data:`DEFAULT_FEATURES`.
        epsilons: failure rates allowed among accepted episodes (one threshold each).
        delta: Learn then Test's allowed probability of a wrong certificate.
        bootstrap: episode-bootstrap resamples of the AUROC intervals (0: none).
        bins: reliability bins of P(success).
        C: inverse L2 strength of the logistic regression.
        isotonic: add the isotonic recalibration of its probabilities.
        weighting: the fit's row weights, ``"keyframe"`` or ``"episode"``
            (:func:`~uatorchrl.modules.success_predictor.fit_success_predictor`); the ablation
            adds the default features fitted with the other one.
        ltt_holdout: share of the calibration episodes of each task kept out of the fit for the
            threshold (0: the same episodes for both; in-sample, no valid certificate).
        selective_risk: the episode risk thresholded: ``"first"`` (before the robot moves:
            run the episode or not) or ``"max"`` (stop at the first keyframe whose risk exceeds
            the threshold; accepted = never stopped).
        bound: Learn then Test's p-value (``"binomial"`` or ``"hoeffding_bentkus"``).
        min_accepted: where its fixed sequence starts (default: its own).
        seed: the seed of the held-out draw and of the bootstraps.
        figures: draw the PNGs (``False``: the numbers only, faster).
        conformal_sets: rows of :func:`conformal_report` to include (``[]`` if none).
        conformal_inputs: their provenance (checkpoint and temperature SHA-256, ...).
        cv_folds: ``>= 2``: ``C`` and ``weighting`` are chosen from ``cv_C`` x
            ``cv_weightings`` by :func:`choose_fit_by_cv` on the fit episodes (the report's
            ``fit_choice``; the given ``C`` and ``weighting`` are then not used); ``0``: as given.
        cv_C, cv_weightings: the grid of ``cv_folds``.
        first_keyframe: a folder of regenerated first keyframes of these calib and test
            episodes (``scripts/first_keyframe.py``): adds ``first_keyframe`` (predictors with
            the epistemic signals, help before the first move) and
            ``auroc_first_keyframe_privileged`` (:func:`first_keyframe_part`).

    Returns:
        The ``uncertainty.json`` document.

    Raises:
        ConfigError: a folder of the wrong split, folders of different policies, a strategy
            or feature the logs lack, bad settings, one outcome only in the fit episodes.
    """
    from uatorchrl.calibration.reliability import plot_reliability_diagram
    from uatorchrl.calibration.selective import (
        BOUNDS,
        evaluate_threshold,
        learn_then_test,
        plot_risk_coverage,
    )
    from uatorchrl.modules.success_predictor import (
        feature_set,
        save_success_model,
        success_reliability,
    )

    features = tuple(features or DEFAULT_FEATURES)
    if bound not in BOUNDS:
        raise ConfigError(f"bound must be one of {', '.join(BOUNDS)}, got {bound!r}")
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ConfigError(f"bins must be an integer >= 1, got {bins!r}")
    if min_accepted is not None and (not isinstance(min_accepted, int) or min_accepted < 1):
        raise ConfigError(f"min_accepted must be an integer >= 1 or null, got {min_accepted!r}")
    if selective_risk not in SELECTIVE_RISKS:
        raise ConfigError(f"selective_risk must be 'first' or 'max', got {selective_risk!r}")
    if isinstance(bootstrap, bool) or not isinstance(bootstrap, int) or bootstrap < 0:
        raise ConfigError(f"bootstrap must be an integer >= 0 (0: no interval), got {bootstrap!r}")
    epsilons = [float(e) for e in epsilons]
    if not epsilons or not all(0.0 < e < 1.0 for e in epsilons) or not 0.0 < delta < 1.0:
        raise ConfigError(
            f"epsilons must be a non-empty list in (0, 1) and delta in (0, 1), got "
            f"epsilons={epsilons}, delta={delta}"
        )
    if first_keyframe is not None and test_dir is None:
        raise ConfigError("first_keyframe needs test rollouts to judge on; set test= or drop it")
    calib = load_rollouts(calib_dir, "calib", strategy)
    test = None if test_dir is None else load_rollouts(test_dir, "test", strategy)
    if test is not None:
        _check_same_policy(calib, test)
    held = _ltt_holdout(calib.episodes, ltt_holdout, seed)
    fit_part = ~held if held.any() else np.ones_like(held)
    ltt_part = held if held.any() else np.ones_like(held)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    if weighting not in ("keyframe", "episode"):
        raise ConfigError(f"weighting must be 'keyframe' or 'episode', got {weighting!r}")
    fit_choice = None
    if cv_folds:
        fit_choice = choose_fit_by_cv(
            calib, fit_part, features, folds=cv_folds, Cs=cv_C, weightings=cv_weightings,
            isotonic=isotonic, bins=bins,
        )  # fmt: skip
        C, weighting = fit_choice["chosen"]["C"], fit_choice["chosen"]["weighting"]

    def fit(feats: Sequence[str], w: str = weighting):
        try:
            return _fit(calib, fit_part, feats, C, isotonic, w)
        except ValueError as err:
            raise ConfigError(
                f"cannot fit the success predictor on {calib.folder} ({err}); set features=[...] "
                "to logged columns, or add calib rollouts"
            ) from None

    def score(m, rollouts: Rollouts, keep: np.ndarray | None = None) -> _Scored:
        try:
            return _score(m, rollouts, keep)
        except ValueError as err:
            raise ConfigError(
                f"cannot score the rollouts of {rollouts.folder} ({err}); set features=[...] "
                "to columns both folders log"
            ) from None

    # Fit, score
    model = fit(features)
    save_success_model(model, out / MODEL_FILE)
    lt = score(model, calib, ltt_part)
    if test is None:
        return _certify_only(
            calib, model, lt, fit_part, ltt_part, held, out, locals_for_settings=dict(
                strategy=strategy, features=features, epsilons=epsilons, delta=delta,
                bootstrap=bootstrap, bins=bins, C=C, isotonic=isotonic, weighting=weighting,
                ltt_holdout=ltt_holdout,
                selective_risk=selective_risk, bound=bound, min_accepted=min_accepted, seed=seed,
            ), conformal_sets=conformal_sets, conformal_inputs=conformal_inputs, figures=figures,
            fit_choice=fit_choice,
        )  # fmt: skip
    te = score(model, test)
    p_first = 1.0 - te.first
    reliability = success_reliability(p_first, ~te.failed, n_bins=bins)
    if figures:
        plot_reliability_diagram(
            reliability,
            None,
            out / RELIABILITY_FILE,
            title=f"First keyframe, {len(te.failed)} test episodes",
            labels=("P(success)",),
        )

    # Ablation: each feature set fitted on the same episodes, judged on the same test episodes
    ablation: list[dict[str, Any]] = []
    # Two references first: the keyframe index alone (the clock: an episode still running at a
    # late keyframe has not succeeded yet, which the max risk over a long failing episode
    # reads) and the default signals without it (what the uncertainty itself knows).
    specs: list[_AblationSpec] = [_AblationSpec("default", features)]
    if "keyframe" in features:
        specs.append(_AblationSpec(KEYFRAME_ONLY, ("keyframe",)))
        if len(features) > 1:
            specs.append(
                _AblationSpec(WITHOUT_KEYFRAME, tuple(f for f in features if f != "keyframe"))
            )
    # and the task itself: its success rate on the fit episodes, a number known before acting
    prior = _task_prior([e for e, f in zip(calib.episodes, fit_part) if f])
    for k in (*calib.keyframes, *test.keyframes):
        k[TASK_PRIOR] = prior.get(k["task"], prior[None])
    specs += [
        _AblationSpec(TASK_PRIOR_ONLY, (TASK_PRIOR,)),
        _AblationSpec(WITH_TASK_PRIOR, (*features, TASK_PRIOR)),
    ]
    specs += [
        _AblationSpec(
            f"{s}, {'calibrated' if c else 'raw'}, "
            + ("translation" if len(h) == 1 else "all heads"),
            feature_set(s, calibrated=c, heads=h),
            signal=s,
            calibrated=c,
            heads=h,
        )
        for s, c, h in ABLATIONS
    ]
    # the fit's weighting: with "episode" a short (successful) episode's rows weigh more than a
    # long one's, which shifts P(success) at a given keyframe (ECE below)
    other = "episode" if weighting == "keyframe" else "keyframe"
    specs.append(_AblationSpec(f"{OTHER_WEIGHTING} ({other})", features, weighting=other))
    for sp in specs:
        row: dict[str, Any] = {
            "name": sp.name,
            "signal": sp.signal,
            "calibrated": sp.calibrated,
            "heads": None if sp.heads is None else list(sp.heads),
            "features": list(sp.features),
            "weighting": sp.weighting or weighting,
        }
        try:
            m = model if sp.name == "default" else fit(sp.features, row["weighting"])
            sc = te if sp.name == "default" else score(m, test)
        except (ConfigError, ValueError) as err:
            ablation.append({**row, "skipped": str(err)})
            continue
        row["auroc_first_keyframe"] = _auroc_entry(sc.first, sc.failed, bootstrap, seed)
        row["auroc_episode"] = _auroc_entry(sc.max, sc.failed, bootstrap, seed)
        row["auroc_still_running"] = _still_running_mean(sc)
        row["success_ece"] = success_reliability(1.0 - sc.first, ~sc.failed, n_bins=bins).ece
        ablation.append(row)

    # Selective deployment
    ltt_risk = lt.first if selective_risk == "first" else lt.max
    test_risk = te.first if selective_risk == "first" else te.max
    selective = []
    for eps in epsilons:
        res = learn_then_test(
            ltt_risk, lt.failed, eps, delta, bound=bound, min_accepted=min_accepted
        )
        ev = evaluate_threshold(test_risk, te.failed, res.threshold)
        png = out / f"risk_coverage_eps{eps:g}.png"
        if figures:
            plot_risk_coverage(
                ltt_risk,
                lt.failed,
                png,
                epsilon=eps,
                threshold=res.threshold if res.valid else None,
                test=(test_risk, te.failed),
                title=f"{strategy}: epsilon = {eps:g}, delta = {delta:g} ({selective_risk} risk)",
            )
        ci = binomial_interval(ev.n_failed, ev.n_accepted)
        test_part = {
            "test_failure_rate_accepted": _num(ev.failure_rate),
            "test_accepted_share": ev.accepted_share,
            "test_failure_rate_accepted_ci95": None if ci is None else list(ci),
            "test_n_accepted": ev.n_accepted,
            "test_n_failed": ev.n_failed,
            "test_failure_rate_all": ev.failure_rate_all,
            **_help_part(te, res.threshold if res.valid else None, selective_risk),
        }
        selective.append(_selective_row(eps, delta, res, test_part, png.name if figures else None))

    # Per task (episode risk), counts
    per_task: dict[str, dict[str, Any]] = {}
    tasks_te = np.asarray(te.tasks)
    for task in sorted(set(te.tasks)):
        m = tasks_te == task
        calib_eps = [e for e in calib.episodes if e["task"] == task]
        per_task[task] = {
            "test_episodes": int(m.sum()),
            "test_success_rate": float(1.0 - te.failed[m].mean()),
            "calib_episodes": len(calib_eps),
            "calib_success_rate": float(np.mean([bool(e["success"]) for e in calib_eps]))
            if calib_eps
            else None,
            # within one task: the pooled AUROC also ranks tasks by their base rates
            "auroc_first_keyframe": _auroc_entry(te.first[m], te.failed[m], bootstrap, seed),
            "auroc_episode": _auroc_entry(te.max[m], te.failed[m], bootstrap, seed),
        }
    within = {t: r["auroc_first_keyframe"]["value"] for t, r in per_task.items()}
    defined = [v for v in within.values() if v is not None]
    doc: dict[str, Any] = {
        "auroc_first_keyframe": _auroc_entry(te.first, te.failed, bootstrap, seed),
        # within each task the task prior cannot help: the mean over tasks of their AUROCs
        "auroc_first_keyframe_within_task": {
            "mean": float(np.mean(defined)) if defined else None,
            "per_task": within,
        },
        "tpr_at_fpr10": {
            "first_keyframe": tpr_at_fpr(te.first, te.failed, 0.10),
            "episode": tpr_at_fpr(te.max, te.failed, 0.10),
        },
        "help_keyframe": {f"{r['epsilon']:g}": r["test_help_keyframe_median"] for r in selective},
        "auroc_episode": _auroc_entry(te.max, te.failed, bootstrap, seed),
        "auroc_by_keyframe": [
            {"keyframe": k, **_auroc_entry(r, f, bootstrap, seed)}
            for k, (r, f) in sorted(te.by_keyframe.items())
        ],
        "success_ece": reliability.ece,
        "selective": selective,
        "conformal_sets": [dict(r) for r in (conformal_sets or [])],
        "success_reliability": reliability.as_dict(),
        "ablation": ablation,
        "per_task": per_task,
        "counts": {
            **_calib_counts(calib, fit_part, ltt_part, held),
            "test_episodes": len(test.episodes),
            "test_keyframes": len(test.keyframes),
            "test_failure_rate": float(te.failed.mean()),
            "test_episodes_without_keyframes": test.dropped,
        },
        "model": {"file": MODEL_FILE, "features": list(model.features), **model.info},
        "fit_choice": fit_choice,
        "ltt_episodes": sorted(
            [e["task"], e["seed"]] for e, h in zip(calib.episodes, ltt_part) if h
        ),
        "settings": _settings(
            strategy=strategy,
            features=features,
            epsilons=epsilons,
            delta=delta,
            bootstrap=bootstrap,
            bins=bins,
            C=C,
            isotonic=isotonic,
            weighting=weighting,
            ltt_holdout=ltt_holdout,
            selective_risk=selective_risk,
            bound=bound,
            min_accepted=min_accepted,
            seed=seed,
        ),  # fmt: skip
        "inputs": {
            "calib": {"folder": str(calib.folder), **_provenance(calib)},
            "test": {"folder": str(test.folder), **_provenance(test)},
            "conformal": dict(conformal_inputs or {}),
        },
    }
    if first_keyframe is not None:
        doc.update(first_keyframe_part(first_keyframe, strategy, calib.episodes, test.episodes))
        doc["inputs"]["first_keyframe"] = {"folder": str(first_keyframe)}
    (out / REPORT_FILE).write_text(json.dumps(doc, indent=1, allow_nan=False))
    (out / TABLES_FILE).write_text(_markdown(doc))
    return doc


def first_keyframe_part(
    folder: str | os.PathLike,
    strategy: str,
    calib_episodes: Sequence[Mapping[str, Any]],
    test_episodes: Sequence[Mapping[str, Any]],
) -> dict[str, Any]:
    """The report's part from regenerated first keyframes (``scripts/first_keyframe.py``'s
    ``<folder>/{calib,test}/first_keyframe.jsonl``): the first-keyframe predictors with the
    epistemic signals and the privileged reference
    (:func:`~uatorchrl.studies.first_keyframe.first_keyframe_report`) and help before the first
    move (:func:`~uatorchrl.studies.first_keyframe.early_help_report`).

    Raises:
        ConfigError: a split without rows, rows of another strategy, a row whose observation was
            not its episode's, or rows that do not cover exactly the report's episodes.
    """
    from uatorchrl.studies.first_keyframe import (
        FIRST_KEYFRAME_FILE,
        early_help_report,
        first_keyframe_report,
    )

    rows = {}
    for split, episodes in (("calib", calib_episodes), ("test", test_episodes)):
        path = Path(folder) / split / FIRST_KEYFRAME_FILE
        got = [json.loads(x) for x in log_lines(path)]
        fix = f"run `python scripts/first_keyframe.py --out {folder}` to regenerate them"
        if not got:
            raise ConfigError(f"first_keyframe: no rows in {path}; {fix}")
        other = sorted({r["strategy"] for r in got} - {strategy})
        if other:
            raise ConfigError(
                f"first_keyframe: {path} holds rows of {other}, not {strategy}; {fix}"
            )
        bad = [(r["task"], r["seed"]) for r in got if not r["matches_log"]]
        if bad:
            raise ConfigError(
                f"first_keyframe: {len(bad)} rows of {path} did not see their episode's "
                f"observation (first: {bad[0]}); {fix}"
            )
        want = {(e["task"], int(e["seed"])) for e in episodes}
        have = {(r["task"], int(r["seed"])) for r in got}
        if have != want:
            raise ConfigError(
                f"first_keyframe: {path} covers {len(have & want)} of the {len(want)} {split} "
                f"episodes (and {len(have - want)} others); {fix}"
            )
        rows[split] = got
    fk = first_keyframe_report(rows["calib"], rows["test"])
    fk["early_help"] = early_help_report(rows["calib"], rows["test"])
    priv = next(r for r in fk["rows"] if r["name"] == "privileged" and r["task_prior"])
    return {
        "first_keyframe": fk,
        # what no deployed policy sees (the expert's first target): a bound on the observation
        "auroc_first_keyframe_privileged": {
            "pooled": priv["auroc"],
            "within_task_mean": priv["auroc_within_task"]["mean"],
            "features": priv["features"],
        },
    }


def _calib_counts(calib, fit_part, ltt_part, held) -> dict[str, Any]:
    """The calibration half of the report's ``counts``."""
    return {
        "calib_episodes": len(calib.episodes),
        "calib_fit_episodes": int(fit_part.sum()),
        "calib_ltt_episodes": int(ltt_part.sum()),
        "ltt_in_sample": not bool(held.any()),
        "calib_keyframes": len(calib.keyframes),
        "calib_failure_rate": float(np.mean([not e["success"] for e in calib.episodes])),
        "calib_episodes_without_keyframes": calib.dropped,
    }


def _selective_row(eps, delta, res, test_part: dict[str, Any], figure) -> dict[str, Any]:
    """One ``selective`` entry: the certified threshold, its test numbers, its calib numbers."""
    return {
        "epsilon": eps,
        "delta": float(delta),
        "threshold": _num(res.threshold),
        **test_part,
        "valid": res.valid,
        "calib_n": res.n,
        "calib_accepted_share": res.accepted_share,
        "calib_failure_rate_accepted": res.n_failed / res.n_accepted if res.n_accepted else None,
        "min_accepted": res.min_accepted,
        "bound": res.bound,
        "reason": res.reason,
        "figure": figure,
    }


def _settings(**kw: Any) -> dict[str, Any]:
    """The report's ``settings`` block."""
    return {
        "strategy": kw["strategy"],
        "features": list(kw["features"]),
        "epsilons": list(kw["epsilons"]),
        "delta": float(kw["delta"]),
        "bootstrap": kw["bootstrap"],
        "bins": kw["bins"],
        "C": kw["C"] if math.isfinite(kw["C"]) else "inf",
        "isotonic": bool(kw["isotonic"]),
        "weighting": kw["weighting"],
        "ltt_holdout": float(kw["ltt_holdout"]),
        "selective_risk": kw["selective_risk"],
        "bound": kw["bound"],
        "min_accepted": kw["min_accepted"],
        "seed": kw["seed"],
    }


def _certify_only(
    calib, model, lt, fit_part, ltt_part, held, out: Path, *, locals_for_settings,
    conformal_sets, conformal_inputs, figures: bool, fit_choice=None,
) -> dict[str, Any]:  # fmt: skip
    """``failure_report`` without test rollouts: the model and the Learn-then-Test thresholds."""
    from uatorchrl.calibration.selective import learn_then_test, plot_risk_coverage

    st = _settings(**locals_for_settings)
    ltt_risk = lt.first if st["selective_risk"] == "first" else lt.max
    selective = []
    for eps in st["epsilons"]:
        res = learn_then_test(
            ltt_risk, lt.failed, eps, st["delta"], bound=st["bound"],
            min_accepted=st["min_accepted"],
        )  # fmt: skip
        png = out / f"risk_coverage_eps{eps:g}.png"
        if figures:
            plot_risk_coverage(
                ltt_risk, lt.failed, png, epsilon=eps,
                threshold=res.threshold if res.valid else None,
                title=f"{st['strategy']}: epsilon = {eps:g}, delta = {st['delta']:g} "
                f"({st['selective_risk']} risk, calib)",
            )  # fmt: skip
        test_part = dict.fromkeys(
            ("test_failure_rate_accepted", "test_accepted_share", "test_failure_rate_accepted_ci95")
        )
        selective.append(
            _selective_row(eps, st["delta"], res, test_part, png.name if figures else None)
        )
    doc: dict[str, Any] = {
        "auroc_first_keyframe": None,
        "auroc_episode": None,
        "success_ece": None,
        "selective": selective,
        "conformal_sets": [dict(r) for r in (conformal_sets or [])],
        "ablation": [],
        "per_task": {},
        "counts": {
            **_calib_counts(calib, fit_part, ltt_part, held),
            "test_episodes": 0,
        },
        "model": {"file": MODEL_FILE, "features": list(model.features), **model.info},
        "fit_choice": fit_choice,
        "ltt_episodes": sorted(
            [e["task"], e["seed"]] for e, h in zip(calib.episodes, ltt_part) if h
        ),
        "settings": st,
        "inputs": {
            "calib": {"folder": str(calib.folder), **_provenance(calib)},
            "test": None,
            "conformal": dict(conformal_inputs or {}),
        },
    }
    (out / REPORT_FILE).write_text(json.dumps(doc, indent=1, allow_nan=False))
    lines = [
        f"# Failure prediction: {st['strategy']} (calibration only: no test rollouts yet)",
        "",
        f"Success predictor fitted on {doc['counts']['calib_fit_episodes']} calib episodes "
        f"(features {', '.join(st['features'])}); Learn-then-Test thresholds (delta = "
        f"{st['delta']:g}, {st['selective_risk']} risk) on {doc['counts']['calib_ltt_episodes']} "
        + (
            "of the same (in-sample: no valid certificate)."
            if held.sum() == 0
            else "held-out ones."
        ),
        "",
        *_fit_choice_lines(fit_choice),
        "| epsilon | threshold | certified | calib accepted |",
        "|---:|---:|---|---:|",
    ]
    for r in selective:
        lines.append(
            f"| {r['epsilon']:g} | {_f(r['threshold'], 4)} | {'yes' if r['valid'] else 'no'} | "
            f"{_f(r['calib_accepted_share'])} |"
        )
    (out / TABLES_FILE).write_text("\n".join(lines) + "\n")
    return doc


def _provenance(r: Rollouts) -> dict[str, Any]:
    return {
        "sha256": r.sha256,
        "checkpoint_sha256": r.run.get("checkpoint_sha256"),
        "signal_temperatures_sha256": r.run.get("signal_temperatures_sha256"),
        "variation": r.run.get("variation"),
        "tasks": r.run.get("tasks"),
    }


# ---------------------------------------------------------------------------------------------
# Conformal voxel sets of the expert keyframes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TranslationLogits:
    """Translation logits of labelled keyframes (the input of :func:`conformal_rows`).

    Attributes:
        logits: ``[N, V, V, V]`` raw translation logits.
        target: ``[N]`` flat (or ``[N, 3]``) expert voxel.
        bounds: ``[N, 6]`` (or ``[6]``) scene bounds in metres, for sizes in cm^3; or ``None``.
        episode_seed: ``[N]`` episode of each keyframe (for the episode count); or ``None``.
    """

    logits: torch.Tensor
    target: torch.Tensor
    bounds: torch.Tensor | None = None
    episode_seed: torch.Tensor | None = None

    @property
    def n_episodes(self) -> int | None:
        """Distinct episodes, if known."""
        return None if self.episode_seed is None else int(torch.unique(self.episode_seed).numel())


LogitsSource = Callable[[str, str, "str | os.PathLike", "int | None"], TranslationLogits]
"""``source(task, split, root, episodes) -> TranslationLogits``: where :func:`conformal_report`
gets its logits (default: :func:`demo_translation_logits` with the checkpoint's actor)."""


def demo_translation_logits(
    actor, task: str, split: str, root: str | os.PathLike, episodes: int | None, batch: int = 8
) -> TranslationLogits:
    """The actor's translation logits on the first ``episodes`` demos of ``task``/``split``.

    :func:`~uatorchrl.calibration.calibration_set.calibration_set` (no augmentation, exact
    logits) as the temperatures were fitted; ``episodes=None`` reads every episode.

    Raises:
        uatorchrl.data.demos.DemosNotFoundError: no such demos (the message names the command).
    """
    from uatorchrl.calibration.calibration_set import calibration_set
    from uatorchrl.data.augmentation import BOUNDS_KEY
    from uatorchrl.data.splits import SPLIT_SIZE

    kf, _, cache = calibration_set(actor, root, task, split, episodes or SPLIT_SIZE, batch)
    return TranslationLogits(
        logits=cache.logits["translation"],
        target=cache.target["translation"],
        bounds=kf.get(BOUNDS_KEY).reshape(-1, 6).double(),
        episode_seed=kf.get("episode_seed").reshape(-1),
    )


def conformal_rows(
    task: str,
    calib: TranslationLogits,
    test: TranslationLogits,
    epsilons: Sequence[float] = (0.05, 0.1, 0.2),
    *,
    temperature: float = 1.0,
    level: float = 0.95,
) -> list[dict[str, Any]]:
    """Split-conformal voxel sets of one task: quantile on ``calib``, coverage/size on ``test``.

    Each row: ``task``, ``epsilon``, ``coverage`` (share of test keyframes whose expert voxel
    lies in its set), ``n`` (test keyframes), ``mean_set_voxels``, ``median_set_voxels``,
    ``mean_set_cm3`` (``None`` without bounds), the threshold (``qhat``, ``k``, ``n_calib``,
    ``finite``), ``coverage_ci95`` (the exact binomial interval of the observed coverage),
    ``target_coverage = 1 - epsilon`` and ``target_in_ci95`` (whether it lies in that
    interval), ``coverage_upper = 1 - epsilon + 1 / (n_calib + 1)`` (the upper bound without
    ties) and the episode counts. The interval treats keyframes as independent; keyframes of
    one episode are correlated, so read it as a tolerance, not a test.

    Args:
        task: the task's name (copied into the rows).
        calib, test: the two sets of labelled keyframes.
        epsilons: the miscoverage levels.
        temperature: the task's translation temperature (1: raw probabilities).
        level: the binomial interval's coverage.

    Examples:
        >>> logits = torch.zeros(10, 2, 2, 2)
        >>> logits[:, 0, 0, 0] = 3.0
        >>> cal = TranslationLogits(logits, torch.tensor([0] * 6 + [3] * 4))
        >>> rows = conformal_rows("T", cal, cal, epsilons=[0.5, 0.2])
        >>> [(r["k"], r["coverage"], r["mean_set_voxels"]) for r in rows]  # k = ceil(11 (1 - eps))
        [(6, 0.6, 1.0), (9, 1.0, 8.0)]
    """
    from uatorchrl.calibration.conformal_sets import (
        conformal_quantile,
        evaluate_conformal_sets,
        nonconformity_scores,
    )

    scores = nonconformity_scores(calib.logits, calib.target, temperature)
    rows = []
    for eps in epsilons:
        q = conformal_quantile(scores, float(eps))
        ev = evaluate_conformal_sets(
            test.logits, test.target, q.qhat, temperature=temperature, bounds=test.bounds
        )
        covered = int(ev.covered.sum())
        ci = binomial_interval(covered, ev.n, level)
        target = 1.0 - float(eps)
        rows.append(
            {
                "task": task,
                "epsilon": float(eps),
                "coverage": ev.coverage,
                "n": ev.n,
                "covered": covered,
                "mean_set_voxels": ev.mean_size_voxels,
                "median_set_voxels": ev.median_size_voxels,
                "mean_set_cm3": ev.mean_size_cm3,
                "target_coverage": target,
                "coverage_ci95": list(ci),
                "target_in_ci95": bool(ci[0] <= target <= ci[1]),
                "coverage_upper": _num(min(1.0, target + 1.0 / (q.n + 1))),
                "qhat": q.qhat if q.finite else None,
                "k": q.k,
                "n_calib": q.n,
                "finite": q.finite,
                "temperature": float(temperature),
                "n_calib_episodes": calib.n_episodes,
                "n_test_episodes": test.n_episodes,
            }
        )
    return rows


def _translation_temperature(temperatures: Any, task: str, checkpoint: Any) -> float:
    """The translation T of ``task`` from a mapping ``{task: T or {head: T}}`` or a scaler."""
    try:
        t = (
            temperatures[task]
            if isinstance(temperatures, Mapping)
            else temperatures.temperature(task)
        )
    except KeyError:
        raise ConfigError(
            f"no temperature for {task}; calibrate it with `uatorchrl calibrate "
            f"checkpoint={checkpoint} tasks=[{task}]`"
        ) from None
    return float(t["translation"] if isinstance(t, Mapping) else t)


def _check_demos(tasks: Sequence[str], calib_root: Any, test_root: Any) -> None:
    """Every task's calib and test demos exist (before any forward pass)."""
    from uatorchrl.data.demos import DemosNotFoundError, generate_command

    for split, root in (("calib", calib_root), ("test", test_root)):
        missing = [t for t in tasks if not (Path(root) / t / split).is_dir()]
        if missing:
            raise DemosNotFoundError(
                f"no {split} demonstrations of {missing} in {root}: record them with "
                f"`{generate_command(root, ','.join(missing), split)}`"
            )


def conformal_report(
    checkpoint: str | os.PathLike | None,
    temperatures: str | os.PathLike | Mapping[str, Any] | None,
    calib_demos_root: str | os.PathLike,
    test_demos_root: str | os.PathLike,
    tasks: Sequence[str] | None,
    epsilons: Sequence[float] = (0.05, 0.1, 0.2),
    *,
    calib_episodes: int | None = 25,
    test_episodes: int | None = None,
    calibrated: bool = True,
    batch: int = 8,
    source: LogitsSource | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Conformal voxel sets of every task: fitted on ``calib`` demos, measured on ``test`` demos.

    Args:
        checkpoint: the policy (its actor computes the logits; ``None`` with ``source``).
        temperatures: a temperature file, ``{task: T}``, or ``None`` (``<checkpoint
            dir>/calibration/temperatures.json``); the translation's ``T`` scales the logits.
        calib_demos_root, test_demos_root: demo roots holding ``<task>/calib`` and
            ``<task>/test`` (``uatorchrl demos split=test ...`` records the latter).
        tasks: the tasks; ``None``: the checkpoint's.
        epsilons: the miscoverage levels.
        calib_episodes: calibration demos per task (default 25: those the temperatures were
            fitted on; ``None``: all).
        test_episodes: test demos per task (``None``: all).
        calibrated: scale by the temperature (``False``: raw probabilities, ``T = 1``).
        batch: keyframes per forward pass.
        source: ``source(task, split, root, episodes)`` returning :class:`TranslationLogits`
            (default: :func:`demo_translation_logits` with the checkpoint's actor).

    Returns:
        ``(rows, inputs)``: the :func:`conformal_rows` of every task, and the provenance
        (checkpoint and temperature files and their SHA-256).

    Raises:
        ConfigError: no tasks, a missing temperature file or task temperature.
        CheckpointError, DemosNotFoundError: a missing checkpoint or missing demos.
    """
    inputs: dict[str, Any] = {
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "checkpoint_sha256": None,
        "calib_demos": str(calib_demos_root),
        "test_demos": str(test_demos_root),
        "calib_episodes": calib_episodes,
        "test_episodes": test_episodes,
        "calibrated": bool(calibrated),
    }
    if source is None:
        from uatorchrl.checkpoint import check_tasks, load_actor
        from uatorchrl.evaluation.store import sha256_file

        if checkpoint is None:
            raise ConfigError("conformal sets need a checkpoint: set conformal.checkpoint=<file>")
        actor, info = load_actor(checkpoint)
        tasks = list(tasks or info["tasks"])
        check_tasks(info["tasks"], tasks, checkpoint)
        inputs["checkpoint_sha256"] = sha256_file(checkpoint)
        _check_demos(tasks, calib_demos_root, test_demos_root)

        def source(task, split, root, episodes):
            return demo_translation_logits(actor, task, split, root, episodes, batch)

    if not tasks:
        raise ConfigError("no tasks for the conformal sets: set conformal.tasks=[...]")
    scaler: Any = None
    if calibrated:
        if isinstance(temperatures, Mapping):
            scaler = temperatures
        else:
            from uatorchrl.evaluation.store import sha256_file
            from uatorchrl.modules.temperature import TemperatureScaler

            if temperatures is None and checkpoint is None:
                raise ConfigError("set conformal.temperatures=<file> (or calibrated=false)")
            path = Path(temperatures or Path(checkpoint).parent / "calibration/temperatures.json")
            if not path.is_file():
                raise ConfigError(
                    f"temperature file {path} not found; run `uatorchrl calibrate "
                    f"checkpoint={checkpoint}` or set conformal.temperatures=<file>"
                )
            scaler = TemperatureScaler.load(path)
            inputs.update(temperatures=str(path), temperatures_sha256=sha256_file(path))
    rows: list[dict[str, Any]] = []
    for task in tasks:
        t = _translation_temperature(scaler, task, checkpoint) if calibrated else 1.0
        cal = source(task, "calib", calib_demos_root, calib_episodes)
        tst = source(task, "test", test_demos_root, test_episodes)
        rows.extend(conformal_rows(task, cal, tst, epsilons, temperature=t))
    return rows, inputs


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------


def failure(cfg: FailureConfig) -> dict[str, Any]:
    """``uatorchrl failure``: the report of a :class:`~uatorchrl.config.FailureConfig`.

    The rollout folders are checked first (a wrong split fails before any forward pass); the
    conformal sets are computed when ``conformal.checkpoint`` is set.

    Raises:
        ConfigError, CheckpointError, DemosNotFoundError: see :func:`failure_report` and
            :func:`conformal_report`.
    """
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    load_rollouts(cfg.calib, "calib", cfg.strategy)
    if cfg.test is not None:
        load_rollouts(cfg.test, "test", cfg.strategy)
    rows, inputs = [], {}
    c = cfg.conformal
    if c.checkpoint:
        rows, inputs = conformal_report(
            c.checkpoint,
            c.temperatures,
            c.calib_demos,
            c.test_demos,
            c.tasks,
            c.epsilons,
            calib_episodes=c.calib_episodes,
            test_episodes=c.test_episodes,
            calibrated=c.calibrated,
            batch=c.batch,
        )
    return failure_report(
        cfg.calib,
        cfg.test,
        cfg.out,
        strategy=cfg.strategy,
        features=cfg.features,
        epsilons=cfg.epsilons,
        delta=cfg.delta,
        bootstrap=cfg.bootstrap,
        bins=cfg.bins,
        C=cfg.C,
        isotonic=cfg.isotonic,
        weighting=cfg.weighting,
        ltt_holdout=cfg.ltt_holdout,
        selective_risk=cfg.selective_risk,
        bound=cfg.bound,
        min_accepted=cfg.min_accepted,
        seed=cfg.seed,
        conformal_sets=rows,
        conformal_inputs=inputs,
        cv_folds=cfg.cv_folds,
        cv_C=cfg.cv_C,
        cv_weightings=cfg.cv_weightings,
        first_keyframe=cfg.first_keyframe,
    )


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


def _f(x: Any, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _auc(e: Mapping[str, Any] | None) -> str:
    if not e or e.get("value") is None:
        return "—"
    ci = e.get("ci95")
    return _f(e["value"]) + (f" [{_f(ci[0])}, {_f(ci[1])}]" if ci else "")


def _fit_choice_lines(fc: Mapping[str, Any] | None) -> list[str]:
    """The cross-validation table of the predictor's settings (none when they were given)."""
    if not fc:
        return []
    return [
        f"## The predictor's settings, by {fc['folds']}-fold cross-validation on calib episodes",
        "",
        f"Chosen: C = {fc['chosen']['C']:g}, weighting {fc['chosen']['weighting']} "
        f"(criterion: {fc['criterion']}).",
        "",
        "| C | weighting | log loss, first keyframe | ECE, first keyframe | episodes |",
        "|---:|---|---:|---:|---:|",
        *[
            f"| {r['C']:g} | {r['weighting']} | {_f(r['log_loss_first'], 4)} | "
            f"{_f(r['ece_first'])} | {r['episodes']} |"
            for r in fc["candidates"]
        ],
        "",
    ]


def _first_keyframe_lines(doc: Mapping[str, Any]) -> list[str]:
    fk = doc.get("first_keyframe")
    if not fk:
        return []
    lines = [
        "",
        "## Before the first move (regenerated first keyframes)",
        "",
        f"Fitted on {fk['calib_episodes']} calib episodes (C by cross-validation), judged on "
        f"{fk['test_episodes']} test episodes. The privileged row sees the expert's first target "
        "(no deployed policy does): it bounds what the observation can carry.",
        "",
        "| predictor | task prior | AUROC | AUROC within task (mean) | TPR at FPR 10 % |",
        "|---|---|---:|---:|---:|",
    ]
    for r in fk["rows"]:
        lines.append(
            f"| {r['name']} | {'yes' if r['task_prior'] else 'no'} | {_f(r['auroc'])} | "
            f"{_f(r['auroc_within_task']['mean'])} | {_f(r['tpr_at_fpr10'])} |"
        )
    eh = fk.get("early_help") or {}
    lines += [
        "",
        f"Help before keyframe 0 (Learn then Test on {eh.get('calib_ltt_episodes')} held-out "
        "calib episodes; every hand-over at keyframe 0):",
        "",
        "| predictor | epsilon | certified | test accepted | test failure rate among accepted "
        "[95 % CI] |",
        "|---|---:|---|---:|---|",
    ]
    for r in eh.get("rows", []):
        ci = r["test_failure_rate_accepted_ci95"]
        lines.append(
            f"| {r['name']} | {r['epsilon']:g} | {'yes' if r['valid'] else 'no'} | "
            f"{_f(r['test_accepted_share'])} | {_f(r['test_failure_rate_accepted'])}"
            + (f" [{_f(ci[0])}, {_f(ci[1])}]" if ci else "")
            + " |"
        )
    return lines


def _markdown(doc: Mapping[str, Any]) -> str:
    s, c = doc["settings"], doc["counts"]
    lines = [
        f"# Failure prediction: {s['strategy']}",
        "",
        f"Success predictor fitted on {c['calib_fit_episodes']} calib episodes (features "
        f"{', '.join(s['features'])}); thresholds on {c['calib_ltt_episodes']} "
        + (
            "of the same calib episodes (in-sample: no valid certificate)"
            if c["ltt_in_sample"]
            else "held-out calib episodes"
        )
        + f"; every number below on {c['test_episodes']} test episodes "
        f"(failure rate {_f(c['test_failure_rate'])}). AUROC of the failure risk with 95 % "
        f"episode-bootstrap intervals ({s['bootstrap']} resamples).",
        "",
        "| measure | value |",
        "|---|---|",
        f"| AUROC, first keyframe | {_auc(doc['auroc_first_keyframe'])} |",
        f"| AUROC, first keyframe, within each task (mean over tasks) | "
        f"{_f((doc.get('auroc_first_keyframe_within_task') or {}).get('mean'))} |",
        f"| TPR at FPR 10 %, first keyframe | "
        f"{_f((doc.get('tpr_at_fpr10') or {}).get('first_keyframe'))} |",
        f"| AUROC, episode (max risk) | {_auc(doc['auroc_episode'])} |",
        f"| ECE of P(success), first keyframe ({s['bins']} bins) | {_f(doc['success_ece'])} |",
        "",
        *_fit_choice_lines(doc.get("fit_choice")),
        "## By keyframe: the episodes still running",
        "",
        "An episode that reaches keyframe k has not succeeded before it, so the max risk over a "
        "long failing episode can rank it by its length alone; the AUROC among the episodes that "
        "reached keyframe k compares episodes of one length.",
        "",
        "| keyframe | episodes running | of which fail | AUROC [95 % CI] |",
        "|---:|---:|---:|---|",
        *[
            f"| {r['keyframe']} | {r['n']} | {r['n_failed']} | {_auc(r)} |"
            for r in doc.get("auroc_by_keyframe", [])
        ],
        "",
        f"## Selective deployment (Learn then Test, delta = {s['delta']:g}, "
        f"{s['selective_risk']} risk)",
        "",
        "| epsilon | threshold | certified | calib accepted | test accepted | "
        "test failure rate among accepted [95 % CI] | help keyframe (median) | "
        "handed-over failures flagged at keyframe 0-1 |",
        "|---:|---:|---|---:|---:|---|---:|---:|",
    ]
    for r in doc["selective"]:
        ci = r["test_failure_rate_accepted_ci95"]
        lines.append(
            f"| {r['epsilon']:g} | {_f(r['threshold'], 4)} | {'yes' if r['valid'] else 'no'} | "
            f"{_f(r['calib_accepted_share'])} | {_f(r['test_accepted_share'])} | "
            f"{_f(r['test_failure_rate_accepted'])}"
            + (f" [{_f(ci[0])}, {_f(ci[1])}]" if ci else "")
            + f" | {_f(r.get('test_help_keyframe_median'))} | "
            f"{_f(r.get('test_help_early_share_of_failures'))} |"
        )
    lines += _first_keyframe_lines(doc)
    lines += [
        "",
        "## Ablation (each row fitted on the same calib episodes)",
        "",
        "| features | AUROC first keyframe | AUROC episode | AUROC still running (mean over k >= 1) "
        "| ECE of P(success), first keyframe |",
        "|---|---|---|---:|---:|",
    ]
    for r in doc["ablation"]:
        if "skipped" in r:
            lines.append(f"| {r['name']} | skipped | {r['skipped'].split(';')[0]} | | |")
        else:
            lines.append(
                f"| {r['name']} | {_auc(r['auroc_first_keyframe'])} | {_auc(r['auroc_episode'])} "
                f"| {_f(r.get('auroc_still_running'))} | {_f(r.get('success_ece'))} |"
            )
    lines += [
        "",
        "## Per task",
        "",
        "| task | test episodes | test success | AUROC first keyframe | AUROC episode |",
        "|---|---:|---:|---|---|",
    ]
    for task, r in doc["per_task"].items():
        lines.append(
            f"| {task} | {r['test_episodes']} | {_f(r['test_success_rate'])} | "
            f"{_auc(r.get('auroc_first_keyframe'))} | {_auc(r['auroc_episode'])} |"
        )
    if doc["conformal_sets"]:
        lines += [
            "",
            "## Conformal voxel sets (expert keyframes: calib demos fit, test demos measure)",
            "",
            "| task | epsilon | coverage [95 % CI] | 1 - epsilon in CI | n | mean set (voxels) | "
            "mean set (cm^3) |",
            "|---|---:|---|---|---:|---:|---:|",
        ]
        for r in doc["conformal_sets"]:
            ci = r.get("coverage_ci95") or [None, None]
            lines.append(
                f"| {r['task']} | {r['epsilon']:g} | {_f(r['coverage'])} "
                f"[{_f(ci[0])}, {_f(ci[1])}] | {'yes' if r.get('target_in_ci95') else 'no'} | "
                f"{r['n']} | {_f(r['mean_set_voxels'], 1)} | {_f(r.get('mean_set_cm3'), 1)} |"
            )
    return "\n".join(lines) + "\n"
