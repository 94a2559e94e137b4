"""``uatorchrl tune``: choose each task's selector by rollouts on calibration seeds.

For every task, greedy and the candidate selectors (:data:`CANDIDATES`, all on the calibrated
logits) play the same calibration-split seeds, in blocks, in one branching run per block
(:func:`~uatorchrl.evaluation.branching.run_branching`: candidates share an episode until their
actions part). :class:`~uatorchrl.evaluation.elimination.TaskRace` drops the clearly worse
candidates at each look and decides at the cap; the guard keeps greedy unless the winner beats
it (:mod:`uatorchrl.evaluation.elimination` states the rule and its error rates). The result is
a deployment profile (:mod:`uatorchrl.deployment_profile`) with, per task, the chosen selector
and its evidence: every policy's episodes and successes, where and by whom it was eliminated,
the winner's paired counts against greedy and the guard's p.

Episodes go to ``<out>/episodes.jsonl`` tagged with a fingerprint of what decides them (the
checkpoint, the temperature file for the candidates, the selector settings, the task's cut), so
an interrupted run resumes: the races are replayed from the recorded outcomes (they are a
deterministic function of them) and only missing episodes run. Each episode row keeps, per
keyframe, the argmax and the executed voxel (``voxels``), for the analyses of where a selector
moved.

Examples:
    >>> sorted(CANDIDATES)[:3], CANDIDATES["level-5"]
    (['exact-2', 'exact-3', 'exact-5'], {'method': 'level', 'tau': 5.0, 'beta': 0.0})
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from uatorchrl.calibration.sweep import RELEASED
from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.elimination import GREEDY, EliminationRule, TaskRace
from uatorchrl.inputs import read_temperature_file
from uatorchrl.shipped import check_writable

__all__ = ["CANDIDATES", "candidate_policy_kwargs", "tune"]

CANDIDATES: dict[str, dict[str, Any]] = {
    # the first study's winner (its registered online check chose it for every task)
    "restricted-1.5": {"method": "restricted", "tau": 1.5, "beta": 0.3},
    "exact-2": {"method": "exact", "tau": 2.0},
    "exact-3": {"method": "exact", "tau": 3.0},
    "exact-5": {"method": "exact", "tau": 5.0},
    # Algorithm 2 as the authors' evaluation scripts run it (tau 5, D 20 in steps of 2)
    "released": dict(RELEASED),
    "region": {"method": "region", "region_threshold": 0.05, "connectivity": 6},
    # the tau-5 ball that cannot move the gripper up or down (the executed voxel keeps z)
    "level-5": {"method": "level", "tau": 5.0, "beta": 0.0},
}
"""Candidate selectors by name (``UncertaintyAwareSelector`` keyword arguments), in tie order."""

TUNE_FILE = "tune.json"
PROFILE_FILE = "profile.json"


def candidate_policy_kwargs(settings: Mapping[str, Any]) -> dict[str, Any]:
    """``make_policy`` keyword arguments of selector settings (``method`` -> ``selection``).

    Examples:
        >>> candidate_policy_kwargs({"method": "restricted", "tau": 1.5, "beta": 0.3})
        {'selection': 'restricted', 'tau': 1.5, 'beta': 0.3}
    """
    kw = dict(settings)
    return {"selection": kw.pop("method"), **kw}


def _fingerprint(*parts: Any) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _compact(res: dict[str, Any]) -> dict[str, Any]:
    """An episode result without its keyframe log, keeping per keyframe [argmax, chosen]."""
    row = {k: v for k, v in res.items() if k != "keyframe_log"}
    log = res.get("keyframe_log")
    if log:
        row["voxels"] = [[k.get("argmax_voxel"), k.get("chosen_voxel")] for k in log]
    return row


def _check(cfg, names: list[str]) -> EliminationRule:
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown or not names:
        raise ConfigError(
            f"candidates {unknown or names} are not known; choose among {list(CANDIDATES)}"
        )
    if len(set(names)) != len(names):
        raise ConfigError(f"candidates are listed twice: {names}")
    try:
        rule = EliminationRule(tuple(cfg.looks), float(cfg.alpha), float(cfg.guard_alpha))
    except ValueError as err:
        raise ConfigError(f"the elimination rule: {err}") from err
    if cfg.seed_offset < 0:
        raise ConfigError(
            f"seed_offset must be >= 0 (an offset inside the calib split), got {cfg.seed_offset}"
        )
    if not cfg.temperatures or not Path(cfg.temperatures).is_file():
        raise ConfigError(
            f"temperatures={cfg.temperatures!r} is not a file: the candidates run on calibrated "
            "logits; pass the shared temperatures (`uatorchrl calibrate` writes temperatures.json)"
        )
    if not Path(cfg.checkpoint).is_file():
        raise ConfigError(f"checkpoint {cfg.checkpoint} not found")
    return rule


def tune(cfg) -> dict[str, Any]:
    """Run the tuning a :class:`~uatorchrl.config.TuneConfig` describes; write the profile and
    ``tune.json`` (the evidence, per round the episodes run and the wall time) to ``cfg.out``.

    Returns:
        The content of ``tune.json``.

    Raises:
        ConfigError: an unknown candidate, a bad rule, a missing checkpoint or temperature file,
            an unknown task.
    """
    import torch

    from uatorchrl.checkpoint import load_actor
    from uatorchrl.data.splits import split_seeds
    from uatorchrl.deployment_profile import DeploymentProfile, TaskProfile
    from uatorchrl.envs.tasks import check_keyframe_cuts, keyframe_cuts
    from uatorchrl.evaluation import branching
    from uatorchrl.evaluation.store import EPISODES_FILE, EpisodeLog, read_episodes, sha256_file
    from uatorchrl.policy import make_policy

    names = list(cfg.candidates)
    rule = _check(cfg, names)
    profile_path = Path(cfg.profile) if cfg.profile else Path(cfg.out) / PROFILE_FILE
    for key, path in (("out", Path(cfg.out) / TUNE_FILE), ("profile", profile_path)):
        check_writable(path, key, cfg.write_shipped)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    missing = [t for t in tasks if t not in info["tasks"]]
    if missing:
        raise ConfigError(f"tasks {missing} are not the checkpoint's {info['tasks']}")
    seeds = list(split_seeds("calib", cfg.seed_offset, cfg.seed_offset + rule.looks[-1]))
    scaler = read_temperature_file(cfg.temperatures)
    policies = {GREEDY: make_policy(actor, "greedy", scaler=scaler)}
    for n in names:
        policies[n] = make_policy(
            actor, "ua-calibrated", scaler=scaler, **candidate_policy_kwargs(CANDIDATES[n])
        )
    per_task = check_keyframe_cuts(dict(cfg.max_keyframes_per_task))
    cuts = keyframe_cuts(cfg.max_keyframes, per_task, tasks) if per_task else cfg.max_keyframes
    cut_of = (lambda t: cuts.get(t)) if isinstance(cuts, dict) else (lambda t: cuts)  # noqa: E731
    ckpt_sha, temps_sha = sha256_file(cfg.checkpoint), sha256_file(cfg.temperatures)
    # per task and policy: what decides its episodes (another task's cut or a renamed candidate
    # leaves them valid)
    prints = {
        (t, n): _fingerprint(
            ckpt_sha,
            "greedy" if n == GREEDY else (temps_sha, CANDIDATES[n]),
            cut_of(t),
            t,
        )
        for t in tasks
        for n in policies
    }
    of_print = {v: k for k, v in prints.items()}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[tuple[str, str, int], int] = {}
    for r in read_episodes(out):
        key = of_print.get(r.get("fingerprint"))
        if key is not None and key[0] == r.get("task") and r.get("seed") in seeds:
            done[key[0], key[1], int(r["seed"])] = int(r["success"])
    races = {t: TaskRace([GREEDY, *names], rule) for t in tasks}
    log = EpisodeLog(out / EPISODES_FILE)
    rounds: list[dict[str, Any]] = []
    prov_path = out / "provenance.json"
    prov = json.loads(prov_path.read_text()) if prov_path.is_file() else {"sessions": []}
    session = {
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "finished": None,
        "machine": f"{platform.node()} {platform.machine()} {platform.processor()}".strip(),
        "workers": int(cfg.workers),
        "rounds": rounds,
    }
    prov["sessions"].append(session)

    def write_provenance() -> None:  # after every round: a run stopped midway keeps its record
        tmp = prov_path.with_name(prov_path.name + ".tmp")
        tmp.write_text(json.dumps(prov, indent=1) + "\n")
        os.replace(tmp, prov_path)

    def on_episode(name: str, res: dict[str, Any]) -> None:
        row = {"candidate": name, "fingerprint": prints[res["task"], name], **_compact(res)}
        log.write(row)
        done[res["task"], name, int(res["seed"])] = int(res["success"])

    try:
        while True:
            pending: dict[tuple[str, str], list[int]] = {}
            for t, race in races.items():
                # replay every block already on record
                while not race.done:
                    want = race.seeds_to_run()
                    todo = {
                        n: [seeds[i] for i in block if (t, n, seeds[i]) not in done]
                        for n, block in want.items()
                    }
                    if any(todo.values()):
                        pending.update({(t, n): s for n, s in todo.items() if s})
                        break
                    race.update({n: [done[t, n, seeds[i]] for i in b] for n, b in want.items()})
            if not pending:
                break
            n_eps = sum(map(len, pending.values()))
            print(f"tune: round {len(rounds) + 1}: {n_eps} policy-episodes on {len(races)} tasks")
            t0 = time.perf_counter()
            branching.run_branching(
                pending,
                policies,
                workers=int(cfg.workers),
                max_keyframes=cuts,
                on_episode=on_episode,
                episode_timeout=cfg.episode_timeout_s,
            )
            rounds.append({"policy_episodes": n_eps, "wall_seconds": time.perf_counter() - t0})
            write_provenance()
    finally:
        log.close()
    decisions = {t: race.decision() for t, race in races.items()}
    first = {"first": seeds[0], "count": len(seeds)}
    profile = DeploymentProfile(
        {
            t: TaskProfile(
                selector=dict(CANDIDATES[d["chosen"]])
                if d["chosen"] != GREEDY
                else {"method": GREEDY},
                temperature_mode="shared",
                evidence={
                    "chosen": d["chosen"],
                    "winner": d["winner"],
                    "p_guard": d["p_guard"],
                    "guard_passed": d["guard_passed"],
                    "calib_seeds": first,
                    "policies": d["policies"],
                },
            )
            for t, d in decisions.items()
        }
    )
    profile.save(profile_path)
    episodes = sum(d["episodes"] for d in decisions.values())
    fixed = sum(d["fixed_design_episodes"] for d in decisions.values())
    doc = {
        "checkpoint_sha256": ckpt_sha,
        "temperatures_sha256": temps_sha,
        "split": "calib",
        "seeds": first,
        "rule": rule.to_dict(),
        "candidates": {n: CANDIDATES[n] for n in names},
        "max_keyframes": cuts,
        "tasks": decisions,
        "policy_episodes": episodes,
        "fixed_design_policy_episodes": fixed,
        "profile": str(profile_path),
    }
    (out / TUNE_FILE).write_text(json.dumps(doc, indent=1) + "\n")
    session["finished"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    write_provenance()
    print(f"tune: {episodes} policy-episodes (a fixed design: {fixed}); profile -> {profile_path}")
    return doc
