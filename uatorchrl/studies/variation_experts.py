"""Expert success and replay faithfulness of the keyframe tasks under each deployment variation.

For each task, variation (``nominal`` = none) and episode seed: run the task's motion-planning
expert through :func:`~uatorchrl.data.recorder.record_expert_episode` in a
:class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` with that variation, and if it
succeeds replay its keyframes from the same seed (:func:`~uatorchrl.data.recorder.replay_episode`,
what ``uatorchrl demos`` keeps an episode by). Prints one markdown table (task x variation):

* expert success, replay success among expert successes;
* ``obs reproduced``: the replay's first observation equals the recorded one bit for bit (the
  variation is reproducible from the seed);
* with distractors: distractors placed / drawn, and the episodes in which the expert moved one
  by more than 1 cm (it plans without obstacles);
* seconds per episode (record + replay).

Usage::

    .venv/bin/python scripts/variation_experts.py                       # 4 tasks x 3 presets, 3 seeds
    .venv/bin/python scripts/variation_experts.py --seeds 20 --json out.json --workers 2
    .venv/bin/python scripts/variation_experts.py --tasks PickCube-v1 --variations distractors \\
        --magnitude 2
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import torch

from uatorchrl.data.recorder import record_expert_episode, replay_episode
from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv
from uatorchrl.envs.tasks import resolve_tasks
from uatorchrl.envs.variations import get_variation, variation_names

REPO = Path(__file__).resolve().parents[2]  # the repository (scripts/, tests/ live there)

TASKS = ["PickCube-v1", "StackCube-v1", "PushCube-v1", "PegInsertionSide-v1"]
VARIATIONS = ["nominal", "distractors", "camera_shift", "depth_noise"]
_CLOUD = ("observation", "point_cloud")


def _distractor_positions(env: ManiSkillKeyframeEnv) -> list[torch.Tensor]:
    return [a.pose.p.reshape(-1).clone() for _, a in getattr(env.unwrapped, "_uat_distractors", [])]


def run_condition(env: ManiSkillKeyframeEnv, variation: str, seeds: list[int], magnitude: float):
    """One task under one variation: the row of the table (and the per-seed details)."""
    env.set_variation(None if variation == "nominal" else get_variation(variation, magnitude))
    row = {
        "task": env.spec_task.env_id,
        "variation": variation if variation == "nominal" else f"{variation}@{magnitude:g}",
        "episodes": len(seeds),
        "expert_success": 0,
        "replay_success": 0,
        "obs_reproduced": 0,
        "distractors_drawn": 0,
        "distractors_placed": 0,
        "distractors_moved_episodes": 0,
        "seconds": 0.0,
        "seeds": {},
    }
    for seed in seeds:
        t0 = time.perf_counter()
        ep = record_expert_episode(env, seed)
        info = ep.variation or {}
        placed = [d for d in info.get("distractors", []) if d["placed"]]
        moved = False
        if placed:
            start = {d["name"]: torch.tensor(d["pose"][:3]) for d in placed}
            names = [a.name for _, a in env.unwrapped._uat_distractors]
            for name, p in zip(names, _distractor_positions(env)):
                if name in start and float((p.double() - start[name].double()).norm()) > 0.01:
                    moved = True
        row["distractors_drawn"] += len(info.get("distractors", []))
        row["distractors_placed"] += len(placed)
        row["distractors_moved_episodes"] += int(moved)
        detail = {"expert": ep.success, "keyframes": len(ep.keyframes), "moved": moved}
        if ep.success:
            row["expert_success"] += 1
            actions = torch.stack([k["action"] for k in ep.keyframes])
            rollout = replay_episode(env, seed, actions)
            ok = bool(rollout[-1]["next", "success"])
            row["replay_success"] += int(ok)
            same = all(
                torch.equal(ep.keyframes[0][(*_CLOUD, k)], rollout[0][(*_CLOUD, k)])
                for k in ("xyz", "rgb", "valid")
            )
            row["obs_reproduced"] += int(same)
            detail.update(replay=ok, obs_reproduced=same)
        row["seconds"] += time.perf_counter() - t0
        row["seeds"][seed] = detail
    row["seconds"] /= max(1, len(seeds))
    return row


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = [
        "| task | variation | expert success | replay success (of expert) | obs reproduced | "
        "distractors placed / drawn | expert moved a distractor | s / episode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n, e = r["episodes"], r["expert_success"]
        dist = (
            f"{r['distractors_placed']}/{r['distractors_drawn']}" if r["distractors_drawn"] else "-"
        )
        moved = f"{r['distractors_moved_episodes']}/{n}" if r["distractors_drawn"] else "-"
        lines.append(
            f"| {r['task']} | {r['variation']} | {e}/{n} | {r['replay_success']}/{e} | "
            f"{r['obs_reproduced']}/{e} | {dist} | {moved} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines)


def _label(variation: str, magnitude: float) -> str:
    """A row's ``variation``: ``nominal`` or ``<preset>@<magnitude>`` (what ``run_study.sh`` reads)."""
    return variation if variation == "nominal" else f"{variation}@{magnitude:g}"


