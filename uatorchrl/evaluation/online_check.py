"""Choose the selector online, on calibration-split seeds: the best offline candidates against greedy.

The sweep (:mod:`uatorchrl.calibration.sweep`) ranks selector settings by an offline proxy (the
selected voxel within 2 voxels of the expert's on held-out calibration keyframes).
:func:`online_check` runs the ``top`` best of them (and with ``include_released`` the authors'
released setting, whatever its offline rank), and greedy, as ``ua-calibrated`` policies on
``episodes`` seeds per task of the ``calib`` split (from ``seed_offset``: seeds no calibration
demo used), all in one branching run (:func:`~uatorchrl.evaluation.branching.run_branching`: the
candidates share an episode until their actions differ), and chooses by success:

* the criterion is the mean success over tasks (tasks weighted equally);
* candidates within ``tie_episodes`` episodes per task on average of the best count as tied,
  and the tie goes to the candidate closest to the paper's setting: exact Algorithm 1 before
  the others, the shared temperature before per-head, then the smaller tau (the order of
  :func:`paper_rank`);
* greedy is a reference, never the winner; the report also gives each candidate's discordance
  with greedy (the share of seeds whose outcomes differ, which sizes the study).

The winner is written into the sweep's ``selector.json`` (``chosen``, with the offline choice
kept as ``offline_chosen`` and the evidence as ``online``), which ``uatorchrl evaluate
selector_file=`` then reads. Episodes go to ``<out>/episodes.jsonl`` tagged with a fingerprint of
each candidate's settings (checkpoint, temperatures, selector), so an interrupted check resumes.
Test seeds are never used.

Examples:
    >>> rows = [{"method": "exact", "tau": 3.0, "temperature_mode": None},
    ...         {"method": "sparse", "tau": 2.0, "temperature_mode": None},
    ...         {"method": "exact", "tau": 2.0, "temperature_mode": "per_head"},
    ...         {"method": "exact", "tau": 5.0, "temperature_mode": "shared"}]
    >>> [rows.index(r) for r in sorted(rows, key=paper_rank)]
    [0, 3, 2, 1]
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uatorchrl.errors import ConfigError
from uatorchrl.evaluation.evaluate import SELECTOR_FILE_EXTRAS
from uatorchrl.inputs import read_selector_file, read_temperature_file
from uatorchrl.shipped import check_writable

__all__ = [
    "candidate_settings",
    "choose_online",
    "online_check",
    "paper_rank",
    "released_candidate",
    "top_candidates",
]

_SELECTOR_KEYS = ("search_size", *SELECTOR_FILE_EXTRAS)


def paper_rank(c: Mapping[str, Any]) -> tuple:
    """Sort key: closest to the paper's setting first (exact, shared T, smaller tau)."""
    method = 0 if c.get("method") == "exact" else 1
    mode = 1 if c.get("temperature_mode") == "per_head" else 0
    tau = c.get("tau")
    return (method, mode, math.inf if tau is None else float(tau))


def top_candidates(selector: Mapping[str, Any], top: int) -> list[dict[str, Any]]:
    """The ``top`` best non-greedy candidates of a sweep's ``selector.json`` (offline hit rate,
    ties to the earlier row).

    Raises:
        ConfigError: a file without candidate rows, or ``top < 1``.
    """
    rows = [dict(r) for r in selector.get("candidates", []) if r.get("method") != "greedy"]
    if not rows or top < 1:
        raise ConfigError(
            "the selector file lists no candidates: run `uatorchrl sweep` first (it writes "
            "selector.json with every candidate's hit rate); top must be >= 1"
        )
    order = sorted(range(len(rows)), key=lambda i: (-round(rows[i]["hit_rate"], 6), i))
    return [rows[i] for i in order[:top]]


def _is_released(c: Mapping[str, Any]) -> bool:
    from uatorchrl.calibration.sweep import RELEASED

    return (
        all(c.get(k) == v for k, v in RELEASED.items())
        and (c.get("temperature_mode") or "shared") == "shared"
    )


def released_candidate(selector: Mapping[str, Any]) -> dict[str, Any]:
    """The authors' released setting on the shared T as an online candidate: the sweep's row
    for it (with its offline hit rate) if the sweep scored it (``sweep released=true``), else
    the setting alone.

    Examples:
        >>> released_candidate({"candidates": []})["tau"], released_candidate({})["top_k"]
        (5.0, 4000)
    """
    from uatorchrl.calibration.sweep import RELEASED

    row = next((r for r in selector.get("candidates", []) if _is_released(r)), None)
    return dict(row) if row is not None else {**RELEASED, "temperature_mode": "shared"}


