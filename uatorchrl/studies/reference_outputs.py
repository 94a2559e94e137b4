"""Record what the shipped checkpoint and temperatures output on a stored, simulator-free input.

Guards ``checkpoints/policy.pt`` and ``checkpoints/calibration/temperatures.json`` (and the
deployed pipeline ``make_policy``: voxelizer -> actor -> TemperatureScaler -> selector ->
signals -> decoder) against silent changes: ``tests/test_shipped_checkpoint.py`` reruns the
pipeline on the stored input and compares with what this script recorded.

**When to run it:** whenever ``checkpoints/policy.pt`` or its temperatures file is replaced
(re-export, retraining, recalibration), or when the pipeline is changed on purpose so that the
shipped policy acts differently. Then commit the two files it writes::

    python scripts/record_reference_outputs.py            # the shipped default's files
    python scripts/record_reference_outputs.py --keep-input \\
        --checkpoint checkpoints/six_task/policy.pt \\
        --temperatures checkpoints/six_task/calibration/temperatures.json \\
        --input tests/data/six_task/reference_input.npz \\
        --out tests/data/six_task/reference_outputs.json  # the six-task model's
    python scripts/record_reference_outputs.py --checkpoint other.pt --temperatures t.json \\
        --out /tmp/reference_outputs.json                 # anything else, elsewhere

It writes

* ``tests/data/reference_input.npz`` -- one keyframe observation per task of the checkpoint, as
  :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv` gives it (``N = 32768`` points:
  ``xyz`` float32 ``[N, 3]``, ``rgb`` uint8 ``[N, 3]``, ``valid`` bool ``[N]``; ``proprio`` ``[4]``;
  ``scene_bounds`` ``[6]``; the instruction and the task name), but synthetic: a table plane and
  a few coloured boxes inside the task's scene bounds, with invalid (zero) points, drawn from a
  fixed numpy seed, coordinates on a 1/1024 m grid (so the file compresses). No simulator.
* ``tests/data/reference_outputs.json`` -- the sha256 of the checkpoint, of the temperatures
  and of the input file, the selector settings, and per task and strategy (``greedy``,
  ``ua-uncalibrated``, ``ua-calibrated`` with the default selector; the scaler is given to all
  three, as ``uatorchrl evaluate`` does, so every strategy logs calibrated signals): the action,
  the chosen and the argmax voxel, the neighbourhood score, the argmax of the other heads, a
  few logits (translation at the argmax voxel and at :data:`FIXED_VOXELS`, rotation max/min,
  gripper and collision), the uncertainty signals and the selection margin (how far the
  executed voxel is ahead of the runner-up; a tiny one is a near tie).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from uatorchrl.checkpoint import load_actor
from uatorchrl.config import DEFAULT_CHECKPOINT
from uatorchrl.envs.tasks import get_task
from uatorchrl.modules.selector import UncertaintyAwareSelector
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.policy import BASE_STRATEGIES, make_policy

REPO = Path(__file__).resolve().parents[2]  # the repository (scripts/, tests/ live there)

DEFAULT_TEMPERATURES = "checkpoints/calibration/temperatures.json"
INPUT_FILE = REPO / "tests" / "data" / "reference_input.npz"
OUTPUT_FILE = REPO / "tests" / "data" / "reference_outputs.json"
FORMAT = "uatorchrl-reference-outputs"
VERSION = 1
N_POINTS = 32768
"""Points per observation: the keyframe env's default cameras (2 x 128 x 128)."""
SEED = 20240917
"""Base numpy seed of the synthetic scenes (task ``i`` of the checkpoint uses ``SEED + i``)."""
FIXED_VOXELS: tuple[tuple[int, int, int], ...] = ((0, 0, 0), (24, 24, 8), (40, 7, 30))
"""Voxels whose translation logits are recorded besides the argmax voxel's (48^3 grid)."""
GRID = 1.0 / 1024.0
"""Coordinates are rounded to this grid (metres): float32-exact, and the file compresses."""
TABLE_RGB = (168, 140, 104)
"""The table top's colour (a light wood)."""
# (colour, half sizes in metres) of each task's objects; colours are those the tasks render
# (uatorchrl.envs.tasks documents them), shapes are boxes (a disc or a ball is a flat box or a cube).
RED, GREEN, BLUE, GREY = (255, 0, 0), (0, 255, 0), (12, 42, 160), (200, 200, 200)
PURE_BLUE, WHITE, GOLD = (0, 0, 255), (255, 255, 255), (219, 181, 57)
ORANGE, LIGHT_ORANGE = (236, 115, 87), (255, 210, 137)
_OBJECTS: dict[str, list[tuple[tuple[int, int, int], tuple[float, float, float], bool]]] = {
    # (colour, half sizes, on the table?) -- False: floating (PickCube's goal marker)
    "PickCube-v1": [(RED, (0.02, 0.02, 0.02), True), (GREEN, (0.025, 0.025, 0.025), False)],
    "PushCube-v1": [(BLUE, (0.02, 0.02, 0.02), True), (RED, (0.1, 0.1, 0.001), True)],
    "PullCube-v1": [(BLUE, (0.02, 0.02, 0.02), True), (RED, (0.1, 0.1, 0.001), True)],
    "StackCube-v1": [(RED, (0.02, 0.02, 0.02), True), (GREEN, (0.02, 0.02, 0.02), True)],
    "PlaceSphere-v1": [(BLUE, (0.02, 0.02, 0.02), True), (GREY, (0.05, 0.05, 0.02), True)],
    "LiftPegUpright-v1": [(RED, (0.06, 0.025, 0.025), True), (BLUE, (0.06, 0.025, 0.025), True)],
    # the ten-task model's four further tasks (the L-shaped tool as its long arm; the charger's
    # receptacle as a white slab, its holes' gold as a thin plate on it)
    "PullCubeTool-v1": [(RED, (0.2, 0.02, 0.01), True), (BLUE, (0.02, 0.02, 0.02), True)],
    "StackPyramid-v1": [
        (RED, (0.02, 0.02, 0.02), True),
        (GREEN, (0.02, 0.02, 0.02), True),
        (PURE_BLUE, (0.02, 0.02, 0.02), True),
    ],
    "PegInsertionSide-v1": [
        (ORANGE, (0.06, 0.015, 0.015), True),
        (LIGHT_ORANGE, (0.05, 0.05, 0.06), True),
    ],
    "PlugCharger-v1": [
        (WHITE, (0.02, 0.02, 0.02), True),
        (WHITE, (0.01, 0.05, 0.05), True),
        (GOLD, (0.012, 0.02, 0.01), False),
    ],
}
_DEFAULT_OBJECTS = [(RED, (0.02, 0.02, 0.02), True), (BLUE, (0.03, 0.03, 0.03), True)]


