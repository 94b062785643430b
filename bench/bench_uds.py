"""UDS request round-trip times with udsoncan on python-can's virtual bus, under diagnosis load.

The server (its own bus object and can.Notifier, as in the daemon) answers a udsoncan Client
while a feeder does what the daemon does at 50 Hz: two 8-byte sensor frames on the bus and one
DtcManager.update (real Verdicts, a fault every other second so DTC status changes hit the
SQLite store with synchronous=FULL). For each request kind it prints the round trip (median,
p99, max) and, as the peer measured in the same run, the handler alone (the same request into
UdsHandler.handle, no bus): the difference is ISO-TP, python-can and thread hand-offs.

    .venv/bin/python bench/bench_uds.py [--n 300] [--interface virtual]

Aim (issue 5): median under 5 ms on the virtual bus.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from pathlib import Path

import can

from diagd.dtc import DtcManager, encode_dtc
from diagd.schema import NO_FAULT, Verdict
from diagd.security import SecurityConfig
from diagd.store import DtcStore
from diagd.uds import UdsConfig, UdsServer, UdsTester

SECRET = b"bench-secret-0123"


def verdict(k: int, fault: str) -> Verdict:
    bad = fault != NO_FAULT
    return Verdict(
        sample=k,
        time_s=0.02 * k,
        residuals=(0.01, 0.4 if bad else 0.02, -0.03),
        combined=0.45 if bad else 0.04,
        detected=bad,
        fault=fault,
        confidence=0.9 if bad else 0.0,
    )


class Feeder(threading.Thread):
    """50 Hz: two sensor frames on the bus, one DtcManager.update; live data for 0x22."""

    def __init__(self, bus: can.BusABC, dtc: DtcManager) -> None:
        super().__init__(daemon=True)
        self.bus, self.dtc = bus, dtc
        self.stop_event = threading.Event()
        self.samples = 0
        self.changes = 0
        self.max_gap_s = 0.0
        self.live: dict = {}

    def run(self) -> None:
        k = 0
        t_next = self.t_start = time.monotonic()
        last = t_next
        faults = ("map_sensor", "air_leak", "injector")
        while not self.stop_event.is_set():
            fault = faults[(k // 100) % 3] if (k // 50) % 2 else NO_FAULT
            for fid in (0x100, 0x101):
                self.bus.send(can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False))
            v = verdict(k, fault)
            self.changes += len(self.dtc.update(v, {"map_kpa": 70.0, "speed_rpm": 2000.0}))
            self.live = {
                "residuals": v.residuals,
                "combined": v.combined,
                "fault": v.fault,
                "confidence": v.confidence,
                "detected": v.detected,
                "samples": k,
                "map_kpa": 70.0,
                "speed_rpm": 2000.0,
            }
            k += 1
            self.samples = k
            now = time.monotonic()
            self.max_gap_s = max(self.max_gap_s, now - last)
            last = now
            t_next += 0.02
            self.stop_event.wait(max(0.0, t_next - time.monotonic()))
        self.t_end = time.monotonic()


def stats_ms(xs: list[float]) -> tuple[float, float, float]:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(round(0.99 * (len(xs) - 1))))]
    return statistics.median(xs) * 1e3, p99 * 1e3, xs[-1] * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="requests per kind")
    ap.add_argument("--interface", default="virtual")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_uds_"))
    channel = f"bench-uds-{time.monotonic_ns()}"
    bus_daemon = can.Bus(interface=args.interface, channel=channel)
    bus_tester = can.Bus(interface=args.interface, channel=channel)
    bus_ecu = can.Bus(interface=args.interface, channel=channel)
    notifier = can.Notifier(bus_daemon, [], timeout=0.1)  # the daemon's notifier
    notifier_t = can.Notifier(bus_tester, [], timeout=0.1)
    store = DtcStore(tmp / "dtc.sqlite3")  # synchronous=FULL, as the daemon runs it
    dtc = DtcManager(store)
    dtc.start_operation_cycle(0.0)
    feeder = Feeder(bus_ecu, dtc)
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET))
    server = UdsServer(bus_daemon, notifier, dtc, config=cfg, live_data=lambda: feeder.live)
    server.start()
    feeder.start()
    time.sleep(2.5)  # let some DTCs set (snapshots exist)
    p0106 = encode_dtc("P0106")
    eight = [0xFD00, 0xFD10, 0xFD11, 0xFD12, 0xFD20, 0xFD21, 0xFD22, 0xFD50]
    kinds = [
        ("TesterPresent 3E 00", lambda c, t: c.tester_present(), b"\x3e\x00"),
        (
            "ReadDID 22 FD00 (residuals)",
            lambda c, t: c.read_data_by_identifier(0xFD00),
            b"\x22\xfd\x00",
        ),
        (
            "ReadDID 22 x8 (multi-frame)",
            lambda c, t: c.read_data_by_identifier(eight),
            b"\x22" + b"".join(d.to_bytes(2, "big") for d in eight),
        ),
        ("ReadDTC 19 02 FF", lambda c, t: c.get_dtc_by_status_mask(0xFF), b"\x19\x02\xff"),
        (
            "ReadDTC 19 04 snapshot",
            lambda c, t: c.get_dtc_snapshot_by_dtc_number(p0106, 1),
            b"\x19\x04\x01\x06\x00\x01",
        ),
        (
            "ReadDTC 19 06 ext. data",
            lambda c, t: c.get_dtc_extended_data_by_dtc_number(p0106),
            b"\x19\x06\x01\x06\x00\xff",
        ),
        ("OBD 03 (functional)", lambda c, t: t.obd(b"\x03"), b"\x03"),
        ("Clear 14 FFFFFF (1 DTC, FULL)", lambda c, t: c.clear_dtc(0xFFFFFF), b"\x14\xff\xff\xff"),
    ]
    rows = []
    with UdsTester(bus_tester, notifier_t, config=cfg, secret=SECRET) as tester:
        c = tester.client
        c.change_session(0x03)  # the client now uses our P2
        for name, call, raw in kinds:
            for _ in range(10):
                call(c, tester)  # warm-up
            rtt = []
            n = args.n if not name.startswith("Clear") else max(20, args.n // 5)
            clearing = name.startswith("Clear")
            for i in range(n):
                if i % 20 == 0:
                    c.tester_present()  # keep S3 alive in long runs
                if clearing:  # something to clear: one failed DTC with its freeze frame
                    dtc.update(verdict(10**6 + i, "mat_sensor"))
                t0 = time.perf_counter()
                call(c, tester)
                rtt.append(time.perf_counter() - t0)
                time.sleep(0.001)
            alone = []
            for i in range(n):
                if clearing:
                    dtc.update(verdict(2 * 10**6 + i, "mat_sensor"))
                t0 = time.perf_counter()
                server.handler.handle(raw, functional=name.startswith("OBD"))
                alone.append(time.perf_counter() - t0)
            rows.append((name, n, *stats_ms(rtt), statistics.median(alone) * 1e3))
    feeder.stop_event.set()
    feeder.join(2.0)
    server.stop()
    notifier_t.stop()
    notifier.stop()
    for b in (bus_tester, bus_daemon, bus_ecu):
        b.shutdown()
    store.close()

    print(
        f"UDS round trips with udsoncan over python-can {args.interface!r} "
        f"(P2 advertised {cfg.p2_ms} ms), feeder at 50 Hz"
    )
    print(
        f"{'request':32s} {'n':>4s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s} "
        f"{'handler ms':>11s} {'rtt/handler':>11s}"
    )
    for name, n, med, p99, mx, h in rows:
        print(f"{name:32s} {n:4d} {med:10.2f} {p99:8.2f} {mx:8.2f} {h:11.3f} {med / h:11.0f}")
    rate = feeder.samples / max(feeder.t_end - feeder.t_start, 1e-9)
    print(
        f"feeder: {feeder.samples} samples at {rate:.1f} Hz, {feeder.changes} DTC status "
        f"changes, max gap between samples {feeder.max_gap_s * 1e3:.1f} ms"
    )
    print(
        f"server: {server.stats.requests} requests, {server.stats.pending_sent} x 0x78, "
        f"max handle {server.stats.max_handle_ms:.2f} ms, ISO-TP errors "
        f"{server.stats.isotp_errors}"
    )
    worst = max(r[2] for r in rows)
    print(f"aim median < 5 ms: {'met' if worst < 5.0 else 'NOT met'} (worst median {worst:.2f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
