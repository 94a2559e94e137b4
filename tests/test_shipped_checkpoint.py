"""Regression test of the shipped policies: ``checkpoints/policy.pt`` (the default, the ten-task
model trained 12,000 steps) and ``checkpoints/six_task/policy.pt``, each with its temperatures.

Guards each shipped checkpoint, its shipped ``calibration/temperatures.json`` and the
deployed pipeline (``make_policy``: voxelizer -> actor -> TemperatureScaler -> selector ->
signals -> decoder, default selector) against silent changes: a replaced or corrupted file, a
weight or temperature that moved, a changed default (``tau``, distance, method), or a change of
any stage that makes the shipped policy act differently. It reruns the three strategies on the
stored synthetic observations ``tests/data/reference_input.npz`` and compares with
``tests/data/reference_outputs.json``, both written by ``scripts/record_reference_outputs.py``
(the six-task model's: ``tests/data/six_task/``, recorded when it was the default).

If the checkpoint, the temperatures or the input were replaced on purpose, every test here
fails with a message saying to rerun that script (they never skip). Besides the record, two
facts are checked from first principles: greedy executes the argmax of the translation logits,
and the uncertainty-aware strategies execute the argmax of a brute-force neighbourhood score of
the logits they should read (``ua-calibrated``: ``logits / T[task]``, ``T`` read from the JSON).

Tolerances: voxels and discrete actions exactly, actions ``1e-5``, logits ``1e-4``,
probabilities and scores ``1e-5``. Two runs of the script on one machine agree bit for bit;
the margins let a different x86 CPU or BLAS round differently. Several uncertainty-aware
choices are near ties (``selection_margin`` in the record, down to ~1e-10 on saturated grids):
on another CPU or torch build they may legitimately flip, so for those the chosen voxel, the
translation and the move are not compared (the score and the brute-force argmax still are).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from uatorchrl.checkpoint import load_actor
from uatorchrl.config import DEFAULT_CHECKPOINT
from uatorchrl.modules.selector import UncertaintyAwareSelector
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.policy import BASE_STRATEGIES as STRATEGIES
from uatorchrl.policy import make_policy

REPO = Path(__file__).resolve().parents[1]
SCRIPT = "scripts/record_reference_outputs.py"


class Shipped(NamedTuple):
    """A shipped policy's files, its record and the command that re-records it."""

    checkpoint: Path
    temperatures: Path
    input: Path
    record: Path
    command: str


_SIX = ("checkpoints/six_task/policy.pt", "checkpoints/six_task/calibration/temperatures.json",
        "tests/data/six_task/reference_input.npz", "tests/data/six_task/reference_outputs.json")  # fmt: skip
SHIPPED = {
    "default": Shipped(
        REPO / DEFAULT_CHECKPOINT,
        REPO / "checkpoints" / "calibration" / "temperatures.json",
        REPO / "tests" / "data" / "reference_input.npz",
        REPO / "tests" / "data" / "reference_outputs.json",
        f"python {SCRIPT}",
    ),
    "six_task": Shipped(
        *(REPO / f for f in _SIX),
        f"python {SCRIPT} --checkpoint {_SIX[0]} --temperatures {_SIX[1]} --input {_SIX[2]} "
        f"--out {_SIX[3]} --keep-input",
    ),
}

ACTION_ATOL = 1e-5
LOGITS_ATOL = 1e-4
PROB_ATOL = 1e-5
NEAR_TIE = 1e-6
"""A recorded selection margin below this is a near tie: its chosen voxel is not compared."""


def _script():
    """The recorder (its ``read_input`` reads the stored observations); ``SCRIPT`` drives it."""
    from uatorchrl.studies import reference_outputs

    return reference_outputs


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _stale(record: dict[str, Any], shipped: Shipped) -> list[str]:
    """The files whose sha256 differs from the record's."""
    files = (
        ("checkpoint", shipped.checkpoint, "checkpoint_sha256"),
        ("temperatures", shipped.temperatures, "temperatures_sha256"),
        ("reference input", shipped.input, "input_sha256"),
    )
    return [
        f"{name} {path} has sha256 {_sha256(path)}, the record {record[key]}"
        for name, path, key in files
        if _sha256(path) != record[key]
    ]