def sha256_file(path: str | Path) -> str:
    """The hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------ the input
def _box_surface(
    rng: np.random.Generator, centre: np.ndarray, half: np.ndarray, n: int
) -> np.ndarray:
    """``n`` points on the top and the four sides of a box (the bottom is not seen)."""
    faces = [(2, 1.0), (0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)]  # (axis, side)
    area = np.array([np.prod(np.delete(half, ax)) for ax, _ in faces])
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    pts = rng.uniform(-1.0, 1.0, size=(n, 3)) * half
    for i, (ax, side) in enumerate(faces):
        pts[face == i, ax] = side * half[ax]
    return centre + pts


def synthetic_observation(task: str, seed: int, n: int = N_POINTS) -> dict[str, np.ndarray]:
    """One keyframe observation of ``task`` without a simulator (see the module docstring).

    About 30 % of the points are invalid (no hit, or the floor: zero xyz and rgb, as the env
    gives them), 20 % lie on the objects and the rest on the table top (z = 0, +-1 mm), which
    extends past the scene bounds as a camera sees it (the voxelizer drops those points).
    """
    spec = get_task(task)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(spec.scene_bounds[:3]), np.array(spec.scene_bounds[3:])
    objects = _OBJECTS.get(task, _DEFAULT_OBJECTS)
    n_invalid, n_objects = int(0.3 * n), int(0.2 * n)
    n_table = n - n_invalid - n_objects
    xyz, rgb = [], []
    # the table: x, y over the bounds' centre +-0.6 m
    mid = (lo + hi) / 2
    table = np.empty((n_table, 3))
    table[:, :2] = mid[:2] + rng.uniform(-0.6, 0.6, size=(n_table, 2))
    table[:, 2] = rng.normal(0.0, 0.001, size=n_table)
    xyz.append(table)
    rgb.append(np.array(TABLE_RGB) + rng.normal(0.0, 6.0, size=(n_table, 3)))
    # the objects: centres in the middle half of the box, on the table or floating
    sizes = np.array([np.prod(h) ** (2 / 3) for _, h, _ in objects])
    counts = np.floor(n_objects * sizes / sizes.sum()).astype(int)
    counts[0] += n_objects - counts.sum()
    for (colour, half, on_table), k in zip(objects, counts, strict=True):
        half = np.array(half)
        centre = mid + rng.uniform(-0.25, 0.25, size=3) * (hi - lo) / 2
        centre[2] = half[2] if on_table else rng.uniform(0.1, 0.3)
        xyz.append(_box_surface(rng, centre, half, int(k)))
        rgb.append(np.array(colour) + rng.normal(0.0, 8.0, size=(int(k), 3)))
    xyz.append(np.zeros((n_invalid, 3)))
    rgb.append(np.zeros((n_invalid, 3)))
    valid = np.zeros(n, dtype=bool)
    valid[: n - n_invalid] = True
    xyz_all = (np.round(np.concatenate(xyz) / GRID) * GRID).astype(np.float32)
    rgb_all = np.clip(np.round(np.concatenate(rgb)), 0, 255).astype(np.uint8)
    rgb_all[~valid] = 0
    # the env's first keyframe: gripper open, fingers apart, time feature 1
    t, budget = 0, spec.keyframe_budget
    time = max(-1.0, (1.0 - t / max(budget - 1, 1)) * 2.0 - 1.0)
    return {
        "xyz": xyz_all,
        "rgb": rgb_all,
        "valid": valid,
        "proprio": np.array([1.0, 0.04, 0.04, time], dtype=np.float32),
        "scene_bounds": np.array(spec.scene_bounds, dtype=np.float32),
        "language_instruction": np.array(spec.instructions[0]),
    }


def write_input(tasks: list[str], path: Path) -> None:
    """Write one synthetic observation per task to ``path`` (keys ``"<task>/<field>"``)."""
    arrays: dict[str, np.ndarray] = {"tasks": np.array(tasks)}
    for i, task in enumerate(tasks):
        for key, value in synthetic_observation(task, SEED + i).items():
            arrays[f"{task}/{key}"] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # a file object: numpy appends no ".npz"
        np.savez_compressed(f, **arrays)


def read_input(path: Path) -> dict[str, TensorDict]:
    """The stored observations as the env's unbatched TensorDicts, by task."""
    with np.load(path) as npz:
        out = {}
        for task in npz["tasks"].tolist():
            get = lambda k, task=task: torch.from_numpy(npz[f"{task}/{k}"])  # noqa: E731
            out[task] = TensorDict(
                {
                    "observation": {
                        "point_cloud": {
                            "xyz": get("xyz"),
                            "rgb": get("rgb"),
                            "valid": get("valid"),
                        },
                        "proprio": get("proprio"),
                        "scene_bounds": get("scene_bounds"),
                    },
                    "language_instruction": str(npz[f"{task}/language_instruction"]),
                    "task": task,
                },
                batch_size=[],
            )
    return out


