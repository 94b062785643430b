"""The daemon on python-can's virtual bus: the paper scenario end to end, and bad input.

Real parts throughout: the virtual ECU's frames, python-can virtual buses (several bus objects on
one channel), cantools decoding of diagd's own DIAG_DTC frames, a real SQLite DTC store.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import threading
import time

import can
import pytest

from diagd.can.dbc import AIRPATH_ID, DTC_ID, RESIDUALS_ID, STATUS_ID, load_database
from diagd.can.decoder import FrameDecoder
from diagd.can.txframes import TxEncoder
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.dtc.store import DtcStore
from diagd.runtime.daemon import Daemon
from diagd.runtime.events import EventLog
from diagd.runtime.session import DiagSession
from virtual_ecu.broadcast import broadcast
from virtual_ecu.frames import messages
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

FAULT_CODES = {"P0336", "P0106", "P0111", "P2279", "P026C"}
OWN = frozenset({DTC_ID, RESIDUALS_ID, STATUS_ID, 0x7E9})
_channels = itertools.count()


@pytest.fixture(scope="module")
def diagnoser():
    return Diagnoser.from_file()


@pytest.fixture(scope="module")
def healthy_frames():
    """A short fault-free run's frames, stamped from t=1000 s."""
    sc = load_scenario("healthy")
    sc = sc.with_seed(sc.seed + 1000)
    res = simulate(dataclasses.replace(sc, samples=1500))
    return list(messages(res, start_time=1000.0))


def make_session(diagnoser, tmp_path, **kw):
    db = load_database()
    store = DtcStore(tmp_path / "dtc.sqlite3")
    diagnoser.reset()
    events = EventLog(tmp_path / "events.jsonl")
    s = DiagSession(
        decoder=FrameDecoder(db),
        diagnoser=diagnoser,
        dtc=DtcManager(store=store),
        events=events,
        **kw,
    )
    s.dtc.start_operation_cycle(0.0)
    return s, store, events


def set_codes(session):
    return {r.code for r in session.dtc.records() if r.status & 0x0C}


@pytest.mark.slow
def test_paper_scenario_live_sets_exactly_the_five_dtcs(diagnoser, tmp_path):
    channel = f"test-daemon-{next(_channels)}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    session, store, events = make_session(
        diagnoser, tmp_path, tx=TxEncoder(load_database()), send=daemon_bus.send, clock=time.time
    )
    daemon = Daemon(daemon_bus, session, own_ids=OWN)
    sc = load_scenario("paper")
    t = threading.Thread(target=broadcast, args=(ecu_bus, sc), kwargs={"speed": None})
    try:
        t.start()
        daemon.run(until=lambda: session.stats.frames_seen >= 2 * sc.samples, duration_s=120)
        t.join()
    finally:
        daemon.stop()
        ecu_bus.shutdown()
        daemon_bus.shutdown()
    # Every frame is accounted for. The in-process sender shares the GIL with the daemon and
    # the test run's garbage collector, and the virtual bus stamps frames at send: a pause of
    # over 0.1 s between a pair's two sends (seen on CI, once in 6000) splits the pair, which
    # the decoder must count as unpaired (both frames), not lose or mis-pair.
    dec = session.decoder.stats
    unpaired = dec.rejected_by_reason["unpaired"]
    assert session.stats.frames_seen == 2 * sc.samples
    assert dec.accepted + unpaired == 2 * sc.samples, dec
    assert session.stats.samples == sc.samples - unpaired // 2
    assert unpaired <= 2 * 3, dec  # a split pair is rare; many would mean a pairing bug
    records = {r.code: r for r in session.dtc.records()}
    confirmed = {c for c, r in records.items() if r.confirmed}
    assert confirmed == FAULT_CODES
    assert all(not (r.status & 0x04) for c, r in records.items() if c not in FAULT_CODES)
    # A third bus object decodes them from DIAG_DTC frames.
    db = load_database()
    seen = {}
    while (m := tester.recv(0.0)) is not None:
        if m.arbitration_id == DTC_ID:
            d = db.decode_message(DTC_ID, m.data)
            seen[d["DTC"]] = d
    tester.shutdown()
    from diagd.dtc.table import decode_dtc

    codes_on_bus = {decode_dtc(dtc)[0] for dtc, d in seen.items() if d["DTCStatus"] & 0x08}
    assert codes_on_bus == FAULT_CODES
    store.close()


