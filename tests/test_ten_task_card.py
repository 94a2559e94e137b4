"""``scripts/ten_task_card.py``: the model card's blocks are the committed episodes' counts, and
the default-checkpoint rule's verdict on hand-made episodes (counts chosen by hand around the
six-task model's 198 of 300)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIX = ["PickCube-v1", "PushCube-v1", "PullCube-v1", "StackCube-v1", "PlaceSphere-v1",
       "LiftPegUpright-v1"]  # fmt: skip


@pytest.fixture
def card(monkeypatch):
    monkeypatch.chdir(ROOT)  # the script reads its paths from the repository root
    spec = importlib.util.spec_from_file_location(
        "ten_task_card", ROOT / "scripts" / "ten_task_card.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_card_s_blocks_are_what_its_episodes_give(card):
    text = (ROOT / "docs" / "model-card.md").read_text()
    for name, block in card.blocks().items():
        found = re.search(rf"<!-- BEGIN {name} .*?-->\n(.*?)\n<!-- END {name} -->", text, re.S)
        assert found and found.group(1) == block, (
            f"{name}: run python scripts/ten_task_card.py --write"
        )


def _episodes(folder: Path, successes: dict[str, int]) -> None:
    folder.mkdir(parents=True)
    rows = [{"task": t, "strategy": "greedy", "seed": 2_000_000 + i, "success": i < k,
             "keyframes": 3, "planning_failures": 0}
            for t, k in successes.items() for i in range(50)]  # fmt: skip
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_the_default_checkpoint_rule_against_the_six_task_model_s_198_of_300(
    card, tmp_path, monkeypatch
):
    # the record, read from the card: 36, 39, 47, 26, 21, 29 of 50 = 198 of 300 = 66.0 %
    assert sum(card.shipped_successes(card.CARD.read_text()).values()) == 198
    runs = {k: tmp_path / k.replace(" ", "_") / "episodes.jsonl" for k in card.DEFAULT_RUNS}
    monkeypatch.setattr(card, "DEFAULT_RUNS", runs)
    monkeypatch.setattr(card, "LONG_STUDY", tmp_path / "none" / "episodes.jsonl")
    twelve = runs["12,000 steps"].parent
    _episodes(twelve, dict(zip(SIX, [33, 33, 33, 33, 33, 32])))  # 197 of 300: 65.67 %
    _episodes(runs["6,000 steps"].parent, dict.fromkeys(SIX, 20))
    text = card.long_block()
    assert "falls short of the record by 0.3 points** (65.7 % against 66.0 %)" in text
    assert "| PickCube-v1 | 33/50 | 20/50 | (0 of 50 so far) | 36/50 |" in text
    # mean 197/300 and its SE by hand: sqrt(5 * .66 * .34 / 50 + .64 * .36 / 50) / 6
    assert (
        "| **mean of the six (equal weight)** | **65.7 % ± 2.7** | **40.0 % ± 2.8** | **—** |"
        in text
    )
    for f in twelve.iterdir():
        os.remove(f)
    twelve.rmdir()
    _episodes(twelve, dict(zip(SIX, [33] * 6)))  # 198 of 300: reaches it, exactly
    assert "**It reaches the record** (66.0 % against 66.0 %)" in card.long_block()
    # an unfinished run decides nothing
    rows = (twelve / "episodes.jsonl").read_text().splitlines()[:-1]
    (twelve / "episodes.jsonl").write_text("\n".join(rows) + "\n")
    text = card.long_block()
    assert "decided once the 12,000-step model's run is complete" in text
    assert "| LiftPegUpright-v1 | (49 of 50 so far) |" in text
