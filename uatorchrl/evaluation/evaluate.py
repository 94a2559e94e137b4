"""Evaluate deployment strategies of a voxel actor on held-out seeds: paired, resumable, reported.

:func:`evaluate` runs every ``(task, strategy)`` of an
:class:`~uatorchrl.config.EvaluateConfig` on the same test seeds (paired) through TorchRL
collectors (:func:`~uatorchrl.evaluation.rollout.run_episodes`), appends each finished episode to
``<out>/episodes.jsonl`` with its fingerprint (:mod:`uatorchrl.evaluation.store`) and its
keyframes to ``<out>/keyframes.jsonl`` (the uncertainty signals of every keyframe; with a
temperature file that covers the tasks, every strategy logs the calibrated signals too), skips
what an earlier run of the same settings finished, and rewrites the report
(:func:`~uatorchrl.evaluation.report.summarise`) after every block. With
``collector.branching=true`` all of a run's episodes go through one worker pool instead, the
strategies of a seed sharing an episode until their actions differ
(:func:`~uatorchrl.evaluation.branching.run_branching`); the rows are the same, and the report is
written at the end.

Examples:
    >>> from uatorchrl.config import EvaluateConfig, load_config
    >>> cfg = load_config(EvaluateConfig, overrides=["tasks=[PickCube-v1]", "episodes=2"])
    >>> run = resolve(cfg)  # checks the checkpoint, tasks, temperatures  # doctest: +SKIP
    >>> result = evaluate(cfg)  # doctest: +SKIP
    >>> result["average"]["greedy"]["success"]  # doctest: +SKIP
    0.5
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any

from uatorchrl.checkpoint import check_tasks, read_checkpoint
from uatorchrl.config import AbstainConfig, EvaluateConfig
from uatorchrl.data.splits import check_split, split_seeds
from uatorchrl.envs.tasks import check_keyframe_cuts, keyframe_cuts, task_names
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.report import summarise
from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    KEYFRAMES_FILE,
    EpisodeLog,
    current_rows,
    fingerprint,
    log_session,
    read_episodes,
    sha256_file,
    write_run_file,
)
from uatorchrl.inputs import read_profile, read_selector_file, read_temperature_file
from uatorchrl.loggers import check_logger, make_logger

__all__ = ["evaluate", "resolve", "run_policy"]

SELECTOR_FILE_EXTRAS = (
    "search_step",
    "alpha",
    "top_k",
    "center",
    "ties",
    "beta",
    "region_threshold",
    "connectivity",
    "tau_cm",
    "search_size_cm",
)
"""selector.json ``chosen`` keys beyond tau/distance/selection/search size (``selector.*``)."""

_SELECTOR_FILE_KEYS = {
    "tau": "tau",
    "distance": "distance",
    "selection": "method",
    "search_size": "search_size",
    **{k: k for k in SELECTOR_FILE_EXTRAS},
}
"""selector.json's ``chosen`` keys -> ``selector.*`` config keys."""


SPARSE_DEFAULTS = {
    "search_step": 1,
    "alpha": None,
    "top_k": 4000,
    "center": "mean",
    "ties": "paper",
}
"""Algorithm 2's settings beyond tau and D, at the paper's values (``selector.*``)."""

SELECTION_METHODS = ("exact", "sparse", "restricted", "region", "level")
"""The uncertainty-aware selection methods an evaluation accepts (``selector.method``)."""


def selector_extra(selector: dict[str, Any]) -> dict[str, Any]:
    """The settings beyond tau/distance/method/search size that ``selector["method"]`` uses.

    Examples:
        >>> selector_extra({"method": "restricted", "beta": 0.3, "tau_cm": None,
        ...                 "search_size_cm": None})
        {'beta': 0.3}
        >>> selector_extra({"method": "exact", "beta": 0.3, "tau_cm": 7.3, "search_size_cm": None})
        {'tau_cm': 7.3}
    """
    keys = {
        "restricted": ("beta",),
        "level": ("beta",),
        "region": ("region_threshold", "connectivity"),
    }
    out = {k: selector[k] for k in keys.get(selector["method"], ())}
    if selector["method"] == "sparse":  # only where not the default: older fingerprints stay
        for k, default in SPARSE_DEFAULTS.items():
            if selector.get(k, default) != default:
                out[k] = selector[k]
    for k in ("tau_cm", "search_size_cm"):
        if selector.get(k) is not None:
            out[k] = selector[k]
    return out


