"""The evaluation's results on disk: an append-only episode log, fingerprints, the run file.

An evaluation writes every finished episode at once to ``<out>/episodes.jsonl`` (gzip-compressed
on disk as ``episodes.jsonl.gz``; an older run's plain file is read first), one JSON line,
flushed and fsync'ed, tagged with a *fingerprint*: a hash of exactly the settings that episode
depends on (:data:`FINGERPRINT_KEYS`). Started again, the evaluation reuses the rows whose
fingerprint, task and seed match and runs only the rest; rows of other settings stay in the file,
unused (so changing tau re-runs the uncertainty-aware strategies but keeps the greedy episodes).

Beside it, ``<out>/keyframes.jsonl`` holds one line per keyframe of those episodes (argmax and
chosen voxel, how far the selector moved it, neighbourhood score, max probability and entropy
raw and calibrated, each head's confidence, planning failure), tagged like the episode. An
episode's keyframe lines are written, in one block, before its episode line: an episode without
its episode line runs again and its new block replaces the old one (:func:`read_keyframes`).

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> out = Path(tempfile.mkdtemp())
    >>> run = {"checkpoint_sha256": "ab", "split": "test", "max_keyframes": 10,
    ...        "cameras": "default", "tasks": ["PickCube-v1"], "strategies": ["greedy"],
    ...        "seeds": [2000000]}
    >>> log = EpisodeLog(out / EPISODES_FILE)
    >>> log.write({"task": "PickCube-v1", "strategy": "greedy", "seed": 2000000,
    ...            "fingerprint": fingerprint(run, "greedy"), "success": True})
    >>> log.close()
    >>> [r["success"] for r in current_rows(run, read_episodes(out))]
    [True]
    >>> run["max_keyframes"] = 5  # another setting: the row is not this run's
    >>> current_rows(run, read_episodes(out))
    []
"""

from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from uatorchrl.machine import machine_summary
from uatorchrl.strategies import ABSTAIN, BASE_STRATEGIES

__all__ = [
    "EPISODES_FILE",
    "KEYFRAMES_FILE",
    "FINGERPRINT_KEYS",
    "RUN_FILE",
    "SESSIONS_FILE",
    "GZ",
    "EpisodeLog",
    "compress_log",
    "current_rows",
    "fingerprint",
    "keyframe_blocks",
    "log_session",
    "log_files",
    "log_lines",
    "read_episodes",
    "read_keyframes",
    "sha256_file",
    "write_run_file",
]

EPISODES_FILE = "episodes.jsonl"
KEYFRAMES_FILE = "keyframes.jsonl"
RUN_FILE = "run.json"
SESSIONS_FILE = "sessions.jsonl"
FINGERPRINT_KEYS: dict[str, tuple[str, ...]] = {
    "greedy": ("checkpoint_sha256", "split", "max_keyframes", "cameras"),
    "ua-uncalibrated": (
        "checkpoint_sha256",
        "split",
        "max_keyframes",
        "cameras",
        "tau",
        "distance",
        "selection",
        "search_size",
    ),
}
FINGERPRINT_KEYS["ua-calibrated"] = FINGERPRINT_KEYS["ua-uncalibrated"] + ("temperatures_sha256",)
for _base in BASE_STRATEGIES:
    # the help request: the success model, its threshold and rule, and the temperatures of the
    # calibrated signals it may read
    FINGERPRINT_KEYS[_base + ABSTAIN] = FINGERPRINT_KEYS[_base] + (
        "abstain",
        "signal_temperatures_sha256",
    )
"""What an episode of each strategy depends on: a resumed run reuses an episode only if these
match."""


