"""Several logs, concatenated logs, time stamps that restart or overlap: each file and each
backward jump is a new operation cycle, and bulk and frame-by-frame replay agree on all of it."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diagd.runtime.bulk_replay import replay_batch, segment_starts
from diagd.runtime.replay import replay
from tests.runtime.test_replay import FAULT_CODES, _run
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cycles")
    healthy, paper = d / "healthy.log", d / "run.log"
    record(load_scenario("healthy"), healthy, d / "healthy.csv")
    record(load_scenario("paper"), paper, d / "truth.csv")  # same start time as healthy
    cat = d / "cat.log"
    cat.write_text(healthy.read_text() + paper.read_text())
    # The second recording starts 30 s into the first: overlapping times in two files.
    shifted = d / "overlap.log"
    lines = []
    for line in paper.read_text().splitlines():
        ts, rest = line.split(" ", 1)
        lines.append(f"({float(ts[1:-1]) + 30.0:.6f}) {rest}")
    shifted.write_text("\n".join(lines) + "\n")
    return {"healthy": healthy, "paper": paper, "cat": cat, "overlap": shifted, "dir": d}


def _cli(*args):
    return subprocess.run(
        [BIN / "diagd", "replay", *map(str, args), "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def _confirmed(out):
    return {d["code"] for d in out["dtcs"] if d["status"] & 0x08}


@pytest.mark.parametrize("mode", ["bulk", "stream"])
def test_two_logs_with_the_same_times_find_all_five_faults(logs, mode, tmp_path):
    trace = tmp_path / "t.csv"
    extra = ["--stream"] if mode == "stream" else []
    r = _cli(logs["healthy"], logs["paper"], "--trace", trace, *extra)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert _confirmed(out) == FAULT_CODES
    assert out["cycles"] == 2
    assert "new operation cycle" in r.stderr and str(logs["paper"]) in r.stderr
    rows = list(csv.DictReader(trace.open()))
    assert len(rows) == 12000
    second = rows[6000:]
    # Never a silent zero: the second run's residuals are live, its elapsed time restarts.
    assert sum(float(x["res_combined"]) != 0.0 for x in second) > 5000
    assert float(second[0]["elapsed_s"]) == pytest.approx(0.0, abs=0.05)
    assert float(rows[5999]["elapsed_s"]) > 100


def test_concatenated_log_is_two_cycles_in_bulk_and_stream(logs):
    bulk, stream = _cli(logs["cat"]), _cli(logs["cat"], "--stream")
    for r in (bulk, stream):
        assert r.returncode == 0, r.stderr
        assert "time stamps went back" in r.stderr
    a, b = json.loads(bulk.stdout), json.loads(stream.stdout)
    assert _confirmed(a) == _confirmed(b) == FAULT_CODES
    assert a["cycles"] == b["cycles"] == 2
    assert a["samples"] == b["samples"] == 12000


@pytest.mark.parametrize(
    "order",
    [
        ("paper", "healthy"),
        ("healthy", "paper"),
        ("cat",),
        ("healthy", "overlap"),
        ("overlap", "healthy"),
    ],
)
def test_bulk_equals_streaming_across_cycles(logs, order, tmp_path):
    files = [logs[k] for k in order]
    s1, r1, e1, t1 = _run(replay, files, tmp_path, "stream")
    s2, r2, e2, t2 = _run(replay_batch, files, tmp_path, "bulk")
    assert s1.frames == s2.frames and s1.samples == s2.samples
    assert len(s1.cycles) == len(s2.cycles) == (len(files) if order != ("cat",) else 2) - 1
    assert r1 == r2  # every DTC: status, occurrence, FDC, freeze frame
    assert t1 == t2  # every trace row
    key = lambda e: (e["event"], e["time_s"], e.get("elapsed_s"), e.get("code"))  # noqa: E731
    assert [key(e) for e in e1 if e["event"] != "bad_frames"] == [
        key(e) for e in e2 if e["event"] != "bad_frames"
    ]
    assert {e["event"] for e in e1} >= {"operation_cycle", "dtc_status"}
    assert {c for c, *_ in r1 if c in FAULT_CODES} == FAULT_CODES


def test_small_backward_steps_are_reordered_frames_not_a_new_cycle():
    t = np.array([0.0, 0.02, 0.01, 0.04, 0.05, 0.3, 0.06, 10.0, 2.0, 2.02])
    assert segment_starts(t) == [0, 8]