def _feed(session, frames):
    for m in frames:
        session.on_frame(m)
    session.tick(frames[-1].timestamp)


def test_healthy_run_sets_no_dtc(diagnoser, tmp_path, healthy_frames):
    session, store, _ = make_session(diagnoser, tmp_path)
    _feed(session, healthy_frames)
    assert session.stats.samples == 1500
    assert set_codes(session) == set()
    store.close()


def _corrupt(frames, every, fn):
    out = []
    for i, m in enumerate(frames):
        if i % every == 7:
            m = fn(m)
            if m is None:
                continue
        out.append(m)
    return out


def _copy(m, **kw):
    return can.Message(
        timestamp=kw.get("timestamp", m.timestamp),
        arbitration_id=kw.get("arbitration_id", m.arbitration_id),
        is_extended_id=False,
        data=kw.get("data", m.data),
    )


def _flip_crc(m):
    d = bytearray(m.data)
    d[4] ^= 0x10
    return _copy(m, data=bytes(d))


def _short(m):
    return _copy(m, data=bytes(m.data[:6]))


def _out_of_range(m):
    if m.arbitration_id != AIRPATH_ID:
        return m
    # 0xFFFF raw speed = 16383 rpm: encodable, CRC-correct, physically implausible
    d = bytearray(m.data)
    d[6] = d[7] = 0xFF
    from diagd.can.dbc import e2e_profiles

    return _copy(m, data=e2e_profiles(load_database())[AIRPATH_ID].protect(d, d[1] & 0xF))


def _unknown_id(m):
    return _copy(m, arbitration_id=0x3A5)


def _drop(m):
    return None  # missing frames: alive-counter jumps and unpaired frames


@pytest.mark.parametrize(
    "name,fn,reason",
    [
        ("crc", _flip_crc, "crc"),
        ("length", _short, "length"),
        ("range", _out_of_range, "range"),
        ("counter", _drop, "counter_jump"),
    ],
)
def test_bad_frames_are_rejected_and_never_set_a_fault_dtc(
    diagnoser, tmp_path, healthy_frames, name, fn, reason
):
    frames = _corrupt(healthy_frames, 53, fn)
    session, store, events = make_session(diagnoser, tmp_path)
    _feed(session, frames)
    st = session.decoder.stats
    assert st.rejected_by_reason[reason] > 0
    assert session.stats.samples > 1300  # the good samples still came through
    assert not (set_codes(session) & FAULT_CODES)
    events.close()
    assert '"bad_frames"' in (tmp_path / "events.jsonl").read_text()
    store.close()


def test_unknown_ids_are_ignored_not_rejected(diagnoser, tmp_path, healthy_frames):
    frames = []
    for m in healthy_frames:
        frames.append(m)
        frames.append(_unknown_id(m))
    session, store, _ = make_session(diagnoser, tmp_path)
    _feed(session, frames)
    st = session.decoder.stats
    assert st.ignored == len(healthy_frames) and st.rejected == 0
    assert session.stats.samples == 1500 and set_codes(session) == set()
    store.close()


def test_flood_of_invalid_frames_sets_u0401_only(diagnoser, tmp_path, healthy_frames):
    frames = []
    for m in healthy_frames:
        frames.append(m)
        for _ in range(3):  # three garbage frames with our IDs per good frame
            frames.append(_flip_crc(_copy(m, timestamp=m.timestamp + 1e-4)))
    session, store, _ = make_session(diagnoser, tmp_path)
    _feed(session, frames)
    assert session.stats.samples == 1500
    codes = set_codes(session)
    assert "U0401" in codes and not (codes & FAULT_CODES)
    store.close()


