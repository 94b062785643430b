"""Live daemon at 50 Hz: latency, CPU and memory, with real processes on udp_multicast.

    .venv/bin/python bench/bench_live.py [--seconds S]

Three processes on one loopback-only bus (own ff11:: group and port): `virtual-ecu run` in real
time (50 samples/s), `diagd` (the daemon under test), and this script as a listener. Measured:
- latency from a sample's last frame (ECM_Actuation, 0x101) to its DIAG_Residuals frame (0x6F1),
  both timestamped by this listener's socket (one clock): median, p99, max;
  the peer figure is the same listener's view of ECM_AirPath -> ECM_Actuation within a sample
  (one process's two back-to-back sends: the bus's own floor);
- diagd's CPU time per second of bus time (user + system, from wait4), as % of one core;
- diagd's peak resident memory (ru_maxrss).
Aims (issue 4): p99 latency under 2 ms; CPU under 3 % of a core; memory reported.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diagd.can.busconfig import open_bus, resolve_bus_config

BIN = Path(sys.executable).parent
CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process, from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=30.0, help="bus time to measure (real time)")
    args = ap.parse_args()
    port = random.randint(40000, 60000)
    group = f"ff11::{random.randint(1, 0xFFFF):x}:beef"
    env = dict(os.environ, CAN_CONFIG=json.dumps({"port": port}))
    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    listener = open_bus(resolve_bus_config(interface="udp_multicast", channel=group, port=port))

    daemon = subprocess.Popen(
        [BIN / "diagd", "-i", "udp_multicast", "-c", group, "--store", tmp / "dtc.sqlite3",
         "--events", tmp / "events.jsonl", "--no-uds", "-q"],
        env=env,
    )  # fmt: skip
    t_wait = time.monotonic() + 60
    while time.monotonic() < t_wait and not (tmp / "events.jsonl").exists():
        time.sleep(0.05)
    time.sleep(0.5)
    samples = int(args.seconds / 0.02)
    scen = tmp / "bench.toml"
    scen.write_text(f'name = "bench"\nsamples = {samples}\nseed = 7\n')
    # Peer: a bare python-can receiver on the same bus (recv in a loop, nothing else): the
    # transport's own CPU floor on this machine, measured over the same window.
    peer = subprocess.Popen(
        [sys.executable, "-c",
         "import sys; from diagd.can.busconfig import open_bus, resolve_bus_config\n"
         f"b = open_bus(resolve_bus_config(interface='udp_multicast', channel='{group}', port={port}))\n"
         "while True: b.recv(1.0)"],
    )  # fmt: skip
    time.sleep(1.0)
    cpu0, t0 = proc_cpu_s(daemon.pid), time.monotonic()
    peer0 = proc_cpu_s(peer.pid)
    ecu = subprocess.Popen(
        [BIN / "virtual-ecu", "run", "-i", "udp_multicast", "-c", group, "--scenario", scen,
         "--quiet"],
        env=env,
    )  # fmt: skip
    lat, intra = [], []
    t_last_ac = []
    t_ap = None
    deadline = time.monotonic() + args.seconds + 30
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
    peer1 = proc_cpu_s(peer.pid)
    peer.kill()
    peer.wait()
    daemon.send_signal(signal.SIGTERM)
    _, status, ru = os.wait4(daemon.pid, 0)
    listener.shutdown()
    cpu_s = ru.ru_utime + ru.ru_stime
    lat_ms = np.array(lat) * 1e3
    intra_ms = np.array(intra) * 1e3
    print(f"bus time {args.seconds:.0f} s at 50 Hz, {len(lat)} samples with a DIAG_Residuals frame")
    print(
        f"latency last frame -> DIAG_Residuals: median {np.median(lat_ms):.3f} ms, "
        f"p99 {np.percentile(lat_ms, 99):.3f} ms, max {lat_ms.max():.3f} ms"
    )
    print(
        f"peer (bus floor, AirPath -> Actuation of one sample): median "
        f"{np.median(intra_ms):.3f} ms, p99 {np.percentile(intra_ms, 99):.3f} ms"
    )
    print(
        f"diagd CPU while the bus ran: {cpu1 - cpu0:.2f} s over {t1 - t0:.1f} s = "
        f"{100 * (cpu1 - cpu0) / (t1 - t0):.2f} % of a core "
        f"(whole process life incl. start-up: {cpu_s:.2f} s)"
    )
    peer_pct = 100 * (peer1 - peer0) / (t1 - t0)
    print(
        f"peer, a bare python-can receiver on the same bus: {peer_pct:.2f} % of a core "
        f"(diagd = {(cpu1 - cpu0) / max(peer1 - peer0, 1e-9):.1f}x the bare receiver)"
    )
    print(f"diagd peak RSS: {ru.ru_maxrss / 1024:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
