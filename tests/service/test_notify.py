"""sd_notify, spoken by diagd itself: against a real Unix datagram socket set as NOTIFY_SOCKET."""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from diagd.runtime.notify import SystemdNotify, status_line
from tests.service.helpers import (
    SHORT_SCENARIO,
    NotifyListener,
    bus_args,
    events,
    run_ecu,
    start_daemon,
    stop,
    wait_for,
)


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_messages_reach_the_socket(tmp_path, abstract):
    name = f"diagd-test-{os.getpid()}-{time.monotonic_ns()}"
    listener = NotifyListener(tmp_path / "notify", abstract=name if abstract else None)
    try:
        sd = SystemdNotify({"NOTIFY_SOCKET": listener.address})
        assert sd.enabled and sd.watchdog_interval_s is None
        assert sd.ready("up") and sd.watchdog() and sd.status("a\nb") and sd.reloading()
        assert sd.stopping()
        assert wait_for(lambda: len(listener.messages) == 5, 2)
        msgs = [m for _, m in listener.messages]
        assert msgs[0] == "READY=1\nSTATUS=up" and msgs[1] == "WATCHDOG=1"
        assert msgs[2] == "STATUS=a b"  # one line: a newline would start another assignment
        assert msgs[3].startswith("RELOADING=1\nMONOTONIC_USEC=") and msgs[4] == "STOPPING=1"
        sd.close()
    finally:
        listener.close()


def test_without_systemd_nothing_is_sent_and_nothing_fails():
    sd = SystemdNotify({})
    assert not sd.enabled and not sd.ready() and not sd.watchdog() and sd.errors == 0
    gone = SystemdNotify({"NOTIFY_SOCKET": "/nonexistent/notify"})
    assert not gone.ready() and gone.errors == 1  # counted, not raised


def test_watchdog_interval_is_half_the_period_for_this_process_only():
    assert SystemdNotify({"WATCHDOG_USEC": "10000000"}).watchdog_interval_s == 5.0
    mine = {"WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid())}
    assert SystemdNotify(mine).watchdog_interval_s == pytest.approx(0.2)
    other = {"WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert SystemdNotify(other).watchdog_interval_s is None
    assert SystemdNotify({"WATCHDOG_USEC": "junk"}).watchdog_interval_s is None


def test_a_reader_that_does_not_read_never_blocks_the_daemon(tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "full"))
    try:
        sd = SystemdNotify({"NOTIFY_SOCKET": str(tmp_path / "full")})
        t0 = time.monotonic()
        for _ in range(2000):
            sd.watchdog()
        assert time.monotonic() - t0 < 2.0
        assert sd.errors > 0 and sd.sent > 0  # the queue filled: dropped, counted
    finally:
        sock.close()


def test_status_line():
    assert status_line("running", 49.96, ["P0106", "U0100"]) == (
        "running, 50.0 samples/s, confirmed DTCs: P0106 U0100"
    )
    assert "no communication (U0100)" in status_line("no_communication", 0.0, [])


def test_daemon_ready_watchdog_through_silence_status_and_stopping(tmp_path):
    """READY once started, WATCHDOG=1 every WATCHDOG_USEC/2 while frames come and after they
    stop (U0100 is a DTC, not a hang), STATUS= with samples/s, STOPPING=1 on SIGTERM."""
    listener = NotifyListener(tmp_path / "notify")
    env = dict(os.environ, NOTIFY_SOCKET=listener.address, WATCHDOG_USEC="300000")
    scen = tmp_path / "short.toml"
    scen.write_text(SHORT_SCENARIO.format(samples=250))
    bus = bus_args()
    daemon, ev = start_daemon(bus, tmp_path, "-q", env=env)
    try:
        assert wait_for(lambda: listener.times("READY=1"), 10), listener.messages
        run_ecu(bus, "--scenario", scen, speed="5")  # 1 s of frames, then silence
        assert wait_for(lambda: any(e["event"] == "communication_lost" for e in events(ev)), 10)
        time.sleep(1.0)  # a second of silence with the heartbeat going on
        rc, err = stop(daemon, signal.SIGTERM)
        t_stop = time.monotonic()
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert rc == 0, err
    assert wait_for(lambda: listener.times("STOPPING=1"), 2)
    listener.close()
    ready, stopping = listener.times("READY=1"), listener.times("STOPPING=1")
    assert len(ready) == 1 and len(stopping) == 1 and ready[0] < stopping[0] <= t_stop
    beats = [t for t in listener.times("WATCHDOG=1") if ready[0] <= t <= stopping[0]]
    span = stopping[0] - ready[0]
    gaps = [b - a for a, b in zip(beats, beats[1:], strict=False)]
    # every 0.15 s: never a gap near the 0.3 s period, on a shared 2-core machine too
    assert len(beats) >= span / 0.15 * 0.6, (len(beats), span)
    assert max(gaps) < 0.3, max(gaps)
    assert min(gaps) > 0.1, min(gaps)  # not faster than asked either
    statuses = listener.fields("STATUS")
    assert any("samples/s" in s and s.startswith("running") for s in statuses), statuses
    assert any(s.startswith("no communication (U0100)") for s in statuses), statuses