def test_silence_sets_u0100_then_recovers(diagnoser, tmp_path, healthy_frames):
    gap = 2.0
    first, second = healthy_frames[:1000], healthy_frames[1000:]
    shifted = [_copy(m, timestamp=m.timestamp + gap) for m in second]
    session, store, events = make_session(diagnoser, tmp_path)
    _feed(session, first + shifted)
    rec = session.dtc.record("U0100")
    assert rec.status & 0x08  # confirmed: it happened
    assert not rec.status & 0x01  # and healed: frames came back
    assert not (set_codes(session) & FAULT_CODES)
    events.close()
    text = (tmp_path / "events.jsonl").read_text()
    assert "communication_lost" in text and "communication_restored" in text
    store.close()


def test_bus_errors_and_reconnect_keep_the_daemon_running(diagnoser, tmp_path, healthy_frames):
    from can.interfaces.virtual import VirtualBus

    from diagd.can.reconnect import ResilientBus

    down = threading.Event()

    class Flaky(VirtualBus):
        def _recv_internal(self, timeout):
            if down.is_set():
                raise can.CanOperationError("controller bus-off")
            return super()._recv_internal(timeout)

    channel = f"test-daemon-{next(_channels)}"
    errors = []

    def factory():
        if down.is_set():
            raise can.CanInitializationError("not yet")
        return Flaky(channel=channel)

    bus = ResilientBus(factory, on_error=errors.append, backoff_start_s=0.01)
    ecu = can.Bus(interface="virtual", channel=channel)
    session, store, _ = make_session(diagnoser, tmp_path, clock=time.time)
    daemon = Daemon(bus, session, own_ids=OWN)
    try:
        # Engine time runs on across the outage: the frames after it are the next samples.
        base = time.time() - healthy_frames[0].timestamp
        for m in healthy_frames[:400]:
            ecu.send(_copy(m, timestamp=m.timestamp + base))
        daemon.run(until=lambda: session.stats.samples >= 200, duration_s=20)
        down.set()
        time.sleep(0.3)
        down.clear()
        deadline = time.monotonic() + 10
        while not bus.connected and time.monotonic() < deadline:
            time.sleep(0.02)
        assert bus.connected and errors
        n0 = session.stats.samples
        for m in healthy_frames[400:800]:
            ecu.send(_copy(m, timestamp=m.timestamp + base))
        daemon.run(until=lambda: session.stats.samples >= n0 + 150, duration_s=20)
        assert session.stats.samples >= n0 + 150
        assert not (set_codes(session) & FAULT_CODES)
    finally:
        daemon.stop()
        bus.shutdown()
        ecu.shutdown()
        store.close()


def _garbling_bus(channel, every=1):
    """A ResilientBus over a virtual bus that, after each frame, refuses ``every`` datagrams as
    python-can's udp_multicast does with one it cannot unpack."""
    from can.interfaces.virtual import VirtualBus

    from diagd.can.reconnect import ResilientBus

    class Garbled(VirtualBus):
        pending = 0

        def _recv_internal(self, timeout):
            if self.pending:
                self.pending -= 1
                try:
                    raise ValueError("unpack(b) received extra data.")
                except ValueError as exc:
                    raise can.CanOperationError("could not unpack received message") from exc
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None:
                self.pending = every
            return msg, filtered

    return ResilientBus(lambda: Garbled(channel=channel))


