"""Live daemon at 50 Hz: CPU against a bare python-can receiver, latency in the process and on
the bus, memory.

    .venv/bin/python bench/bench_live.py [--bus virtual|udp_multicast|both] [--seconds S] [--uds]

``--bus virtual`` (the default): one process, python-can's virtual bus. A sender thread plays
the virtual ECU in real time (50 samples/s, ``virtual_ecu.broadcast``) on two channels: one to
the daemon (built as `diagd` builds it: shipped DBC and model, the compiled step, its bus
filters, a `ResilientBus`, `Daemon.run` in its own thread), one to the peer, a python-can bus
receiving the same frames in a loop and doing nothing else. Measured over the same window,
from each thread's own CPU clock (``time.pthread_getcpuclockid``, so the sender is counted in
neither): CPU time / wall time of the daemon's threads (receive + main) and of the peer's, as %
of one core; and, from the daemon itself (`Daemon.latency`), per-sample latency apart from the
transport: ``Diagnoser.step`` alone; a sample's last frame received to its verdict (decode,
step, DTC bookkeeping, DIAG frame encoded); and to the DIAG frame handed to the bus.

``--bus udp_multicast``: real processes on a loopback-only bus (own ff11:: group and port):
`virtual-ecu run` in real time, `diagd` (the daemon under test, ``--no-uds`` unless ``--uds``),
this script as a listener, and two bare python-can receivers as peers: one of all the traffic
(the ECU's frames and diagd's own DIAG frames, as python-can delivers them), one opened with
diagd's frame filters (the same datagrams diagd wakes for: on udp_multicast diagd puts its
filters in the kernel). Measured:
each process's CPU time / wall time (/proc), latency from a sample's last frame (0x101) to its
DIAG_Residuals frame (0x6F1) as this listener sees them (one clock: transport twice included),
beside the bus's floor (AirPath -> Actuation of one sample), diagd's peak RSS.

Aims (issue 14): CPU under 3 % of a core at 50 Hz; diagd's own work per sample p99 < 0.5 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

BIN = Path(sys.executable).parent
CLK_TCK = os.sysconf("SC_CLK_TCK")


def thread_cpu_s(ident: int | None) -> float:
    """CPU seconds of a thread of this process so far."""
    assert ident is not None
    return time.clock_gettime(time.pthread_getcpuclockid(ident))


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process, from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def pct(ms: np.ndarray) -> str:
    return (
        f"p50 {np.percentile(ms, 50):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, "
        f"max {ms.max():.3f} ms"
    )


# -- the virtual bus, in one process -------------------------------------------------------------
def run_virtual(seconds: float) -> dict[str, Any]:
    import can

    from diagd.can.busconfig import open_bus, resolve_bus_config
    from diagd.can.reconnect import ResilientBus
    from diagd.cli.components import build_components, make_session
    from diagd.runtime.daemon import Daemon
    from diagd.runtime.events import EventLog
    from virtual_ecu.broadcast import broadcast
    from virtual_ecu.scenario import load_scenario

    tag = f"bench-live-{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    ns = argparse.Namespace(dbc=None, model=None, store=tmp / "dtc.sqlite3", uds_rx=None,
                            uds_tx=None, uds_functional=None)  # fmt: skip
    parts = build_components(ns)
    events = EventLog(tmp / "events.jsonl")
    cfg = resolve_bus_config("virtual", channel=f"{tag}-diagd")
    filters = parts["decoder"].frame_filters()
    bus = ResilientBus(lambda: open_bus(cfg, can_filters=filters))
    session = make_session(parts, events, send=bus.send, clock=time.time)
    ids = parts["ids"]
    own = frozenset({ids["dtc_id"], ids["residuals_id"], ids["status_id"]})
    parts["dtc"].start_operation_cycle(time.time())
    daemon = Daemon(bus, session, own_ids=own, compiled=True)
    steps: list[float] = []
    step = session.diagnoser.step

    def timed_step(sample: Any) -> Any:  # Diagnoser.step alone, in the live run
        t = time.perf_counter()
        v = step(sample)
        steps.append(time.perf_counter() - t)
        return v

    session.diagnoser.step = timed_step  # type: ignore[method-assign]

    peer_bus = can.Bus(interface="virtual", channel=f"{tag}-peer")
    stop = threading.Event()

    def peer() -> None:  # python-can receiving the same frames, doing nothing with them
        while not stop.is_set():
            peer_bus.recv(0.1)

    class FanOut(can.BusABC):
        """The ECU's one send, to the daemon's channel and to the peer's."""

        def __init__(self, *buses: can.BusABC) -> None:
            self.buses = buses
            super().__init__(channel="fanout")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            for b in self.buses:
                b.send(msg, timeout)

        def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
            return None, False

    ecu_d = can.Bus(interface="virtual", channel=f"{tag}-diagd")
    ecu_p = can.Bus(interface="virtual", channel=f"{tag}-peer")
    scenario = load_scenario("healthy")
    main = threading.Thread(target=daemon.run, name="daemon-main", daemon=True)
    peer_th = threading.Thread(target=peer, name="peer", daemon=True)
    sender = threading.Thread(
        target=broadcast, args=(FanOut(ecu_d, ecu_p), scenario),
        kwargs={"speed": 1.0, "loop": True, "stop": stop}, name="ecu", daemon=True,
    )  # fmt: skip
    main.start()
    peer_th.start()
    sender.start()
    time.sleep(2.0)  # settle: first samples, the model's warm-up
    rx = daemon.notifier._readers[0]
    assert isinstance(rx, threading.Thread)
    mine = [rx.ident, main.ident]
    n0, lat0, steps0 = session.stats.samples, daemon.latency.count, len(steps)
    d0, p0, t0 = sum(map(thread_cpu_s, mine)), thread_cpu_s(peer_th.ident), time.monotonic()
    time.sleep(seconds)
    d1, p1, t1 = sum(map(thread_cpu_s, mine)), thread_cpu_s(peer_th.ident), time.monotonic()
    n1, lat1 = session.stats.samples, daemon.latency.count
    stop.set()
    sender.join(5)
    daemon.stop()
    main.join(5)
    peer_th.join(5)
    n = lat1 - lat0
    to_verdict = np.array(daemon.latency.values()[-n:]) * 1e3
    to_sent = np.array(daemon.latency_sent.values()[-n:]) * 1e3
    step_ms = np.array(steps[steps0 : steps0 + (n1 - n0)]) * 1e3
    for b in (bus, peer_bus, ecu_d, ecu_p):
        b.shutdown()
    parts["store"].close()
    events.close()
    wall = t1 - t0
    return {
        "wall_s": wall, "samples": n1 - n0, "compiled": daemon.compiled,
        "diagd_pct": 100 * (d1 - d0) / wall, "peer_pct": 100 * (p1 - p0) / wall,
        "step_ms": step_ms, "to_verdict_ms": to_verdict, "to_sent_ms": to_sent,
        "errors": daemon.listener.errors,
    }  # fmt: skip