def _require_current(record: dict[str, Any], shipped: Shipped) -> None:
    stale = _stale(record, shipped)
    if stale:
        pytest.fail(
            f"the shipped files are not the ones {shipped.record.relative_to(REPO)} was "
            f"recorded with: {'; '.join(stale)}. If they were replaced on purpose, re-record "
            f"with `{shipped.command}` and commit tests/data/; otherwise restore them",
            pytrace=False,
        )


@pytest.fixture(scope="module", params=list(SHIPPED))
def shipped(request: pytest.FixtureRequest) -> Shipped:
    return SHIPPED[request.param]


@pytest.fixture(scope="module")
def record(shipped: Shipped) -> dict[str, Any]:
    return json.loads(shipped.record.read_text())


@pytest.fixture(scope="module")
def temperatures(shipped: Shipped) -> dict[str, float]:
    """``{task: T}`` straight from the shipped JSON (not through TemperatureScaler)."""
    return json.loads(shipped.temperatures.read_text())["temperatures"]


@pytest.fixture(scope="module")
def observations(record: dict[str, Any], shipped: Shipped) -> dict[str, TensorDict]:
    _require_current(record, shipped)
    return _script().read_input(shipped.input)


@pytest.fixture(scope="module")
def policies(record: dict[str, Any], shipped: Shipped) -> dict[str, torch.nn.Module]:
    """The three strategies as ``uatorchrl evaluate`` builds them (the scaler given to all)."""
    _require_current(record, shipped)
    actor, _ = load_actor(shipped.checkpoint)
    scaler = TemperatureScaler.load(shipped.temperatures)
    return {s: make_policy(actor, s, scaler=scaler) for s in STRATEGIES}


@contextlib.contextmanager
def _one_thread():
    """One torch thread, as recorded: the reduction order of the kernels is then fixed."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def outputs(
    policies: dict[str, torch.nn.Module], observations: dict[str, TensorDict]
) -> dict[tuple[str, str], TensorDict]:
    with _one_thread(), torch.no_grad():
        return {
            (task, s): policy(obs.clone())
            for s, policy in policies.items()
            for task, obs in observations.items()
        }


def _selector(policy: torch.nn.Module) -> UncertaintyAwareSelector:
    (sel,) = [m for m in policy.module if isinstance(m, UncertaintyAwareSelector)]
    return sel


def _ball_scores(logits: torch.Tensor, tau: float, distance: str) -> torch.Tensor:
    """``S(a)`` for every voxel in float64 by an FFT ball convolution (the script's
    ``ball_scores``): independent of the selector's code."""
    return _script().ball_scores(logits, tau, distance)


def _close(errors: list[str], what: str, got: Any, want: Any, atol: float) -> None:
    g, w = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    if g.shape != w.shape or not np.allclose(g, w, rtol=0.0, atol=atol, equal_nan=True):
        diff = np.abs(g - w).max() if g.shape == w.shape else "shape"
        errors.append(
            f"{what}: got {g.tolist()}, recorded {w.tolist()} (max diff {diff}, atol {atol})"
        )


def _equal(errors: list[str], what: str, got: Any, want: Any, hint: str = "") -> None:
    if got != want:
        errors.append(f"{what}: got {got}, recorded {want}{hint}")


def test_shipped_files_match_the_record(record: dict[str, Any], shipped: Shipped) -> None:
    _require_current(record, shipped)


