"""The episode log on disk: gzip-compressed, readable after a kill, resumable, merged with an
older run's plain file; compress_log rewrites a plain log without losing a line."""

from __future__ import annotations

import gzip
import json
import shutil

from uatorchrl.evaluation.store import (
    EPISODES_FILE,
    EpisodeLog,
    compress_log,
    log_files,
    log_lines,
    read_episodes,
)


def _rows(n, start=0):
    return [{"task": "T", "strategy": "greedy", "seed": i, "success": i % 2 == 0}
            for i in range(start, start + n)]  # fmt: skip


def test_a_log_is_compressed_and_readable_while_its_writer_lives(tmp_path):
    log = EpisodeLog(tmp_path / EPISODES_FILE)
    for r in _rows(3):
        log.write(r)
    # the writer is alive (its gzip member unterminated): a copy taken now, as a kill leaves
    # the file, still holds every row written
    killed = tmp_path / "killed"
    killed.mkdir()
    shutil.copy(log.file, killed / (EPISODES_FILE + ".gz"))
    log.write_many(_rows(2, start=3))
    log.close()
    assert log_files(tmp_path / EPISODES_FILE) == [tmp_path / (EPISODES_FILE + ".gz")]
    assert [r["seed"] for r in read_episodes(tmp_path)] == [0, 1, 2, 3, 4]
    with gzip.open(log.file, "rt") as f:  # a plain gzip file to any other reader too
        assert [json.loads(x)["seed"] for x in f] == [0, 1, 2, 3, 4]
    assert [r["seed"] for r in read_episodes(killed)] == [0, 1, 2]
    # resuming after the kill: the unterminated member is rewritten, then appended to
    again = EpisodeLog(killed / EPISODES_FILE)
    again.write(_rows(1, start=7)[0])
    again.close()
    assert [r["seed"] for r in read_episodes(killed)] == [0, 1, 2, 7]
    with gzip.open(again.file, "rt") as f:
        assert len(f.read().splitlines()) == 4


def test_a_torn_block_is_dropped_and_the_rest_kept(tmp_path):
    log = EpisodeLog(tmp_path / EPISODES_FILE)
    log.write_many(_rows(4))
    log.close()
    log = EpisodeLog(tmp_path / EPISODES_FILE)  # a second member
    log.write_many(_rows(3, start=4))
    size = log.file.stat().st_size
    log.close()
    data = log.file.read_bytes()
    log.file.write_bytes(data[: size - 6])  # the second block torn mid-way
    assert [r["seed"] for r in read_episodes(tmp_path)][:4] == [0, 1, 2, 3]
    seeds = [r["seed"] for r in read_episodes(tmp_path)]
    assert seeds == sorted(seeds) and set(seeds) <= set(range(7))


def test_an_older_plain_log_is_read_first_and_compress_log_merges_them(tmp_path):
    plain = tmp_path / EPISODES_FILE
    plain.write_text("".join(json.dumps(r) + "\n" for r in _rows(3)) + '{"torn": ')
    log = EpisodeLog(plain)
    log.write_many(_rows(2, start=3))
    log.close()
    assert [r["seed"] for r in read_episodes(tmp_path)] == [0, 1, 2, 3, 4]
    assert len(log_lines(plain)) == 5  # the torn line is not a line
    before, after = compress_log(plain)
    assert not plain.exists() and log_files(plain) == [log.file] and after < before
    assert [r["seed"] for r in read_episodes(tmp_path)] == [0, 1, 2, 3, 4]
