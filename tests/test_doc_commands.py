"""Every ``uatorchrl`` command shown in the README and docs/ is a valid command: its subcommand
exists and every key=value parses against the real config schema (an unknown or mistyped key, a
value of the wrong type, fails here rather than for a user who copies it)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from uatorchrl.cli import COMMANDS, parse

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
_PLACEHOLDER = re.compile(r"<[^>]+>")  # <folder>, <head>:6379 ... stand for the user's values


def _commands(page: Path) -> list[tuple[int, str]]:
    """``(line, command)`` of every ``uatorchrl <subcommand> ...`` in a page's shell code blocks
    (fences without a language too), backslash continuations joined, comments dropped."""
    out, fence, pending, start = [], None, "", 0
    for n, raw in enumerate(page.read_text().splitlines(), 1):
        line = raw.strip()
        if line.startswith("```"):
            fence = None if fence is not None else line[3:].strip()
            continue
        if fence not in ("bash", "sh", "console", ""):
            continue
        if not pending:
            start = n
        pending += line.removesuffix("\\") + " "
        if line.endswith("\\"):
            continue
        cmd, pending = pending.split(" #")[0].strip(), ""
        if cmd.startswith("uatorchrl ") and not cmd.startswith("uatorchrl <"):
            out.append((start, cmd))
    return out


CASES = [(p, n, c) for p in PAGES for n, c in _commands(p)]


def test_the_docs_show_commands():
    assert len(CASES) >= 25
    assert {c.split()[1] for _, _, c in CASES} >= {"evaluate", "calibrate", "tune", "study"}


@pytest.mark.parametrize(
    "page, line, command", CASES, ids=[f"{p.name}:{n}" for p, n, _ in CASES]
)  # fmt: skip
def test_a_documented_command_parses(page, line, command, monkeypatch):
    monkeypatch.chdir(ROOT)
    argv = shlex.split(_PLACEHOLDER.sub("x", command))[1:]
    name, args = argv[0], argv[1:]
    assert name in COMMANDS, f"{page.name}:{line}: no subcommand {name!r}"
    if "--help" in args:
        return
    parse(name, args)  # raises on an unknown key or a bad value
