"""Bulk replay in rounds (bounded memory) and with the compiled kernels, against bulk replay
in one round and frame-by-frame replay (the reference).

Rounds of a few hundred to a few thousand frames put round boundaries between the two frames
of a sample, inside silences and gaps, inside fault windows, at backward time jumps; the DTCs
(status, occurrence, FDC, freeze frames), the events and the trace text must be those of one
round, and the DTCs and events those of streaming.

Bulk replay runs the model compiled on long logs (``kernels.BATCH_MIN_SAMPLES``); forced on
for the paper log, the DTCs, events and trace must be those of streaming, which steps on the
numpy path: the trace compared value by value to 1e-9 (the two paths agree to round-off; a
value printed with 6 significant digits can differ in its last digit where it lies within
round-off of a rounding boundary), exactly for everything that is not a residual.
"""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from diagd.can.decoder import FrameDecoder
from diagd.diagnosis import kernels
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.runtime.bulk_replay import replay_batch
from diagd.runtime.events import EventLog
from diagd.runtime.replay import replay
from diagd.runtime.session import DiagSession
from diagd.runtime.trace import TraceWriter

pytest.importorskip("numba")
record = pytest.importorskip("virtual_ecu.record").record
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("chunks") / "paper.log"
    record(load_scenario("paper"), log)
    return log


def _run(fn, log, tmp_path, tag, compiled, **kw):
    d = Diagnoser.from_file()
    d.use_compiled(compiled)
    ev = tmp_path / f"{tag}.jsonl"
    events = EventLog(ev)
    s = DiagSession(decoder=FrameDecoder(), diagnoser=d, dtc=DtcManager(), events=events)
    s.dtc.start_operation_cycle(0.0)
    tw = TraceWriter(tmp_path / f"{tag}.csv", spans=d.model.scaling_.y_span)
    fn(log if isinstance(log, list) else [log], s, trace=tw, **kw)
    tw.close()
    events.close()
    recs = [
        (r.code, r.status, r.occurrence, r.fdc,
         None if r.snapshot is None else {k: round(v, 6) if isinstance(v, float) else v
                                          for k, v in r.snapshot.items()})
        for r in s.dtc.records()
    ]  # fmt: skip
    evs = [json.loads(x) for x in ev.read_text().splitlines()]
    return recs, evs, (tmp_path / f"{tag}.csv").read_text()


def test_compiled_bulk_replay_equals_streaming(paper_log, tmp_path):
    if kernels.disabled() or kernels.load() is None:
        pytest.skip("compiled kernels unavailable")
    r1, e1, t1 = _run(replay, paper_log, tmp_path, "stream", None)
    r2, e2, t2 = _run(replay_batch, paper_log, tmp_path, "bulk", True)
    assert r1 == r2
    assert len([r for r in r1 if r[1] & 0x08]) == 5  # the paper's five faults, confirmed
    key = lambda e: (e["event"], e["time_s"], e.get("code"), tuple(e.get("what", ())))  # noqa: E731
    assert [key(e) for e in e1 if e["event"] != "bad_frames"] == [
        key(e) for e in e2 if e["event"] != "bad_frames"
    ]
    a = list(csv.reader(io.StringIO(t1)))
    b = list(csv.reader(io.StringIO(t2)))
    assert a[0] == b[0] and len(a) == len(b) == 6001
    exact = [0, 1, 6, 7, 8, 9]  # sample, time, detected, fault, confidence (4 decimals), elapsed
    assert [[r[i] for i in exact] for r in a] == [[r[i] for i in exact] for r in b]
    num = [2, 3, 4, 5, 10, 11, 12]
    x = np.array([[float(r[i]) for i in num] for r in a[1:]])
    y = np.array([[float(r[i]) for i in num] for r in b[1:]])
    np.testing.assert_allclose(x, y, rtol=2e-6, atol=1e-9)  # 6 significant digits


