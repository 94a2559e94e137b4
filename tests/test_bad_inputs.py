"""Every input file a user names on the command line, given badly, ends in one ``error:`` line.

For each command and each key that names a file it reads (a checkpoint, temperatures, a
selector file, a deployment profile), five bad files: none at the path, binary bytes, text that
is not JSON, a JSON list, and a JSON object of another kind. Each must exit 2 with a single
``error: ...`` line that names the key or the file, before any episode or fit runs.
"""

from __future__ import annotations

import json

import pytest
from _tiny_policy import tiny_policy_files

from uatorchrl.cli import run

BAD = {
    "missing": None,
    "binary": b"\x80\x00\x01garbage",
    "not JSON": b"T = 2.0\n",
    "a JSON list": b"[1, 2]",
    "another JSON object": b'{"format": "something-else", "a": 1}',
}

# (command, the key given the bad file, the other arguments: {ckpt}, {temps}, {out} filled in)
CASES = [
    ("evaluate", "checkpoint", ["tasks=[PickCube-v1]", "episodes=1", "selector_file=null"]),
    (
        "evaluate",
        "temperatures",
        ["checkpoint={ckpt}", "tasks=[PickCube-v1]", "episodes=1", "selector_file=null"],
    ),  # fmt: skip
    (
        "evaluate",
        "selector_file",
        ["checkpoint={ckpt}", "temperatures={temps}", "tasks=[PickCube-v1]", "episodes=1"],
    ),  # fmt: skip
    (
        "evaluate",
        "profile",
        [
            "checkpoint={ckpt}",
            "temperatures={temps}",
            "selector_file=null",
            "tasks=[PickCube-v1]",
            "episodes=1",
        ],
    ),  # fmt: skip
    (
        "online-check",
        "selector_file",
        ["checkpoint={ckpt}", "temperatures={temps}", "episodes=1"],
    ),  # fmt: skip
    ("online-check", "temperatures", ["checkpoint={ckpt}", "selector_file={sel}", "episodes=1"]),
    ("online-check", "checkpoint", ["temperatures={temps}", "selector_file={sel}", "episodes=1"]),
    ("tune", "temperatures", ["checkpoint={ckpt}", "tasks=[PickCube-v1]"]),
    ("tune", "checkpoint", ["temperatures={temps}", "tasks=[PickCube-v1]"]),
    ("failure", "calib", ["test=null"]),
    ("calibrate", "compare_temperatures", ["checkpoint={ckpt}", "tasks=[PickCube-v1]"]),
    ("calibrate", "checkpoint", []),
    ("sweep", "checkpoint", []),
]


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """(checkpoint, temperatures, a selector file of sweep's shape): good files for the keys
    not under test."""
    folder = tmp_path_factory.mktemp("policy")
    ckpt, temps = tiny_policy_files(folder)
    sel = folder / "selector.json"
    rows = [{"method": "greedy", "tau": None, "distance": "euclidean", "search_size": None,
             "hit_rate": 0.2},
            {"method": "exact", "tau": 2.0, "distance": "euclidean", "search_size": None,
             "hit_rate": 0.3}]  # fmt: skip
    sel.write_text(json.dumps({"chosen": {"tau": 2.0, "distance": "euclidean",
                                          "selection": "exact"}, "candidates": rows}))  # fmt: skip
    return ckpt, temps, sel


@pytest.mark.parametrize("kind", list(BAD))
@pytest.mark.parametrize("command, key, rest", CASES, ids=[f"{c}-{k}" for c, k, _ in CASES])
def test_a_bad_input_file_is_one_error_line(policy, tmp_path, capsys, command, key, rest, kind):
    ckpt, temps, sel = policy
    bad = tmp_path / "bad.json"
    if BAD[kind] is not None:
        bad.write_bytes(BAD[kind])
    out = tmp_path / "out"
    args = [a.format(ckpt=ckpt, temps=temps, sel=sel) for a in rest]
    args += [f"{key}={bad}", f"out={out}"] + (["progress=false"] if command == "evaluate" else [])
    capsys.readouterr()
    assert run(command, args) == 2, (command, key, kind)
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert str(bad) in err[0] or f"{key}=" in err[0], err[0]
    assert not list(tmp_path.glob("out/**/episodes.jsonl*")), "an episode ran"


