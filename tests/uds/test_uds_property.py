"""Property: any request gets a well-formed answer (or a documented silence), never a crash.

First straight into the handler (many examples, random request sequences, a fake clock that
jumps so S3 and the security delay timer come into play), then a smaller number over the real
ISO-TP stacks on the virtual bus while a feeder keeps the DTC manager diagnosing at 50 Hz.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from diagd.dtc.manager import DtcManager
from diagd.schema import NO_FAULT
from diagd.uds.config import UdsConfig
from diagd.uds.constants import (
    FUNCTIONAL_SUPPRESSED_NRCS,
    NRC_GENERAL_REJECT,
    NRC_NAMES,
    NRC_RESPONSE_PENDING,
    SUBFUNCTION_SERVICES,
)
from diagd.uds.handler import UdsHandler
from diagd.uds.security import SecurityConfig
from diagd.uds.server import UdsServer
from diagd.uds.tester import UdsTester
from tests.uds.live_rig import TOLERANT_TIMING
from tests.uds.test_uds import SECRET, drive, paper_like_memory, verdict

KNOWN_SIDS = [0x01, 0x03, 0x04, 0x07, 0x10, 0x11, 0x14, 0x19, 0x22, 0x27, 0x28, 0x2E, 0x31]
KNOWN_SIDS += [0x3E, 0x85]
ALLOWED_NRCS = set(NRC_NAMES) - {NRC_GENERAL_REJECT, NRC_RESPONSE_PENDING}
INTERESTING_BYTES = [
    0x00,
    0x01,
    0x02,
    0x03,
    0x04,
    0x06,
    0x0A,
    0x14,
    0x7F,
    0x80,
    0x81,
    0xFD,
    0xF1,
    0xFF,
]


def byte_values():
    return st.one_of(st.integers(0, 255), st.sampled_from(INTERESTING_BYTES))


@st.composite
def requests(draw, max_len: int = 40):
    """Random bytes, or a known SID with a random (often short, often plausible) tail."""
    if draw(st.booleans()):
        return draw(st.binary(min_size=1, max_size=max_len))
    sid = draw(st.sampled_from(KNOWN_SIDS))
    tail = draw(st.lists(byte_values(), max_size=min(max_len - 1, 12)))
    return bytes([sid, *tail])


def check_well_formed(req: bytes, resp: bytes) -> None:
    """One response to ``req``: negative ``7F SID NRC`` with a known NRC, or positive SID+0x40
    with the service's echo bytes."""
    sid = req[0]
    if resp[0] == 0x7F:
        assert len(resp) == 3 and resp[1] == sid, resp.hex()
        assert resp[2] in ALLOWED_NRCS, f"{req.hex()} -> {resp.hex()}"
        return
    assert resp[0] == sid + 0x40, f"{req.hex()} -> {resp.hex()}"
    if sid in SUBFUNCTION_SERVICES:
        assert resp[1] == req[1] & 0x7F
    if sid == 0x10:
        assert len(resp) == 6
    elif sid == 0x22:
        assert resp[1:3] in {req[i : i + 2] for i in range(1, len(req), 2)}
    elif sid == 0x2E:
        assert resp[1:3] == req[1:3] and len(resp) == 3
    elif sid in (0x03, 0x07):
        assert len(resp) == 2 + 2 * resp[1]
    elif sid in (0x14, 0x04):
        assert len(resp) == 1


class JumpingClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(requests(), st.booleans(), st.sampled_from([0.0, 0.01, 1.0, 6.0, 11.0])),
        min_size=1,
        max_size=12,
    )
)
def test_handler_answers_every_request(sequence):
    clock = JumpingClock()
    dtc = DtcManager()
    paper_like_memory(dtc)
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=10.0))
    h = UdsHandler(dtc, live_data=lambda: {"detected": False}, settings={}, config=cfg, clock=clock)
    for req, functional, dt in sequence:
        clock.t += dt
        reply = h.process(req, functional=functional)
        assert reply.payload is not None
        check_well_formed(req, reply.payload)
        nrc = reply.nrc
        if reply.suppressed:  # only where ISO 14229-1 says so
            if nrc is None:
                assert req[0] in SUBFUNCTION_SERVICES and req[1] & 0x80
            else:
                assert functional and nrc in FUNCTIONAL_SUPPRESSED_NRCS
        assert h.handle(req, functional=functional) is None or not reply.suppressed
    assert h.stats.internal_errors == 0, h.stats.last_error
    assert h.handle(b"\x3e\x00") == b"\x7e\x00"
    assert len(dtc.records()) == len(dtc.table)