def _selector_kwargs(tau: float, search_size: float | None, extra: dict[str, Any]) -> dict:
    """``tau``, ``search_size`` and the method's extra settings as the selector takes them:
    centimetres, when set, replace the voxel values (the selector refuses both)."""
    kwargs: dict[str, Any] = {"tau": None if "tau_cm" in extra else tau}
    if search_size and "search_size_cm" not in extra:
        kwargs["search_size"] = search_size
    return {**kwargs, **extra}


SELECTOR_KEYS_USED = {
    "exact": ("tau", "distance", "tau_cm"),
    "restricted": ("tau", "distance", "tau_cm", "beta"),
    "level": ("tau", "distance", "tau_cm", "beta"),
    "region": ("region_threshold", "connectivity"),
    "sparse": ("tau", "distance", "tau_cm", "search_size", "search_size_cm", *SPARSE_DEFAULTS),
}
"""The ``selector.*`` keys each method reads (``method`` aside); the rest it ignores."""


def _check_used(selector: dict[str, Any], explicit: set[str], strategies: list[str]) -> None:
    """A ``selector.<key>`` set on the command line that the run would not read is a config
    error: ``selector.beta=0.5`` with ``method=exact``, or any selector key when every strategy
    is greedy, would otherwise run the defaults while the command line says otherwise."""
    from uatorchrl.strategies import base_strategy

    given = sorted(k.removeprefix("selector.") for k in explicit if k.startswith("selector."))
    given = [k for k in given if k != "method"]
    if not given:
        return
    if all(base_strategy(s) == "greedy" for s in strategies):
        raise ConfigError(
            f"selector.{given[0]} is set, but strategies={strategies} deploy no selector (greedy "
            "is the argmax): add ua-calibrated or ua-uncalibrated to strategies, or drop "
            f"selector.{given[0]}"
        )
    method = selector["method"]
    unused = [k for k in given if k not in SELECTOR_KEYS_USED.get(method, given)]
    if unused:
        users = sorted(m for m, keys in SELECTOR_KEYS_USED.items() if unused[0] in keys)
        raise ConfigError(
            f"selector.{unused[0]} is not read by selector.method={method} (it reads "
            f"{', '.join(SELECTOR_KEYS_USED[method])}): set selector.method to "
            f"{' or '.join(users)}, or drop selector.{unused[0]}"
        )


def _check_selector(selector: dict[str, Any]) -> None:
    """Build the selector the run would deploy once, before any episode, so that a bad
    ``selector.*`` value (``tau=-1``, an unknown distance) ends as a config error naming it."""
    from uatorchrl.modules import UncertaintyAwareSelector

    kwargs = _selector_kwargs(selector["tau"], selector["search_size"], selector_extra(selector))
    try:
        UncertaintyAwareSelector(method=selector["method"], distance=selector["distance"], **kwargs)
    except (ValueError, TypeError) as err:
        raise ConfigError(
            f"selector: {err.args[0] if err.args else err} (set selector.<key>=<value>; "
            "`uatorchrl evaluate --help` lists the keys)"
        ) from err


def _resolve_profile(cfg: EvaluateConfig, tasks: list[str], explicit: set[str]):
    """The deployment profile of ``cfg.profile``, checked against the run: it covers every task,
    and no selector key or file competes with it."""
    # the default config's selector file gives way; one set on the command line clashes
    clash = sorted(k for k in explicit if k == "selector" or k.startswith("selector."))
    if cfg.selector_file and "selector_file" in explicit:
        clash.insert(0, "selector_file")
    if clash:
        given = ", ".join(clash)
        raise ConfigError(
            f"profile={cfg.profile} gives each task its selector; {given} would too: set one"
        )
    return read_profile(cfg.profile, tasks)


def _check_positive(name: str, value: Any) -> None:
    if not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}: set {name}=N")


