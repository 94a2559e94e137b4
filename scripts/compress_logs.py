"""Rewrite evaluation logs as gzip files (``episodes.jsonl`` -> ``episodes.jsonl.gz``, the same
for ``keyframes.jsonl``), merging any compressed part already there; prints the sizes.

Not while a run writes to a folder: skip it with ``--skip``. Readers and resumed runs take
either form (``uatorchrl.evaluation.store``), so nothing else changes.

Usage::

    python scripts/compress_logs.py outputs/ten_task [--skip outputs/ten_task/tune]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from uatorchrl.evaluation.store import EPISODES_FILE, KEYFRAMES_FILE, compress_log


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--skip", type=Path, nargs="*", default=[], help="folders a run writes to")
    args = p.parse_args(argv)
    skip = [s.resolve() for s in args.skip]
    total = [0, 0]
    for name in (EPISODES_FILE, KEYFRAMES_FILE):
        for plain in sorted(args.root.rglob(name)):
            if any(plain.resolve().is_relative_to(s) for s in skip):
                continue
            before, after = compress_log(plain)
            total[0] += before
            total[1] += after
            print(f"{plain}: {before / 1e6:.2f} -> {after / 1e6:.2f} MB")
    print(f"total: {total[0] / 1e6:.1f} -> {total[1] / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
