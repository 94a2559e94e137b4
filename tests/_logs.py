"""The lines of an evaluation's JSON-lines log read straight from disk (plain, then gzip), as an
independent reference for tests of the code that reads them."""

from __future__ import annotations

import gzip
from pathlib import Path


def raw_lines(path: str | Path) -> list[str]:
    """Complete lines of ``path`` (a torn last line is none) and of ``path.gz`` (the compressed
    log written after it)."""
    p = Path(path)
    gz = p.with_name(p.name + ".gz")
    text = p.read_text() if p.is_file() else ""
    out = text[: text.rfind("\n") + 1].splitlines()
    if gz.is_file():
        with gzip.open(gz, "rt") as f:
            out += f.read().splitlines()
    return out
