"""``scripts/study_tables.py``: the docs' per-task tables of a ``study.json``, read off the
committed first study (its page quotes them) and a study whose primary is not ua-calibrated -
greedy, with tasks where the selector never moved."""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tables():
    spec = importlib.util.spec_from_file_location(
        "study_tables", ROOT / "scripts" / "study_tables.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.tables


def test_the_first_study_s_table_as_its_page_quotes_it():
    doc = json.loads((ROOT / "docs" / "results" / "study.json").read_text())
    text = _tables()(doc)
    lines = text.splitlines()
    assert lines[0].startswith(
        "| task | pairs | greedy | ua-uncalibrated | ua-calibrated | released |"
    )
    push = next(x for x in lines if x.startswith("| PushCube-v1"))
    c = next(c for c in doc["comparisons"] if c["role"] == "primary")["per_task"]["PushCube-v1"]
    assert f"**{c['diff_points']:+.1f}**" in push and f"| {c['a_only']} / {c['b_only']} |" in push
    assert "| **equal-weight mean** | 1200 |" in text


def test_another_primary_and_a_task_that_never_moved():
    doc = json.loads((ROOT / "docs" / "results" / "study.json").read_text())
    doc = copy.deepcopy(doc)
    for c in doc["comparisons"]:
        c["role"] = "secondary"
    prim = next(c for c in doc["comparisons"] if (c["a"], c["b"]) == ("released", "greedy"))
    prim["role"] = "primary"
    doc["selector_moves"] = {"released": {
        "PickCube-v1": {"keyframes": 10, "moved_keyframes": 0, "moved_cm_mean": None},
        "all": {"keyframes": 10, "moved_keyframes": 0, "moved_cm_mean": None,
                "moved_cm_median": None},
    }}  # fmt: skip
    lines = _tables()(doc).splitlines()
    assert "released - greedy (points)" in lines[0]
    pick = next(x for x in lines if x.startswith("| PickCube-v1"))
    assert pick.endswith("| 0 % | — |")
    assert "- moves of released: none in 10 keyframes" in lines


def test_a_report_without_a_primary_tabulates_its_first_comparison():
    doc = copy.deepcopy(json.loads((ROOT / "docs" / "results" / "study.json").read_text()))
    for c in doc["comparisons"]:
        c["role"] = "secondary"
    first = doc["comparisons"][0]
    lines = _tables()(doc).splitlines()
    assert f"{first['a']} - {first['b']} (points)" in lines[0]
    assert f"| **equal-weight mean** | {first['pairs']} |" in "\n".join(lines)