def resolve(cfg: EvaluateConfig) -> dict[str, Any]:
    """Check a config against the checkpoint, the task registry and the temperature file.

    Every check runs before any episode, in the order below, so a bad run ends in one error
    naming its key: the tasks (:func:`_resolve_tasks`), the strategies and seeds, the collector
    and the env (:func:`_check_collector`), the selector (:func:`_resolve_selector`), the
    temperatures (:func:`_resolve_temperatures`) and the help request
    (:func:`resolve_abstain`).

    Returns:
        The run's settings as a flat dict: the config's values, the tasks, the selector (with a
        selector file's choice applied unless a ``selector.*`` key was set on the command line),
        the seeds and the SHA-256 of the checkpoint and temperature files (the fingerprints'
        inputs).

    Raises:
        ConfigError: unknown task or strategy, a task the checkpoint was not trained on
            (:class:`~uatorchrl.errors.TaskNotInCheckpointError`), a missing temperature or
            selector file, bad numbers.
        uatorchrl.checkpoint.CheckpointError: a missing, corrupt or mismatched checkpoint.
    """
    from uatorchrl.policy import STRATEGIES, base_strategy

    ckpt_path, tasks = _resolve_tasks(cfg)
    strategies = list(cfg.strategies)
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad or not strategies:
        raise ConfigError(
            f"unknown strategy(ies) {bad}; choose from {list(STRATEGIES)} (strategies=[...])"
        )
    try:
        check_split(cfg.split)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    _check_positive("episodes", cfg.episodes)
    mk, mk_tasks, variation = _check_collector(cfg)
    explicit = set(getattr(cfg, "_overrides", ()))
    selector, temperature_mode, profile = _resolve_selector(cfg, tasks, strategies, explicit)
    temps, temps_sha, signal_sha = _resolve_temperatures(
        cfg, ckpt_path, tasks, strategies, profile, temperature_mode
    )
    abstain = None
    if any(s != base_strategy(s) for s in strategies):
        abstain = resolve_abstain(cfg.abstain)
        if abstain["calibrated_features"] and signal_sha is None:
            raise ConfigError(
                f"the success model {abstain['model']} reads calibrated signals, but {temps} "
                f"does not cover the tasks {tasks}: set temperatures=<the file it was fitted with>"
            )
    off = int(cfg.seed_offset)
    return {
        "checkpoint": str(ckpt_path),
        "checkpoint_sha256": sha256_file(ckpt_path),
        "temperatures": temps,
        "temperatures_sha256": temps_sha,
        "signal_temperatures_sha256": signal_sha,
        "tasks": tasks,
        "strategies": strategies,
        "episodes": cfg.episodes,
        "split": cfg.split,
        "seed_offset": off,
        "seeds": list(split_seeds(cfg.split, off, off + int(cfg.episodes))),
        # flat selector keys: what the fingerprints hash (kept from the first results files)
        "tau": float(selector["tau"]),
        "distance": selector["distance"],
        "selection": selector["method"],
        "search_size": selector["search_size"],
        # the newer selector settings, only those the chosen method uses (so the fingerprints
        # of runs made before they existed stay valid)
        "selector_extra": selector_extra(selector) or None,
        # a deployment profile: each task's selector (the ua-* fingerprints hash their task's
        # entry in place of the keys above)
        "profile": None
        if profile is None
        else {t: profile.tasks[t].selector for t in tasks},  # fmt: skip
        "profile_file": cfg.profile,
        "workers": cfg.collector.workers,
        "backend": cfg.collector.backend,
        "ray_address": cfg.collector.ray_address,
        "max_keyframes": mk,
        # per-task cuts (a fingerprint input only when set)
        "max_keyframes_per_task": mk_tasks or None,
        "lockstep": bool(cfg.collector.lockstep),
        "branching": bool(cfg.collector.branching),
        "episode_timeout_s": cfg.collector.episode_timeout_s,
        "cameras": cfg.cameras,
        # the deployment variation (None: the nominal env; a fingerprint input only when set)
        "variation": variation.to_dict() if variation is not None else None,
        # the +abstain strategies' help request (what their fingerprints hash) and its sources
        "abstain": None
        if abstain is None
        else {k: abstain[k] for k in ("model_sha256", "threshold", "rule")},
        "abstain_source": None
        if abstain is None
        else {k: abstain[k] for k in ("model", "report", "epsilon")},
        "video": cfg.video,
        "out": cfg.out,
        "threads": cfg.threads,
        "bootstrap": cfg.bootstrap,
        "logger": cfg.logger,
        "progress": cfg.progress,
    }


