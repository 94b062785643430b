"""The DTC store that cannot be written: loud at start, loud later, nothing lost; and schema
upgrades that keep every DTC. Real mounts (tmpfs, read-only remount) where this runs as root."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from diagd.can.decoder import FrameDecoder
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.dtc.store import SCHEMA_VERSION, DtcStore, StoreError
from diagd.runtime.bulk_replay import replay_batch
from diagd.runtime.events import EventLog
from diagd.runtime.session import DiagSession
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent
FIVE = {"P0336", "P0106", "P0111", "P026C", "P2279"}


def _mount(path: Path, *opts: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(opts), "tmpfs", str(path)],
                       capture_output=True)  # fmt: skip
    return r.returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="mounts need root")


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("store") / "paper.log"
    record(load_scenario("paper"), p)
    return p


@needs_root
def test_a_store_on_a_read_only_mount_is_an_error_at_start(tmp_path, paper_log):
    mnt = tmp_path / "ro"
    if not _mount(mnt, "size=4m"):
        pytest.skip("cannot mount tmpfs here")
    try:
        DtcStore(mnt / "dtc.sqlite3").close()
        assert subprocess.run(["mount", "-o", "remount,ro", str(mnt)]).returncode == 0
        r = subprocess.run(
            [BIN / "diagd", "replay", paper_log, "--store", mnt / "dtc.sqlite3"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 2, r.stdout + r.stderr
        assert r.stderr.startswith("diagd: error: DTC store") and r.stderr.count("\n") == 1
        assert "DTCs:" not in r.stdout  # nothing diagnosed into a store that cannot keep it
    finally:
        _umount(mnt)


@needs_root
def test_a_disk_that_fills_up_later_is_loud_and_loses_nothing(tmp_path, paper_log):
    mnt = tmp_path / "small"
    if not _mount(mnt, "size=1m"):
        pytest.skip("cannot mount tmpfs here")
    try:
        store = DtcStore(mnt / "dtc.sqlite3")
        mgr = DtcManager(store=store)
        filler = mnt / "filler"
        with filler.open("wb", buffering=0) as fh:  # the disk is full from here on
            try:
                while True:
                    fh.write(b"\0" * 4096)
            except OSError:
                pass
        events = EventLog()
        seen = []
        events.subscribe(seen.append)
        s = DiagSession(decoder=FrameDecoder(), diagnoser=Diagnoser.from_file(), dtc=mgr,
                        events=events)  # fmt: skip
        mgr.start_operation_cycle(0.0)
        replay_batch([paper_log], s)
        failed = [e for e in seen if e["event"] == "store_write_failed"]
        assert failed and "save failed" in failed[0]["error"]
        assert mgr.flush() is False  # still unsaved, still in memory
        assert {r.code for r in mgr.records() if r.status & 0x08} >= FIVE
        filler.unlink()  # space again: the retry writes everything
        assert mgr.flush() is True
        store.close()
        again = DtcManager(store=DtcStore(mnt / "dtc.sqlite3"))
        assert {r.code for r in again.records() if r.status & 0x08} >= FIVE
    finally:
        _umount(mnt)


def test_an_older_store_is_upgraded_with_every_dtc_kept(tmp_path, paper_log):
    path = tmp_path / "old.sqlite3"
    r = subprocess.run([BIN / "diagd", "replay", paper_log, "--store", path],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    con = sqlite3.connect(path)  # make it a version-1 file, as diagd 0.1 wrote it
    con.execute("DROP TABLE IF EXISTS security_access")
    con.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    store = DtcStore(path)
    assert store.migrated_from == 1
    assert len(store.load_dtcs()) >= 5  # every DTC row the old file held
    assert store.load_security_state() == (0, None)
    store.close()
    con = sqlite3.connect(path)
    assert con.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == str(
        SCHEMA_VERSION
    )


def test_a_store_of_a_newer_diagd_is_refused(tmp_path):
    path = tmp_path / "new.sqlite3"
    DtcStore(path).close()
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="newer diagd"):
        DtcStore(path)