def print_virtual(r: dict[str, Any]) -> None:
    print(
        f"virtual bus, {r['wall_s']:.1f} s at 50 Hz: {r['samples']} samples "
        f"({r['samples'] / r['wall_s']:.1f}/s), compiled step: {r['compiled']}, "
        f"errors: {r['errors']}"
    )
    print(
        f"  diagd CPU (receive + main thread): {r['diagd_pct']:.2f} % of a core; peer, python-can "
        f"receiving the same frames: {r['peer_pct']:.2f} % "
        f"(diagd = {r['diagd_pct'] / max(r['peer_pct'], 1e-9):.1f}x the peer, "
        f"{r['diagd_pct'] - r['peer_pct']:+.2f} points)"
    )
    print(f"  Diagnoser.step alone:                  {pct(r['step_ms'])}")
    print(f"  last frame received -> verdict:        {pct(r['to_verdict_ms'])}")
    print(f"  last frame received -> DIAG frame sent: {pct(r['to_sent_ms'])}")


# -- udp_multicast, real processes ---------------------------------------------------------------
PEER = """
import sys
from diagd.can.busconfig import open_bus, resolve_bus_config
filters = {filters!r}
b = open_bus(resolve_bus_config(interface="udp_multicast", channel={group!r}, port={port}),
             **({{"can_filters": filters}} if filters else {{}}))
while True:
    b.recv(1.0)
"""


def _text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