def candidate_settings(c: Mapping[str, Any]) -> dict[str, Any]:
    """``make_policy`` keyword arguments of a sweep candidate row (besides the scaler)."""
    kw: dict[str, Any] = {
        "selection": c["method"],
        "tau": 5.0 if c.get("tau") is None else float(c["tau"]),
        "distance": c.get("distance") or "euclidean",
    }
    kw.update({k: c[k] for k in _SELECTOR_KEYS if c.get(k) is not None})
    return kw


def choose_online(
    success: Mapping[str, Mapping[str, Sequence[int]]],
    candidates: Mapping[str, Mapping[str, Any]],
    *,
    tie_episodes: float = 1.0,
) -> tuple[str, dict[str, float]]:
    """The online winner: best mean success over tasks; ties (within ``tie_episodes`` episodes
    per task on average) to the candidate closest to the paper's setting.

    Args:
        success: ``name -> task -> 0/1 outcomes`` (``"greedy"`` included as a reference).
        candidates: ``name -> sweep row`` (for :func:`paper_rank`); greedy excluded.

    Returns:
        ``(winner, name -> mean success over tasks)``.

    Examples:
        >>> s = {"greedy": {"T": [0, 1, 0, 0]}, "a": {"T": [1, 1, 0, 0]}, "b": {"T": [1, 1, 1, 0]}}
        >>> cands = {"a": {"method": "exact", "tau": 2.0}, "b": {"method": "sparse", "tau": 5.0}}
        >>> choose_online(s, cands)  # b leads by one episode: a tie, exact goes first
        ('a', {'greedy': 0.25, 'a': 0.5, 'b': 0.75})
        >>> choose_online(s, cands, tie_episodes=0.5)[0]
        'b'
    """
    mean = {n: float(np.mean([np.mean(v) for v in per.values()])) for n, per in success.items()}
    names = [n for n in candidates if n in mean]
    if not names:
        raise ConfigError("no candidate has online episodes")
    episodes = np.mean([len(v) for n in names for v in success[n].values()])
    margin = tie_episodes / episodes
    best = max(mean[n] for n in names)
    tied = [n for n in names if mean[n] >= best - margin - 1e-12]
    return min(tied, key=lambda n: paper_rank(candidates[n])), mean


