"""Calibration summaries of a policy (:mod:`uatorchrl.studies.regimes`) against the files
``uatorchrl calibrate`` writes: hand-built rows, and the shipped ten-task calibration read
back through its own ``temperatures.json`` (written by the temperature scaler, not by the
table writer)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from uatorchrl.errors import ConfigError
from uatorchrl.studies.regimes import calibration_summary, studies_of, temperature_figure

ROOT = Path(__file__).resolve().parents[1]
HEADS = ("translation", "rotation", "gripper", "collision")


def write_rows(folder: Path, temps: dict[str, float], per_head: bool = False) -> Path:
    rows = []
    for i, (task, t) in enumerate(temps.items()):
        for j, head in enumerate([*HEADS, "joint"]):
            rows.append({
                "task": task, "head": head, "episodes": 25, "keyframes": 75 + i,
                "temperature": t * (1 + 0.1 * j) if per_head and head != "joint" else
                ("" if per_head else t),
                "nll_before": 5.0 + i + j, "nll_after": 4.0 + i + j,
                "ece_before": 0.2 + 0.01 * j, "ece_after": 0.1 + 0.01 * j,
                "nll_before_lo": 4.5 + i + j, "nll_before_hi": 5.5 + i + j,
                "nll_after_lo": None, "nll_after_hi": None,
                "ece_before_lo": 0.15 if head == "translation" else None,
                "ece_before_hi": 0.25 if head == "translation" else None,
                "cv_nll_t1": 5.0 + i, "cv_nll_shared": 4.2 + i,
            })  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "calibration.json").write_text(json.dumps(rows))
    return folder


def test_summary_by_hand(tmp_path: Path) -> None:
    temps = {"A-v1": 2.0, "B-v1": 1.6, "C-v1": 0.7, "D-v1": 1.5}
    shared = write_rows(tmp_path / "shared", temps)
    heads = write_rows(tmp_path / "heads", temps, per_head=True)
    s = calibration_summary(shared, heads)
    a = s["tasks"]["A-v1"]
    assert a["temperature"] == 2.0
    assert a["temperature_per_head"] == pytest.approx({"translation": 2.0, "rotation": 2.2,
                                                       "gripper": 2.4, "collision": 2.6})  # fmt: skip
    assert (a["nll_before"], a["nll_after"]) == (9.0, 8.0)  # the joint row (j = 4)
    assert a["nll_before_ci95"] == [8.5, 9.5] and a["nll_after_ci95"] is None
    assert (a["ece_before"], a["ece_after"], a["ece_before_ci95"]) == (0.2, 0.1, [0.15, 0.25])
    assert (a["translation_nll_before"], a["translation_nll_after"]) == (5.0, 4.0)
    assert s["tasks"]["B-v1"]["keyframes"] == 76
    assert s["median_temperature"] == pytest.approx((1.5 + 1.6) / 2)
    assert s["tasks_above"] == {"threshold": 1.5, "count": 2, "of": 4}  # 1.5 itself is not above
    only = calibration_summary(shared, tasks=["C-v1", "D-v1"])
    assert only["tasks_above"]["count"] == 0 and only["median_temperature"] == pytest.approx(1.1)
    assert (
        set(only["tasks"]) == set(temps) and only["tasks"]["C-v1"]["temperature_per_head"] is None
    )
    with pytest.raises(ConfigError, match="no calibration of \\['E-v1'\\]"):
        calibration_summary(shared, tasks=["E-v1"])
    with pytest.raises(ConfigError, match="uatorchrl calibrate"):
        calibration_summary(tmp_path / "nowhere")


def test_summary_of_the_shipped_calibration_matches_its_temperature_file() -> None:
    folder = ROOT / "checkpoints/ten_task/calibration"
    temps = json.loads((folder / "temperatures.json").read_text())
    s = calibration_summary(folder, folder / "per_head")
    assert set(s["tasks"]) == set(temps["temperatures"])
    for task, t in temps["temperatures"].items():
        e = s["tasks"][task]
        assert e["temperature"] == pytest.approx(t, rel=1e-9)
        assert e["nll_before"] == pytest.approx(temps["fits"][task]["nll_before"], rel=1e-6)
        assert e["ece_before"] == pytest.approx(temps["fits"][task]["ece_before"]["translation"])
    heads = json.loads((folder / "per_head" / "temperatures.json").read_text())["temperatures"]
    for task, per in heads.items():
        assert s["tasks"][task]["temperature_per_head"] == pytest.approx(per, rel=1e-9)
    assert s["tasks_above"]["count"] == 0  # the ten-task model is not over-confident anywhere


def test_temperature_figure(tmp_path: Path) -> None:
    shared = calibration_summary(write_rows(tmp_path / "a", {"A-v1": 0.9, "B-v1": 1.1}))
    later = calibration_summary(write_rows(tmp_path / "b", {"A-v1": 1.8, "B-v1": 2.5}))
    pols = [{"run": "base", "training_steps": 100, "calibration": shared},
            {"run": "fine-tune", "training_steps": 300, "calibration": later}]  # fmt: skip
    out = temperature_figure(pols, tmp_path / "fig" / "t.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no policies"):
        temperature_figure([], tmp_path / "x.png")


def test_studies_are_matched_to_the_policy_by_its_file_s_hash(tmp_path: Path) -> None:
    # the shipped ten-task policy ran the first study: hashed here with hashlib, not the store
    sha = hashlib.sha256((ROOT / "checkpoints/ten_task/policy.pt").read_bytes()).hexdigest()
    first = ROOT / "docs/results/study.json"
    found = studies_of(sha, [first, tmp_path / "not_run_yet.json"])
    assert list(found) == [str(first)]
    entry = found[str(first)]
    assert set(entry) == {"checkpoint_sha256", "seeds", "tasks", "comparisons"}
    assert entry["comparisons"] == json.loads(first.read_text())["comparisons"]
    assert studies_of("0" * 64, [first]) == {}  # another policy's file ran no study
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not a study report.*rerun"):
        studies_of(sha, [tmp_path / "bad.json"])
    (tmp_path / "other.json").write_text(json.dumps({"checkpoint_sha256": sha}))
    with pytest.raises(ConfigError, match="no seeds, tasks, comparisons"):
        studies_of(sha, [tmp_path / "other.json"])


def test_the_regimes_script_keeps_a_policy_whose_run_folder_is_gone() -> None:
    """``scripts/regimes.py``'s doctests: a fine-tune snapshot whose file went with its run
    folder, or that an earlier run recorded at its shipped copy, is read again from its
    calibration; one without a calibration is not."""
    import doctest
    import importlib.util

    spec = importlib.util.spec_from_file_location("regimes_script", ROOT / "scripts" / "regimes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = doctest.testmod(module)
    assert result.attempted >= 1 and result.failed == 0, result
