"""Evaluate deployment strategies of a trained voxel actor on held-out seeds, through TorchRL collectors.

TorchRL-recipe style: a YAML config (``--config``, default ``recipes/configs/evaluate.yaml``)
plus ``key=value`` overrides on the command line (values parsed as YAML)::

    python recipes/evaluate.py                                  # the config as it is
    python recipes/evaluate.py --config recipes/configs/evaluate_small.yaml
    python recipes/evaluate.py episodes=50 workers=2 "tasks=[PickCube-v1,PushCube-v1]"

Every strategy meets the same test seeds (paired). Each finished episode is appended to
``<out>/episodes.jsonl`` at once, with a fingerprint of the settings it depends on
(:data:`FINGERPRINT_KEYS`), so an interrupted run started again skips the episodes it already
has, and a run with, say, another tau re-runs only the strategies tau affects. At the end (and after every task/strategy block) the recipe writes
``results.json``, ``results.csv``, ``results.md`` (per-task success ± SE per strategy, the
average over tasks, the paired difference ``ua-calibrated - greedy`` with a 95 % paired-bootstrap
CI and McNemar's exact p) and ``figure2.png``.

For clusters, ``collector: {backend: ray}`` runs the same loop on torchrl's Ray backend
(``Collector(..., backend="ray")``, needs ``pip install ray``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import yaml

DEFAULT_CONFIG = Path(__file__).with_name("configs") / "evaluate.yaml"
EPISODES_FILE = "episodes.jsonl"
RUN_FILE = "run.json"
FINGERPRINT_KEYS: dict[str, tuple[str, ...]] = {
    "greedy": ("checkpoint_sha256", "split", "max_keyframes", "cameras"),
    "ua-uncalibrated": (
        "checkpoint_sha256",
        "split",
        "max_keyframes",
        "cameras",
        "tau",
        "distance",
        "selection",
        "search_size",
    ),
}
FINGERPRINT_KEYS["ua-calibrated"] = FINGERPRINT_KEYS["ua-uncalibrated"] + ("temperatures_sha256",)
"""What an episode of each strategy depends on: a resumed run reuses an episode only if these
match (so changing tau re-runs the uncertainty-aware strategies but keeps the greedy episodes)."""

DEFAULTS: dict[str, Any] = {
    "checkpoint": "checkpoints/policy.pt",
    "temperatures": None,
    "selector": None,
    "tasks": None,
    "strategies": ["greedy", "ua-uncalibrated", "ua-calibrated"],
    "episodes": 50,
    "split": "test",
    "seed_offset": 0,
    "tau": 5.0,
    "distance": "euclidean",
    "selection": "exact",
    "search_size": None,
    "workers": 1,
    "max_keyframes": None,
    "cameras": "default",
    "out": "outputs/evaluate",
    "threads": 1,
    "bootstrap": 10000,
    "progress": True,
    "collector": {},
}


class ConfigError(ValueError):
    """A configuration the recipe cannot run (the message names the field and the fix)."""


# ---------------------------------------------------------------------------- configuration
def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a=1", "b.c=[x,y]"]`` -> ``{"a": 1, "b": {"c": ["x", "y"]}}`` (values as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value (e.g. episodes=10)")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw else None
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def load_config(path: str | os.PathLike | None, overrides: list[str]) -> dict[str, Any]:
    """Defaults <- the YAML file <- the overrides; unknown keys are errors.

    The overridden keys are listed under ``"_explicit"``: they also win over the values of a
    ``selector`` file.
    """
    cfg = dict(DEFAULTS)
    layers = []
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} not found (see recipes/configs/)")
        layers.append((str(p), yaml.safe_load(p.read_text()) or {}))
    layers.append(("command line", parse_overrides(overrides)))
    for where, layer in layers:
        unknown = sorted(set(layer) - set(DEFAULTS))
        if unknown:
            raise ConfigError(
                f"unknown config key(s) {unknown} in {where}; the keys are {sorted(DEFAULTS)}"
            )
        cfg.update(layer)
    # keys set on the command line win over the selector file's values
    cfg["_explicit"] = sorted(layers[-1][1])
    return cfg


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check the config against the checkpoint, the task registry and the temperature file.

    Returns the config completed with the tasks, the temperature path and the file hashes.

    Raises:
        ConfigError: unknown task or strategy, a task the checkpoint was not trained on, a
            missing temperature file for ``ua-calibrated``, bad numbers.
        uatorchrl.checkpoint.CheckpointError: a missing, corrupt or mismatched checkpoint.
    """
    from uatorchrl.checkpoint import read_checkpoint  # noqa: PLC0415
    from uatorchrl.data.splits import check_split  # noqa: PLC0415
    from uatorchrl.envs.tasks import task_names  # noqa: PLC0415
    from uatorchrl.policy import STRATEGIES  # noqa: PLC0415

    cfg = dict(cfg)
    ckpt_path = Path(cfg["checkpoint"])
    ckpt = read_checkpoint(ckpt_path)
    trained = list(ckpt.get("tasks", []))
    tasks = cfg["tasks"] or trained
    if isinstance(tasks, str):
        tasks = [tasks]
    known = set(task_names())
    bad = [t for t in tasks if t not in known]
    if bad:
        raise ConfigError(f"unknown task(s) {bad}; the tasks are {sorted(known)}")
    untrained = [t for t in tasks if trained and t not in trained]
    if untrained:
        raise ConfigError(
            f"the checkpoint {ckpt_path} was trained on {trained}, not on {untrained}; "
            "drop them from tasks= or use another checkpoint"
        )
    cfg["tasks"] = list(tasks)
    strategies = cfg["strategies"]
    if isinstance(strategies, str):
        strategies = [strategies]
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad or not strategies:
        raise ConfigError(f"unknown strategy(ies) {bad}; choose from {list(STRATEGIES)}")
    cfg["strategies"] = list(strategies)
    try:
        check_split(cfg["split"])
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    for key in ("episodes", "workers"):
        if not isinstance(cfg[key], int) or cfg[key] < 1:
            raise ConfigError(f"{key} must be a positive integer, got {cfg[key]!r}")
    if cfg["max_keyframes"] is not None and int(cfg["max_keyframes"]) < 1:
        raise ConfigError(f"max_keyframes must be >= 1 or null, got {cfg['max_keyframes']!r}")
    if cfg["selector"]:
        sel_path = Path(cfg["selector"])
        if not sel_path.is_file():
            raise ConfigError(
                f"selector file {sel_path} not found; run recipes/sweep.py or set selector=null"
            )
        chosen = json.loads(sel_path.read_text()).get("chosen", {})
        for key in ("tau", "distance", "selection", "search_size"):
            if key in chosen and key not in cfg.get("_explicit", ()):
                cfg[key] = chosen[key]
    temps = cfg["temperatures"]
    if temps is None:
        temps = str(ckpt_path.parent / "calibration" / "temperatures.json")
    cfg["temperatures"] = temps
    if "ua-calibrated" in cfg["strategies"]:
        if not Path(temps).is_file():
            raise ConfigError(
                f"temperature file {temps} not found (needed by ua-calibrated); run "
                f"python recipes/calibrate.py --checkpoint {ckpt_path} or set temperatures=<file>"
            )
        from uatorchrl.modules import TemperatureScaler  # noqa: PLC0415

        scaler = TemperatureScaler.load(temps)
        missing = [t for t in cfg["tasks"] if t not in scaler.tasks]
        if missing:
            raise ConfigError(
                f"{temps} has no temperature for {missing}; calibrate them with "
                f"python recipes/calibrate.py --checkpoint {ckpt_path} --tasks {' '.join(missing)}"
            )
        cfg["temperatures_sha256"] = _sha256(Path(temps))
    else:
        cfg["temperatures_sha256"] = None
    cfg["checkpoint_sha256"] = _sha256(ckpt_path)
    if cfg["cameras"] not in ("default",):
        raise ConfigError(f"cameras must be 'default', got {cfg['cameras']!r}")
    return cfg


