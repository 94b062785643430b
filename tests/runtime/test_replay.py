"""`diagd replay`: bulk and streaming give the same diagnosis; bad lines; the trace contract."""

from __future__ import annotations

import csv
import json
import random
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest

from diagd.can.decoder import FrameDecoder
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.runtime.bulk_replay import replay_batch
from diagd.runtime.events import EventLog
from diagd.runtime.replay import replay
from diagd.runtime.session import DiagSession
from diagd.runtime.trace import TraceWriter
from diagd.schema import TRACE_COLUMNS, TRACE_HEADER
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent
FAULT_CODES = {"P0336", "P0106", "P0111", "P2279", "P026C"}


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    log, truth = d / "paper.log", d / "truth.csv"
    record(load_scenario("paper"), log, truth)
    return log


@pytest.fixture(scope="module")
def damaged_log(paper_log, tmp_path_factory):
    """The paper log with silences, corrupted and short frames, garbage, unknown IDs."""
    rng = random.Random(3)
    out, shift = [], 0.0
    for i, line in enumerate(paper_log.read_text().splitlines()):
        ts, ch, fr = line.split()
        t = float(ts[1:-1]) + shift
        if i == 4000:
            shift += 1.7  # a silence: U0100, then the model restarts
        if 7000 <= i < 7600:
            continue  # 6 s of frames missing
        fid, data = fr.split("#")
        if rng.random() < 0.02:
            data = data[:-2] + ("00" if data[-2:] != "00" else "11")  # CRC no longer matches
        if rng.random() < 0.005:
            data = data[:10]  # 5 bytes
        if 9000 <= i < 9600:  # a flood of random ECM_AirPath payloads
            junk = "".join(rng.choice("0123456789ABCDEF") for _ in range(16))
            out.append(f"({t + 0.0001:.6f}) {ch} 100#{junk}")
        if rng.random() < 0.003:
            out.append("garbage line here")
        if rng.random() < 0.002:
            out.append(f"({t:.6f}) {ch} 3A5#0102")
        out.append(f"({t:.6f}) {ch} {fid}#{data}")
    p = tmp_path_factory.mktemp("damaged") / "damaged.log"
    p.write_text("\n".join(out) + "\n")
    return p


def _rounded(snap):
    """Bulk and streaming model runs agree to round-off (~1e-15), not bit for bit."""
    if snap is None:
        return None
    return {k: float(f"{v:.9g}") if isinstance(v, float) else v for k, v in snap.items()}


def _run(fn, log, tmp_path, tag):
    d = Diagnoser.from_file()
    ev = tmp_path / f"{tag}.jsonl"
    events = EventLog(ev)
    s = DiagSession(decoder=FrameDecoder(), diagnoser=d, dtc=DtcManager(), events=events)
    s.dtc.start_operation_cycle(0.0)
    tw = TraceWriter(tmp_path / f"{tag}.csv")
    summary = fn(log if isinstance(log, list) else [log], s, trace=tw)
    tw.close()
    events.close()
    recs = [(r.code, r.status, r.occurrence, r.fdc, _rounded(r.snapshot)) for r in s.dtc.records()]
    evs = [json.loads(x) for x in ev.read_text().splitlines()]
    return summary, recs, evs, (tmp_path / f"{tag}.csv").read_text()


@pytest.mark.parametrize("which", ["paper", "damaged"])
def test_bulk_replay_equals_streaming(which, paper_log, damaged_log, tmp_path):
    log = paper_log if which == "paper" else damaged_log
    s1, r1, e1, t1 = _run(replay, log, tmp_path, "stream")
    s2, r2, e2, t2 = _run(replay_batch, log, tmp_path, "bulk")
    assert s1.frames == s2.frames and s1.samples == s2.samples and s1.bad_lines == s2.bad_lines
    assert r1 == r2  # every DTC: status, occurrence, FDC, freeze frame
    assert t1 == t2  # every trace row
    # The same events at the same times (bad-frame summaries may differ by an unpaired frame).
    key = lambda e: (e["event"], e["time_s"], e.get("code"), tuple(e.get("what", ())))  # noqa: E731
    assert [key(e) for e in e1 if e["event"] != "bad_frames"] == [
        key(e) for e in e2 if e["event"] != "bad_frames"
    ]
    if which == "paper":  # a regular stream: every engine test result taken
        assert "engine_tests_held" not in {e["event"] for e in e1}
    if which == "damaged":
        kinds = {e["event"] for e in e1}
        assert {"communication_lost", "communication_restored", "bad_frames", "bad_lines"} <= kinds
        assert s1.decoder["rejected"] > 0