# ------------------------------------------------------------------------------ the outputs
def _floats(t: torch.Tensor) -> list[float] | float:
    return t.detach().double().tolist()


def _ints(t: torch.Tensor) -> list[int] | int:
    return t.detach().long().tolist()


def summarise(out: TensorDict) -> dict[str, Any]:
    """The recorded facts of one policy output (see the module docstring)."""
    logits = out["logits"]
    trans = logits["translation"]
    argmax = tuple(_ints(out["action_index", "greedy_translation"]))
    top2 = trans.flatten().topk(2).values
    return {
        "action": _floats(out["action"]),
        "chosen_voxel": _ints(out["action_index", "translation"]),
        "argmax_voxel": list(argmax),
        "neighbourhood_score": _floats(out["neighbourhood_score"]),
        "action_index": {
            h: _ints(out["action_index", h]) for h in ("rotation", "gripper", "collision")
        },
        "logits": {
            "translation_at_argmax": _floats(trans[argmax]),
            "translation_at_fixed": [_floats(trans[v]) for v in FIXED_VOXELS],
            "translation_top2_gap": _floats(top2[0] - top2[1]),
            "scaled_translation_at_argmax": _floats(out["scaled_logits", "translation"][argmax]),
            "rotation_max": _floats(logits["rotation"].max()),
            "rotation_min": _floats(logits["rotation"].min()),
            "gripper": _floats(logits["gripper"]),
            "collision": _floats(logits["collision"]),
        },
        "signals": {
            "max_prob": _floats(out["signals", "max_prob"]),
            "entropy": _floats(out["signals", "entropy"]),
            "calibrated_max_prob": _floats(out["signals", "calibrated", "max_prob"]),
            "calibrated_entropy": _floats(out["signals", "calibrated", "entropy"]),
            "moved_voxels": _floats(out["signals", "moved_voxels"]),
        },
    }