# ---------------------------------------------------------------------------- results file
def fingerprint(cfg: dict[str, Any], strategy: str) -> str:
    """A short hash of the settings an episode of ``strategy`` depends on."""
    keys = FINGERPRINT_KEYS[strategy]
    blob = json.dumps({k: cfg.get(k) for k in keys}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _write_run_file(out: Path, cfg: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (RUN_FILE + ".tmp")
    prints = {s: fingerprint(cfg, s) for s in cfg["strategies"]}
    tmp.write_text(json.dumps({"fingerprints": prints, "config": cfg}, indent=1, default=str))
    os.replace(tmp, out / RUN_FILE)


def current_rows(cfg: dict[str, Any], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows that belong to this configuration (matching fingerprint, task, seed), the last
    one per ``(task, strategy, seed)``; rows of other configurations stay in the file unused."""
    prints = {s: fingerprint(cfg, s) for s in cfg["strategies"]}
    seeds = set(_seeds(cfg))
    keep: dict[tuple[str, str, int], dict[str, Any]] = {}
    for r in rows:
        s = r.get("strategy")
        if (
            s in prints
            and r.get("fingerprint") == prints[s]
            and r.get("task") in cfg["tasks"]
            and r.get("seed") in seeds
        ):
            keep[(r["task"], s, r["seed"])] = r
    return list(keep.values())


def read_episodes(out: Path) -> list[dict[str, Any]]:
    """The episodes already in ``<out>/episodes.jsonl`` (a torn last line is ignored)."""
    path = out / EPISODES_FILE
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # an interrupted write; that episode runs again
    return rows


class EpisodeLog:
    """Append-only JSON-lines log of finished episodes, flushed and fsync'ed per line."""

    def __init__(self, path: Path) -> None:
        self.path = path
        # Drop a torn last line so the next append starts on a fresh line.
        if path.is_file():
            text = path.read_text()
            if text and not text.endswith("\n"):
                path.write_text(text[: text.rfind("\n") + 1])
        self._f = open(path, "a")

    def write(self, row: dict[str, Any]) -> None:
        self._f.write(json.dumps(row) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


# ---------------------------------------------------------------------------- summary
def summarise(cfg: dict[str, Any], rows: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Tables, paired statistics and the figure from the episode rows; written under ``out``."""
    import numpy as np  # noqa: PLC0415

    from uatorchrl.evaluation import (  # noqa: PLC0415
        mcnemar_exact,
        paired_bootstrap,
        plot_success_bars,
        success_rate,
    )

    by: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for r in current_rows(cfg, rows):
        by.setdefault((r["task"], r["strategy"]), {})[r["seed"]] = r
    table: dict[str, dict[str, Any]] = {}
    for task in cfg["tasks"]:
        table[task] = {}
        for s in cfg["strategies"]:
            eps = by.get((task, s), {})
            succ = [int(e["success"]) for e in eps.values()]
            p, se = success_rate(succ)
            kfs = [e["keyframes"] for e in eps.values()]
            table[task][s] = {
                "success": p,
                "se": se,
                "episodes": len(succ),
                "keyframes": int(sum(kfs)),
                "mean_keyframes": float(np.mean(kfs)) if kfs else float("nan"),
                "planning_failures": int(sum(e["planning_failures"] for e in eps.values())),
                "changed_keyframes": int(sum(e.get("changed", 0) for e in eps.values())),
            }
    average = {}
    for s in cfg["strategies"]:
        ps = [table[t][s]["success"] for t in cfg["tasks"] if table[t][s]["episodes"]]
        ses = [table[t][s]["se"] for t in cfg["tasks"] if table[t][s]["episodes"]]
        average[s] = {
            "success": float(np.mean(ps)) if ps else float("nan"),
            # the SE of an equal-weight mean of independent task rates
            "se": float(np.sqrt(np.sum(np.square(ses))) / len(ses)) if ses else float("nan"),
            "episodes": int(sum(table[t][s]["episodes"] for t in cfg["tasks"])),
        }
    comparisons = {}
    for s in cfg["strategies"]:
        if s == "greedy" or "greedy" not in cfg["strategies"]:
            continue
        a, b, per_task = {}, {}, {}
        for task in cfg["tasks"]:
            common = sorted(set(by.get((task, s), {})) & set(by.get((task, "greedy"), {})))
            if not common:
                continue
            a[task] = np.array([int(by[task, s][x]["success"]) for x in common])
            b[task] = np.array([int(by[task, "greedy"][x]["success"]) for x in common])
            per_task[task] = {
                "difference": float(a[task].mean() - b[task].mean()),
                **mcnemar_exact(a[task], b[task]),
                "pairs": len(common),
            }
        if a:
            boot = paired_bootstrap(a, b, n_boot=int(cfg["bootstrap"]), seed=0)
            pooled = mcnemar_exact(
                np.concatenate(list(a.values())), np.concatenate(list(b.values()))
            )
            comparisons[f"{s} - greedy"] = {
                "overall": boot,
                "mcnemar": pooled,
                "per_task": per_task,
            }
    result = {
        "config": {k: v for k, v in cfg.items()},
        "machine": _machine(),
        "per_task": table,
        "average": average,
        "comparisons": comparisons,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "task",
                "strategy",
                "episodes",
                "success",
                "se",
                "mean_keyframes",
                "planning_failures",
                "changed_keyframes",
            ]
        )
        for task in cfg["tasks"]:
            for s in cfg["strategies"]:
                e = table[task][s]
                w.writerow(
                    [
                        task,
                        s,
                        e["episodes"],
                        e["success"],
                        e["se"],
                        e["mean_keyframes"],
                        e["planning_failures"],
                        e["changed_keyframes"],
                    ]
                )
        for s in cfg["strategies"]:
            w.writerow(
                [
                    "average",
                    s,
                    average[s]["episodes"],
                    average[s]["success"],
                    average[s]["se"],
                    "",
                    "",
                    "",
                ]
            )
    (out / "results.md").write_text(markdown_table(cfg, table, average, comparisons))
    plot_table = {
        t: {s: (table[t][s]["success"], table[t][s]["se"]) for s in cfg["strategies"]}
        for t in cfg["tasks"]
    }
    plot_table["average"] = {
        s: (average[s]["success"], average[s]["se"]) for s in cfg["strategies"]
    }
    n = min((table[t][s]["episodes"] for t in cfg["tasks"] for s in cfg["strategies"]), default=0)
    plot_success_bars(
        plot_table,
        out / "figure2.png",
        strategies=cfg["strategies"],
        footnote=f"{n}+ episodes per task and strategy, paired seeds; {_machine()['summary']}",
    )
    return result


def markdown_table(cfg, table, average, comparisons) -> str:
    """The results as a markdown table (success % ± SE) plus the paired comparisons."""
    s_list = cfg["strategies"]
    lines = [
        "| task | " + " | ".join(s_list) + " | episodes |",
        "|---|" + "---:|" * (len(s_list) + 1),
    ]
    for task in cfg["tasks"]:
        cells = [
            f"{100 * table[task][s]['success']:.1f} ± {100 * table[task][s]['se']:.1f}"
            for s in s_list
        ]
        n = min(table[task][s]["episodes"] for s in s_list)
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {n} |")
    cells = [
        f"**{100 * average[s]['success']:.1f} ± {100 * average[s]['se']:.1f}**" for s in s_list
    ]
    lines.append("| **average** | " + " | ".join(cells) + " | |")
    for name, c in comparisons.items():
        o = c["overall"]
        lines.append("")
        lines.append(
            f"Paired difference {name}: {100 * o['difference']:+.1f} points, 95 % CI "
            f"[{100 * o['ci_low']:+.1f}, {100 * o['ci_high']:+.1f}] (stratified paired bootstrap, "
            f"{o['n_pairs']} pairs over {o['n_tasks']} tasks); McNemar exact p = "
            f"{c['mcnemar']['p_value']:.3g} ({c['mcnemar']['a_only']} won / "
            f"{c['mcnemar']['b_only']} lost)."
        )
    return "\n".join(lines) + "\n"


def _machine() -> dict[str, Any]:
    from uatorchrl.machine import cpu_model, machine_summary  # noqa: PLC0415

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "summary": machine_summary()}


def _seeds(cfg: dict[str, Any]) -> list[int]:
    from uatorchrl.data.splits import split_seeds  # noqa: PLC0415

    off = int(cfg["seed_offset"])
    return list(split_seeds(cfg["split"], off, off + int(cfg["episodes"])))


# ---------------------------------------------------------------------------- run
def evaluate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Run (or resume) the evaluation described by a loaded config; returns the summary."""
    import torch  # noqa: PLC0415
    from tqdm import tqdm  # noqa: PLC0415

    from uatorchrl.checkpoint import load_actor  # noqa: PLC0415
    from uatorchrl.evaluation import run_episodes  # noqa: PLC0415
    from uatorchrl.modules import TemperatureScaler  # noqa: PLC0415
    from uatorchrl.policy import make_policy  # noqa: PLC0415

    cfg = resolve(cfg)
    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    out = Path(cfg["out"])
    _write_run_file(out, cfg)
    rows = read_episodes(out)
    have = {(r["task"], r["strategy"], r["seed"]) for r in current_rows(cfg, rows)}
    seeds = _seeds(cfg)
    todo = {
        (t, s): [x for x in seeds if (t, s, x) not in have]
        for t in cfg["tasks"]
        for s in cfg["strategies"]
    }
    n_todo = sum(len(v) for v in todo.values())
    n_all = len(seeds) * len(cfg["tasks"]) * len(cfg["strategies"])
    print(f"{n_all - n_todo} of {n_all} episodes already in {out / EPISODES_FILE}; {n_todo} to run")
    actor, _ = load_actor(cfg["checkpoint"])
    scaler = (
        TemperatureScaler.load(cfg["temperatures"])
        if "ua-calibrated" in cfg["strategies"]
        else None
    )
    log = EpisodeLog(out / EPISODES_FILE)
    bar = tqdm(total=n_all, initial=n_all - n_todo, disable=not cfg["progress"], desc="episodes")
    sel_kwargs = {"search_size": cfg["search_size"]} if cfg["search_size"] else {}
    try:
        for (task, strategy), pending in todo.items():
            if not pending:
                continue
            policy = make_policy(
                actor,
                strategy,
                scaler=scaler,
                tau=float(cfg["tau"]),
                distance=cfg["distance"],
                selection=cfg["selection"],
                **sel_kwargs,
            )
            bar.set_postfix_str(f"{task} {strategy}")
            t0 = time.perf_counter()

            def record(res: dict[str, Any], strategy: str = strategy) -> None:
                row = {"strategy": strategy, "fingerprint": fingerprint(cfg, strategy), **res}
                log.write(row)
                rows.append(row)

            run_episodes(
                task,
                policy,
                pending,
                workers=int(cfg["workers"]),
                max_keyframes=cfg["max_keyframes"],
                on_episode=record,
                progress=bar,
                collector_kwargs=dict(cfg["collector"] or {}),
            )
            bar.write(
                f"{task} {strategy}: {len(pending)} episodes in {time.perf_counter() - t0:.0f} s"
            )
            summarise(cfg, rows, out)
    finally:
        bar.close()
        log.close()
    return summarise(cfg, rows, out)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of the recipe."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Overrides: key=value, e.g. episodes=10 workers=2 'tasks=[PickCube-v1]'. "
        f"Keys: {', '.join(sorted(DEFAULTS))}.",
    )
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    p.add_argument("overrides", nargs="*", help="key=value overrides")
    return p


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    from uatorchrl.checkpoint import CheckpointError  # noqa: PLC0415

    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        result = evaluate(cfg)
    except (ConfigError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(Path(result["config"]["out"], "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
