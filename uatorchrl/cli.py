"""The ``uatorchrl`` command line: the recipes as subcommands, one config system, one error style.

Usage::

    uatorchrl demos    tasks=[PickCube-v1] split=calib episodes=25
    uatorchrl train    tasks=[all] steps=6000 bf16=true out=runs/ten
    uatorchrl calibrate checkpoint=runs/ten/policy.pt
    uatorchrl sweep    checkpoint=runs/ten/policy.pt
    uatorchrl evaluate --config recipes/configs/evaluate_small.yaml episodes=10
    uatorchrl failure  calib=outputs/calib test=outputs/evaluate
    uatorchrl evaluate --help          # every key, its type, default and meaning

Each subcommand reads its :mod:`uatorchrl.config` schema, the YAML file given with
``--config`` (default: ``recipes/configs/<command>.yaml`` of a source checkout, if there is one)
and ``key=value`` overrides, runs the library and prints what it did. A
:class:`~uatorchrl.errors.UatorchrlError` (bad config, missing file, task not in the checkpoint,
...) prints one line, ``error: <problem and fix>``, and exits with status 2; an interrupted run
exits with 130 and resumes when run again.

Examples:
    >>> main(["evaluate", "episods=3"])  # doctest: +SKIP
    error: unknown config key 'episods' (from the command line); the keys are: ...
    2
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from uatorchrl.config import (
    CONFIG_DIR,
    CalibrateConfig,
    DemosConfig,
    EvaluateConfig,
    ExportTrajectoriesConfig,
    FailureConfig,
    FaithfulnessConfig,
    ImportTrajectoriesConfig,
    OnlineCheckConfig,
    StudyConfig,
    SweepConfig,
    TrainConfig,
    TuneConfig,
    config_help,
    load_config,
)
from uatorchrl.errors import ConfigError, UatorchrlError

__all__ = ["COMMANDS", "Command", "main", "parse", "report_errors", "run"]


# ---------------------------------------------------------------------- the commands
def run_demos(cfg: DemosConfig) -> None:
    """Record (or resume) expert demonstrations; one summary line per task."""
    import torch

    from uatorchrl.data.demos import generate_demos, reference_failures
    from uatorchrl.envs.tasks import resolve_tasks
    from uatorchrl.envs.variations import resolve_variation

    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    if cfg.episodes < 1:
        raise ConfigError(f"episodes must be >= 1 (demos per task), got {cfg.episodes}")
    ref = cfg.reference_manifest
    try:  # an unknown preset or a bad magnitude fails before any episode
        variation = resolve_variation(cfg.variation)
    except (KeyError, ValueError, TypeError) as err:
        raise ConfigError(f"variation: {err.args[0] if err.args else err}") from err
    env_kwargs = {"variation": variation.to_dict()} if variation is not None else None
    for task in resolve_tasks(cfg.tasks):
        known = reference_failures(ref, task, cfg.split) if ref else None
        summary = generate_demos(
            cfg.out,
            task,
            cfg.split,
            cfg.episodes,
            start=cfg.seed_start,
            max_attempts=cfg.max_attempts,
            allow_version_mismatch=cfg.allow_version_mismatch,
            verify_replay=cfg.verify_replay,
            progress=cfg.progress,
            known_failures=known,
            env_kwargs=env_kwargs,
        )
        print(summary, flush=True)


def run_train(cfg: TrainConfig) -> None:
    """Train (or resume); prints the final step, validation metrics and the learning curve."""
    from uatorchrl.training.learning_curve import plot_learning_curve
    from uatorchrl.training.trainer import train

    result = train(cfg)
    print(f"step {result['step']}; policy {result['policy']}; val {result['val']}")
    for path in result["snapshots"]:
        print(f"snapshot {path}")
    print(f"learning curve: {plot_learning_curve(cfg.out)}")


def run_calibrate(cfg: CalibrateConfig) -> None:
    """Fit and report temperatures."""
    from uatorchrl.calibration.calibrate import calibrate

    result = calibrate(cfg)
    print(f"temperatures: {result['temperatures']}; tables: {result['out']}/calibration.md")


def run_sweep(cfg: SweepConfig) -> None:
    """Cross-validated selector sweep (prints the choice)."""
    from uatorchrl.calibration.sweep import sweep

    sweep(cfg)


def run_evaluate(cfg: EvaluateConfig) -> None:
    """Evaluate (or resume) and print the results table."""
    from uatorchrl.evaluation.evaluate import evaluate

    result = evaluate(cfg)
    print(Path(result["config"]["out"], "results.md").read_text())


def run_faithfulness(cfg: FaithfulnessConfig) -> None:
    """Replay experts' keyframes per task; print (and write) the markdown table."""
    import json
    import platform
    import time

    import torch

    from uatorchrl.data.faithfulness import check_task, table
    from uatorchrl.envs.tasks import resolve_tasks

    torch.set_num_threads(1)  # torch threads compete with the software renderer
    rows, t0 = [], time.perf_counter()
    for task in resolve_tasks(cfg.tasks):
        rows.append(check_task(task, cfg.episodes, cfg.seed_start, cfg.progress))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = (
        f"Seeds {cfg.seed_start}..{cfg.seed_start + cfg.episodes - 1} per task; machine: "
        f"{platform.machine()} CPU, {torch.get_num_threads()} torch thread; "
        f"wall time {time.perf_counter() - t0:.0f} s.\n\n" + table(rows) + "\n"
    )
    print(text)
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(text)
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(rows, indent=1))