def test_replay_cli_paper_sets_the_five_dtcs_and_writes_the_trace(paper_log, tmp_path):
    trace = tmp_path / "trace.csv"
    r = subprocess.run(
        [BIN / "diagd", "replay", paper_log, "--trace", trace, "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    confirmed = {d["code"] for d in out["dtcs"] if d["status"] & 0x08}
    assert confirmed == FAULT_CODES
    rows = list(csv.reader(trace.open()))
    # The contract's nine columns first, in order; the later ones after them.
    assert tuple(rows[0][: len(TRACE_COLUMNS)]) == TRACE_COLUMNS
    assert tuple(rows[0]) == TRACE_HEADER
    assert len(rows) == 6001 and rows[1][0] == "0" and rows[-1][0] == "5999"
    assert {row[7] for row in rows[1:]} <= {"none", *(k for k in (
        "speed_sensor", "map_sensor", "mat_sensor", "injector", "air_leak"))}  # fmt: skip


def test_replay_reports_bad_lines_with_file_and_line_and_strict_stops(damaged_log, tmp_path):
    r = subprocess.run(
        [BIN / "diagd", "replay", damaged_log], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert f"{damaged_log}:" in r.stdout and "bad lines" in r.stdout
    r = subprocess.run(
        [BIN / "diagd", "replay", damaged_log, "--strict"], capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    first_bad = next(
        i for i, x in enumerate(damaged_log.read_text().splitlines(), 1) if x.startswith("garbage")
    )
    assert f"{damaged_log}:{first_bad}:" in r.stderr
    assert "Traceback" not in r.stderr


def test_replay_from_stdin_streams(paper_log):
    with paper_log.open() as fin:
        r = subprocess.run(
            [BIN / "diagd", "replay", "-", "--json"], stdin=fin, capture_output=True, text=True,
            timeout=120,
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["samples"] == 6000


def test_unknown_format_and_missing_file_are_one_line(tmp_path):
    bad = tmp_path / "x.weird"
    bad.write_text("hello\n")
    for path in (bad, tmp_path / "missing.log"):
        r = subprocess.run([BIN / "diagd", "replay", path], capture_output=True, text=True)
        assert r.returncode == 2
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert str(path.name) in r.stderr


@pytest.fixture(scope="module")
def counter_faults_log(tmp_path_factory):
    """A healthy log with every alive-counter fault the gap rules and the session's watches
    judge: glitches on time, reordered samples, ECU restarts (on time; after a silence), lost
    samples, and a second ECU from 60 s to 75 s, its counter one ahead (the sequences merge)."""
    from tests.faults import logtools as lt

    d = tmp_path_factory.mktemp("counter_faults")
    smp = [list(p) for p in lt.samples(lt.read(lt.recorded(d / "a.log", seed=5)))]
    other = lt.read(lt.recorded(d / "b.log", seed=6))
    for k in (700, 1500):
        smp[k] = [lt.with_counter(f, lt.counter(f) + 5) for f in smp[k]]
    smp[1100], smp[1101] = smp[1101], smp[1100]
    for k in range(2003, len(smp)):
        smp[k] = [lt.with_counter(f, k - 2003) for f in smp[k]]
    for k in range(4515, len(smp)):
        smp[k] = [lt.with_counter(f, k - 4515) for f in smp[k]]
    kept = [p for k, p in enumerate(smp) if not (4505 <= k < 4515 or k % 97 == 0)]
    joined = [
        lt.shifted(lt.with_counter(f, lt.counter(f) + 1), 0.007)
        for f in other
        if 60.0 <= f[0] - 1.7e9 < 75.0
    ]
    return lt.write(d / "faults.log", lt.interleaved([f for p in kept for f in p], joined))


def test_counter_faults_stream_bulk_rounds_and_compiled_agree(
    counter_faults_log, tmp_path, monkeypatch
):
    """Streaming, bulk in one round, bulk in rounds of 333 frames, and bulk with the compiled
    kernels: the same DTCs, events and trace (the per-sample watch and the gap rules carried
    across rounds, the model restarted at the same samples)."""
    log = counter_faults_log
    s1, r1, e1, t1 = _run(replay, log, tmp_path, "stream")
    runs = [_run(replay_batch, log, tmp_path, "bulk")]
    runs.append(_run(partial(replay_batch, chunk_frames=333), log, tmp_path, "rounds"))
    load = Diagnoser.from_file

    def compiled():
        d = load()
        assert d.use_compiled(True)
        return d

    monkeypatch.setattr(Diagnoser, "from_file", compiled)
    runs.append(_run(replay_batch, log, tmp_path, "compiled"))
    key = lambda e: (e["event"], e["time_s"], e.get("code"), tuple(e.get("what", ())))  # noqa: E731
    for s2, r2, e2, t2 in runs:
        assert s1.samples == s2.samples
        assert r1 == r2
        assert t1 == t2
        assert [key(e) for e in e1 if e["event"] != "bad_frames"] == [
            key(e) for e in e2 if e["event"] != "bad_frames"
        ]
    kinds = [e["event"] for e in e1]
    assert {"second_sender", "second_sender_gone", "engine_tests_held"} <= set(kinds)
    assert {code for code, status, *_ in r1 if status & 0x0C} == {"U0401"}