_channels = itertools.count()
MARKER = bytes.fromhex("22f197f195")  # a multi-frame answer nothing random will ask for


@pytest.fixture(scope="module")
def live_rig():
    """Server + tester on one virtual bus, a feeder updating the DTC manager at 50 Hz."""
    channel = f"uds-prop-{next(_channels)}-{time.monotonic_ns()}"
    bus_s = can.Bus(interface="virtual", channel=channel)
    bus_t = can.Bus(interface="virtual", channel=channel)
    ns = can.Notifier(bus_s, [], timeout=0.05)
    nt = can.Notifier(bus_t, [], timeout=0.05)
    dtc = DtcManager()
    paper_like_memory(dtc)
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=0.2))
    server = UdsServer(bus_s, ns, dtc, config=cfg, live_data=lambda: {"detected": False})
    tester = UdsTester(bus_t, nt, config=cfg, secret=SECRET, **TOLERANT_TIMING)
    stop = threading.Event()
    feed = {"n": 0, "max_gap_s": 0.0, "error": None}

    def feeder():
        k, last = 100_000, time.monotonic()
        try:
            while not stop.is_set():
                fault = "air_leak" if (k // 100) % 2 else NO_FAULT
                dtc.update(verdict(k, fault), {"map_kpa": 70.0})
                k += 1
                feed["n"] += 1
                now = time.monotonic()
                feed["max_gap_s"] = max(feed["max_gap_s"], now - last)
                last = now
                stop.wait(0.02)
        except Exception as exc:  # reported by the test
            feed["error"] = exc

    thread = threading.Thread(target=feeder, daemon=True)
    server.start()
    tester.open()
    thread.start()
    t0 = time.monotonic()
    yield server, tester, feed, dtc
    stop.set()
    thread.join(2.0)
    feed["elapsed_s"] = time.monotonic() - t0
    tester.close()
    server.stop()
    nt.stop()
    ns.stop()
    bus_t.shutdown()
    bus_s.shutdown()


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(req=requests(max_len=30), functional=st.booleans())
def test_server_answers_random_requests_over_isotp(live_rig, req, functional):
    server, tester, feed, _ = live_rig
    assume(req != MARKER)
    if functional:
        assume(len(req) <= 7)  # functional requests are single frames
    conn = tester.functional_connection if functional else tester.connection
    conn.empty_rxqueue()
    conn.send(req)
    # The marker goes the same way as the request: the physical and functional stacks are read
    # by separate threads, so only within one addressing mode is arrival order kept.
    conn.send(MARKER)
    answers = []
    while True:
        frame = tester.connection.wait_frame(timeout=5.0, exception=True)  # loaded CI machine
        if frame[:5] == b"\x62\xf1\x97" + b"diagd"[:2]:
            break
        answers.append(frame)
    finals = [a for a in answers if not (a[0] == 0x7F and a[2] == NRC_RESPONSE_PENDING)]
    assert len(finals) <= 1, [a.hex() for a in answers]
    for a in finals:
        check_well_formed(req, a)
    if not finals:  # silence only where the standard allows it
        reply_sid = req[0]
        assert (reply_sid in SUBFUNCTION_SERVICES and len(req) > 1 and req[1] & 0x80) or functional
    assert feed["error"] is None
    assert server.handler.stats.internal_errors == 0, server.handler.stats.last_error


def test_daemon_side_kept_diagnosing(live_rig):
    """Runs after the property test (same module fixture): the feeder never stalled."""
    server, tester, feed, dtc = live_rig
    n0 = feed["n"]
    drive(dtc, [(NO_FAULT, 3)], start=900_000)  # the manager still takes verdicts directly
    time.sleep(0.25)
    assert feed["n"] > n0 + 5  # still ~50 Hz
    assert feed["error"] is None
    assert feed["max_gap_s"] < 0.5, feed["max_gap_s"]
    assert tester.client.tester_present().positive
    assert server.stats.isotp_errors == 0, server.stats.last_error
    assert server.stats.requests >= 60  # the property test above really went over the bus