def test_record_covers_the_checkpoint_tasks(
    record: dict[str, Any], temperatures: dict, shipped: Shipped
) -> None:
    _require_current(record, shipped)
    _, info = load_actor(shipped.checkpoint)
    assert sorted(record["tasks"]) == sorted(info["tasks"]), (
        f"the record covers {record['tasks']}, the checkpoint was trained on {info['tasks']}; "
        f"re-record with `{shipped.command}`"
    )
    missing = [t for t in record["tasks"] if t not in temperatures]
    assert not missing, f"{shipped.temperatures} has no temperature for {missing}"


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_selector_settings_match_the_record(
    record: dict[str, Any],
    policies: dict[str, torch.nn.Module],
    strategy: str,
    shipped: Shipped,
) -> None:
    sel = _selector(policies[strategy])
    got = {
        "method": sel.method,
        "tau": sel.tau,
        "distance": sel.distance,
        "logits_key": list(sel.in_keys[0][:-1]),
    }
    assert got == record["selector"][strategy], (
        f"{strategy}'s default selector changed: {got}, recorded {record['selector'][strategy]}; "
        f"if on purpose, re-record with `{shipped.command}`"
    )


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_outputs_match_the_record(
    record: dict[str, Any],
    outputs: dict[tuple[str, str], TensorDict],
    strategy: str,
    shipped: Shipped,
) -> None:
    errors: list[str] = []
    fixed = [tuple(v) for v in record["fixed_voxels"]]
    for task in record["tasks"]:
        rec, out = record["outputs"][task][strategy], outputs[task, strategy]
        where = f"{task} {strategy}"
        margin = rec["selection_margin"]
        # A near tie may break the other way on another CPU or torch build (float32 logits
        # differ by ~1e-5 across kernels): then the voxel, action and move may differ, while
        # the score (checked below) and the brute-force argmax test still hold.
        near_tie = margin < NEAR_TIE
        argmax = tuple(out["action_index", "greedy_translation"].tolist())
        if not near_tie:
            _equal(
                errors,
                f"{where} chosen voxel",
                out["action_index", "translation"].tolist(),
                rec["chosen_voxel"],
            )
        _equal(errors, f"{where} argmax voxel", list(argmax), rec["argmax_voxel"])
        for h in ("rotation", "gripper", "collision"):
            _equal(
                errors,
                f"{where} {h} index",
                out["action_index", h].tolist(),
                rec["action_index"][h],
            )
        if near_tie:
            _close(
                errors,
                f"{where} action rotation, gripper, collision",
                out["action"][3:],
                rec["action"][3:],
                ACTION_ATOL,
            )
        else:
            _close(errors, f"{where} action", out["action"], rec["action"], ACTION_ATOL)
        _close(
            errors,
            f"{where} neighbourhood score",
            out["neighbourhood_score"],
            rec["neighbourhood_score"],
            PROB_ATOL,
        )
        trans, lg = out["logits", "translation"], rec["logits"]
        _close(
            errors,
            f"{where} translation logit at argmax",
            trans[argmax],
            lg["translation_at_argmax"],
            LOGITS_ATOL,
        )
        _close(
            errors,
            f"{where} translation logits at {fixed}",
            [trans[v] for v in fixed],
            lg["translation_at_fixed"],
            LOGITS_ATOL,
        )
        _close(
            errors,
            f"{where} scaled translation logit at argmax",
            out["scaled_logits", "translation"][argmax],
            lg["scaled_translation_at_argmax"],
            LOGITS_ATOL,
        )
        rot = out["logits", "rotation"]
        _close(
            errors,
            f"{where} rotation logits max/min",
            [rot.max(), rot.min()],
            [lg["rotation_max"], lg["rotation_min"]],
            LOGITS_ATOL,
        )
        for h in ("gripper", "collision"):
            _close(errors, f"{where} {h} logits", out["logits", h], lg[h], LOGITS_ATOL)
        sig, rs = out["signals"], rec["signals"]
        _close(errors, f"{where} max_prob", sig["max_prob"], rs["max_prob"], PROB_ATOL)
        _close(errors, f"{where} entropy", sig["entropy"], rs["entropy"], LOGITS_ATOL)
        _close(
            errors,
            f"{where} calibrated max_prob",
            sig["calibrated", "max_prob"],
            rs["calibrated_max_prob"],
            PROB_ATOL,
        )
        _close(
            errors,
            f"{where} calibrated entropy",
            sig["calibrated", "entropy"],
            rs["calibrated_entropy"],
            LOGITS_ATOL,
        )
        if not near_tie:
            _close(errors, f"{where} moved voxels", sig["moved_voxels"], rs["moved_voxels"], 1e-6)
    assert not errors, (
        f"the shipped policy's outputs differ from the record ({len(errors)}):\n  "
        + "\n  ".join(errors)
        + f"\nif the pipeline changed on purpose, re-record with `{shipped.command}`"
    )