def sha256_file(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (what the fingerprints hold for checkpoints)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


OPTIONAL_FINGERPRINT_KEYS: dict[str, tuple[str, ...]] = {
    "greedy": ("variation", "max_keyframes_per_task"),
    "ua-uncalibrated": ("selector_extra", "variation", "max_keyframes_per_task"),
    "ua-calibrated": ("selector_extra", "variation", "max_keyframes_per_task"),
}
for _base in BASE_STRATEGIES:
    OPTIONAL_FINGERPRINT_KEYS[_base + ABSTAIN] = OPTIONAL_FINGERPRINT_KEYS[_base]
"""Settings hashed only when set (not ``None``): added after the first results files, so the
fingerprints of episodes that did not use them stay what they were."""


# the run-wide selector keys a deployment profile replaces, per task, in a fingerprint
_SELECTOR_KEYS = ("tau", "distance", "selection", "search_size", "selector_extra")


def fingerprint(run: dict[str, Any], strategy: str, task: str | None = None) -> str:
    """A short hash of the settings an episode of ``strategy`` (on ``task``) depends on.

    With a deployment profile (``run["profile"]``: ``{task: selector settings}``) an
    uncertainty-aware strategy's episode depends on its own task's entry instead of the
    run-wide selector keys, so ``task`` is then required: another task's entry, or a task added
    to the profile, leaves it valid.

    Raises:
        ValueError: a profile run without ``task`` for an uncertainty-aware strategy.
    """
    data = {k: run.get(k) for k in FINGERPRINT_KEYS[strategy]}
    data.update({k: run[k] for k in OPTIONAL_FINGERPRINT_KEYS[strategy] if run.get(k) is not None})
    profile = run.get("profile")
    if profile is not None and "tau" in FINGERPRINT_KEYS[strategy]:
        if task is None:
            raise ValueError(f"a profile run's {strategy} fingerprint is per task: pass task=")
        for k in _SELECTOR_KEYS:
            data.pop(k, None)
        data["profile_selector"] = profile[task]
    blob = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _prints(run: dict[str, Any]) -> dict[tuple[str, str], str]:
    return {(t, s): fingerprint(run, s, t) for s in run["strategies"] for t in run["tasks"]}


def write_run_file(out: Path, run: dict[str, Any]) -> None:
    """``<out>/run.json``: the resolved settings and the strategies' fingerprints (atomic):
    ``{strategy: fingerprint}``, or ``{strategy: {task: fingerprint}}`` where they differ by
    task (a deployment profile).

    A folder that several evaluations fill (e.g. three strategies on 100 seeds, then two of
    them on 200) keeps the settings of every earlier one that the new one does not cover (a
    strategy it does not run, another fingerprint, seeds beyond its own) under ``"earlier"``,
    newest first: :func:`run_configs` reads them back, so each strategy's episodes stay
    readable after the next command.
    """
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (RUN_FILE + ".tmp")
    prints: dict[str, Any] = {}
    for (t, s), fp in _prints(run).items():
        prints.setdefault(s, {})[t] = fp
    prints = {
        s: next(iter(v.values())) if len(set(v.values())) == 1 else v for s, v in prints.items()
    }
    doc: dict[str, Any] = {"fingerprints": prints, "config": run}
    earlier = _earlier(out / RUN_FILE, run)
    if earlier:
        doc["earlier"] = earlier
    tmp.write_text(json.dumps(doc, indent=1, default=str))
    os.replace(tmp, out / RUN_FILE)


def log_session(out: Path, episodes_on_disk: int) -> dict[str, Any]:
    """Append one line to ``<out>/sessions.jsonl``: when an evaluation command started on this
    folder, on what machine, and how many episode lines the folder held then. A run resumed on
    another machine thus says which machine played which episodes (the simulation's outcome can
    differ between CPUs); ``run.json`` stays a function of the settings alone.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp())
        >>> _ = log_session(out, 0)
        >>> _ = log_session(out, 12)  # resumed
        >>> lines = [json.loads(x) for x in (out / SESSIONS_FILE).read_text().splitlines()]
        >>> [x["episodes_on_disk"] for x in lines], "cores" in lines[0]["machine"]
        ([0, 12], True)
    """
    out.mkdir(parents=True, exist_ok=True)
    line = {
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_summary(),
        "episodes_on_disk": int(episodes_on_disk),
    }
    with open(out / SESSIONS_FILE, "a") as fh:
        fh.write(json.dumps(line) + "\n")
    return line


def _covers(new: dict[str, Any], old: dict[str, Any]) -> bool:
    """Whether ``new`` reads every episode ``old`` did: each of its strategy-task fingerprints,
    on a superset of its seeds."""
    try:
        mine = _prints(new)
        theirs = _prints(old)
    except (KeyError, TypeError):
        return False
    return set(old["seeds"]) <= set(new["seeds"]) and all(
        mine.get(k) == v for k, v in theirs.items()
    )


def _earlier(path: Path, run: dict[str, Any]) -> list[dict[str, Any]]:
    """The settings an existing ``run.json`` holds that ``run`` does not cover, newest first."""
    try:
        prev = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(prev, dict) or not isinstance(prev.get("config"), dict):
        return []
    out, seen = [], set()
    for cfg in [prev["config"], *prev.get("earlier", [])]:
        key = json.dumps(cfg, sort_keys=True, default=str)
        if key in seen or _covers(run, cfg):
            continue
        seen.add(key)
        out.append(cfg)
    return out


def run_configs(out: Path) -> list[dict[str, Any]]:
    """The settings of ``<out>/run.json``: the latest evaluation's, then the earlier ones it did
    not cover (:func:`write_run_file`), newest first; ``[]`` without a run file."""
    path = Path(out) / RUN_FILE
    if not path.is_file():
        return []
    doc = json.loads(path.read_text())
    return [doc["config"], *doc.get("earlier", [])]


def current_rows(run: dict[str, Any], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows that belong to this run (matching fingerprint, task and seed), the last one per
    ``(task, strategy, seed)``."""
    prints = _prints(run)
    seeds = set(run["seeds"])
    keep: dict[tuple[str, str, int], dict[str, Any]] = {}
    for r in rows:
        key = (r.get("task"), r.get("strategy"))
        if key in prints and r.get("fingerprint") == prints[key] and r.get("seed") in seeds:
            keep[(r["task"], r["strategy"], r["seed"])] = r
    return list(keep.values())


GZ = ".gz"
"""Logs are written gzip-compressed, as ``<name>.gz`` beside (after) any plain ``<name>``."""


def log_files(path: str | os.PathLike) -> list[Path]:
    """The files holding the log ``path`` names (``episodes.jsonl``): the plain file an older
    run wrote, then the compressed one, those that exist, in the order their lines were written.

    Examples:
        >>> log_files("/nonexistent/episodes.jsonl")
        []
    """
    path = Path(path)
    return [p for p in (path, path.with_name(path.name + GZ)) if p.is_file()]


def _gz_lines(path: Path) -> tuple[list[str], bool]:
    """The complete lines of a gzip log and whether the file ends cleanly (a writer that was
    killed leaves its last member unterminated: its complete lines still count)."""
    import zlib

    data, clean = bytearray(), True
    with open(path, "rb") as f:
        raw = f.read()
    while raw:
        d = zlib.decompressobj(wbits=31)  # one gzip member
        try:
            data += d.decompress(raw)
        except zlib.error:
            clean = False
            break
        if not d.eof:  # the member's end is missing: a writer that was killed
            clean = False
            break
        raw = d.unused_data
    text = data.decode("utf-8", errors="replace")
    if not text.endswith("\n"):
        clean = False
    return text.splitlines(keepends=True), clean


def log_lines(path: str | os.PathLike) -> list[str]:
    """Every complete line of the log ``path`` names (plain and compressed, in order); a torn
    last line is dropped."""
    out: list[str] = []
    for p in log_files(path):
        lines = _gz_lines(p)[0] if p.name.endswith(GZ) else p.read_text().splitlines(True)
        out.extend(line for line in lines if line.endswith("\n"))
    return out


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    for line in log_lines(path):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # an interrupted write; that episode runs again
    return rows


def read_episodes(out: Path) -> list[dict[str, Any]]:
    """The episodes already in ``<out>/episodes.jsonl`` (a torn last line is ignored)."""
    return _read_jsonl(Path(out) / EPISODES_FILE)


_EPISODE_ID = ("task", "strategy", "seed", "fingerprint")


def keyframe_blocks(out: Path) -> dict[tuple, list[dict[str, Any]]]:
    """Every episode's last block of keyframe lines in ``<out>/keyframes.jsonl``, by episode id
    (task, strategy, seed, fingerprint): read it once and pass it to :func:`read_keyframes` when
    several arms of one folder are read."""
    blocks: dict[tuple, list[dict[str, Any]]] = {}
    for r in _read_jsonl(Path(out) / KEYFRAMES_FILE):
        key = tuple(r.get(k) for k in _EPISODE_ID)
        if r.get("keyframe") == 0:
            blocks[key] = []
        blocks.setdefault(key, []).append(r)
    return blocks


def read_keyframes(
    out: Path,
    episodes: list[dict[str, Any]],
    blocks: dict[tuple, list[dict[str, Any]]] | None = None,
) -> list[dict[str, Any]]:
    """The keyframe lines of ``episodes`` (e.g. :func:`current_rows`), in their order.

    Lines are matched to an episode by task, strategy, seed and fingerprint; when an episode ran
    more than once (it was interrupted before its episode line was written), its last complete
    block (the lines from its last ``keyframe == 0`` on) is the one returned. ``blocks``
    (:func:`keyframe_blocks` of ``out``) saves reading the log again.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp())
        >>> ep = {"task": "T", "strategy": "greedy", "seed": 1, "fingerprint": "f", "keyframes": 2}
        >>> log = EpisodeLog(out / KEYFRAMES_FILE)
        >>> log.write_many([{**ep, "keyframe": 0, "max_prob": 0.1}])  # interrupted run
        >>> log.write_many([{**ep, "keyframe": k, "max_prob": 0.5} for k in (0, 1)])
        >>> log.close()
        >>> [(r["keyframe"], r["max_prob"]) for r in read_keyframes(out, [ep])]
        [(0, 0.5), (1, 0.5)]
    """
    if blocks is None:
        blocks = keyframe_blocks(out)
    out_rows: list[dict[str, Any]] = []
    for e in episodes:
        block = blocks.get(tuple(e.get(k) for k in _EPISODE_ID), [])
        out_rows.extend(block[: e.get("keyframes", len(block))])
    return out_rows


class EpisodeLog:
    """Append-only JSON-lines log of finished episodes, gzip-compressed, flushed and fsync'ed
    per block.

    ``EpisodeLog(out / "episodes.jsonl")`` appends to ``episodes.jsonl.gz`` (readers take an
    older run's plain ``episodes.jsonl`` first, then it: :func:`log_lines`). Every block ends in
    a zlib sync flush, so what was written is readable even if the process is then killed; a
    file whose last member such a kill left unterminated (or a torn last line) is rewritten with
    its complete lines before anything is appended.

    Args:
        path: the log's name (without ``.gz``).
    """

    def __init__(self, path: Path) -> None:
        import gzip

        self.path = Path(path)
        self.file = self.path.with_name(self.path.name + GZ)
        if self.file.is_file():
            lines, clean = _gz_lines(self.file)
            if not clean:
                tmp = self.file.with_name(self.file.name + ".tmp")
                with gzip.open(tmp, "wb") as f:
                    f.write("".join(line for line in lines if line.endswith("\n")).encode())
                os.replace(tmp, self.file)
        self._raw = open(self.file, "ab")
        self._f = gzip.GzipFile(fileobj=self._raw, mode="ab")

    def write(self, row: dict[str, Any]) -> None:
        """Append one row and make it durable before returning."""
        self.write_many([row])

    def write_many(self, rows: list[dict[str, Any]]) -> None:
        """Append rows (one block, one ``fsync``) and make them durable before returning."""
        if not rows:
            return
        self._f.write("".join(json.dumps(r) + "\n" for r in rows).encode())
        self._f.flush()  # a zlib sync flush: the block is decodable on disk from here on
        self._raw.flush()
        os.fsync(self._raw.fileno())

    def close(self) -> None:
        """End the gzip member and close the file."""
        self._f.close()
        self._raw.close()


def compress_log(path: str | os.PathLike) -> tuple[int, int]:
    """Rewrite the log ``path`` names as one gzip file (its plain and compressed lines, in
    order) and delete the plain one; returns ``(bytes before, bytes after)``. Not while a
    run writes to it.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "episodes.jsonl"
        >>> _ = p.write_text('{"seed": 1}\\n' * 1000)
        >>> before, after = compress_log(p)
        >>> before, after < before // 20, log_files(p) == [p.with_name("episodes.jsonl.gz")]
        (12000, True, True)
    """
    import gzip

    path = Path(path)
    files = log_files(path)
    before = sum(p.stat().st_size for p in files)
    lines = log_lines(path)
    target = path.with_name(path.name + GZ)
    tmp = target.with_name(target.name + ".tmp")
    with gzip.open(tmp, "wb", compresslevel=9) as f:
        f.write("".join(lines).encode())
    os.replace(tmp, target)
    if path.is_file():
        path.unlink()
    return before, target.stat().st_size
