"""diagd monitor: real encoded frames through the state updater and the renderer, bad frames,
and the command itself on python-can's virtual bus and over udp_multicast (a second process)."""

import fcntl
import os
import pty
import random
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time

import can
import pytest

from diagd.can.dbc import AIRPATH_ID, DTC_ID, RESIDUALS_ID, load_database
from diagd.can.txframes import TxEncoder
from diagd.cli import main
from diagd.dtc.table import encode_dtc
from diagd.views.monitor import BAR_WIDTH, BusMonitor, Thresholds, render, residual_bar
from virtual_ecu.frames import messages
from virtual_ecu.scenario import Scenario
from virtual_ecu.simulate import simulate

DB = load_database()
TX = TxEncoder(DB)
TH = Thresholds(hi=(0.03, 0.04, 0.09), lo=(0.03, 0.03, 0.1), combined=0.1, source="test")
SIM = simulate(Scenario(name="mon", samples=40, seed=3))


def _number(lines, label):
    """The number printed right after ``label`` anywhere in the view."""
    for ln in lines:
        m = re.search(re.escape(label) + r"\s+([-+]?\d+\.\d+)", ln)
        if m:
            return float(m.group(1))
    raise AssertionError(f"{label!r} not in view")


def _frames():
    """ECU frames of a short run, then what diagd would send: residuals and two DTC reports."""
    out = list(messages(SIM, start_time=100.0))
    out.append(TX.residuals((0.01, 0.055, -0.02), 0.06))
    out.append(TX.dtc(encode_dtc("P0106"), 0x2F, "map_sensor", 0.93, 2, 127))
    out.append(TX.dtc(encode_dtc("P2279"), 0x28, "air_leak", 0.0, 1, -128))
    out.append(TX.status("running", 1, 1234, 5, 617))
    return out


def test_real_frames_render_signals_residuals_dtcs_status():
    mon = BusMonitor(DB, TH, bus="virtual:test", now_s=0.0)
    for k, msg in enumerate(_frames()):
        mon.feed(msg, now_s=1.0 + 0.001 * k)
    now = 1.5
    lines = render(mon.state, now, width=120)
    text = "\n".join(lines)
    # Signals: the last sample of the simulation, within the DBC resolution.
    assert _number(lines, "engine speed") == pytest.approx(SIM.speed_rpm[-1], abs=0.25)
    assert _number(lines, "manifold pressure") == pytest.approx(SIM.map_kpa[-1], abs=0.01)
    assert _number(lines, "manifold temperature") == pytest.approx(SIM.mat_degc[-1], abs=0.01)
    assert _number(lines, "throttle angle") == pytest.approx(SIM.throttle_deg[-1], abs=0.01)
    assert _number(lines, "fuel mass flow") == pytest.approx(SIM.fuel_gps[-1], abs=1e-4)
    assert f"alive counter {39 % 16}" in text
    # Residuals: pressure 0.055 is over +0.04, the others are inside, combined 0.06 < 0.1.
    res = {ln.split()[0]: ln for ln in lines if ln.startswith("  ") and "[" in ln}
    assert "ABOVE" in res["pressure"] and "+0.055" in res["pressure"]
    assert "ABOVE" not in res["speed"] and "ok" in res["speed"]
    assert "ABOVE" not in res["combined"] and "0.060" in res["combined"]
    assert "-0.030/+0.040" in res["pressure"]
    # DTC table: code, status byte with its bits, class, confidence, occurrence, FDC, age.
    p0106 = next(ln for ln in lines if ln.strip().startswith("P0106"))
    assert "0x2F" in p0106 and "TF TFTOC PDTC CDTC TFSLC" in p0106
    assert "map_sensor" in p0106 and "93.0%" in p0106 and " 127 " in p0106
    assert "Manifold Absolute Pressure" in p0106  # the meaning, on a wide view
    assert re.search(r"\s2\s+127", p0106)  # occurrence 2, FDC 127
    p2279 = next(ln for ln in lines if ln.strip().startswith("P2279"))
    assert "0x28" in p2279 and "CDTC TFSLC" in p2279 and "TF " not in p2279 and "-128" in p2279
    assert "testFailedSinceLastClear" in text  # the bits spelled out
    # Heartbeat.
    assert "daemon running, active DTCs 1, frames accepted 1234, rejected 5, samples 617" in text
    assert " 0 bad" in lines[0] and "STALE" not in text
    # Nothing is fresh five seconds later.
    later = "\n".join(render(mon.state, now + 5.0))
    assert later.count("STALE") == 3


