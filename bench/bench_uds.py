"""UDS request round-trip times with udsoncan on python-can's virtual bus, under diagnosis load.

The real daemon (Daemon + DiagSession: decoder, shipped model, DtcManager on SQLite with
synchronous=FULL) diagnoses the virtual ECU's paper-scenario frames, sent at 50 Hz real time,
and its UdsServer (UdsServer.for_daemon, sharing the daemon's can.Notifier) answers a udsoncan
Client on a third bus object. For each request kind it prints the round trip (median, p99, max)
and, as the peer measured in the same run, the handler alone (the same request into
UdsHandler.handle, no bus): the difference is ISO-TP, python-can and thread hand-offs.

    .venv/bin/python bench/bench_uds.py [--n 300] [--first-sample 2900]

Aim (issue 5): median under 5 ms on the virtual bus.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import can
import udsoncan.exceptions

from diagd.dtc.manager import DtcManager
from diagd.dtc.store import DtcStore
from diagd.dtc.table import encode_dtc
from diagd.schema import NO_FAULT, Verdict
from diagd.uds.config import UdsConfig
from diagd.uds.security import SecurityConfig
from diagd.uds.server import UdsServer
from diagd.uds.tester import UdsTester

SECRET = b"bench-secret-0123"


def verdict(k: int, fault: str) -> Verdict:
    """An extra failing verdict, injected so that every timed clear has a DTC to clear."""
    bad = fault != NO_FAULT
    return Verdict(
        sample=k,
        time_s=time.time(),
        residuals=(0.01, 0.4 if bad else 0.02, -0.03),
        combined=0.45 if bad else 0.04,
        detected=bad,
        fault=fault,
        confidence=0.9 if bad else 0.0,
    )


class EcuFeeder(threading.Thread):
    """The virtual ECU's paper-scenario frames at 50 Hz real time (wall-clock stamps), from
    ``first_sample`` on, looping; the daemon on the other bus object diagnoses them."""

    def __init__(self, bus: can.BusABC, first_sample: int) -> None:
        super().__init__(daemon=True)
        from virtual_ecu.frames import iter_payloads
        from virtual_ecu.scenario import load_scenario
        from virtual_ecu.simulate import simulate

        result = simulate(load_scenario("paper"))
        self.payloads = [(ap, ac) for k, ap, ac in iter_payloads(result) if k >= first_sample]
        self.bus = bus
        self.stop_event = threading.Event()
        self.samples = 0
        self.max_gap_s = 0.0

    def run(self) -> None:
        t_next = self.t_start = time.monotonic()
        last = t_next
        i = 0
        while not self.stop_event.is_set():
            ap, ac = self.payloads[i % len(self.payloads)]
            for fid, data in ((0x100, ap), (0x101, ac)):
                self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            i += 1
            self.samples = i
            now = time.monotonic()
            self.max_gap_s = max(self.max_gap_s, now - last)
            last = now
            t_next += 0.02
            self.stop_event.wait(max(0.0, t_next - time.monotonic()))
        self.t_end = time.monotonic()


def thread_cpu_s() -> dict[int, tuple[str, float]]:
    """CPU seconds (user + system) of each thread of this process, by native id (Linux)."""
    tick = os.sysconf("SC_CLK_TCK")
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[int, tuple[str, float]] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = (names.get(int(tid), tid), (int(fields[11]) + int(fields[12])) / tick)
    return out


def stats_ms(xs: list[float]) -> tuple[float, float, float]:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(round(0.99 * (len(xs) - 1))))]
    return statistics.median(xs) * 1e3, p99 * 1e3, xs[-1] * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="requests per kind")
    ap.add_argument("--p2-ms", type=int, default=UdsConfig().p2_ms, help="advertised P2")
    ap.add_argument(
        "--first-sample",
        type=int,
        default=2900,
        help="paper-scenario sample to start from (faults begin at 3000)",
    )
    args = ap.parse_args()

    from diagd.can.decoder import FrameDecoder
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.runtime.daemon import Daemon
    from diagd.runtime.session import DiagSession

    tmp = Path(tempfile.mkdtemp(prefix="bench_uds_"))
    channel = f"bench-uds-{time.monotonic_ns()}"
    bus_daemon = can.Bus(interface="virtual", channel=channel)
    bus_tester = can.Bus(interface="virtual", channel=channel)
    bus_ecu = can.Bus(interface="virtual", channel=channel)
    store = DtcStore(tmp / "dtc.sqlite3")  # synchronous=FULL, as the daemon runs it
    dtc = DtcManager(store)
    dtc.start_operation_cycle(time.time())
    session = DiagSession(decoder=FrameDecoder(), diagnoser=Diagnoser.from_file(), dtc=dtc)
    daemon = Daemon(bus_daemon, session)
    notifier_t = can.Notifier(bus_tester, [], timeout=0.1)
    cfg = UdsConfig(
        p2_ms=args.p2_ms,
        pending_after_ms=min(25.0, args.p2_ms / 2),
        security=SecurityConfig(secret=SECRET),
    )
    server = UdsServer.for_daemon(daemon, config=cfg).start()
    feeder = EcuFeeder(bus_ecu, args.first_sample)
    feeder.start()
    # Warm-up and the first fault (sample 3000): DTCs with freeze frames. Meanwhile: what the
    # idle server costs (its threads are the only ISO-TP and uds-* threads so far).
    cpu0, w0 = thread_cpu_s(), time.monotonic()
    time.sleep(5.0)
    cpu1, idle_s = thread_cpu_s(), time.monotonic() - w0

    def cpu_of(pred) -> float:
        return sum(v - cpu0.get(t, (n, v))[1] for t, (n, v) in cpu1.items() if pred(n))

    server_cpu = cpu_of(lambda n: n.startswith("uds-") or "_thread_fn" in n)
    notifier_cpu = cpu_of(lambda n: n.startswith("Notifier"))
    p0336 = encode_dtc("P0336")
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
            lambda c, t: c.get_dtc_snapshot_by_dtc_number(p0336, 1),
            b"\x19\x04" + p0336.to_bytes(3, "big") + b"\x01",
        ),
        (
            "ReadDTC 19 06 ext. data",
            lambda c, t: c.get_dtc_extended_data_by_dtc_number(p0336),
            b"\x19\x06" + p0336.to_bytes(3, "big") + b"\xff",
        ),
        ("OBD 03 (functional)", lambda c, t: t.obd(b"\x03"), b"\x03"),
        ("Clear 14 FFFFFF (1 DTC, FULL)", lambda c, t: c.clear_dtc(0xFFFFFF), b"\x14\xff\xff\xff"),
    ]
    has_snapshot = dtc.record(p0336).snapshot is not None
    rows = []
    timeouts: dict[str, int] = {}
    with UdsTester(bus_tester, notifier_t, config=cfg, secret=SECRET) as tester:
        c = tester.client
        c.change_session(0x03)  # the client now uses our P2
        for name, call, raw in kinds:
            for _ in range(10):
                try:
                    call(c, tester)  # warm-up
                except udsoncan.exceptions.TimeoutException:
                    timeouts[name] = timeouts.get(name, 0) + 1
            clearing = name.startswith("Clear")
            n = args.n if not clearing else max(20, args.n // 5)
            rtt, alone = [], []
            for i in range(n):
                if i % 20 == 0:  # keep S3 alive in long runs
                    try:
                        c.tester_present()
                    except udsoncan.exceptions.TimeoutException:
                        timeouts["(keep-alive)"] = timeouts.get("(keep-alive)", 0) + 1
                if clearing:  # something to clear: one failed DTC with its freeze frame
                    dtc.update(verdict(10**6 + i, "mat_sensor"))
                t0 = time.perf_counter()
                try:
                    call(c, tester)
                except udsoncan.exceptions.TimeoutException:
                    timeouts[name] = timeouts.get(name, 0) + 1
                    time.sleep(0.2)  # let a late answer drain before the next request
                    tester.connection.empty_rxqueue()
                    continue
                rtt.append(time.perf_counter() - t0)
                time.sleep(0.001)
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
    daemon.stop()
    notifier_t.stop()
    for b in (bus_tester, bus_daemon, bus_ecu):
        b.shutdown()
    store.close()

    print(
        f"UDS round trips with udsoncan over python-can 'virtual' (P2 advertised {cfg.p2_ms} ms) "
        f"while the daemon diagnoses the paper scenario from sample {args.first_sample} at 50 Hz"
    )
    print(
        f"{'request':32s} {'n':>4s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s} "
        f"{'handler ms':>11s} {'rtt/handler':>11s}"
    )
    for name, n, med, p99, mx, h in rows:
        print(f"{name:32s} {n:4d} {med:10.2f} {p99:8.2f} {mx:8.2f} {h:11.3f} {med / h:11.0f}")
    rate = feeder.samples / max(feeder.t_end - feeder.t_start, 1e-9)
    print(
        f"ECU: {feeder.samples} samples sent at {rate:.1f} Hz (max gap "
        f"{feeder.max_gap_s * 1e3:.1f} ms); daemon diagnosed {session.stats.samples}, "
        f"P0336 freeze frame at the snapshot runs: {has_snapshot}"
    )
    print(
        f"server: {server.stats.requests} requests, {server.stats.pending_sent} x 0x78, "
        f"max handle {server.stats.max_handle_ms:.2f} ms, ISO-TP errors {server.stats.isotp_errors}"
    )
    print(
        f"idle server threads (2 ISO-TP stacks, 2 readers, watchdog): {server_cpu:.3f} s CPU in "
        f"{idle_s:.1f} s = {100 * server_cpu / idle_s:.2f} % of a core; the daemon's notifier "
        f"thread (decode + diagnose + UDS filter): {100 * notifier_cpu / idle_s:.2f} %"
    )
    print(f"client timeouts (P2 {cfg.p2_ms} ms): {sum(timeouts.values())} {timeouts or ''}")
    worst = max(r[2] for r in rows)
    print(f"aim median < 5 ms: {'met' if worst < 5.0 else 'NOT met'} (worst median {worst:.2f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