def _fingerprint(*parts: Any) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def online_check(cfg) -> dict[str, Any]:
    """``uatorchrl online-check``: run the check a :class:`~uatorchrl.config.OnlineCheckConfig`
    describes, update its selector file and return the evidence.

    Raises:
        ConfigError: a missing selector or temperature file, a per-head candidate without
            per-head temperatures, a split other than ``calib``.
    """
    import torch

    from uatorchrl.checkpoint import load_actor
    from uatorchrl.data.splits import split_seeds
    from uatorchrl.envs.tasks import check_keyframe_cuts, keyframe_cuts
    from uatorchrl.evaluation import branching
    from uatorchrl.evaluation.store import EPISODES_FILE, EpisodeLog, read_episodes, sha256_file
    from uatorchrl.policy import make_policy

    if cfg.split != "calib":
        raise ConfigError(
            f"the online check runs on calibration-split seeds only, got split={cfg.split!r}: "
            "test seeds are never used for choosing"
        )
    from uatorchrl.envs.variations import resolve_variation

    try:  # an unknown preset fails before any episode
        variation = resolve_variation(cfg.variation)
    except (KeyError, ValueError, TypeError) as err:
        raise ConfigError(f"variation: {err.args[0] if err.args else err}") from err
    varied = variation.to_dict() if variation is not None else None
    sel_path = Path(cfg.selector_file)
    if not sel_path.is_file():
        raise ConfigError(f"selector file {sel_path} not found; run `uatorchrl sweep` first")
    # the check writes its winner into the selector file: not a shipped one by default
    check_writable(sel_path, "selector_file", cfg.write_shipped)
    selector = read_selector_file(sel_path, need="candidates")
    cands = {f"candidate{i + 1}": c for i, c in enumerate(top_candidates(selector, cfg.top))}
    if cfg.include_released and not any(_is_released(c) for c in cands.values()):
        # a fixed candidate, whatever its offline rank (the offline proxy can rank it wrongly)
        cands["released"] = released_candidate(selector)
    temps: dict[str, str | None] = {
        "shared": cfg.temperatures,
        "per_head": cfg.per_head_temperatures,
    }
    for name, c in cands.items():
        mode = c.get("temperature_mode") or "shared"
        if not temps[mode] or not Path(temps[mode]).is_file():
            raise ConfigError(
                f"{name} ({c['method']}, tau {c.get('tau')}) needs the {mode} temperatures: set "
                f"{'temperatures' if mode == 'shared' else 'per_head_temperatures'}=<file> "
                f"(`uatorchrl calibrate{' per_head=true' if mode == 'per_head' else ''}`)"
            )
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    actor, info = load_actor(cfg.checkpoint)
    tasks = list(cfg.tasks or info["tasks"])
    seeds = list(split_seeds("calib", cfg.seed_offset, cfg.seed_offset + cfg.episodes))
    ckpt_sha = sha256_file(cfg.checkpoint)
    scalers = {
        m: read_temperature_file(p, "temperatures" if m == "shared" else "per_head_temperatures")
        for m, p in temps.items()
        if p and Path(p).is_file()
    }
    policies = {"greedy": make_policy(actor, "greedy", scaler=scalers.get("shared"))}
    # a variation is part of every fingerprint (only when set: nominal records stay valid)
    vary = () if varied is None else (varied,)
    # per-task cuts: {task: cut} in place of the one number (only when set, as the variation)
    per_task = check_keyframe_cuts(dict(cfg.max_keyframes_per_task))
    cut = keyframe_cuts(cfg.max_keyframes, per_task, tasks) if per_task else cfg.max_keyframes
    prints = {"greedy": _fingerprint(ckpt_sha, "greedy", cut, *vary)}
    for name, c in cands.items():
        mode = c.get("temperature_mode") or "shared"
        kw = candidate_settings(c)
        policies[name] = make_policy(actor, "ua-calibrated", scaler=scalers[mode], **kw)
        prints[name] = _fingerprint(
            ckpt_sha, sha256_file(temps[mode]), kw, cut, *vary
        )  # the settings, not the name: a re-ranked sweep reuses what still applies
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[tuple[str, str, int], dict[str, Any]] = {}
    fp_of = {v: k for k, v in prints.items()}
    for r in read_episodes(out):
        if r.get("fingerprint") in fp_of and r.get("task") in tasks and r.get("seed") in seeds:
            done[r["task"], fp_of[r["fingerprint"]], int(r["seed"])] = r
    pending = {(t, n): [s for s in seeds if (t, n, s) not in done] for t in tasks for n in policies}
    pending = {k: v for k, v in pending.items() if v}
    print(f"online check: {len(done)} episodes on record, {sum(map(len, pending.values()))} to run")
    log = EpisodeLog(out / EPISODES_FILE)

    def on_episode(name: str, res: dict[str, Any]) -> None:
        res = {k: v for k, v in res.items() if k != "keyframe_log"}
        row = {"candidate": name, "fingerprint": prints[name], **res}
        log.write(row)
        done[res["task"], name, int(res["seed"])] = row

    try:
        if pending:
            branching.run_branching(
                pending,
                policies,
                workers=int(cfg.workers),
                max_keyframes=cut,
                env_kwargs=None if varied is None else {"variation": varied},
                on_episode=on_episode,
                episode_timeout=cfg.episode_timeout_s,
            )
    finally:
        log.close()
    success = {
        n: {t: [int(done[t, n, s]["success"]) for s in seeds] for t in tasks} for n in policies
    }
    winner, mean = choose_online(success, cands, tie_episodes=cfg.tie_episodes)
    greedy = np.concatenate([np.array(success["greedy"][t]) for t in tasks])
    evidence = {
        "split": "calib",
        "seeds": {"first": seeds[0], "count": len(seeds)},
        "variation": varied,
        "max_keyframes": cut,
        "tasks": tasks,
        "criterion": "mean success over tasks; ties within "
        f"{cfg.tie_episodes:g} episode(s) per task go to exact, shared T, smaller tau",
        "candidates": {
            n: {
                # its settings and offline hit rate (not the per-task tables of the sweep)
                **(
                    {"offline": {k: v for k, v in cands[n].items() if not isinstance(v, dict)}}
                    if n in cands
                    else {}
                ),  # fmt: skip
                "success": mean[n],
                "per_task": {t: float(np.mean(success[n][t])) for t in tasks},
                "discordance_with_greedy": float(
                    np.mean(np.concatenate([np.array(success[n][t]) for t in tasks]) != greedy)
                ),
            }
            for n in policies
        },
        "winner": winner,
    }
    c = cands[winner]
    kw = candidate_settings(c)
    chosen = {"tau": kw["tau"], "distance": kw["distance"], "selection": c["method"]}
    chosen.update({k: kw[k] for k in _SELECTOR_KEYS if k in kw})
    if c.get("temperature_mode"):
        chosen["temperature_mode"] = c["temperature_mode"]
    if "offline_chosen" not in selector:
        selector["offline_chosen"] = selector.get("chosen")
    selector["chosen"] = chosen
    selector["online"] = evidence
    sel_path.write_text(json.dumps(selector, indent=1))
    print(
        f"online winner {winner} {chosen}: success {mean[winner]:.3f} (greedy "
        f"{mean['greedy']:.3f}) -> {sel_path}"
    )
    return evidence