def test_bad_frames_are_counted_and_change_nothing():
    mon = BusMonitor(DB, TH, now_s=0.0)
    good = list(messages(SIM))[:2]
    for m in good:
        mon.feed(m, 0.1)
    before = dict(mon.state.signals)
    bad_crc = bytearray(good[0].data)
    bad_crc[3] ^= 0x40  # flip a pressure bit, CRC now wrong
    mon.feed(can.Message(arbitration_id=AIRPATH_ID, data=bad_crc, is_extended_id=False), 0.2)
    mon.feed(can.Message(arbitration_id=RESIDUALS_ID, data=b"\x01\x02", is_extended_id=False), 0.3)
    mon.feed(can.Message(arbitration_id=DTC_ID, data=b"\x00" * 3, is_extended_id=False), 0.3)
    mon.feed(can.Message(arbitration_id=0x7E8, data=b"\x02\x41\x00", is_extended_id=False), 0.4)
    mon.feed(can.Message(arbitration_id=AIRPATH_ID, data=bad_crc, is_extended_id=True), 0.4)
    st = mon.state
    assert st.signals == before
    assert st.bad_frames == 3 and st.other_frames == 2 and st.total_frames == 7
    assert st.residuals is None and not st.dtcs
    assert "DIAG_DTC: 3 bytes, want 8" in st.last_bad
    head = render(st, 1.0)[:2]
    assert "7 frames, 3 bad, 2 other" in head[0] and "last bad frame: 0x6F0" in head[1]


def test_residual_bar_marks_thresholds_and_clips():
    n = BAR_WIDTH
    mid, half = 1 + n // 2, n // 2  # index of zero in the string ("[" first)
    b = residual_bar(0.0, 0.03, 0.03, 0.06)
    assert len(b) == n + 2 and b[mid] == "0" and b.count(":") == 2
    # Threshold marks are symmetric at half the span; an over-threshold value crosses its mark.
    assert b.index(":") == mid - round(half / 2) and b.rindex(":") == mid + round(half / 2)
    over = residual_bar(0.045, 0.03, 0.03, 0.06)
    assert "|" in over and over.rindex("#") > over.index("|")
    assert residual_bar(1.0, 0.03, 0.03, 0.06).endswith(">]")
    assert residual_bar(-1.0, 0.03, 0.03, 0.06).startswith("[<")
    one = residual_bar(0.05, None, 0.1, 0.2)
    # A quarter of the scale fills a quarter of the cells; the threshold (half) is marked.
    assert one[1:].index(" ") == round(n / 4) and one.index(":") == 1 + round(n / 2)
    assert residual_bar(float("nan"), 0.03, 0.03, 0.06)[mid] == "0"


def test_render_without_data_or_thresholds():
    mon = BusMonitor(DB, None, bus="x", now_s=0.0)
    text = "\n".join(render(mon.state, 0.5))
    assert "no ECM_AirPath" in text and "no DIAG_Residuals" in text and "no DIAG_DTC" in text
    mon.feed(TX.residuals((0.5, 0.0, 0.0), 0.5), 0.6)
    mon.state.no_thresholds_why = "model.json: made for another DBC"
    text = "\n".join(render(mon.state, 0.7))
    assert "no thresholds: model.json: made for another DBC" in text and "ABOVE" not in text


def _send_in_thread(bus, frames, period_s, stop):
    def go():
        while not stop.is_set():
            for m in frames:
                if stop.is_set():
                    return
                bus.send(m)
                time.sleep(period_s)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def test_monitor_command_on_virtual_bus_is_read_only(capsys):
    channel = f"mon-{os.getpid()}-{random.randint(0, 1 << 30)}"
    sender = can.Bus(interface="virtual", channel=channel)
    observer = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    frames = _frames()
    t = _send_in_thread(sender, frames, 0.002, stop)
    try:
        t0 = time.monotonic()
        rc = main(["monitor", "-i", "virtual", "-c", channel, "--once", "--duration", "0.5"])
        took = time.monotonic() - t0
    finally:
        stop.set()
        t.join(2)
    out = capsys.readouterr().out
    assert rc == 0 and 0.45 < took < 5
    assert "\x1b[" not in out  # not a terminal: a plain snapshot
    assert f"channel {channel}" in out
    assert "P0106" in out and "ABOVE" in out and "daemon running" in out
    assert "engine speed" in out and "no ECM_AirPath" not in out
    # Read-only: everything on the bus came from the sender.
    seen = 0
    while (m := observer.recv(timeout=0)) is not None:
        assert any(bytes(m.data) == bytes(f.data) for f in frames)
        seen += 1
    assert seen > 50
    sender.shutdown()
    observer.shutdown()