_ENV: tuple[str, ManiSkillKeyframeEnv] | None = None  # a worker's env, kept while its task lasts


def _job(task: str, variation: str, seeds: list[int], magnitude: float) -> dict:
    """One (task, variation) row, in this process's env for the task (built once per task)."""
    global _ENV
    torch.set_num_threads(1)  # torch's threads compete with the software renderer
    if _ENV is None or _ENV[0] != task:
        if _ENV is not None:
            _ENV[1].close()
        _ENV = (task, ManiSkillKeyframeEnv(task))
    return run_condition(_ENV[1], variation, seeds, magnitude)


def _old_rows(path: Path | None) -> list[dict]:
    return [] if path is None or not path.exists() else json.loads(path.read_text())


def _done_rows(rows: list[dict], seeds: list[int]) -> dict[tuple[str, str], dict]:
    """The rows a previous run already wrote for exactly these seeds (resume)."""
    want = [str(s) for s in seeds]
    return {(r["task"], r["variation"]): r for r in rows if list(r.get("seeds", {})) == want}


def _write_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(rows, indent=1) + "\n")
    tmp.replace(path)  # atomic: an interrupted run leaves the last complete file


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=TASKS, help="task names, or all")
    parser.add_argument(
        "--variations",
        nargs="+",
        default=VARIATIONS,
        help=f"nominal and/or presets ({', '.join(variation_names())}; '+' combines)",
    )
    parser.add_argument("--magnitude", type=float, default=1.0, help="preset magnitude")
    parser.add_argument("--seeds", type=int, default=3, help="episode seeds per task")
    parser.add_argument("--seed-start", type=int, default=0, help="first episode seed")
    parser.add_argument(
        "--json",
        default=None,
        help="also write the rows (with per-seed details), after each row; a rerun with the same "
        "file keeps the rows already there for the same seeds and runs the rest",
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="processes, one env each (a seed's episode is the "
        "same in any process)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    for v in args.variations:
        if v != "nominal":
            get_variation(v, args.magnitude)  # an unknown preset fails before any env is built
    if args.workers < 1:
        parser.error(f"--workers {args.workers}: give at least 1")
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    path = Path(args.json) if args.json else None
    jobs = [(t, v) for t in resolve_tasks(args.tasks) for v in args.variations]
    old = _old_rows(path)
    done = _done_rows(old, seeds)
    by_key = {k: done[k] for k in ((t, _label(v, args.magnitude)) for t, v in jobs) if k in done}
    todo = [(t, v) for t, v in jobs if (t, _label(v, args.magnitude)) not in by_key]
    if by_key:
        print(
            f"{len(by_key)} of {len(jobs)} rows already in {path}; {len(todo)} to run", flush=True
        )

    def finished(row: dict) -> None:
        by_key[(row["task"], row["variation"])] = row
        print(table([row]).splitlines()[-1], flush=True)
        if path is not None:
            keys = [(t, _label(v, args.magnitude)) for t, v in jobs]
            # this run's rows in its order, then the file's other rows (other tasks, variations or
            # seeds): nothing a rerun does not redo is dropped
            _write_rows(path, [by_key[k] for k in keys if k in by_key]
                        + [r for r in old if (r["task"], r["variation"]) not in by_key])  # fmt: skip

    t0 = time.perf_counter()
    if args.workers == 1:
        for t, v in todo:
            finished(_job(t, v, seeds, args.magnitude))
        if _ENV is not None:
            _ENV[1].close()
    else:
        # spawn, not fork: each worker starts its own renderer
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
            futures = [pool.submit(_job, t, v, seeds, args.magnitude) for t, v in todo]
            for f in as_completed(futures):
                finished(f.result())
    rows = [by_key[(t, _label(v, args.magnitude))] for t, v in jobs]
    print(
        f"\nSeeds {seeds[0]}..{seeds[-1]} per task; {platform.machine()} CPU, 1 torch thread per "
        f"process, {args.workers} process(es); wall time {time.perf_counter() - t0:.0f} s.\n"
    )
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
