"""A UDP datagram that is no frame is one rejected frame, not a bus failure (ResilientBus), and
counts toward U0401 in the daemon; the kernel filter of a udp_multicast bus drops what
python-can's filters would, and passes garbage on to be counted.

Real python-can ``udp_multicast`` buses on diagd's loopback-only defaults (interface-local
``ff11::`` group, hop limit 0, a free port of this host) and a raw socket sending garbage to the
same group and port; every loop is bounded.
"""

from __future__ import annotations

import json
import random
import socket
import threading
import time

import can
import msgpack
import pytest

from diagd.can.busconfig import UDP_MULTICAST_DEFAULT_GROUP, open_bus, resolve_bus_config
from diagd.can.reconnect import ResilientBus, is_rejected_datagram

FRAME_ID = 0x100


def _free_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


@pytest.fixture
def udp():
    """(config, sender bus, raw garbage socket): loopback only, on a free port."""
    try:
        cfg = resolve_bus_config("udp_multicast", port=_free_port())
        tx = open_bus(cfg)
    except Exception as exc:  # no IPv6 multicast on this host
        pytest.skip(f"udp_multicast unavailable here: {exc}")
    assert cfg["channel"] == UDP_MULTICAST_DEFAULT_GROUP and cfg["hop_limit"] == 0
    raw = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)  # never off the host
    yield cfg, tx, raw
    raw.close()
    tx.shutdown()


def _packed(**fields) -> bytes:
    d = {
        "timestamp": 0.0,
        "arbitration_id": FRAME_ID,
        "is_extended_id": False,
        "is_remote_frame": False,
        "is_error_frame": False,
        "channel": None,
        "dlc": 1,
        "data": b"\x01",
        "is_fd": False,
        "bitrate_switch": False,
        "error_state_indicator": False,
    }
    d.update(fields)
    return msgpack.packb(d, use_bin_type=True)


GARBAGE = [
    b"\xc1 not msgpack at all",
    b"",
    b"\x00" * 9000,  # longer than the bus's 4096-byte receive buffer: cut, then unreadable
    msgpack.packb(42),  # msgpack, but no dict
    msgpack.packb({"no_such_field": 1}),  # can.Message(**d): TypeError
    _packed(is_error_frame=True, is_extended_id=True, arbitration_id=0x3FFFFFFF),  # > 29 bits
    _packed(dlc=9, data=b"\x00" * 9),  # classic frame of 9 bytes: check=True refuses it
]


def _collect(bus: ResilientBus, got: list, stop: threading.Event) -> None:
    while not stop.is_set():
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == FRAME_ID:
            got.append(m.data[0])