def _resolve_tasks(cfg: EvaluateConfig) -> tuple[Path, list[str]]:
    """The checkpoint's path and the run's tasks: known to the registry, trained on."""
    ckpt_path = Path(cfg.checkpoint)
    ckpt = read_checkpoint(ckpt_path)
    trained = list(ckpt.get("tasks", []))
    tasks = list(cfg.tasks or trained)
    known = set(task_names())
    bad = [t for t in tasks if t not in known]
    if bad:
        raise ConfigError(f"unknown task(s) {bad}; the tasks are {sorted(known)}")
    check_tasks(trained, tasks, ckpt_path)
    return ckpt_path, tasks


def _check_collector(cfg: EvaluateConfig):
    """The collector's and the env's settings, checked: returns the keyframe cut, the per-task
    cuts and the deployment variation (``None``: the nominal env)."""
    _check_positive("collector.workers", cfg.collector.workers)
    limit = cfg.collector.episode_timeout_s
    if limit is not None and not limit > 0:
        raise ConfigError(
            f"collector.episode_timeout_s must be > 0 seconds or null (no limit), got {limit!r}"
        )
    mk = cfg.collector.max_keyframes
    if mk is not None and mk < 1:
        raise ConfigError(f"collector.max_keyframes must be >= 1 or null, got {mk!r}")
    mk_tasks = check_keyframe_cuts(
        dict(cfg.collector.max_keyframes_per_task), "collector.max_keyframes_per_task"
    )
    if cfg.collector.backend not in ("local", "ray"):
        raise ConfigError(f"collector.backend must be local or ray, got {cfg.collector.backend!r}")
    if cfg.cameras != "default":
        raise ConfigError(f"cameras must be 'default', got {cfg.cameras!r}")
    from uatorchrl.envs.variations import resolve_variation

    try:  # an unknown preset fails before any episode
        variation = resolve_variation(cfg.variation)
    except (KeyError, ValueError, TypeError) as err:
        raise ConfigError(f"variation: {err.args[0] if err.args else err}") from err
    if cfg.logger is not None:
        check_logger(cfg.logger)  # a missing package fails before hours of episodes
    if cfg.video < 0:
        raise ConfigError(f"video must be >= 0 (episodes per task and strategy), got {cfg.video}")
    if cfg.collector.branching:
        if cfg.collector.lockstep:
            raise ConfigError(
                "collector.branching and collector.lockstep both share episodes between "
                "strategies: set only one (branching keeps the shared prefix, so it is faster)"
            )
        if cfg.collector.backend != "local":
            raise ConfigError(
                "collector.branching runs its worker pool on this machine: set "
                "collector.backend=local, or collector.branching=false to run on Ray"
            )
        if cfg.video:
            raise ConfigError(
                "collector.branching films no episode (a branch replays its start in another "
                "episode): set video=0, or collector.branching=false to film"
            )
    return mk, mk_tasks, variation


def _resolve_selector(cfg: EvaluateConfig, tasks: list[str], strategies: list[str], explicit):
    """The selector the run deploys: ``selector.*``, then a selector file's choice for the keys
    the command line left alone, or a deployment profile instead of both. Returns the selector
    keys, the temperature mode the file's choice was made with (or ``None``) and the profile
    (or ``None``)."""
    selector = dataclasses.asdict(cfg.selector)
    temperature_mode = None  # what the selector file's winner was chosen with (shared/per_head)
    profile = _resolve_profile(cfg, tasks, explicit) if cfg.profile else None
    if cfg.selector_file and profile is None:
        chosen = read_selector_file(cfg.selector_file)["chosen"]
        temperature_mode = chosen.get("temperature_mode")
        for file_key, key in _SELECTOR_FILE_KEYS.items():
            if (
                file_key in chosen
                and f"selector.{key}" not in explicit
                and "selector" not in explicit
            ):
                selector[key] = chosen[file_key]
    if selector["method"] not in SELECTION_METHODS:
        raise ConfigError(
            f"selector.method must be one of {', '.join(SELECTION_METHODS)}, got "
            f"{selector['method']!r}"
        )
    _check_selector(selector)
    _check_used(selector, explicit, strategies)
    return selector, temperature_mode, profile


