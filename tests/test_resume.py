"""Resume, proven on a real run: an evaluation killed with SIGKILL after some episodes and
started again gives the results of an uninterrupted run, and leaves no collector worker behind.

Uses the shipped six-task checkpoint (a trained policy, so episodes end in different ways; the
default before the 12,000-step model, on which these seeds were chosen) on PickCube-v1;
the killed run has a 2-worker ``MultiSyncCollector``, the reference and the resumed run one
in-process worker.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _logs import raw_lines

from uatorchrl.cli import run
from uatorchrl.evaluation.store import log_lines

pytestmark = [pytest.mark.sim, pytest.mark.workers]

REPO = Path(__file__).resolve().parents[1]
ARGS = [
    f"checkpoint={REPO / 'checkpoints' / 'six_task' / 'policy.pt'}",
    "selector_file=null",
    "tasks=[PickCube-v1]",
    "strategies=[greedy]",
    "episodes=4",
    "collector.workers=2",
    "collector.max_keyframes=4",
    "progress=false",
]
KEYS = ("task", "strategy", "seed", "success", "truncated", "keyframes", "planning_failures")


def _rows(out: Path) -> list[dict]:
    rows = [json.loads(x) for x in raw_lines(out / "episodes.jsonl") if x]
    return sorted(({k: r[k] for k in KEYS} for r in rows), key=lambda r: r["seed"])


def _children(pid: int) -> set[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_killed_evaluation_resumes_to_the_uninterrupted_results(tmp_path):
    # the uninterrupted reference and the resumed run use one in-process worker (no worker
    # start-ups: the suite's time); episodes do not depend on the worker count
    # (tests/test_determinism.py), and the killed run below has two worker processes
    one_worker = ["collector.workers=1"]
    straight = tmp_path / "straight"
    assert run("evaluate", ARGS + one_worker + [f"out={straight}"]) == 0
    expected = _rows(straight)
    assert len(expected) == 4

    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "uatorchrl.cli", "evaluate", *ARGS, f"out={out}"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    log = out / "episodes.jsonl"
    deadline = time.monotonic() + 600
    workers: set[int] = set()
    while time.monotonic() < deadline:
        workers |= _children(proc.pid)
        if log_lines(log):  # read while the run writes it (its gzip member still open)
            break
        assert proc.poll() is None, "the evaluation ended before it could be interrupted"
        time.sleep(0.2)
    else:
        pytest.fail("no episode finished within 10 minutes")
    workers |= _children(proc.pid)
    done_before = len(log_lines(log))
    os.kill(proc.pid, signal.SIGKILL)  # the parent only, as a crash or the OOM killer would
    proc.wait()
    assert 1 <= done_before < 4
    assert len(workers) >= 2, f"expected the collector's worker processes, saw {workers}"
    # its collector workers must not outlive it (they die with their parent)
    t0 = time.monotonic()
    while any(_alive(w) for w in workers) and time.monotonic() - t0 < 10:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "collector workers outlived the killed parent"

    assert run("evaluate", ARGS + one_worker + [f"out={out}"]) == 0
    assert _rows(out) == expected  # the same episodes, each once
    res = json.loads((out / "results.json").read_text())
    ref = json.loads((straight / "results.json").read_text())
    assert res["per_task"] == ref["per_task"]
