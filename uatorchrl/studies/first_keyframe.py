"""The first keyframe of finished rollouts, seen again: extra uncertainty signals without rerunning
an episode.

An episode's first observation depends only on its task and seed (the keyframe env resets
deterministically), so the signals a policy could have computed before its first move can be
added to rollouts already on disk: :func:`first_keyframe_signals` resets the task's env with each
episode's seed, runs the run's own deployed policy (rebuilt from its ``run.json``) with
:class:`~uatorchrl.modules.signals.UncertaintySignals` ``(shape=True)``, and optionally
:class:`~uatorchrl.modules.ensemble_signals.EnsembleSignals` (training snapshots) and
:class:`~uatorchrl.modules.tta_signals.TTASignals`, and appends one row per episode to
``<out>/first_keyframe.jsonl``: task, seed, the episode's logged outcome, and every signal. Rows
already there are skipped (an interrupted run resumes). Each row also checks itself: the
regenerated keyframe's chosen voxel must equal the one the episode logged at its keyframe 0 and
its ``max_prob`` agree to 1e-4 (float32 forwards in another process differ by ~1e-6)
(``"matches_log"``), or the observation was not the episode's.

Examples:
    >>> from uatorchrl.studies.first_keyframe import first_keyframe_signals
    >>> first_keyframe_signals("checkpoints/ten_task/policy.pt", "outputs/ten_task/study",
    ...                        "ua-calibrated", "outputs/ten_task/first_keyframe")  # doctest: +SKIP
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from uatorchrl.evaluation.store import (
    EpisodeLog,
    current_rows,
    read_episodes,
    read_keyframes,
)

__all__ = [
    "FEATURE_SETS",
    "FIRST_KEYFRAME_FILE",
    "early_help_report",
    "first_keyframe_report",
    "first_keyframe_signals",
]

FIRST_KEYFRAME_FILE = "first_keyframe.jsonl"


def _policy(run: dict[str, Any], strategy: str, actor, scaler, snapshots, tta_draws: int):
    """The run's deployed policy for ``strategy``, its signals with the shape columns, and the
    extra signal modules before the decoder."""
    from tensordict.nn import TensorDictSequential

    from uatorchrl.evaluation.evaluate import run_policy
    from uatorchrl.modules import EnsembleSignals, TTASignals, Voxelizer
    from uatorchrl.modules.signals import UncertaintySignals

    policy = run_policy(run, actor, strategy, scaler=scaler)
    from uatorchrl.modules import KeyframeActionDecoder

    # without the pose decoder: nothing here executes
    modules = [
        m for m in policy.module if not isinstance(m, (UncertaintySignals, KeyframeActionDecoder))
    ]
    voxelizer = next(m for m in modules if isinstance(m, Voxelizer))
    extra = [UncertaintySignals(shape=True)]
    if snapshots:
        extra.append(EnsembleSignals(list(snapshots)))
    if tta_draws:
        extra.append(TTASignals(voxelizer, actor, draws=tta_draws))
    return TensorDictSequential(*modules, *extra)


def first_keyframe_signals(
    checkpoint: str | Path,
    folder: str | Path,
    strategy: str,
    out: str | Path,
    *,
    temperatures: str | Path | None = None,
    snapshots: Sequence[str | Path] = (),
    tta_draws: int = 4,
    tasks: Sequence[str] | None = None,
    limit: int | None = None,
    privileged: bool = False,
) -> Path:
    """Append the first-keyframe signals of ``strategy``'s episodes in ``folder`` to
    ``<out>/first_keyframe.jsonl`` (see the module docstring); returns that path.

    Args:
        checkpoint: the run's policy (its SHA-256 must be the one in ``run.json``).
        folder: an evaluation's output folder (``run.json``, ``episodes.jsonl``,
            ``keyframes.jsonl``).
        strategy: whose episodes (``"ua-calibrated"``, ``"greedy"``, ...).
        out: where the rows go.
        temperatures: the run's temperature file (default: the one in ``run.json``).
        snapshots: policy files of training snapshots for the ensemble signals (none: skipped).
        tta_draws: test-time augmentation draws (0: skipped).
        tasks: only these tasks; limit: at most this many episodes per task (in seed order).
        privileged: also run the task's expert (motion planning) on the seed and log what no
            deployed policy sees: ``"privileged/expert_distance_cm"`` and
            ``"privileged/argmax_expert_distance_cm"`` (from the expert's first keyframe
            position to the centre of the chosen and of the argmax voxel) and
            ``"privileged/expert_success"``; a predictor on them bounds what the observation's
            signals can reach (an expert episode costs several seconds).

    Raises:
        ValueError: a checkpoint other than the run's, or a strategy the run did not play.
    """
    from uatorchrl.checkpoint import load_actor
    from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
    from uatorchrl.evaluation.store import sha256_file
    from uatorchrl.modules import TemperatureScaler

    folder, out = Path(folder), Path(out)
    run = json.loads((folder / "run.json").read_text())["config"]
    if sha256_file(checkpoint) != run["checkpoint_sha256"]:
        raise ValueError(f"{checkpoint} is not the checkpoint {folder}/run.json ran")
    if strategy not in run["strategies"]:
        raise ValueError(
            f"{folder} has no {strategy} episodes (its strategies: {run['strategies']})"
        )
    rows = [r for r in current_rows(run, read_episodes(folder)) if r["strategy"] == strategy]
    rows.sort(key=lambda r: (r["task"], r["seed"]))
    if tasks is not None:
        rows = [r for r in rows if r["task"] in set(tasks)]
    if limit is not None:
        kept, per = [], {}
        for r in rows:
            per[r["task"]] = per.get(r["task"], 0) + 1
            if per[r["task"]] <= limit:
                kept.append(r)
        rows = kept
    logged = {(k["task"], k["seed"]): k for k in read_keyframes(folder, rows) if k["keyframe"] == 0}
    out.mkdir(parents=True, exist_ok=True)
    path = out / FIRST_KEYFRAME_FILE
    done = {(r["task"], r["seed"]) for r in _read_rows(path)}
    todo = [r for r in rows if (r["task"], r["seed"]) not in done]
    if not todo:
        return path
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    actor, _ = load_actor(checkpoint)
    temps = temperatures or run["temperatures"]
    scaler = TemperatureScaler.load(temps) if Path(temps).is_file() else None
    members = [load_actor(s)[0] for s in snapshots]
    policy = _policy(run, strategy, actor, scaler, members, tta_draws)
    log = EpisodeLog(path)
    env, env_task = None, None
    try:
        for r in todo:
            if r["task"] != env_task:
                if env is not None:
                    env.close()
                env, env_task = ManiSkillKeyframeEnv(r["task"]), r["task"]
            td = env.reset(TensorDict(episode_seed=torch.tensor([r["seed"]])))
            with torch.no_grad():
                td = policy(td)
            row = {"task": r["task"], "seed": r["seed"], "strategy": strategy,
                   "success": bool(r["success"])}  # fmt: skip
            sig = td.get("signals")
            for key in sig.keys(include_nested=True, leaves_only=True):
                name = "/".join((key,) if isinstance(key, str) else key)
                v = float(sig.get(key))
                row[name] = None if v != v else v  # NaN -> null
            row["neighbourhood_score"] = float(td.get("neighbourhood_score"))
            row["chosen_voxel"] = td.get(("action_index", "translation")).tolist()
            if privileged:
                row.update(_privileged(env, r["seed"], td))
            ref = logged.get((r["task"], r["seed"]))
            row["matches_log"] = ref is not None and (
                # float32 forwards in another process differ by ~1e-6 (measured up to 2e-6 on
                # the study's rollouts); another observation moves it far more
                abs(ref["max_prob"] - row["max_prob"]) <= 1e-4 * max(1.0, ref["max_prob"])
                and list(ref["chosen_voxel"]) == row["chosen_voxel"]
            )
            log.write(row)
    finally:
        log.close()
        if env is not None:
            env.close()
    return path


def _voxel_centre(index: torch.Tensor, bounds: torch.Tensor, v: int) -> torch.Tensor:
    lo, hi = bounds[:3].double(), bounds[3:].double()
    return lo + (index.double() + 0.5) * (hi - lo) / v


def _privileged(env, seed: int, td) -> dict[str, Any]:
    """The expert's first keyframe against the policy's voxels (see ``privileged``)."""
    from uatorchrl.data.recorder import record_expert_episode

    bounds = td.get(("observation", "scene_bounds")).reshape(6)
    v = int(td.get(("logits", "translation")).shape[-1])
    chosen = _voxel_centre(td.get(("action_index", "translation")).reshape(3), bounds, v)
    argmax = _voxel_centre(td.get(("action_index", "greedy_translation")).reshape(3), bounds, v)
    ep = record_expert_episode(env, seed)
    if not ep.keyframes:
        return {"privileged/expert_distance_cm": None,
                "privileged/argmax_expert_distance_cm": None,
                "privileged/expert_success": bool(ep.success)}  # fmt: skip
    target = ep.keyframes[0]["action"][:3].double()
    return {
        "privileged/expert_distance_cm": float(100 * (chosen - target).norm()),
        "privileged/argmax_expert_distance_cm": float(100 * (argmax - target).norm()),
        "privileged/expert_success": bool(ep.success),
    }


def _read_rows(path: Path) -> list[dict[str, Any]]:
    from uatorchrl.evaluation.store import _read_jsonl

    return _read_jsonl(path)


_HEATMAP = (
    "calibrated/max_prob",
    "calibrated/entropy",
    "neighbourhood_score",
    "calibrated/confidence/rotation",
    "calibrated/confidence/gripper",
    "calibrated/confidence/collision",
)
_SHAPE = (
    "n_modes", "first_mass", "second_mass", "second_ratio", "second_cm",
    "head_entropy/rotation", "margin/rotation", "margin/gripper", "margin/collision",
)  # fmt: skip
_ENSEMBLE = (
    "ensemble/argmax_spread_cm", "ensemble/js_translation", "ensemble/rotation_agreement",
    "ensemble/gripper_agreement",
)  # fmt: skip
_TTA = ("tta/spread_cm", "tta/js_translation", "tta/gripper_agreement")

_PRIVILEGED = ("privileged/expert_distance_cm", "privileged/argmax_expert_distance_cm")

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "heatmap": _HEATMAP,
    "heatmap+shape": _HEATMAP + _SHAPE,
    "heatmap+ensemble": _HEATMAP + _ENSEMBLE,
    "heatmap+tta": _HEATMAP + _TTA,
    "all": _HEATMAP + _SHAPE + _ENSEMBLE + _TTA,
    "privileged": _HEATMAP + _PRIVILEGED,
}
"""The first-keyframe predictors compared: today's heatmap signals (the keyframe index is 0
here), each kind of new signal added to them, and the privileged reference (the distance from
the expert's first target; rows of ``first_keyframe_signals(..., privileged=True)``)."""

TASK_PRIOR = "task_prior"


def _matrix(rows, features, fill: np.ndarray | None = None):
    x = np.array([[np.nan if r.get(f) is None else float(r[f]) for f in features] for r in rows])
    if fill is None:  # the calib means; a signal undefined on a row (one mode: no distance)
        fill = np.array([np.nanmean(c) if np.isfinite(c).any() else 0.0 for c in x.T])
    return np.where(np.isnan(x), fill, x), fill


def _designs(fit_rows, others, feats, with_prior: bool) -> list[np.ndarray]:
    """The design matrices of ``fit_rows`` and of each of ``others``: the columns ``feats``
    (missing values: their ``fit_rows`` mean) and, ``with_prior``, the task prior of
    ``fit_rows``."""
    x_fit, fill = _matrix(fit_rows, feats)
    xs = [x_fit] + [_matrix(rows, feats, fill)[0] for rows in others]
    if with_prior:
        from uatorchrl.studies.failure_report import _task_prior

        prior = _task_prior(fit_rows)  # None: over all rows, for a task fit_rows lack
        rows_of = [fit_rows, *others]
        xs = [np.c_[x, [prior.get(r["task"], prior[None]) for r in rows]]
              for x, rows in zip(xs, rows_of)]  # fmt: skip
    return xs


def _fit_cv(x: np.ndarray, y: np.ndarray, Cs: Sequence[float], folds: int):
    """A standardised L2 logistic regression of ``y`` on ``x`` with ``C`` chosen by
    ``folds``-fold cross-validation (pooled out-of-fold log loss; fold ``i`` holds rows
    ``i::folds``; ties: the earlier ``C``), refitted on every row: ``(scaler, model, C, loss)``."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import log_loss
    from sklearn.preprocessing import StandardScaler

    def fit(xs, ys, c):
        sc = StandardScaler().fit(xs)
        return sc, LogisticRegression(C=c, max_iter=2000).fit(sc.transform(xs), ys)

    fold_of = np.arange(len(y)) % folds
    losses = []
    for c in Cs:
        p = np.empty(len(y))
        for i in range(folds):
            tr, te = fold_of != i, fold_of == i
            sc, m = fit(x[tr], y[tr], c)
            p[te] = m.predict_proba(sc.transform(x[te]))[:, 1]
        losses.append(log_loss(y, np.clip(p, 1e-12, 1 - 1e-12), labels=[0, 1]))
    best = int(np.argmin(losses))
    sc, m = fit(x, y, Cs[best])
    return sc, m, Cs[best], float(losses[best])


def _risk(sc, m, x: np.ndarray) -> np.ndarray:
    return 1.0 - m.predict_proba(sc.transform(x))[:, 1]


def _sets(feature_sets) -> list[tuple[str, tuple[str, ...], bool]]:
    """``(name, columns, with_prior)`` of every predictor compared: each set without and with
    the task prior, and the task prior alone (``"task prior"``)."""
    sets = dict(feature_sets or FEATURE_SETS)
    out = [(n, tuple(f), p) for n, f in sets.items() for p in (False, True)]
    return out + [("task prior", (), True)]


def first_keyframe_report(
    calib: Sequence[dict[str, Any]],
    test: Sequence[dict[str, Any]],
    *,
    feature_sets: dict[str, Sequence[str]] | None = None,
    Cs: Sequence[float] = (0.01, 0.1, 1.0, 10.0),
    folds: int = 5,
) -> dict[str, Any]:
    """Predict failure before the first move from first-keyframe rows: fitted on ``calib``
    only, judged on ``test``.

    For each feature set, with and without the task prior (the task's calib success rate
    ``(k + 1) / (n + 2)``), and for the task prior alone: ``C`` of a standardised L2 logistic
    regression chosen by ``folds``-fold cross-validation on calib (pooled out-of-fold log loss;
    fold ``i`` holds the sorted ``(task, seed)`` ids ``i::folds``), refitted on all calib rows,
    then on test: the pooled AUROC of the failure risk, the AUROC within each task and their
    mean (where the task prior cannot help), and the TPR at 10 % FPR. A missing value (a signal
    undefined on a row) is the column's calib mean.

    Args:
        calib, test: rows of :func:`first_keyframe_signals` (``task``, ``success`` and the
            signal columns).
        feature_sets: name -> columns (default :data:`FEATURE_SETS`).
        Cs, folds: the cross-validation grid and folds.

    Returns:
        ``{"rows": [{"name", "features", "task_prior", "C", "cv_log_loss", "auroc",
        "auroc_within_task": {"mean", "per_task"}, "tpr_at_fpr10"}], "signals": [{"signal",
        "larger_means_failure", "auroc", "auroc_within_task_mean", "test_rows"}],
        "calib_episodes", "test_episodes"}``: ``signals`` ranks by each signal alone, no fit
        (its direction read off calib).

    Examples:
        >>> rows = [{"task": t, "seed": i, "success": i % 3 == 0, "calibrated/max_prob": i / 9}
        ...         for t in "AB" for i in range(30)]
        >>> doc = first_keyframe_report(rows, rows, feature_sets={"max": ["calibrated/max_prob"]})
        >>> [(r["name"], r["task_prior"]) for r in doc["rows"]]
        [('max', False), ('max', True), ('task prior', True)]
    """
    from uatorchrl.modules.success_predictor import auroc
    from uatorchrl.studies.failure_report import tpr_at_fpr

    calib = sorted(calib, key=lambda r: (r["task"], r["seed"]))
    y_c = np.array([int(r["success"]) for r in calib])
    failed_t = np.array([not r["success"] for r in test])
    tasks_t = np.array([r["task"] for r in test])
    out = []
    for name, feats, with_prior in _sets(feature_sets):
        x_c, x_t = _designs(calib, [test], feats, with_prior)
        sc, m, c_best, loss = _fit_cv(x_c, y_c, Cs, folds)
        risk = _risk(sc, m, x_t)
        within = {}
        for t in sorted(set(tasks_t)):
            f = failed_t[tasks_t == t]
            within[t] = (
                None if f.all() or not f.any() else auroc(risk[tasks_t == t], f, n_boot=0).auroc
            )
        defined = [v for v in within.values() if v is not None]
        out.append({
            "name": name,
            "features": list(feats) + ([TASK_PRIOR] if with_prior else []),
            "task_prior": with_prior,
            "C": c_best,
            "cv_log_loss": loss,
            "auroc": auroc(risk, failed_t, n_boot=0).auroc,  # the value: no interval
            "auroc_within_task": {
                "mean": float(np.mean(defined)) if defined else None,
                "per_task": within,
            },
            "tpr_at_fpr10": tpr_at_fpr(risk, failed_t, 0.10),
        })  # fmt: skip
    return {"rows": out, "signals": _signal_rows(calib, test, _sets(feature_sets)),
            "calib_episodes": len(calib), "test_episodes": len(test)}  # fmt: skip


def _signal_rows(calib, test, sets) -> list[dict[str, Any]]:
    """Each signal alone, no fit: its value as the risk, its direction (does a larger value
    mean failure?) read off the calib rows' pooled AUROC; on test the pooled AUROC and the
    mean over tasks of the within-task AUROCs. Rows where the signal is undefined are left out."""
    from uatorchrl.modules.success_predictor import auroc

    def scores(rows, col):
        v = np.array([np.nan if r.get(col) is None else float(r[col]) for r in rows])
        f = np.array([not r["success"] for r in rows])
        t = np.array([r["task"] for r in rows])
        m = np.isfinite(v)
        return v[m], f[m], t[m]

    def defined(f) -> bool:
        return bool(f.any() and not f.all())

    out = []
    for col in dict.fromkeys(c for _, feats, _ in sets for c in feats):
        v_c, f_c, _ = scores(calib, col)
        v_t, f_t, t_t = scores(test, col)
        if not (defined(f_c) and defined(f_t)):
            continue
        sign = 1.0 if auroc(v_c, f_c, n_boot=0).auroc >= 0.5 else -1.0
        within = [auroc(sign * v_t[t_t == t], f_t[t_t == t], n_boot=0).auroc
                  for t in sorted(set(t_t)) if defined(f_t[t_t == t])]  # fmt: skip
        out.append({
            "signal": col,
            "larger_means_failure": sign > 0,
            "auroc": auroc(sign * v_t, f_t, n_boot=0).auroc,
            "auroc_within_task_mean": float(np.mean(within)) if within else None,
            "test_rows": int(v_t.size),
        })  # fmt: skip
    return out


def early_help_report(
    calib: Sequence[dict[str, Any]],
    test: Sequence[dict[str, Any]],
    *,
    feature_sets: dict[str, Sequence[str]] | None = None,
    epsilons: Sequence[float] = (0.1, 0.2, 0.3),
    delta: float = 0.1,
    ltt_holdout: float = 0.5,
    seed: int = 0,
    Cs: Sequence[float] = (0.01, 0.1, 1.0, 10.0),
    folds: int = 5,
) -> dict[str, Any]:
    """Help asked before the first move, with a Learn-then-Test guarantee on the accepted
    episodes.

    The rule: before keyframe 0 is executed, an episode whose first-keyframe failure risk
    exceeds the threshold is handed over; the others run to their end unaided. Per predictor
    (each feature set with the task prior, and the prior alone; see
    :func:`first_keyframe_report`), ``ltt_holdout`` of each task's calib rows (drawn with
    ``seed``, as ``uatorchrl failure`` does) are kept out of the fit; the model is fitted (``C``
    by cross-validation) on the rest, and
    :func:`~uatorchrl.calibration.selective.learn_then_test` certifies, on the held-out rows,
    the loosest threshold whose failure rate among accepted episodes is ``<= epsilon`` with
    probability ``>= 1 - delta``. On test: the accepted share (overall and per task), the
    failure rate among accepted with its exact 95 % interval. Every hand-over is at keyframe 0
    by construction.

    Args:
        calib, test: rows of :func:`first_keyframe_signals`.
        feature_sets: name -> columns (default :data:`FEATURE_SETS`).
        epsilons, delta: the guarantee's failure rates and error probability.
        ltt_holdout, seed: the share of calib rows per task kept for the threshold, and the draw.
        Cs, folds: the cross-validation grid and folds of the fit.

    Returns:
        ``{"rows": [{"name", "features", "C", "epsilon", "delta", "threshold", "valid",
        "calib_n", "calib_accepted_share", "test_accepted_share", "test_accepted_by_task",
        "test_n_accepted", "test_n_failed", "test_failure_rate_accepted",
        "test_failure_rate_accepted_ci95", "help_keyframe_median"}], "calib_fit_episodes",
        "calib_ltt_episodes", "test_episodes"}``.
    """
    from uatorchrl.calibration.selective import evaluate_threshold, learn_then_test
    from uatorchrl.studies.failure_report import _ltt_holdout, binomial_interval

    calib = sorted(calib, key=lambda r: (r["task"], r["seed"]))
    held = _ltt_holdout(list(calib), ltt_holdout, seed)
    fit_rows = [r for r, h in zip(calib, held) if not h]
    ltt_rows = [r for r, h in zip(calib, held) if h]
    y_fit = np.array([int(r["success"]) for r in fit_rows])
    failed_l = np.array([not r["success"] for r in ltt_rows])
    failed_t = np.array([not r["success"] for r in test])
    tasks_t = np.array([r["task"] for r in test])
    out = []
    for name, feats, with_prior in _sets(feature_sets):
        if not with_prior:
            continue
        x_f, x_l, x_t = _designs(fit_rows, [ltt_rows, test], feats, with_prior)
        sc, m, c_best, _ = _fit_cv(x_f, y_fit, Cs, folds)
        risk_l, risk_t = _risk(sc, m, x_l), _risk(sc, m, x_t)
        for eps in epsilons:
            res = learn_then_test(risk_l, failed_l, eps, delta)
            ev = evaluate_threshold(risk_t, failed_t, res.threshold)
            acc = risk_t <= res.threshold
            ci = binomial_interval(ev.n_failed, ev.n_accepted)
            out.append({
                "name": name,
                "features": list(feats) + [TASK_PRIOR],
                "C": c_best,
                "epsilon": eps,
                "delta": delta,
                "threshold": float(res.threshold) if res.valid else None,
                "valid": bool(res.valid),
                "calib_n": int(res.n),
                "calib_accepted_share": float(res.accepted_share),
                "test_accepted_share": ev.accepted_share,
                "test_accepted_by_task": {t: float(acc[tasks_t == t].mean())
                                          for t in sorted(set(tasks_t))},
                "test_n_accepted": ev.n_accepted,
                "test_n_failed": ev.n_failed,
                "test_failure_rate_accepted": None if not ev.n_accepted else ev.failure_rate,
                "test_failure_rate_accepted_ci95": None if ci is None else list(ci),
                "help_keyframe_median": 0.0 if ev.n_accepted < ev.n else None,
            })  # fmt: skip
    return {"rows": out, "calib_fit_episodes": len(fit_rows),
            "calib_ltt_episodes": len(ltt_rows), "test_episodes": len(test)}  # fmt: skip
