"""No command overwrites a shipped file by default: calibrate, sweep, online-check, tune and study
refuse to write under the repository's checkpoints/ or docs/ (one error line naming the key and
both ways out) unless write_shipped=true, and their defaults write elsewhere."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from uatorchrl.cli import main
from uatorchrl.config import StudyConfig, load_config
from uatorchrl.shipped import ROOT, is_shipped

SHIPPED_FILES = [
    "checkpoints/calibration/temperatures.json",
    "checkpoints/calibration/selector.json",
    "docs/results/study.json",
]


def _digests() -> dict[str, str]:
    return {f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest() for f in SHIPPED_FILES}


@pytest.mark.parametrize(
    "argv, key",
    [
        (["calibrate", "checkpoint=checkpoints/policy.pt"], "out"),
        (["sweep", "checkpoint=checkpoints/policy.pt"], "out"),
        (["online-check"], "selector_file"),
        (
            [
                "tune",
                "checkpoint=checkpoints/ten_task/policy.pt",
                "temperatures=checkpoints/ten_task/calibration/temperatures.json",
                "profile=checkpoints/ten_task/calibration/profile.json",
            ],
            "profile",
        ),  # fmt: skip
        (["study", "arms=[greedy=outputs/none]", "out=docs/results/study.json"], "out"),
    ],
)
def test_writing_a_shipped_file_is_an_error_by_default(argv, key, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    before = _digests()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert f"{key}: " in err[0] and "the repository ships" in err[0]
    assert "write_shipped=true" in err[0] and f"{key}=outputs/" in err[0]
    assert _digests() == before


def test_write_shipped_lets_the_command_past_the_check(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert main(["study", "arms=[greedy=outputs/none]", "out=docs/results/study.json",
                 "write_shipped=true"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "ships" not in err and "outputs/none" in err  # it went on, to the missing folder


def test_the_defaults_write_outside_the_shipped_folders():
    cfg = load_config(StudyConfig, None, [])
    for path in (cfg.out, cfg.variations_out, cfg.quality_out):
        assert not is_shipped(path), path
    assert is_shipped(ROOT / "docs" / "results" / "study.json")
    assert not is_shipped(Path("/tmp/elsewhere/docs/results/study.json"))