def run_import_trajectories(cfg: ImportTrajectoriesConfig) -> None:
    """Import ManiSkill trajectories (faithful episodes only) into a demo split."""
    import torch

    from uatorchrl.data.maniskill_trajectory import import_trajectories

    torch.set_num_threads(1)
    summary = import_trajectories(
        cfg.traj_path,
        cfg.out,
        cfg.split,
        task=cfg.task,
        max_episodes=cfg.max_episodes,
        check_split_seeds=cfg.check_split_seeds,
        progress=cfg.progress,
    )
    print(summary)


def run_export_trajectories(cfg: ExportTrajectoriesConfig) -> None:
    """Export a demo split as a ManiSkill trajectory file."""
    import torch

    from uatorchrl.data.maniskill_trajectory import export_trajectories

    torch.set_num_threads(1)
    s = export_trajectories(cfg.demos, cfg.task, cfg.split, cfg.out, progress=cfg.progress)
    print(
        f"{s.path} (+ {s.json_path.name}): {len(s.exported)} episodes, "
        f"{len(s.skipped)} left out {s.skipped or ''}; replay it with `python -m "
        f"mani_skill.trajectory.replay_trajectory --traj-path {s.path}`"
    )


def run_failure(cfg: FailureConfig) -> None:
    """Failure prediction, selective deployment and conformal sets; print the tables."""
    from uatorchrl.studies.failure_report import TABLES_FILE, failure

    failure(cfg)
    print(Path(cfg.out, TABLES_FILE).read_text())


def run_online_check(cfg: OnlineCheckConfig) -> None:
    """The online check of the sweep's best candidates; print the table."""
    from uatorchrl.evaluation.online_check import online_check

    ev = online_check(cfg)
    for name, c in ev["candidates"].items():
        off = c.get("offline", {})
        setting = " ".join(
            f"{k} {off[k]}" for k in ("method", "tau", "distance", "search_size", "beta",
                                      "temperature_mode") if off.get(k) is not None
        )  # fmt: skip
        print(
            f"{name:>11}: success {c['success']:.3f}, discordance with greedy "
            f"{c['discordance_with_greedy']:.3f}  {setting}"
        )


def run_tune(cfg: TuneConfig) -> None:
    """Per-task selector tuning on calib seeds; print each task's choice."""
    from uatorchrl.evaluation.tune import tune

    doc = tune(cfg)
    for task, d in doc["tasks"].items():
        w = d["winner"]
        vs = d["policies"][w]["vs_greedy"] if w else None
        detail = (
            f"winner {w} ({vs['winner_only']} vs {vs['greedy_only']} discordant seeds, one-sided "
            f"p = {d['p_guard']:.3g})"
            if w
            else "every candidate eliminated"
        )
        print(f"{task:>20}: {d['chosen']:<15} {detail}, {d['episodes']} policy-episodes")


def run_study(cfg: StudyConfig) -> None:
    """study.json and the gain-per-task figure from evaluation folders; print the comparisons."""
    from uatorchrl.studies.study_report import study

    doc = study(cfg)
    for c in doc["comparisons"]:
        holm = "" if c["p_holm"] is None else f", Holm p = {c['p_holm']:.3g}"
        print(
            f"{c['a']} - {c['b']} ({c['role']}): {c['diff_points']:+.1f} points, 95 % CI "
            f"[{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}], {c['pairs']} pairs, McNemar p = "
            f"{c['p_mcnemar']:.3g}{holm}"
        )
    print(f"wrote {cfg.out}")