def _read_until(fd, want: bytes, timeout_s: float) -> bytes:
    buf = b""
    t_end = time.monotonic() + timeout_s
    while want not in buf and time.monotonic() < t_end:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            buf += chunk
    return buf


def test_live_view_in_a_terminal_over_udp_multicast_then_ctrl_c():
    """A second process on a pseudo-terminal: live redraws with decoded data, Ctrl-C exits 0
    and gives the terminal back (cursor shown, alternate screen left), then prints the view."""
    port = random.randint(40000, 60000)
    group = f"ff11::{random.randint(1, 0xFFFF):x}:{os.getpid() & 0xFFFF:x}"
    from diagd.can.busconfig import open_bus, resolve_bus_config

    sender = open_bus(resolve_bus_config("udp_multicast", group, port=port))
    stop = threading.Event()
    t = _send_in_thread(sender, _frames(), 0.002, stop)
    master, slave = pty.openpty()
    # The classic 80x24 terminal: the whole view has to fit.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "diagd", "monitor", "--interface", "udp_multicast",
             "--channel", group, "--port", str(port), "--duration", "30"],
            stdin=slave, stdout=slave, stderr=subprocess.PIPE, close_fds=True,
        )  # fmt: skip
        os.close(slave)
        seen = _read_until(master, b"frames accepted 1234", 30)
        redraws_before = seen.count(b"\x1b[H")
        seen += _read_until(master, b"\x1b[H" * 0 + b"Ctrl-C quits", 5)
        proc.send_signal(signal.SIGINT)
        seen += _read_until(master, b"\x1b[?1049l", 10)
        seen += _read_until(master, b"heartbeat-never", 1.5)  # the final snapshot
        rc = proc.wait(timeout=10)
        err = proc.stderr.read().decode()
    finally:
        stop.set()
        t.join(2)
        sender.shutdown()
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    text = seen.decode("utf-8", "replace")
    assert rc == 0, err
    assert "Traceback" not in err
    assert redraws_before >= 1 and "\x1b[?1049h" in text  # full-screen redraws
    live, _, after = text.rpartition("\x1b[?1049l")
    assert "\x1b[?25h" in live[-40:]  # cursor shown again before leaving the screen
    assert "\x1b[31m" in live  # colour on a terminal: an ABOVE mark / failing DTC in red
    last = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", live.rsplit("\x1b[H", 1)[1])
    rows = last.replace("\r", "").split("\n")
    assert len(rows) <= 24 and max(len(r) for r in rows) < 80
    assert any("frames accepted 1234" in r for r in rows)
    assert "P0106" in after and "map_sensor" in after and "engine speed" in after
    assert "\x1b[" not in after  # the snapshot left behind is plain text


def test_bus_that_cannot_open_is_one_line(capsys, monkeypatch):
    for k in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(k)
    rc = main(["monitor", "-i", "not_an_interface", "--once"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "not_an_interface" in err


def test_explicit_bad_model_is_one_line(tmp_path, capsys):
    bad = tmp_path / "nope.npz"
    rc = main(["monitor", "-i", "virtual", "--model", str(bad), "--once"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "nope" in err


def test_bus_that_fails_while_watching_is_shown_not_fatal():
    from diagd.cli.monitor import watch

    channel = f"mon-fail-{os.getpid()}-{random.randint(0, 1 << 30)}"
    bus = can.Bus(interface="virtual", channel=channel)
    sender = can.Bus(interface="virtual", channel=channel)
    mon = BusMonitor(DB, TH, now_s=time.time())
    for m in _frames()[:4]:
        sender.send(m)
    stop = threading.Event()
    draws = []
    # The bus goes away under the monitor (python-can raises CanOperationError from then on).
    threading.Timer(0.3, bus.shutdown).start()
    watch(bus, mon, duration_s=1.2, draw=draws.append, stop=stop)
    st = mon.state
    assert st.total_frames == 4 and st.bus_errors >= 1
    assert "CanOperationError" in st.last_bus_error
    assert len(draws) >= 3  # kept redrawing after the failure
    assert "bus errors" in "\n".join(render(st, time.time()))
    sender.shutdown()