def test_greedy_executes_the_argmax_of_the_translation_logits(
    record: dict[str, Any], outputs: dict[tuple[str, str], TensorDict]
) -> None:
    for task in record["tasks"]:
        out = outputs[task, "greedy"]
        logits = out["logits", "translation"]
        flat = int(torch.argmax(logits.flatten()))
        argmax = [int(i) for i in np.unravel_index(flat, tuple(logits.shape))]
        assert out["action_index", "translation"].tolist() == argmax, task
        assert out["action_index", "greedy_translation"].tolist() == argmax, task
        # the other heads are argmax too, whatever the strategy
        for h in ("gripper", "collision"):
            assert int(out["action_index", h]) == int(out["logits", h].argmax()), (task, h)
        assert out["action_index", "rotation"].tolist() == (
            out["logits", "rotation"].argmax(-1).tolist()
        ), task


@pytest.mark.parametrize("strategy", ["ua-uncalibrated", "ua-calibrated"])
def test_uncertainty_aware_strategies_select_on_the_right_logits(
    record: dict[str, Any],
    outputs: dict[tuple[str, str], TensorDict],
    policies: dict[str, torch.nn.Module],
    temperatures: dict[str, float],
    strategy: str,
) -> None:
    sel = _selector(policies[strategy])
    expected_key = "scaled_logits" if strategy == "ua-calibrated" else "logits"
    assert sel.in_keys[0] == (expected_key, "translation")
    discriminating = 0
    for task in record["tasks"]:
        out = outputs[task, strategy]
        raw = out["logits", "translation"]
        t = temperatures[task] if strategy == "ua-calibrated" else 1.0
        # the scaler divides every head by the task's T of the JSON, once
        for h in ("translation", "rotation", "gripper", "collision"):
            torch.testing.assert_close(
                out["scaled_logits", h],
                out["logits", h] / temperatures[task],
                rtol=1e-6,
                atol=0.0,
                msg=lambda m, h=h, task=task: f"{task} {h}: scaled logits != logits / T: {m}",
            )
        s = _ball_scores(raw / t, sel.tau, sel.distance)
        chosen = tuple(out["action_index", "translation"].tolist())
        score = float(out["neighbourhood_score"])
        # the executed voxel maximises S on these logits (float64 vs the selector's float32
        # probabilities: up to ~1e-7 apart), and its reported score is S there
        assert float(s[chosen]) >= float(s.max()) - 1e-6, (task, chosen, float(s[chosen]))
        assert abs(score - float(s[chosen])) < 1e-6, (task, score, float(s[chosen]))
        if t != 1.0:
            s_raw = _ball_scores(raw, sel.tau, sel.distance)
            discriminating += abs(score - float(s_raw[chosen])) > 1e-3
        # the calibrated signal is softmax(logits / T[task]) whatever the strategy
        p_cal = torch.softmax(raw.double().flatten() / temperatures[task], 0).max()
        assert abs(float(out["signals", "calibrated", "max_prob"]) - float(p_cal)) < 1e-6, task
    if strategy == "ua-calibrated":
        # on some task the raw-logit score differs: the check above tells the two apart
        assert discriminating > 0


def test_the_recorder_reproduces_the_default_record(tmp_path: Path) -> None:
    # the script, run now on the record's first task (its scene drawn afresh from the same
    # seed), writes what the committed record holds: the record is the recorder's output
    shipped = SHIPPED["default"]
    committed = json.loads(shipped.record.read_text())
    _require_current(committed, shipped)
    task = committed["tasks"][0]
    rec = _script()
    rec.write_input([task], tmp_path / "input.npz")
    with _one_thread():
        doc = rec.record(shipped.checkpoint, shipped.temperatures, tmp_path / "input.npz")
    assert doc["tasks"] == [task] and doc["selector"] == committed["selector"]
    assert doc["checkpoint_sha256"] == committed["checkpoint_sha256"]
    for strategy, want in committed["outputs"][task].items():
        got = doc["outputs"][task][strategy]
        assert got["argmax_voxel"] == want["argmax_voxel"], strategy
        if want["selection_margin"] >= NEAR_TIE:
            assert got["chosen_voxel"] == want["chosen_voxel"], strategy
        assert abs(got["neighbourhood_score"] - want["neighbourhood_score"]) < PROB_ATOL, strategy