def _resolve_temperatures(cfg, ckpt_path, tasks, strategies, profile, temperature_mode):
    """The temperature file and its fingerprints: ``(path, SHA-256 when ua-calibrated deploys
    it, SHA-256 when it covers the tasks)``. The second is ``None`` without ua-calibrated; the
    third makes every strategy log the calibrated signals too (they change no action, so no
    greedy fingerprint depends on them)."""
    from uatorchrl.modules import TemperatureScaler
    from uatorchrl.policy import base_strategy

    temps = cfg.temperatures or str(ckpt_path.parent / "calibration" / "temperatures.json")
    signal_sha = None
    if Path(temps).is_file():
        try:
            if all(t in TemperatureScaler.load(temps).tasks for t in tasks):
                signal_sha = sha256_file(temps)
        except (ValueError, KeyError, json.JSONDecodeError):
            signal_sha = None  # unreadable here; ua-calibrated (if asked) reports it below
    if "ua-calibrated" not in {base_strategy(s) for s in strategies}:
        return temps, None, signal_sha
    if not Path(temps).is_file():
        raise ConfigError(
            f"temperature file {temps} not found (needed by ua-calibrated); run "
            f"`uatorchrl calibrate checkpoint={ckpt_path}` or set temperatures=<file>"
        )
    scaler = read_temperature_file(temps, fix=f"`uatorchrl calibrate checkpoint={ckpt_path}`")
    missing = [t for t in tasks if t not in scaler.tasks]
    if missing:
        raise ConfigError(
            f"{temps} has no temperature for {missing}; calibrate them with `uatorchrl "
            f"calibrate checkpoint={ckpt_path} tasks=[{','.join(missing)}]`"
        )
    have = "per_head" if scaler.per_head else "shared"
    if profile is not None:
        try:
            profile.check_temperatures(scaler.per_head)
        except ValueError as err:
            raise ConfigError(f"profile={cfg.profile}: {err}") from err
    if temperature_mode is not None and temperature_mode != have:
        # the sweep and the online check chose the selector with these temperatures: the
        # other kind would deploy a setting nobody chose
        raise ConfigError(
            f"{cfg.selector_file} chose its selector with {temperature_mode} temperatures "
            f"(chosen.temperature_mode), but {temps} holds {have} ones: set temperatures=<the "
            f"file of `uatorchrl calibrate checkpoint={ckpt_path}"
            f"{' per_head=true' if temperature_mode == 'per_head' else ''}`>"
        )
    return temps, sha256_file(temps), signal_sha


def resolve_abstain(cfg: AbstainConfig) -> dict[str, Any]:
    """The help request of the ``+abstain`` strategies: success model, threshold and rule.

    From ``cfg.report`` (``uatorchrl failure``'s ``uncertainty.json``): the threshold Learn then
    Test certified at ``cfg.epsilon``, the ``selective_risk`` it was certified for and the
    ``success_model.json`` beside it; ``cfg.threshold``, ``cfg.rule`` and ``cfg.model`` replace
    them (a threshold given by hand carries no certificate).

    Returns:
        ``{"model", "model_sha256", "threshold", "rule", "report", "epsilon",
        "calibrated_features"}``.

    Raises:
        ConfigError: no report and no threshold, a report without a certified threshold at
            ``epsilon``, a missing or unreadable model, an unknown rule.
    """
    from uatorchrl.modules import load_success_model
    from uatorchrl.modules.help_request import HELP_RULES
    from uatorchrl.studies.failure_report import MODEL_FILE

    threshold, rule, model = cfg.threshold, cfg.rule, cfg.model
    if cfg.report is not None:
        path = Path(cfg.report)
        try:
            report = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(
                f"abstain.report {path} is not a readable uncertainty.json ({err}); run "
                "`uatorchrl failure` on calib rollouts first"
            ) from err
        rule = rule or report.get("settings", {}).get("selective_risk")
        model = model or str(path.parent / MODEL_FILE)
        if threshold is None:
            rows = [
                r
                for r in report.get("selective", [])
                if abs(float(r["epsilon"]) - cfg.epsilon) < 1e-9
            ]
            have = [r["epsilon"] for r in report.get("selective", [])]
            if not rows:
                raise ConfigError(
                    f"{path} has no selective threshold at abstain.epsilon={cfg.epsilon:g} "
                    f"(it has {have}): pick one of those or rerun `uatorchrl failure "
                    f"epsilons=[{cfg.epsilon:g}]`"
                )
            if not rows[0].get("valid") or rows[0].get("threshold") is None:
                raise ConfigError(
                    f"{path}: Learn then Test certified no threshold at epsilon "
                    f"{cfg.epsilon:g} ({rows[0].get('reason')}); allow a larger abstain.epsilon "
                    "or record more calibration rollouts"
                )
            threshold = float(rows[0]["threshold"])
    if threshold is None:
        raise ConfigError(
            "the +abstain strategies need a risk threshold: abstain.report=<uncertainty.json> "
            "(`uatorchrl failure`) or abstain.threshold=<risk>"
        )
    rule = rule or "max"
    if rule not in HELP_RULES:
        raise ConfigError(f"abstain.rule must be one of {HELP_RULES}, got {rule!r}")
    if model is None or not Path(model).is_file():
        raise ConfigError(
            f"success model {model} not found: set abstain.model=<success_model.json> "
            "(`uatorchrl failure` writes it beside uncertainty.json)"
        )
    try:
        features = load_success_model(model).features
    except (OSError, ValueError, KeyError) as err:
        raise ConfigError(f"abstain.model {model} is not a success model: {err}") from err
    return {
        "model": str(model),
        "model_sha256": sha256_file(model),
        "threshold": float(threshold),
        "rule": rule,
        "report": cfg.report,
        "epsilon": cfg.epsilon if cfg.threshold is None and cfg.report else None,
        "calibrated_features": any(f.startswith("calibrated/") for f in features),
    }


