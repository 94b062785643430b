"""Shared by the service tests: the daemon and the virtual ECU as processes over udp_multicast
on a loopback-only (interface-local ff11::) group with a port of their own, and a listener for
the sd_notify datagrams."""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

BIN = Path(sys.executable).parent
SHORT_SCENARIO = """\
name = "short"
samples = {samples}
sample_time = 0.02
seed = 4242
[excitation]
throttle_deg = [20.0, 60.0]
hold_s = [0.2, 2.0]
fuel = "feedforward"
[noise]
sensor_rel_sd = 0.002
"""
FAULT_SCENARIO = (
    SHORT_SCENARIO
    + """\
[[fault]]
kind = "map_sensor"
start = 600
stop = 900
magnitude = 0.15
"""
)


def bus_args() -> list[str]:
    """``-i udp_multicast -c GROUP --port PORT``, unique per call (parallel runs never meet)."""
    group = f"ff11::{random.randint(1, 0xFFFF):x}:{os.getpid() & 0xFFFF:x}"
    return ["-i", "udp_multicast", "-c", group, "--port", str(random.randint(40000, 60000))]


def events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]


def wait_for(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step_s)
    return False


def start_daemon(bus: list[str], tmp: Path, *extra, env=None) -> tuple[subprocess.Popen, Path]:
    ev = tmp / "events.jsonl"
    cmd = [BIN / "diagd", *bus, "--events", ev, "--store", tmp / "dtc.sqlite3",
           "--max-runtime", "90", *extra]  # fmt: skip
    p = subprocess.Popen(
        [str(c) for c in cmd],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    ok = wait_for(
        lambda: any(e["event"] == "started" for e in events(ev)) or p.poll() is not None, 60
    )
    if not ok or p.poll() is not None:
        p.kill()
        raise AssertionError(f"diagd did not start: {p.communicate(timeout=10)[1]}")
    return p, ev


def run_ecu(bus: list[str], *args, speed: str = "10", timeout: float = 60) -> None:
    r = subprocess.run(
        [str(BIN / "virtual-ecu"), "run", *bus, "--speed", speed, "--quiet", *map(str, args)],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr


def stop(p: subprocess.Popen, sig: int = 15) -> tuple[int, str]:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate(timeout=10)
        raise AssertionError(f"diagd did not stop: {err}") from None
    return p.returncode, err


class NotifyListener:
    """A Unix datagram socket (a path, or an abstract name) collecting (monotonic time, message)
    in a thread, as systemd would; ``env`` is what the daemon needs to find it."""

    def __init__(self, path: Path | None = None, abstract: str | None = None) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract is not None:
            self.sock.bind("\0" + abstract)
            self.address = "@" + abstract
        else:
            assert path is not None
            self.sock.bind(str(path))
            self.address = str(path)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, assignment: str) -> list[float]:
        return [t for t, m in self.messages if assignment in m.split("\n")]

    def fields(self, key: str) -> list[str]:
        out = []
        for _, m in self.messages:
            out += [line.split("=", 1)[1] for line in m.split("\n") if line.startswith(key + "=")]
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()