def test_the_shipped_selector_files_read(policy):
    # the check is not stricter than the files the project ships
    from pathlib import Path

    from uatorchrl.inputs import read_selector_file

    root = Path(__file__).resolve().parents[1] / "checkpoints"
    files = sorted(root.rglob("selector.json"))
    assert files
    for f in files:
        assert read_selector_file(f)["chosen"]["selection"]
        json.loads(f.read_text())


# (command, the bad value, a word the error must hold): values that used to end in a traceback
# or run anyway; the rest of each command's arguments are good
BAD_VALUES = [
    ("calibrate", "threads=-1", "threads must be >= 0"),
    ("evaluate", "threads=-2", "threads must be >= 0"),
    ("evaluate", "collector.workers=0", "collector.workers must be >= 1"),
    ("tune", "workers=0", "workers must be >= 1"),
    ("study", "arms=[]", "arms is empty"),
    ("demos", "episodes=0", "episodes must be >= 1"),
    # a key the run would not read: it used to run the defaults silently
    ("evaluate", "selector.beta=0.5", "selector.beta is not read by selector.method=exact"),
    ("evaluate", "selector.method=region selector.tau=2", "selector.tau is not read"),
    ("evaluate", "selector.connectivity=26", "set selector.method to region"),
    ("evaluate", "strategies=[greedy] selector.tau=2", "deploy no selector"),
    ("evaluate", "variation.magnitude=2", "no preset is set"),
    ("demos", "variation.magnitude=2", "no preset is set"),
]


@pytest.mark.parametrize("command, value, names", BAD_VALUES, ids=[v for _, v, _ in BAD_VALUES])
def test_a_bad_value_is_one_error_line(policy, tmp_path, capsys, command, value, names):
    ckpt, temps, _ = policy
    base = {
        "calibrate": [f"checkpoint={ckpt}"],
        "evaluate": [f"checkpoint={ckpt}", f"temperatures={temps}", "selector_file=null",
                     "tasks=[PickCube-v1]", "episodes=1", "progress=false"],
        "tune": [f"checkpoint={ckpt}", f"temperatures={temps}", "tasks=[PickCube-v1]"],
        "study": [],
        "demos": ["tasks=[PickCube-v1]", "progress=false"],
    }[command]  # fmt: skip
    out = tmp_path / ("out.json" if command == "study" else "out")
    capsys.readouterr()
    assert run(command, [*base, f"out={out}", *value.split()]) == 2, value
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and names in err[0], err


@pytest.mark.parametrize(
    "overrides",
    [
        ["selector.method=restricted", "selector.beta=0.5"],
        ["selector.method=level", "selector.beta=0.5", "selector.tau=2"],
        ["selector.method=region", "selector.connectivity=26"],
        ["selector.method=sparse", "selector.search_step=2", "selector.tau_cm=7.3"],
        ["strategies=[greedy]", "selector.method=exact"],
        ["variation.preset=distractors", "variation.magnitude=2"],
    ],
)
def test_the_keys_a_run_reads_are_accepted(policy, overrides):
    # the checks above refuse only what would be ignored
    from uatorchrl.config import EvaluateConfig, load_config
    from uatorchrl.evaluation.evaluate import resolve

    ckpt, temps, _ = policy
    base = [f"checkpoint={ckpt}", f"temperatures={temps}", "selector_file=null",
            "tasks=[PickCube-v1]"]  # fmt: skip
    run_cfg = resolve(load_config(EvaluateConfig, None, [*base, *overrides]))
    method = next((o.split("=")[1] for o in overrides if o.startswith("selector.method")), None)
    assert method is None or run_cfg["selection"] == method
