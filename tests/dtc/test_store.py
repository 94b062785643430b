"""DTC store on real SQLite files: round trip, schema marker, corrupt and foreign files, the
move-aside recovery, and SIGKILL mid-write (child processes hammering the store)."""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from diagd.dtc.manager import DtcManager
from diagd.dtc.store import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    DtcStore,
    StoreCorruptError,
    StoredDtc,
    StoreError,
    StoreForeignError,
    default_store_path,
    move_aside,
)
from diagd.dtc.table import DEFAULT_TABLE

DTCS = [d.dtc for d in DEFAULT_TABLE]


def row(dtc: int, n: int) -> StoredDtc:
    """A row whose every field is a function of n: a torn write would break the relations."""
    return StoredDtc(
        dtc=dtc,
        status=n % 256,
        fdc=n % 256 - 128,
        occurrence=n % 256,
        aging=n,
        failed_cycles=n + 1,
        max_fdc_cycle=(n + 1) % 256 - 128,
        max_fdc_since_clear=(n + 2) % 256 - 128,
        confidence=(n % 1000) / 1000,
        snapshot={"n": n, "pad": "x" * (n % 300)},
    )


def test_round_trip_and_schema_marker(tmp_path: Path):
    path = tmp_path / "sub" / "dtc.sqlite3"
    with DtcStore(path) as s:
        s.save([row(d, 7) for d in DTCS], {"operation_cycle": 3, "cycle_open": True})
        s.set_setting("detect.threshold", [0.1, 0.2, float("nan")])
        s.set_setting("filter.alpha", 0.95)
        assert s.get_setting("missing", "dflt") == "dflt"
        with pytest.raises(ValueError):
            s.set_setting("", 1)
        with pytest.raises(TypeError):
            s.set_setting("obj", object())
    with DtcStore(path) as s:
        assert s.load_dtcs() == {d: row(d, 7) for d in DTCS}
        assert s.load_state() == {"operation_cycle": 3, "cycle_open": True}
        assert s.settings() == {"detect.threshold": [0.1, 0.2, None], "filter.alpha": 0.95}
        assert s.integrity_check() == "ok" and s.load_problems == []
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    meta = dict(con.execute("SELECT key, value FROM meta"))
    assert meta["schema_version"] == str(SCHEMA_VERSION)
    con.close()


def test_synchronous_mode_applied(tmp_path: Path):
    s = DtcStore(tmp_path / "a.sqlite3")
    assert s._conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
    s.close()
    s = DtcStore(tmp_path / "b.sqlite3", synchronous="full")
    assert s._conn.execute("PRAGMA synchronous").fetchone()[0] == 2
    s.close()
    with pytest.raises(ValueError):
        DtcStore(tmp_path / "c.sqlite3", synchronous="OFF")


def test_default_path_follows_xdg(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "st"))
    assert default_store_path() == tmp_path / "st" / "diagd" / "dtc.sqlite3"
    monkeypatch.setenv("XDG_STATE_HOME", "relative/dir")  # invalid per the spec: ignored
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_store_path() == tmp_path / "home" / ".local/state/diagd/dtc.sqlite3"
    monkeypatch.delenv("XDG_STATE_HOME")
    assert default_store_path() == tmp_path / "home" / ".local/state/diagd/dtc.sqlite3"


def test_garbage_file_is_a_clear_error_and_can_be_moved_aside(tmp_path: Path):
    path = tmp_path / "dtc.sqlite3"
    junk = random.Random(1).randbytes(8192)
    path.write_bytes(junk)
    with pytest.raises(StoreCorruptError, match=str(path)) as exc:
        DtcStore(path)
    assert "not a readable SQLite database" in str(exc.value)
    store, moved = DtcStore.open_or_recover(path)
    assert moved is not None and moved.name.startswith("dtc.sqlite3.corrupt-")
    assert moved.read_bytes() == junk
    assert store.load_dtcs() == {} and store.integrity_check() == "ok"
    # The fresh store works through a DtcManager.
    mgr = DtcManager(store)
    mgr.communication_lost(1.0)
    store.close()
    with DtcStore(path) as again:
        assert again.load_dtcs()[DTCS[5]].status == 0xAF
    # A second recovery in the same second does not overwrite the first.
    path.write_bytes(b"junk" * 100)
    second = move_aside(path)
    assert second != moved and moved.exists() and second.exists() and not path.exists()


def test_damaged_page_is_detected(tmp_path: Path):
    path = tmp_path / "dtc.sqlite3"
    with DtcStore(path) as s:
        for n in range(50):
            s.save([row(d, n) for d in DTCS])
    con = sqlite3.connect(path)
    (root,) = con.execute("SELECT rootpage FROM sqlite_master WHERE name = 'dtc'").fetchone()
    (page,) = con.execute("PRAGMA page_size").fetchone()
    con.close()
    data = bytearray(path.read_bytes())
    data[(root - 1) * page : root * page] = b"\xa5" * page  # the dtc table's b-tree page
    path.write_bytes(bytes(data))
    with pytest.raises(StoreCorruptError, match=str(path)):
        DtcStore(path)


def test_unopenable_path_is_not_called_corrupt(tmp_path: Path):
    # A directory where the file should be: an error, but never a reason to move it aside.
    path = tmp_path / "dtc.sqlite3"
    path.mkdir()
    with pytest.raises(StoreError, match="cannot open") as exc:
        DtcStore(path)
    assert not isinstance(exc.value, (StoreCorruptError, StoreForeignError))
    with pytest.raises(StoreError, match="cannot open"):
        DtcStore.open_or_recover(path)
    assert path.is_dir() and list(tmp_path.iterdir()) == [path]