@dataclasses.dataclass(frozen=True)
class Command:
    """A subcommand: its config schema, what it runs and a one-line description."""

    schema: type
    run: Callable[[Any], None]
    description: str


COMMANDS: dict[str, Command] = {
    "demos": Command(DemosConfig, run_demos, "record expert keyframe demonstrations"),
    "train": Command(TrainConfig, run_train, "behaviour-clone the voxel actor"),
    "calibrate": Command(CalibrateConfig, run_calibrate, "fit per-task temperatures"),
    "sweep": Command(SweepConfig, run_sweep, "choose the selector by cross-validation"),
    "evaluate": Command(EvaluateConfig, run_evaluate, "evaluate deployment strategies"),
    "faithfulness": Command(
        FaithfulnessConfig, run_faithfulness, "do expert keyframes replay through the env?"
    ),
    "import-trajectories": Command(
        ImportTrajectoriesConfig, run_import_trajectories, "ManiSkill .h5 demos -> keyframe demos"
    ),
    "export-trajectories": Command(
        ExportTrajectoriesConfig, run_export_trajectories, "keyframe demos -> ManiSkill .h5"
    ),
    "failure": Command(
        FailureConfig, run_failure, "failure prediction, selective deployment, conformal sets"
    ),
    "online-check": Command(
        OnlineCheckConfig, run_online_check, "the sweep's best selectors vs greedy on calib seeds"
    ),
    "tune": Command(TuneConfig, run_tune, "choose each task's selector by calib rollouts"),
    "study": Command(StudyConfig, run_study, "study.json: paired comparisons of evaluation runs"),
}
"""The subcommands, by name (each has ``recipes/<name>.py`` and ``recipes/configs/<name>.yaml``)."""


# ---------------------------------------------------------------------- parsing
def default_config_file(name: str) -> Path | None:
    """``recipes/configs/<name>.yaml`` of the source checkout, if it exists."""
    path = CONFIG_DIR / f"{name}.yaml"
    return path if path.is_file() else None


def _parser(name: str) -> argparse.ArgumentParser:
    cmd = COMMANDS[name]
    default = default_config_file(name)
    p = argparse.ArgumentParser(
        prog=f"uatorchrl {name}",
        description=f"{cmd.description}\n\nconfig keys (set with key=value; nested keys with "
        f"dots; values as YAML):\n{config_help(cmd.schema)}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        default=str(default) if default else None,
        help=f"YAML config file (default: {default or 'none, the schema defaults'})",
    )
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. episodes=10")
    return p


def parse(name: str, argv: Sequence[str] | None = None):
    """The config of subcommand ``name`` from ``[--config FILE] key=value ...``.

    Raises:
        ConfigError: unknown key, bad value, missing file.
    """
    args = _parser(name).parse_args(list(argv) if argv is not None else None)
    return load_config(COMMANDS[name].schema, args.config, args.overrides)


def report_errors(fn: Callable[..., int]) -> Callable[..., int]:
    """Wrap a command's ``main``: a :class:`UatorchrlError` prints ``error: <message>`` (one
    line naming the problem and the fix) and returns 2; Ctrl-C returns 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> int:
        try:
            return fn(*args, **kwargs)
        except UatorchrlError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: run the same command again to resume", file=sys.stderr)
            return 130

    return wrapper


@report_errors
def run(name: str, argv: Sequence[str] | None = None) -> int:
    """Parse and run subcommand ``name``; the exit status (0, 2 on an error, 130 interrupted)."""
    COMMANDS[name].run(parse(name, argv))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``uatorchrl <command> [--config FILE] [key=value ...]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    names = ", ".join(COMMANDS)
    if not argv or argv[0] in ("-h", "--help"):
        lines = [f"  {n:<12} {c.description}" for n, c in COMMANDS.items()]
        print("usage: uatorchrl <command> [--config FILE] [key=value ...]\n\ncommands:")
        print("\n".join(lines))
        print("\n`uatorchrl <command> --help` lists the command's config keys.")
        return 0 if argv else 2
    if argv[0] not in COMMANDS:
        print(f"error: unknown command {argv[0]!r}; the commands are {names}", file=sys.stderr)
        return 2
    return run(argv[0], argv[1:])


if __name__ == "__main__":
    sys.exit(main())
