"""Study episodes stay bit-identical: a small set of the ten-task study's configuration against
episodes recorded from the code before the evaluation speed-up (``scripts/record_study_digests.py``
wrote ``tests/data/study_digests.json``; it checked them against the committed study's rows)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uatorchrl.cli import run
from uatorchrl.evaluation.store import read_episodes

REFERENCE = Path(__file__).parent / "data" / "study_digests.json"

pytestmark = [pytest.mark.sim, pytest.mark.workers]


def test_study_episodes_equal_the_recorded_ones(tmp_path):
    ref = json.loads(REFERENCE.read_text())
    # one worker here (the reference ran two): an episode does not depend on which worker, or
    # how many, ran it
    assert run("evaluate", ref["argv"] + ["collector.workers=1", f"out={tmp_path}"]) == 0
    rows = {(r["task"], r["strategy"], r["seed"]): r for r in read_episodes(tmp_path)}
    assert len(rows) == len(ref["episodes"]) == 12
    for want in ref["episodes"]:
        got = rows[want["task"], want["strategy"], want["seed"]]
        assert {k: got[k] for k in ref["same"]} == {k: want[k] for k in ref["same"]}, want
    # the set exercises a real branch: an episode that left greedy's after sharing keyframes
    assert any(0 < r["branch"] < r["keyframes"] for r in rows.values() if r["strategy"] != "greedy")