def evaluate(cfg: EvaluateConfig) -> dict[str, Any]:
    """Run (or resume) the evaluation a config describes; returns the summary.

    The way through: :func:`resolve` checks the config and fixes every fingerprint input; the
    episodes already in ``out`` with the same fingerprints are skipped; the rest are played by
    one branching worker pool (``collector.branching``) or task by task, strategy by strategy
    (in lockstep behind greedy first with ``collector.lockstep``), each episode appended to the
    logs as it ends; :func:`~uatorchrl.evaluation.report.summarise` writes the report.

    Raises:
        ConfigError, CheckpointError: see :func:`resolve`.
    """
    import torch

    run = resolve(cfg)
    if run["threads"]:
        torch.set_num_threads(int(run["threads"]))
    out = Path(run["out"])
    write_run_file(out, run)
    rows = read_episodes(out)
    log_session(out, len(rows))
    todo = _todo(run, rows)
    session = _Session(run, rows, done=len(run["seeds"]) * len(todo) - sum(map(len, todo.values())))
    try:
        if run["branching"]:  # one worker pool for the whole run; the report at the end
            _branching(run, todo, session.policy_for, session.record, session.bar)
        else:
            for task in run["tasks"]:
                pending = {s: todo[task, s] for s in run["strategies"] if todo[task, s]}
                if run["lockstep"] and len(pending) > 1:
                    pending = _lockstep(
                        task, pending, session.policy_for, session.play, session.record,
                        session.bar,
                    )  # fmt: skip
                    summarise(run, rows, out)
                for strategy, seeds in pending.items():
                    on_episode = functools.partial(session.record, strategy=strategy)
                    session.play(task, strategy, session.policy_for(strategy), seeds, on_episode)
                    summarise(run, rows, out)
    finally:
        session.close()
    result = summarise(run, rows, out)
    if run["logger"]:
        log_results(result, make_logger(run["logger"], out, exp_name="evaluation"))
    return result


def run_policy(run: dict[str, Any], actor, strategy: str, *, scaler=None, **help_kwargs):
    """The policy a resolved run (:func:`resolve`, or a ``run.json``'s ``config``) deploys for
    ``strategy``: its deployment profile's per-task selectors, or its selector keys."""
    from uatorchrl.policy import make_policy

    if run.get("profile") is not None:  # each task's own selector, routed by "task"
        return make_policy(actor, strategy, scaler=scaler, per_task=run["profile"], **help_kwargs)
    return make_policy(
        actor,
        strategy,
        scaler=scaler,
        distance=run["distance"],
        selection=run["selection"],
        **help_kwargs,
        **_selector_kwargs(run["tau"], run["search_size"], dict(run["selector_extra"] or {})),
    )