def test_datagrams_the_bus_refuses_count_toward_u0401(diagnoser, tmp_path, healthy_frames):
    channel = f"test-daemon-{next(_channels)}"
    bus = _garbling_bus(channel)
    ecu = can.Bus(interface="virtual", channel=channel)
    session, store, events = make_session(diagnoser, tmp_path, clock=time.time)
    daemon = Daemon(bus, session, own_ids=OWN)
    try:
        base = time.time() - healthy_frames[0].timestamp
        for m in healthy_frames[:600]:
            ecu.send(_copy(m, timestamp=m.timestamp + base))
        daemon.run(until=lambda: "U0401" in set_codes(session), duration_s=10)
    finally:
        daemon.stop()
        bus.shutdown()
        ecu.shutdown()
    assert bus.rejected >= 500 and bus.errors == 0  # one refused datagram per frame
    assert session.stats.samples == 300 and session.decoder.stats.rejected == 0
    codes = set_codes(session)
    assert "U0401" in codes and not (codes & FAULT_CODES)
    events.close()
    bad = [
        e for e in map(json.loads, (tmp_path / "events.jsonl").open()) if e["event"] == "bad_frames"
    ]
    assert bad and bad[0]["by_reason"]["bad_datagram"] == bad[0]["total"] > 0
    assert bad[0]["last"].startswith("datagram: could not unpack received message (ValueError")
    store.close()


def test_timers_tick_on_the_receive_thread_latency_is_kept(diagnoser, tmp_path, healthy_frames):
    channel = f"test-daemon-{next(_channels)}"
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    ecu = can.Bus(interface="virtual", channel=channel)
    session, store, events = make_session(diagnoser, tmp_path, clock=time.time)
    threads = []
    tick = session.tick

    def noting_tick(now, counts=None):
        threads.append(threading.current_thread().name)
        tick(now, counts)

    session.tick = noting_tick
    daemon = Daemon(daemon_bus, session, own_ids=OWN)
    try:
        base = time.time() - healthy_frames[0].timestamp
        for m in healthy_frames[:200]:
            ecu.send(_copy(m, timestamp=m.timestamp + base))
        # then silence: U0100 is the receive thread's tick alone (the main thread only polls)
        daemon.run(until=lambda: session.comm_lost, duration_s=10)
    finally:
        daemon.stop()
        daemon_bus.shutdown()
        ecu.shutdown()
    assert session.stats.samples == 100 and session.comm_lost
    assert len(threads) > 5 and set(threads[1:]) == {daemon.notifier._readers[0].name}
    assert daemon.latency.count == daemon.latency_sent.count == 100
    p50, p99 = daemon.latency.percentile(50), daemon.latency.percentile(99)
    assert 0 < p50 <= p99 <= max(daemon.latency.values())
    store.close()


def test_the_daemon_runs_the_compiled_step_or_numpy_without_numba(tmp_path, monkeypatch):
    from diagd.diagnosis import kernels

    for no_jit in ("", "1"):
        monkeypatch.setenv(kernels.ENV_OFF, no_jit)
        diagnoser = Diagnoser.from_file()
        session, store, _ = make_session(diagnoser, tmp_path / f"jit{no_jit}")
        bus = can.Bus(interface="virtual", channel=f"test-daemon-{next(_channels)}")
        daemon = Daemon(bus, session, compiled=True)
        try:
            want = not no_jit and kernels.step_kernel() is not None
            assert daemon.compiled is want  # no numba (or DIAGD_NO_JIT): numpy, no error
            assert (diagnoser._cstep is not None) is want
            daemon.request_reload()  # a reload keeps the compiled step (no on_reload: no-op)
            daemon._reload()
            assert daemon.compiled is want
        finally:
            daemon.stop()
            bus.shutdown()
            store.close()


def test_latency_log_keeps_the_last_values_and_gives_percentiles():
    from diagd.runtime.daemon import LatencyLog

    log = LatencyLog(size=4)
    assert log.percentile(50) is None
    for v in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0):
        log.add(v)
    assert log.count == 6 and log.values() == [3.0, 4.0, 5.0, 6.0]
    assert log.percentile(0) == 3.0 and log.percentile(50) == 4.0 and log.percentile(100) == 6.0
