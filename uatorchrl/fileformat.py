"""The project's JSON files carry a format tag and a version; one reader checks both.

Examples:
    >>> import json, os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = os.path.join(d, "t.json")
    ...     _ = open(p, "w").write(json.dumps({"format": "something-else", "version": 1}))
    ...     read_format_file(p, "uatorchrl-temperatures", 1, "temperature file")
    Traceback (most recent call last):
    ...
    ValueError: ...t.json is not a temperature file: format is 'something-else', expected 'uatorchrl-temperatures'
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["read_format_file"]


def read_format_file(path: str | os.PathLike, fmt: str, version: int, kind: str) -> dict[str, Any]:
    """The JSON document at ``path``, checked to be ``{"format": fmt, "version": version, ...}``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not JSON (or not text), another format, another version (each message names the file and
            calls it a ``kind``).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:  # text that is not JSON, or bytes
        raise ValueError(f"{path} is not a JSON {kind}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise ValueError(f"{path} is not a {kind}: format is {found!r}, expected {fmt!r}")
    if doc.get("version") != version:
        raise ValueError(
            f"{path}: unsupported version {doc.get('version')!r}; this library reads "
            f"version {version}"
        )
    return doc
