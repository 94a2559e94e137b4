"""The configuration system and the command line: schemas, YAML files, overrides, errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from uatorchrl.cli import COMMANDS, default_config_file, main, parse
from uatorchrl.config import (
    CONFIG_DIR,
    DEFAULT_CHECKPOINT,
    EvaluateConfig,
    TrainConfig,
    load_config,
)
from uatorchrl.errors import ConfigError, UatorchrlError

REPO = Path(__file__).resolve().parents[1]


def test_every_recipe_yaml_loads_against_its_schema():
    names = {p.stem for p in CONFIG_DIR.glob("*.yaml")}
    assert {"demos", "train", "calibrate", "sweep", "evaluate", "faithfulness"} <= names
    for name, cmd in COMMANDS.items():
        path = default_config_file(name)
        if path is None:
            continue
        cfg = load_config(cmd.schema, path)
        assert isinstance(cfg, cmd.schema)
    small = load_config(EvaluateConfig, CONFIG_DIR / "evaluate_small.yaml")
    assert small.tasks == ["PickCube-v1", "PushCube-v1"] and small.episodes == 5
    assert small.collector.workers == 2 and small.collector.backend == "local"


def test_overrides_merge_nested_keys_and_are_typed():
    cfg = load_config(
        EvaluateConfig,
        CONFIG_DIR / "evaluate.yaml",
        ["collector.backend=ray", "selector.tau=1.5", "tasks=[PickCube-v1]", "episodes=7"],
    )
    # a nested override changes one field; the file's other nested values stay
    assert cfg.collector.backend == "ray" and cfg.collector.workers == 2
    assert cfg.collector.max_keyframes == 10
    assert cfg.selector.tau == 1.5 and isinstance(cfg.selector.tau, float)
    assert cfg.selector.method == "exact"
    assert cfg.tasks == ["PickCube-v1"] and cfg.episodes == 7
    assert cfg.checkpoint == DEFAULT_CHECKPOINT  # the schema's default, defined once
    assert cfg._overrides == ["collector.backend", "episodes", "selector.tau", "tasks"]
    t = load_config(TrainConfig, None, ["model.feat_dim=16", "model.decoder=linear"])
    assert t.model.overrides() == {"feat_dim": 16, "decoder": "linear"}


@pytest.mark.parametrize(
    "override, message",
    [
        ("episods=3", r"unknown config key 'episods' .*the keys are: .*episodes"),
        ("selector.taux=3", r"unknown config key 'selector.taux'"),
        ("episodes=three", r"bad value for config key 'episodes'"),
        ("episodes", r"not key=value"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(EvaluateConfig, None, [override])


def test_a_bad_yaml_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("collector:\n  wrkers: 2\n")
    with pytest.raises(
        ConfigError, match=r"unknown config key 'collector.wrkers' \(from .*bad.yaml"
    ):
        load_config(EvaluateConfig, bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(EvaluateConfig, tmp_path / "none.yaml")
    assert issubclass(ConfigError, UatorchrlError)


def test_command_line_help_errors_and_exit_codes(capsys):
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for f in dataclasses.fields(EvaluateConfig):
        assert f.name in text
    assert "collector.ray_address" in text and "selector.tau" in text
    assert main(["evaluate", "episods=3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown config key 'episods'") and err.count("\n") == 1
    assert main(["evaluate", "checkpoint=/nowhere/policy.pt"]) == 2
    assert "no checkpoint at /nowhere/policy.pt" in capsys.readouterr().err
    assert main(["nosuchcommand"]) == 2
    assert main([]) == 2 and "commands:" in capsys.readouterr().out
    assert main(["export-trajectories"]) == 2
    assert "config key 'task' is required" in capsys.readouterr().err


def test_recipes_are_thin_and_read_the_same_config():
    for path in sorted((REPO / "recipes").glob("*.py")):
        lines = path.read_text().splitlines()
        assert len(lines) <= 150, f"{path.name} has {len(lines)} lines"
        assert "argparse" not in path.read_text(), f"{path.name} parses its own arguments"
    cfg = parse("train", ["steps=5"])  # recipes/configs/train.yaml + the override
    assert cfg.steps == 5 and cfg.tasks == ["all"] and cfg.snapshots == [0.25, 0.5]