def _todo(run: dict[str, Any], rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[int]]:
    """Per ``(task, strategy)``, the run's seeds without a current episode in ``rows`` (one
    whose fingerprint matches the run's); prints how many are done."""
    have = {(r["task"], r["strategy"], r["seed"]) for r in current_rows(run, rows)}
    todo = {
        (t, s): [x for x in run["seeds"] if (t, s, x) not in have]
        for t in run["tasks"]
        for s in run["strategies"]
    }
    n_todo = sum(len(v) for v in todo.values())
    n_all = len(run["seeds"]) * len(todo)
    out = Path(run["out"])
    print(f"{n_all - n_todo} of {n_all} episodes already in {out / EPISODES_FILE}; {n_todo} to run")
    return todo


class _Session:
    """What one evaluation holds while its episodes play: the actor and the temperatures it
    deploys (loaded once), the open episode and keyframe logs, the progress bar.

    :meth:`policy_for` builds a strategy's policy, :meth:`play` runs seeds of one task through
    :func:`~uatorchrl.evaluation.rollout.run_episodes`, and :meth:`record` appends an episode
    (its keyframe block first) to the logs and to ``rows``.
    """

    def __init__(self, run: dict[str, Any], rows: list[dict[str, Any]], done: int) -> None:
        from tqdm import tqdm

        from uatorchrl.checkpoint import load_actor
        from uatorchrl.modules import TemperatureScaler, load_success_model
        from uatorchrl.policy import base_strategy

        self.run, self.rows, self.out = run, rows, Path(run["out"])
        self.actor, _ = load_actor(run["checkpoint"])
        needs_scaler = "ua-calibrated" in {base_strategy(s) for s in run["strategies"]}
        self.scaler = (
            TemperatureScaler.load(run["temperatures"])
            if needs_scaler or run["signal_temperatures_sha256"]
            else None
        )
        self.help_kwargs: dict[str, Any] = {}
        if run["abstain"] is not None:
            self.help_kwargs = {
                "success_model": load_success_model(run["abstain_source"]["model"]),
                "help_threshold": run["abstain"]["threshold"],
                "help_rule": run["abstain"]["rule"],
            }
        self.log = EpisodeLog(self.out / EPISODES_FILE)
        self.kf_log = EpisodeLog(self.out / KEYFRAMES_FILE)
        n_all = len(run["seeds"]) * len(run["tasks"]) * len(run["strategies"])
        self.bar = tqdm(total=n_all, initial=done, disable=not run["progress"], desc="episodes")

    def record(self, res: dict[str, Any], strategy: str) -> None:
        run = self.run
        keyframes = res.pop("keyframe_log", [])
        if isinstance(res.get("lockstep"), dict):
            res.pop("lockstep")  # run_episodes' per-strategy lockstep info, not provenance
        row = {"strategy": strategy, "fingerprint": fingerprint(run, strategy, res["task"]), **res}
        tag = {k: row[k] for k in ("task", "strategy", "seed", "fingerprint")}
        tag["signal_temperatures_sha256"] = run["signal_temperatures_sha256"]
        # the keyframes first: an episode line always has its keyframe block before it
        self.kf_log.write_many([{**tag, **k} for k in keyframes])
        self.log.write(row)
        self.rows.append(row)

    def policy_for(self, strategy: str):
        from uatorchrl.policy import base_strategy

        help_ = self.help_kwargs if strategy != base_strategy(strategy) else {}
        return run_policy(self.run, self.actor, strategy, scaler=self.scaler, **help_)

    def play(self, task: str, strategy: str, policy, seeds: list[int], on_episode, progress=True):
        from uatorchrl.evaluation.rollout import run_episodes

        run, bar = self.run, self.bar
        # the first `video` seeds of the run are filmed (those still to run)
        filmed = [x for x in run["seeds"][: run["video"]] if x in seeds]
        env_kwargs: dict[str, Any] = (
            {"video_dir": str(self.out / "videos" / strategy), "video_seeds": filmed}
            if filmed
            else {}
        )
        if run["variation"] is not None:
            env_kwargs["variation"] = run["variation"]
        bar.set_postfix_str(f"{task} {strategy}")
        t0 = time.perf_counter()
        run_episodes(
            task,
            policy,
            seeds,
            workers=int(run["workers"]),
            max_keyframes=keyframe_cuts(
                run["max_keyframes"], run.get("max_keyframes_per_task"), [task]
            )[task],
            env_kwargs=env_kwargs,
            on_episode=on_episode,
            progress=bar if progress else None,
            backend=run["backend"],
            ray_address=run["ray_address"],
        )
        bar.write(f"{task} {strategy}: {len(seeds)} episodes in {time.perf_counter() - t0:.0f} s")

    def close(self) -> None:
        self.bar.close()
        self.log.close()
        self.kf_log.close()