def _killed(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def run_udp(seconds: float, uds: bool = False) -> dict[str, Any]:
    from diagd.can.busconfig import open_bus, resolve_bus_config
    from diagd.can.dbc import STATUS_ID, load_database
    from diagd.can.decoder import FrameDecoder

    port = random.randint(40000, 60000)
    group = f"ff11::{random.randint(1, 0xFFFF):x}:beef"
    env = dict(os.environ, CAN_CONFIG=json.dumps({"port": port}))
    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    events = tmp / "events.jsonl"
    # diagd's receive filters: its decoder's frames, DIAG_Status, the UDS request IDs
    wanted = [STATUS_ID] + ([0x7E1, 0x7DF] if uds else [])
    filters = FrameDecoder(load_database()).frame_filters() + [
        {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in wanted
    ]
    procs: list[subprocess.Popen] = []
    with contextlib.ExitStack() as stack:
        stack.callback(_killed, procs)  # whatever happens, no process is left behind
        listener = open_bus(resolve_bus_config(interface="udp_multicast", channel=group, port=port))
        stack.callback(listener.shutdown)
        daemon = subprocess.Popen(
            [BIN / "diagd", "-i", "udp_multicast", "-c", group, "--store", tmp / "dtc.sqlite3",
             "--events", events, "-q", *([] if uds else ["--no-uds"])],
            env=env,
        )  # fmt: skip
        procs.append(daemon)
        t_wait = time.monotonic() + 120  # the first run after install compiles the kernels
        while time.monotonic() < t_wait and '"started"' not in _text(events):
            if daemon.poll() is not None:
                raise SystemExit(f"diagd exited with {daemon.returncode}")
            time.sleep(0.05)
        started = json.loads(_text(events).splitlines()[0])
        scen = tmp / "bench.toml"
        scen.write_text(f'name = "bench"\nsamples = {int(seconds / 0.02)}\nseed = 7\n')
        peers = {
            name: subprocess.Popen(
                [sys.executable, "-c", PEER.format(filters=f, group=group, port=port)]
            )
            for name, f in (("all", None), ("filtered", filters))
        }
        procs += peers.values()
        time.sleep(1.5)
        cpu0, t0 = proc_cpu_s(daemon.pid), time.monotonic()
        peer0 = {k: proc_cpu_s(p.pid) for k, p in peers.items()}
        ecu = subprocess.Popen(
            [BIN / "virtual-ecu", "run", "-i", "udp_multicast", "-c", group, "--scenario", scen,
             "--quiet"],
            env=env,
        )  # fmt: skip
        procs.append(ecu)
        lat, intra = [], []
        t_last_ac: list[float] = []
        t_ap = None
        deadline = time.monotonic() + seconds + 30
        while ecu.poll() is None and time.monotonic() < deadline:
            m = listener.recv(0.1)
            if m is None:
                continue
            if m.arbitration_id == 0x100:
                t_ap = m.timestamp
            elif m.arbitration_id == 0x101:
                t_last_ac.append(m.timestamp)
                if t_ap is not None:
                    intra.append(m.timestamp - t_ap)
            elif m.arbitration_id == 0x6F1 and t_last_ac:
                lat.append(m.timestamp - t_last_ac.pop(0))
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            m = listener.recv(0.05)
            if m is not None and m.arbitration_id == 0x6F1 and t_last_ac:
                lat.append(m.timestamp - t_last_ac.pop(0))
        cpu1, t1 = proc_cpu_s(daemon.pid), time.monotonic()
        peer1 = {k: proc_cpu_s(p.pid) for k, p in peers.items()}
        daemon.send_signal(signal.SIGTERM)
        _, _status, ru = os.wait4(daemon.pid, 0)
        daemon.returncode = _status
    wall = t1 - t0
    return {
        "wall_s": wall, "samples": len(lat), "compiled": started.get("compiled"), "uds": uds,
        "diagd_pct": 100 * (cpu1 - cpu0) / wall,
        "peer_pct": {k: 100 * (peer1[k] - peer0[k]) / wall for k in peers},
        "life_cpu_s": ru.ru_utime + ru.ru_stime, "rss_mib": ru.ru_maxrss / 1024,
        "lat_ms": np.array(lat) * 1e3, "intra_ms": np.array(intra) * 1e3,
    }  # fmt: skip


def print_udp(r: dict[str, Any]) -> None:
    d, peer = r["diagd_pct"], r["peer_pct"]
    print(
        f"udp_multicast, {r['wall_s']:.1f} s at 50 Hz: {r['samples']} samples with a "
        f"DIAG_Residuals frame, compiled step: {r['compiled']}, UDS server: {r['uds']}"
    )
    print(
        f"  diagd CPU: {d:.2f} % of a core (process life incl. start-up: {r['life_cpu_s']:.2f} s)"
    )
    print(
        f"  peers, bare python-can receivers: of the same frames (diagd's filters, in the "
        f"kernel) {peer['filtered']:.2f} % (diagd = {d / max(peer['filtered'], 1e-9):.1f}x); "
        f"of all the traffic {peer['all']:.2f} % (diagd = {d / max(peer['all'], 1e-9):.1f}x)"
    )
    print(f"  last frame -> DIAG_Residuals on the bus: {pct(r['lat_ms'])}")
    print(f"  the bus's floor (AirPath -> Actuation of one sample): {pct(r['intra_ms'])}")
    print(f"  diagd peak RSS: {r['rss_mib']:.1f} MiB")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--bus", choices=("virtual", "udp_multicast", "both"), default="virtual")
    ap.add_argument("--seconds", type=float, default=30.0, help="bus time to measure (real time)")
    ap.add_argument("--uds", action="store_true", help="udp_multicast: diagd with its UDS server")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.bus in ("virtual", "both"):
        print_virtual(run_virtual(args.seconds))
    if args.bus in ("udp_multicast", "both"):
        print_udp(run_udp(args.seconds, uds=args.uds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