def ball_scores(logits: torch.Tensor, tau: float, distance: str) -> torch.Tensor:
    """Algorithm 1's ``S(a)`` for every voxel in float64, as an FFT ball convolution (~1e-15 off)."""
    p = torch.softmax(logits.double().flatten(), 0).reshape(logits.shape)
    r = math.ceil(tau)
    ax = torch.arange(-r, r + 1)
    d2 = (torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij")) ** 2).sum(0).double()
    kernel = (d2.sqrt() < tau if distance == "euclidean" else d2 < tau).double()
    size = [n + 2 * r for n in p.shape]  # zero padding: a linear, not circular, convolution
    full = torch.fft.irfftn(torch.fft.rfftn(p, s=size) * torch.fft.rfftn(kernel, s=size), s=size)
    return full[r : r + p.shape[0], r : r + p.shape[1], r : r + p.shape[2]]


def selection_margin(out: TensorDict, strategy: str, settings: dict[str, Any]) -> float:
    """How far the executed voxel is ahead of the runner-up (how fragile the choice is).

    greedy: the top translation logit minus the second; the others: ``S(chosen) - max S(a)``
    over the other voxels, ``S`` brute force in float64 on the logits the selector read (the
    selector sums float32 probabilities: a margin below ~1e-7 is a near tie, which another CPU
    or torch build may break the other way).
    """
    if strategy == "greedy":
        top2 = out["logits", "translation"].flatten().topk(2).values
        return float(top2[0] - top2[1])
    logits = out[(*settings["logits_key"], "translation")]
    s = ball_scores(logits, settings["tau"], settings["distance"])
    chosen = tuple(_ints(out["action_index", "translation"]))
    best = float(s[chosen])
    s[chosen] = -1.0
    return best - float(s.max())


def selector_settings(policy: torch.nn.Module) -> dict[str, Any]:
    """Method, tau, distance and logits key of the policy's selector."""
    (sel,) = [m for m in policy.module if isinstance(m, UncertaintyAwareSelector)]
    key = sel.in_keys[0][:-1]
    return {"method": sel.method, "tau": sel.tau, "distance": sel.distance, "logits_key": list(key)}


def record(checkpoint: Path, temperatures: Path, input_path: Path) -> dict[str, Any]:
    """Run every strategy on every stored observation; the JSON document to write."""
    actor, info = load_actor(checkpoint)
    scaler = TemperatureScaler.load(temperatures)
    observations = read_input(input_path)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "note": "written by scripts/record_reference_outputs.py; rerun it when checkpoints/"
        "policy.pt or its temperatures are replaced",
        "checkpoint": _rel(checkpoint),
        "checkpoint_sha256": sha256_file(checkpoint),
        "temperatures": _rel(temperatures),
        "temperatures_sha256": sha256_file(temperatures),
        "input": _rel(input_path),
        "input_sha256": sha256_file(input_path),
        "recorded_with": {
            "torch": torch.__version__,
            "machine": platform.machine(),
            "platform": platform.platform(),
        },
        "fixed_voxels": [list(v) for v in FIXED_VOXELS],
        "selector": {},
        "tasks": list(observations),
        "outputs": {},
    }
    with torch.no_grad():
        # the three base strategies (the abstaining ones add a help request, not an action)
        for strategy in BASE_STRATEGIES:
            policy = make_policy(actor, strategy, scaler=scaler)
            doc["selector"][strategy] = selector_settings(policy)
            for task, obs in observations.items():
                out = policy(obs.clone())
                rec = summarise(out)
                rec["selection_margin"] = selection_margin(out, strategy, doc["selector"][strategy])
                doc["outputs"].setdefault(task, {})[strategy] = rec
    return doc


def _rel(path: Path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=REPO / DEFAULT_CHECKPOINT)
    parser.add_argument("--temperatures", type=Path, default=REPO / DEFAULT_TEMPERATURES)
    parser.add_argument("--input", type=Path, default=INPUT_FILE, help="the .npz to (re)write")
    parser.add_argument("--out", type=Path, default=OUTPUT_FILE, help="the .json to write")
    parser.add_argument(
        "--tasks", nargs="*", default=None, help="default: every task of the checkpoint"
    )
    parser.add_argument(
        "--keep-input", action="store_true", help="reuse --input as it is (do not regenerate)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    if not args.keep_input:
        tasks = args.tasks or load_actor(args.checkpoint)[1]["tasks"]
        write_input(list(tasks), args.input)
    doc = record(args.checkpoint, args.temperatures, args.input)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")

    print(
        f"input   {args.input}  ({args.input.stat().st_size / 1e6:.2f} MB, {len(doc['tasks'])} tasks)"
    )
    print(f"outputs {args.out}  ({args.out.stat().st_size / 1e3:.1f} kB)")
    print(f"checkpoint   {doc['checkpoint']}  sha256 {doc['checkpoint_sha256']}")
    print(f"temperatures {doc['temperatures']}  sha256 {doc['temperatures_sha256']}")
    print(f"selector     {doc['selector']['ua-calibrated']}")
    print(f"{'task':<18} {'strategy':<16} {'chosen':<14} {'argmax':<14} {'score':>8} {'margin':>9}")
    for task, by_strategy in doc["outputs"].items():
        for strategy, rec in by_strategy.items():
            print(
                f"{task:<18} {strategy:<16} {rec['chosen_voxel']!s:<14} "
                f"{rec['argmax_voxel']!s:<14} {rec['neighbourhood_score']:8.4f} "
                f"{rec['selection_margin']:9.2e}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
