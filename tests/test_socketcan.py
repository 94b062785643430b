"""Real SocketCAN on vcan0: python-can, can-utils and cantools first, then diagd end to end.

Every test here is marked ``socketcan`` and skipped where ``/sys/class/net/vcan0`` is missing
(tests/conftest.py), so the ordinary lane stays green. Run them in the VM lane
(``tests/vm/vcan-pytest.sh``) or on Linux with a vcan0 (docs/socketcan.md):

    .venv/bin/python -m pytest -m socketcan -o addopts='' tests/test_socketcan.py

Nothing is mocked: the kernel's vcan driver carries the frames, ``candump`` (can-utils) captures
them, ``cantools decode`` reads the capture, and diagd and virtual-ecu run as separate processes.
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest

from diagd.busconfig import BusOpenError, open_bus, resolve_bus_config
from diagd.dbc import ACTUATION_ID, AIRPATH_ID, default_dbc_path, e2e_profiles, load_database

pytestmark = pytest.mark.socketcan

CHANNEL = "vcan0"
# Generous: under the VM lane's software emulation a Python start-up alone takes seconds.
PROC_TIMEOUT_S = 300.0


def std(arbitration_id: int, data: bytes) -> can.Message:
    """A classic 11-bit frame (python-can's Message defaults to a 29-bit ID)."""
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def socketcan_bus(**kwargs) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


def receive_all(bus: can.BusABC, quiet_s: float = 1.0) -> list[can.Message]:
    """Frames received until the bus has been quiet for ``quiet_s`` seconds."""
    out = []
    while (msg := bus.recv(timeout=quiet_s)) is not None:
        out.append(msg)
    return out


def _raw_receivers(channel: str) -> int:
    """Unfiltered CAN receivers the kernel has registered on ``channel`` (candump is one)."""
    text = Path("/proc/net/can/rcvlist_all").read_text()
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


@contextmanager
def candump(path: Path) -> Iterator[subprocess.Popen]:
    """``candump -L vcan0 > path`` while the block runs; all of it is on disk afterwards.

    Waits until candump's socket is registered with the kernel before yielding, so no frame sent
    in the block is missed, and until the file has stopped growing before stopping candump.
    ``stdbuf -oL`` makes candump write each line at once, so "stopped growing" means drained.
    """
    if shutil.which("candump") is None:
        pytest.skip("candump not found (apt-get install can-utils)")
    before = _raw_receivers(CHANNEL)
    with path.open("wb") as out:
        proc = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", CHANNEL], stdout=out)
    try:
        deadline = time.monotonic() + 30
        while _raw_receivers(CHANNEL) <= before:
            assert proc.poll() is None, f"candump exited early with {proc.returncode}"
            assert time.monotonic() < deadline, "candump did not open vcan0 within 30 s"
            time.sleep(0.02)
        yield proc
        wait_until_file_quiet(path)
    finally:
        proc.send_signal(signal.SIGINT)  # candump's normal way out: flushes and exits 0
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, f"candump exited with {proc.returncode}"


def wait_until_file_quiet(path: Path, quiet_s: float = 0.5, limit_s: float = 30.0) -> None:
    """Return once ``path`` has not grown for ``quiet_s`` seconds (or after ``limit_s``)."""
    size, since, start = -1, time.monotonic(), time.monotonic()
    while time.monotonic() - start < limit_s:
        now_size = path.stat().st_size
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.05)


def read_candump_log(path: Path) -> list[can.Message]:
    with can.CanutilsLogReader(str(path)) as reader:
        return list(reader)


def frame_key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def cantools_decode(capture: Path) -> list[str]:
    """Lines of ``cantools decode --single-line dbc/engine.dbc < capture`` (the real CLI)."""
    with capture.open("rb") as stdin:
        done = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "--single-line", str(default_dbc_path())],
            stdin=stdin,
            capture_output=True,
            text=True,
            timeout=PROC_TIMEOUT_S,
        )
    assert done.returncode == 0, f"cantools decode failed: {done.stderr}"
    return done.stdout.splitlines()


def undecoded_lines(lines: list[str], names: set[str]) -> list[str]:
    """Lines that cantools did not decode as one of ``names`` (unknown IDs, bad lengths, junk)."""
    pattern = re.compile(r" :: (\w+)\(")
    return [ln for ln in lines if not ((m := pattern.search(ln)) and m.group(1) in names)]


# --- python-can, can-utils and cantools on the real vcan0 -------------------------------------