@pytest.fixture(scope="module")
def damaged_log(paper_log, tmp_path_factory):
    """The paper log with two silences (U0100, model restarts), 6 s of frames missing,
    corrupted and short frames, a flood of random ECM_AirPath payloads, garbage lines."""
    import random

    rng = random.Random(5)
    out, shift = [], 0.0
    for i, line in enumerate(paper_log.read_text().splitlines()):
        ts, ch, fr = line.split()
        t = float(ts[1:-1]) + shift
        if i in (4000, 6301):
            shift += 1.7
        if 7000 <= i < 7600:
            continue
        fid, data = fr.split("#")
        if rng.random() < 0.02:
            data = data[:-2] + ("00" if data[-2:] != "00" else "11")
        if rng.random() < 0.005:
            data = data[:10]
        if 9000 <= i < 9300:
            junk = "".join(rng.choice("0123456789ABCDEF") for _ in range(16))
            out.append(f"({t + 0.0001:.6f}) {ch} 100#{junk}")
        if rng.random() < 0.003:
            out.append("garbage line here")
        out.append(f"({t:.6f}) {ch} {fid}#{data}")
    p = tmp_path_factory.mktemp("damaged") / "damaged.log"
    p.write_text("\n".join(out) + "\n")
    return p


@pytest.fixture(scope="module")
def two_drives(paper_log, tmp_path_factory):
    """Two recordings in one file (time stamps go back: a new cycle inside a round)."""
    text = paper_log.read_text()
    p = tmp_path_factory.mktemp("two") / "two.log"
    p.write_text(text + text)
    return p


def _round(v):
    if isinstance(v, float):
        return float(f"{v:.12g}")
    return [_round(x) for x in v] if isinstance(v, list) else v


def _rounded(events):
    """Events with their floats (in lists too) to 12 digits: a confidence is a classifier
    output and a residual a model output, which BLAS sums in an order that depends on the
    batch's length (1e-16 apart)."""
    return [{k: _round(v) for k, v in e.items()} for e in events]


def _rounds_seen(monkeypatch):
    """Record each round's frames (first and last time, first ID) as the replay feeds them."""
    from diagd.runtime import bulk_replay

    seen: list[tuple[float, float, int]] = []
    feed = bulk_replay._Segment.feed

    def spy(self, frames):
        seen.append((float(frames.time_s[0]), float(frames.time_s[-1]), int(frames.frame_id[0])))
        return feed(self, frames)

    monkeypatch.setattr(bulk_replay._Segment, "feed", spy)
    return seen


@pytest.mark.parametrize("which", ["paper", "damaged", "two"])
@pytest.mark.parametrize("chunk", [61, 1000, 4001])
def test_rounds_give_the_result_of_one_round(which, chunk, paper_log, damaged_log, two_drives,
                                             tmp_path, monkeypatch):  # fmt: skip
    log = {"paper": paper_log, "damaged": damaged_log, "two": two_drives}[which]
    r1, e1, t1 = _run(replay_batch, log, tmp_path, "one", False)
    seen = _rounds_seen(monkeypatch)
    r2, e2, t2 = _run(replay_batch, log, tmp_path, "rounds", False, chunk_frames=chunk)
    assert len(seen) >= 3
    assert r1 == r2  # every DTC: status, occurrence, FDC, freeze frame
    assert _rounded(e1) == _rounded(e2)  # every event, bad-frame summaries included
    assert t1 == t2  # every trace row, byte for byte
    if which == "paper" and chunk % 2:  # rounds began mid-pair, inside a fault window (60-66 s)
        assert any(fid == 0x101 for _, _, fid in seen)
        t0 = seen[0][0]
        assert chunk > 100 or any(60.0 < a - t0 < 66.0 for a, _, _ in seen[1:])
    if which == "damaged" and chunk == 1000:  # ... and at a silence, at the missing stretch
        gaps = [b0 - a1 for (_, a1, _), (b0, _, _) in zip(seen[:-1], seen[1:], strict=True)]
        assert max(gaps) > 1.0


def test_rounds_equal_streaming(damaged_log, tmp_path):
    r1, e1, _ = _run(replay, damaged_log, tmp_path, "stream", False)
    r2, e2, _ = _run(replay_batch, damaged_log, tmp_path, "rounds", False, chunk_frames=333)
    assert r1 == r2
    key = lambda e: (e["event"], e["time_s"], e.get("code"), tuple(e.get("what", ())))  # noqa: E731
    assert [key(e) for e in e1 if e["event"] != "bad_frames"] == [
        key(e) for e in e2 if e["event"] != "bad_frames"
    ]
    kinds = {e["event"] for e in e1}
    assert {"communication_lost", "communication_restored", "bad_frames", "bad_lines"} <= kinds