def test_foreign_and_newer_files_are_refused(tmp_path: Path):
    other = tmp_path / "other.sqlite3"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE songs (title TEXT)")
    con.commit()
    con.close()
    with pytest.raises(StoreForeignError, match="another application"):
        DtcStore(other)
    assert other.exists()  # refused, never modified or moved by the constructor

    newer = tmp_path / "newer.sqlite3"
    DtcStore(newer).close()
    con = sqlite3.connect(newer)
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(StoreForeignError, match="schema version 99"):
        DtcStore(newer)
    assert issubclass(StoreForeignError, StoreError)


def test_out_of_range_rows_are_skipped_and_reported(tmp_path: Path):
    path = tmp_path / "dtc.sqlite3"
    with DtcStore(path) as s:
        s.save([row(d, 5) for d in DTCS])
    con = sqlite3.connect(path)
    con.execute("UPDATE dtc SET status = 300 WHERE dtc = ?", (DTCS[0],))
    con.execute("UPDATE dtc SET snapshot = '[1, 2' WHERE dtc = ?", (DTCS[1],))
    con.commit()
    con.close()
    with DtcStore(path) as s:
        got = s.load_dtcs()
        assert set(got) == set(DTCS[2:])
        assert len(s.load_problems) == 2
        assert any(str(DTCS[0]) in p and "status=300 outside 0..255" in p for p in s.load_problems)
        mgr = DtcManager(s)  # the damaged DTCs start fresh; the daemon keeps going
        assert mgr.records()[0].status == 0x50 and len(mgr.load_problems) == 2


CHILD = textwrap.dedent(
    """
    import sys
    from diagd.dtc.store import DtcStore, StoredDtc
    sys.path.insert(0, sys.argv[2])
    from test_store import DTCS, row
    store = DtcStore(sys.argv[1], synchronous=sys.argv[3])
    n = store.load_state().get("n", 0)
    print("ready", n, flush=True)
    while True:
        n += 1
        # Seven rows, the state and a setting in one transaction; a second one right after.
        store.save([row(d, n) for d in DTCS], {"n": n})
        store.set_setting("n", n)
    """
)

CHILD_MANAGER = textwrap.dedent(
    """
    import sys
    from diagd.dtc.manager import DtcManager
    from diagd.schema import FAULTS, Verdict
    from diagd.dtc.store import DtcStore
    mgr = DtcManager(DtcStore(sys.argv[1]))
    mgr.start_operation_cycle()
    print("ready", mgr.operation_cycle, flush=True)
    i = 0
    while True:
        kind = FAULTS[(i // 60) % len(FAULTS)]
        fault = kind if (i // 30) % 2 else "none"
        mgr.update(Verdict(i, i * 0.02, (0.1, 0.2, 0.3), 0.4, fault != "none", fault, 0.7))
        i += 1
        if i % 400 == 0:
            mgr.start_operation_cycle()
        if i % 700 == 0:
            mgr.clear()
    """
)


def _kill_at_random(
    script: str, path: Path, rounds: int, seed: int, sync: str = "NORMAL"
) -> list[str]:
    """Run the child ``rounds`` times, SIGKILL it at a random moment, return its ready lines."""
    rnd = random.Random(seed)
    here = str(Path(__file__).resolve().parent)
    lines = []
    for _ in range(rounds):
        proc = subprocess.Popen(
            [sys.executable, "-c", script, str(path), here, sync],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            line = proc.stdout.readline()
            assert line.startswith("ready"), proc.stderr.read()
            lines.append(line)
            time.sleep(rnd.uniform(0.03, 0.2))
            assert proc.poll() is None, proc.stderr.read()  # still hammering when killed
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            proc.stdout.close()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
    return lines


@pytest.mark.parametrize("sync", ["NORMAL", "FULL"])
def test_sigkill_mid_write_leaves_committed_or_nothing(tmp_path: Path, sync: str):
    path = tmp_path / "dtc.sqlite3"
    DtcStore(path).close()
    last = 0
    for k in range(3):
        _kill_at_random(CHILD, path, 1, seed=k, sync=sync)
        with DtcStore(path) as s:  # opens: WAL replayed or its torn tail discarded
            assert s.integrity_check() == "ok"
            rows = s.load_dtcs()
            n = s.load_state()["n"]
            assert s.load_problems == []
            # The last committed save, all seven rows of it, exactly as written.
            assert rows == {d: row(d, n) for d in DTCS}
            # The setting is the next transaction: either committed too or not yet.
            assert s.get_setting("n") in (n - 1, n)
            assert n > last  # the child made progress each round
            last = n


def test_sigkill_of_a_diagnosing_manager_keeps_consistent_records(tmp_path: Path):
    path = tmp_path / "dtc.sqlite3"
    lines = _kill_at_random(CHILD_MANAGER, path, 3, seed=42)
    cycles = [int(line.split()[1]) for line in lines]
    assert cycles == sorted(cycles) and len(set(cycles)) == 3  # the cycle counter persisted
    with DtcStore(path) as s:
        assert s.integrity_check() == "ok"
        mgr = DtcManager(s)
        assert mgr.load_problems == []
        assert mgr.operation_cycle >= cycles[-1]
        for r in mgr.records():
            # Every record is a state the state machine can reach (see test_dtc invariants).
            st = r.status
            if st & 0x80:
                assert st & 0x09 == 0x09
            if st & 0x0F:
                assert st & 0x20
            assert r.occurrence >= (1 if st & 0x20 else 0)
            assert (r.snapshot is None) == (r.occurrence == 0)