def _lockstep(task, pending, policy_for, play, record, bar) -> dict[str, list[int]]:
    """Run ``task``'s pending strategies in lockstep behind greedy (or the first); returns, per
    strategy, the seeds still to run on their own (where it chose another action)."""
    from uatorchrl.lockstep import LockstepPolicy

    strategies = list(pending)
    lead = "greedy" if "greedy" in strategies else strategies[0]
    seeds = sorted(set().union(*pending.values()))
    wanted = {s: set(v) for s, v in pending.items()}
    rest: dict[str, list[int]] = {s: [] for s in strategies if s != lead}
    policy = LockstepPolicy({s: policy_for(s) for s in strategies}, lead=lead)

    def on_episode(res: dict[str, Any]) -> None:
        others = res.pop("lockstep", {})
        seed = res["seed"]
        for s, info in others.items():
            if seed not in wanted[s]:
                continue
            if info["agreed"]:
                # the lead's episode is this strategy's, bit for bit: it never chose otherwise
                # (so its "changed" count is the lead's: a positive T keeps the argmax)
                record({**res, "keyframe_log": info["keyframe_log"], "lockstep": lead}, s)
                bar.update(1)
            else:
                rest[s].append(seed)
        if seed in wanted[lead]:
            record(res, lead)
            bar.update(1)

    bar.write(f"{task}: {', '.join(strategies)} in lockstep behind {lead} ({len(seeds)} seeds)")
    play(task, lead, policy, seeds, on_episode, progress=False)
    left = {s: sorted(v) for s, v in rest.items() if v}
    bar.write(
        f"{task}: "
        + ", ".join(f"{s} agreed on {len(wanted[s]) - len(rest[s])}/{len(wanted[s])}" for s in rest)
    )
    return left


def _branching(run, todo, policy_for, record, bar) -> None:
    """Run every pending ``(task, strategy, seed)`` through one branching worker pool
    (:func:`~uatorchrl.evaluation.branching.run_branching`), recording each episode as it ends."""
    from uatorchrl.evaluation.branching import run_branching

    pending = {key: seeds for key, seeds in todo.items() if seeds}
    if not pending:
        return
    strategies = [s for s in run["strategies"] if any(k[1] == s for k in pending)]
    shared: dict[str, list[int]] = {s: [0, 0] for s in strategies}

    def on_episode(strategy: str, res: dict[str, Any]) -> None:
        shared[strategy][0] += res["branch"]
        shared[strategy][1] += res["keyframes"]
        record(res, strategy)
        bar.update(1)

    n = sum(len(v) for v in pending.values())
    bar.write(
        f"branching: {n} episodes of {len({t for t, _ in pending})} task(s) x "
        f"{len(strategies)} strategy(ies) on {run['workers']} worker(s)"
    )
    bar.set_postfix_str("branching")
    t0 = time.perf_counter()
    # the env settings every episode of the run shares (a variation, when the run has one)
    env_kwargs = {"variation": run["variation"]} if run.get("variation") is not None else None
    run_branching(
        pending,
        {s: policy_for(s) for s in strategies},
        workers=int(run["workers"]),
        max_keyframes=keyframe_cuts(
            run["max_keyframes"], run.get("max_keyframes_per_task"), sorted({t for t, _ in pending})
        ),
        env_kwargs=env_kwargs,
        on_episode=on_episode,
        episode_timeout=run.get("episode_timeout_s"),
    )
    bar.write(
        f"branching: {n} episodes in {time.perf_counter() - t0:.0f} s; keyframes shared with "
        "another strategy: " + ", ".join(f"{s} {a}/{b}" for s, (a, b) in shared.items())
    )


def log_results(result: dict[str, Any], logger) -> None:
    """Success per task and strategy (and the averages) as scalars of a torchrl logger; the
    step is the number of episodes behind each value."""
    for task, per_strategy in result["per_task"].items():
        for strategy, row in per_strategy.items():
            if row["episodes"]:
                logger.log_scalar(f"success/{task}/{strategy}", row["success"], row["episodes"])
    for strategy, row in result["average"].items():
        if row["episodes"]:
            logger.log_scalar(f"success/average/{strategy}", row["success"], row["episodes"])