@pytest.mark.parametrize("filtered", [False, True], ids=["no-filters", "kernel-filter"])
def test_garbage_datagrams_are_rejected_frames_and_the_bus_stays_open(udp, filtered):
    cfg, tx, raw = udp
    seen = []
    kw = {"can_filters": [{"can_id": FRAME_ID, "can_mask": 0x7FF, "extended": False}]}
    bus = ResilientBus(
        lambda: open_bus(cfg, **(kw if filtered else {})),
        on_rejected=seen.append,
        backoff_start_s=0.05,
    )
    got: list[int] = []
    stop = threading.Event()
    th = threading.Thread(target=_collect, args=(bus, got, stop), daemon=True)
    th.start()
    try:
        time.sleep(0.1)
        # 1 s: frames at 50 Hz, a garbage datagram after every second frame (25 a second)
        t0 = time.monotonic()
        for k in range(50):
            tx.send(can.Message(arbitration_id=FRAME_ID, data=bytes([k]), is_extended_id=False))
            if k % 2:
                raw.sendto(GARBAGE[k // 2 % len(GARBAGE)], (cfg["channel"], cfg["port"]))
            time.sleep(max(t0 + (k + 1) * 0.02 - time.monotonic(), 0.0))
        t_end = time.monotonic() + 2.0
        while (len(got) < 50 or bus.rejected < 25) and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        stop.set()
        th.join(2.0)
        bus.shutdown()
    assert got == list(range(50)), f"lost {50 - len(got)} frames"
    assert bus.rejected == 25 and len(seen) == 25
    assert all(isinstance(e, can.CanOperationError) for e in seen)
    assert bus.errors == 0 and bus.reconnects == 0
    assert bus.last_rejected.startswith("could not unpack received message (")


FILTERS = [
    {"can_id": 0x100, "can_mask": 0x7FE, "extended": False},  # 0x100 and 0x101
    {"can_id": 0x7E1, "can_mask": 0x7FF},  # either ID kind
    {"can_id": 0x18DA00F1, "can_mask": 0x1FFF00FF, "extended": True},
    {"can_id": 0x5, "can_mask": 0x7FF, "extended": False},  # a one-byte msgpack ID
]


@pytest.mark.parametrize("group", [None, "239.74.163.2"], ids=["ipv6", "ipv4"])
def test_the_kernel_filter_drops_exactly_what_python_can_would(udp, group):
    from can.bus import BusABC

    from diagd.can.busconfig import kernel_filter

    cfg, tx, raw = udp
    if group is not None:  # an IPv4 group on the same free port
        cfg = resolve_bus_config("udp_multicast", channel=group, port=cfg["port"])
        tx = open_bus(cfg)
    assert kernel_filter(FILTERS) is not None
    rx = open_bus(cfg, can_filters=FILTERS)
    rx.set_filters(None)  # python-can's own filters off: what arrives passed the kernel's

    class Reference(BusABC):
        def __init__(self):
            super().__init__(channel=None, can_filters=FILTERS)

        def send(self, msg, timeout=None):
            pass

    ref = Reference()
    rng = random.Random(3)
    ids = [0x5, 0x100, 0x101, 0x102, 0x7E1, 0x6F1, 0x7DF, 0x18DA00F1, 0x18DA55F1, 0x18DB33F1]
    sent = []
    try:
        for i in range(300):
            aid = rng.choice(ids + [rng.randrange(0x800), rng.randrange(1 << 29)])
            ext = aid > 0x7FF or rng.random() < 0.3
            m = can.Message(arbitration_id=aid, is_extended_id=ext, data=bytes([i % 256]))
            sent.append(m)
            tx.send(m)
            if i % 50 == 49:
                time.sleep(0.01)
        want = [
            (m.arbitration_id, m.is_extended_id, m.data[0]) for m in sent if ref._matches_filters(m)
        ]
        got = []
        while (m := rx.recv(0.3)) is not None:
            got.append((m.arbitration_id, m.is_extended_id, m.data[0]))
    finally:
        rx.shutdown()
        ref.shutdown()
        if group is not None:
            tx.shutdown()
    assert 50 < len(want) < len(sent)
    assert got == want


def test_garbage_datagrams_set_u0401_in_the_daemon_and_no_engine_dtc(udp, tmp_path):
    """The bus's own rejected count reaches the DTC manager (issue 18): a healthy engine's
    frames, each followed by a garbage datagram, on a real udp_multicast bus."""
    import dataclasses

    from diagd.can.dbc import load_database
    from diagd.can.decoder import FrameDecoder
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.dtc.manager import DtcManager
    from diagd.runtime.daemon import Daemon
    from diagd.runtime.events import EventLog
    from diagd.runtime.session import DiagSession
    from virtual_ecu.frames import messages
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    cfg, tx, raw = udp
    decoder = FrameDecoder(load_database())
    bus = ResilientBus(lambda: open_bus(cfg, can_filters=decoder.frame_filters()))
    events = EventLog(tmp_path / "events.jsonl")
    session = DiagSession(
        decoder=decoder, diagnoser=Diagnoser.from_file(), dtc=DtcManager(), events=events,
        clock=time.time,
    )  # fmt: skip
    session.dtc.start_operation_cycle(time.time())
    daemon = Daemon(bus, session)
    sc = load_scenario("healthy")
    frames = list(messages(simulate(dataclasses.replace(sc, samples=400)), start_time=time.time()))

    def send() -> None:  # in real time (a sample each 20 ms), a garbage datagram per frame
        t0 = time.monotonic()
        for k, m in enumerate(frames):
            tx.send(m)
            raw.sendto(GARBAGE[k % len(GARBAGE)], (cfg["channel"], cfg["port"]))
            if k % 2:
                time.sleep(max(0.0, t0 + (k + 1) * 0.01 - time.monotonic()))
            if done.is_set():
                return

    done = threading.Event()
    sender = threading.Thread(target=send, daemon=True)
    try:
        sender.start()
        daemon.run(until=lambda: session.dtc.record("U0401").status & 0x04, duration_s=15)
    finally:
        done.set()
        sender.join(10)
        daemon.stop()
        bus.shutdown()
    codes = {r.code for r in session.dtc.records() if r.status & 0x0C}
    assert codes == {"U0401"}, codes
    assert bus.rejected > 50 and bus.errors == 0 and bus.reconnects == 0
    assert session.decoder.stats.rejected == 0  # every rejection was the bus's
    events.close()
    bad = [json.loads(line) for line in (tmp_path / "events.jsonl").open()]
    bad = [e for e in bad if e["event"] == "bad_frames"]
    assert bad and bad[0]["by_reason"]["bad_datagram"] > 0


def test_a_failing_socket_still_closes_and_reopens_the_bus(udp):
    cfg, tx, raw = udp
    errors = []
    bus = ResilientBus(lambda: open_bus(cfg), on_error=errors.append, backoff_start_s=0.02)
    try:
        bus._inner._multicast._socket.close()  # the bus's own socket is gone: a bus failure
        assert bus.recv(0.05) is None
        assert bus.errors == 1 and bus.rejected == 0 and errors
        t_end = time.monotonic() + 3.0
        while not bus.connected and time.monotonic() < t_end:
            bus.recv(0.01)
        assert bus.connected and bus.reconnects == 1
        raw.sendto(GARBAGE[0], (cfg["channel"], cfg["port"]))
        tx.send(can.Message(arbitration_id=FRAME_ID, data=b"\x07", is_extended_id=False))
        got = None
        t_end = time.monotonic() + 2.0
        while got is None and time.monotonic() < t_end:
            got = bus.recv(0.1)
        assert got is not None and got.data == b"\x07"
        assert bus.rejected == 1 and bus.errors == 1
    finally:
        bus.shutdown()


def test_which_errors_are_one_datagram():
    def raised(msg, cause=None):
        try:
            raise can.CanOperationError(msg) from cause
        except can.CanOperationError as exc:
            return exc

    assert is_rejected_datagram(raised("could not unpack received message", ValueError("x")))
    assert is_rejected_datagram(raised("could not unpack received message", TypeError("x")))
    assert not is_rejected_datagram(raised("Failed to wait for IP/UDP socket: x", OSError(9, "x")))
    assert not is_rejected_datagram(raised("could not unpack received message", OSError(9, "x")))
    assert not is_rejected_datagram(raised("adapter gone"))
    assert not is_rejected_datagram(ValueError("file descriptor cannot be a negative integer"))
    assert not is_rejected_datagram(OSError(100, "Network is down"))