def test_python_can_round_trip_with_kernel_filters():
    std_filter = {"can_id": AIRPATH_ID, "can_mask": 0x7FF, "extended": False}
    ext_filter = {"can_id": 0x18DAF1E9, "can_mask": 0x1FFFFFFF, "extended": True}
    sent = [
        can.Message(arbitration_id=AIRPATH_ID, data=b"\x01\x02\x03\x04", is_extended_id=False),
        can.Message(arbitration_id=0x123, data=b"\xff", is_extended_id=False),  # filtered out
        can.Message(arbitration_id=0x18DAF1E9, data=b"\xde\xad", is_extended_id=True),
        # Same ID as the standard filter but 29-bit: the "extended": False filter rejects it.
        can.Message(arbitration_id=AIRPATH_ID, data=b"\x09", is_extended_id=True),
        can.Message(arbitration_id=AIRPATH_ID, data=bytes(range(8)), is_extended_id=False),
    ]
    with socketcan_bus(can_filters=[std_filter, ext_filter]) as rx, socketcan_bus() as tx:
        for msg in sent:
            tx.send(msg)
        got = receive_all(rx)
        own = tx.recv(timeout=0.2)
    assert [frame_key(m) for m in got] == [frame_key(sent[i]) for i in (0, 2, 4)]
    assert all(m.channel == CHANNEL for m in got)
    assert own is None, "a socketcan bus must not receive its own frames by default"
    # Real SocketCAN behaviour worth knowing (reference pitfall 8): frames from another socket
    # on the same host carry MSG_DONTROUTE, so python-can reports them as is_rx=False. On vcan
    # that is every frame: a daemon must not drop frames because is_rx is False.
    assert all(m.is_rx is False for m in got)


def test_candump_captures_python_can_frames(tmp_path):
    capture = tmp_path / "candump.log"
    sent = [
        std(0x100, bytes.fromhex("0011223344556677")),
        std(0x7FF, b""),
        can.Message(arbitration_id=0x01ABCDEF, data=b"\xde\xad", is_extended_id=True),
        std(0x6F0, bytes.fromhex("0336090100c80105")),
    ]
    with candump(capture), socketcan_bus() as tx:
        for msg in sent:
            tx.send(msg)
    lines = capture.read_text().splitlines()
    assert len(lines) == len(sent), lines
    assert all(re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3,8}#[0-9A-F]*", ln) for ln in lines)
    assert lines[2].split()[2] == "01ABCDEF#DEAD"  # 29-bit IDs are written with 8 digits
    got = read_candump_log(capture)
    assert [frame_key(m) for m in got] == [frame_key(m) for m in sent]
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] < 30


def ecm_frames(n_samples: int) -> list[tuple[can.Message, dict]]:
    """E2E-protected ECM_AirPath/ECM_Actuation pairs, as the virtual ECU would send them."""
    db = load_database()
    e2e = e2e_profiles(db)
    out = []
    for k in range(n_samples):
        for name, values in (
            (
                "ECM_AirPath",
                {
                    "ManifoldPressure": 40.0 + 0.5 * k,
                    "ManifoldTemperature": 25.0 + 0.1 * k,
                    "EngineSpeed": 800.0 + 25.0 * k,
                },
            ),
            ("ECM_Actuation", {"ThrottleAngle": 20.0 + 0.25 * k, "FuelMassFlow": 1.0 + 0.01 * k}),
        ):
            msg_def = db.get_message_by_name(name)
            raw = msg_def.encode({"CRC": 0, "AliveCounter": 0, **values})
            data = e2e[msg_def.frame_id].protect(raw, k % 16)
            out.append((std(msg_def.frame_id, data), values))
    return out


def test_cantools_decode_reads_a_vcan0_capture_of_ecm_frames(tmp_path):
    capture = tmp_path / "ecm.log"
    frames = ecm_frames(40)
    with candump(capture), socketcan_bus() as tx:
        for msg, _ in frames:
            tx.send(msg)
    # What travelled the kernel still carries valid E2E protection and counters.
    e2e = e2e_profiles(load_database())
    got = read_candump_log(capture)
    assert [frame_key(m) for m in got] == [frame_key(m) for m, _ in frames]
    assert all(e2e[m.arbitration_id].check(m.data) for m in got)
    assert [e2e[m.arbitration_id].counter(m.data) for m in got[::2]] == [k % 16 for k in range(40)]

    lines = cantools_decode(capture)
    assert len(lines) == len(frames)
    assert undecoded_lines(lines, {"ECM_AirPath", "ECM_Actuation"}) == []
    # The decoded physical values are the ones encoded (to the DBC's resolution).
    for line, (msg, values) in zip(lines, frames, strict=True):
        assert f"{msg.arbitration_id:03X}#" in line
        for signal_name, value in values.items():
            m = re.search(rf"{signal_name}: (-?[\d.]+)", line)
            assert m is not None, line
            assert float(m.group(1)) == pytest.approx(value, abs=0.011), (signal_name, line)


def test_busconfig_open_bus_on_vcan0_sends_and_receives():
    cfg = resolve_bus_config(interface="socketcan", channel=CHANNEL)
    assert cfg["interface"] == "socketcan" and cfg["channel"] == CHANNEL
    with open_bus(cfg) as bus, socketcan_bus() as peer:
        bus.send(std(ACTUATION_ID, b"\x00" * 8))
        got = peer.recv(timeout=2.0)
        peer.send(std(AIRPATH_ID, b"\x11" * 8))
        back = bus.recv(timeout=2.0)
    assert got is not None and frame_key(got) == (ACTUATION_ID, False, b"\x00" * 8)
    assert back is not None and frame_key(back) == (AIRPATH_ID, False, b"\x11" * 8)


def test_busconfig_names_a_missing_socketcan_interface():
    cfg = resolve_bus_config(interface="socketcan", channel="vcan97")
    with pytest.raises(BusOpenError, match="vcan97") as info:
        open_bus(cfg)
    assert "ip link add dev vcan0 type vcan" in str(info.value)  # tells how to create one
