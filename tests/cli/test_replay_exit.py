"""`diagd replay` as a program ends at once after its work (``diagd.cli._exit_at_once``, no
interpreter teardown): its exit status, standard output and files are complete all the same."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    record = pytest.importorskip("virtual_ecu.record").record
    load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario
    path = tmp_path_factory.mktemp("exit") / "run.log"
    record(dataclasses.replace(load_scenario("paper"), samples=400, faults=()), path)
    return path


def _replay(*args):
    return subprocess.run(
        [BIN / "diagd", "replay", *map(str, args)], capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize("mode", [[], ["--stream"]])
def test_outputs_and_files_complete(log, tmp_path, mode):
    trace, events, store = tmp_path / "t.csv", tmp_path / "e.jsonl", tmp_path / "dtc.sqlite3"
    r = _replay(log, *mode, "--json", "--trace", trace, "--events", events, "--store", store)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)  # stdout flushed before the process ended
    assert summary["samples"] == 400
    assert len(trace.read_text().splitlines()) == 1 + 400
    assert all(json.loads(line) for line in events.read_text().splitlines())
    # the store closed by replay: no journal (-wal, -shm) left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dtc.sqlite3", "e.jsonl", "t.csv"]
    db = sqlite3.connect(store)
    try:
        assert db.execute("select count(*) from dtc").fetchone()[0] > 0
    finally:
        db.close()


def test_exit_status_of_an_error(tmp_path):
    bad = tmp_path / "truth.csv"
    bad.write_text("sample,fault\n0,none\n")
    r = _replay(bad)
    assert r.returncode == 2
    assert r.stderr.startswith("diagd: error:")


def test_in_process_main_returns(log, tmp_path):
    """Called with its arguments (tests, benches), main returns the status instead."""
    from diagd.cli import main

    assert main(["replay", str(log), "-q", "--trace", str(tmp_path / "t.csv")]) == 0
