"""`--events FILE --events-max-bytes N --events-keep K`: rotation by size, no event lost."""

from __future__ import annotations

import json
import threading

import pytest

from diagd.runtime.events import EventLog


def _files_oldest_first(path, keep):
    return [p for p in (path.with_name(f"{path.name}.{i}") for i in range(keep, 0, -1))
            if p.exists()] + [path]  # fmt: skip


def test_concurrent_writers_lose_nothing_across_rotations(tmp_path):
    path = tmp_path / "ev.jsonl"
    log = EventLog(path, max_bytes=2000, keep=1000)  # keep all: every event must be found
    n_threads, n_each = 4, 400

    def writer(k: int) -> None:
        for i in range(n_each):
            log.emit("tick", float(i), writer=k, seq=i, pad="x" * (i % 17))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()
    assert log.rotations > 10
    files = _files_oldest_first(path, 1000)
    assert len(files) == log.rotations + 1
    seen: dict[int, list[int]] = {k: [] for k in range(n_threads)}
    for f in files:
        text = f.read_text()
        assert text == "" or text.endswith("\n")  # whole lines only
        lines = text.splitlines()
        for line in lines:
            rec = json.loads(line)
            seen[rec["writer"]].append(rec["seq"])
        if f != path:  # rotated once it reached the limit, by at most one line past it
            size = len(text.encode())
            assert size >= 2000 and size - len(lines[-1]) - 1 < 2000
    for k in range(n_threads):
        assert seen[k] == list(range(n_each))  # every event once, in order, oldest file first


def test_only_keep_rotated_files_remain(tmp_path):
    path = tmp_path / "ev.jsonl"
    log = EventLog(path, max_bytes=200, keep=3)
    for i in range(200):
        log.emit("tick", float(i), seq=i)
    log.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "ev.jsonl", "ev.jsonl.1", "ev.jsonl.2", "ev.jsonl.3",
    ]  # fmt: skip
    seqs = [json.loads(s)["seq"] for f in _files_oldest_first(path, 3) for s in
            f.read_text().splitlines()]  # fmt: skip
    assert seqs == list(range(seqs[0], 200))  # the newest events, contiguous


def test_an_existing_file_counts_toward_the_limit_and_appends(tmp_path):
    path = tmp_path / "ev.jsonl"
    path.write_text('{"event": "old"}\n' * 30)  # 510 bytes: over the limit already
    log = EventLog(path, max_bytes=400, keep=2)
    log.emit("new", 1.0)
    log.close()
    assert (tmp_path / "ev.jsonl.1").read_text().splitlines()[-1].startswith('{"event": "new"')
    assert path.read_text() == ""


def test_without_a_limit_nothing_rotates(tmp_path):
    log = EventLog(tmp_path / "ev.jsonl")
    for i in range(100):
        log.emit("tick", float(i))
    log.close()
    assert [p.name for p in tmp_path.iterdir()] == ["ev.jsonl"] and log.rotations == 0


def test_bad_limits_are_refused():
    with pytest.raises(ValueError):
        EventLog(None, max_bytes=0)
    with pytest.raises(ValueError):
        EventLog(None, keep=0)
