"""Real SocketCAN on vcan0: python-can, can-utils and cantools first, then diagd end to end.

Every test here is marked ``socketcan`` and skipped where ``/sys/class/net/vcan0`` is missing
(tests/conftest.py), so the ordinary lane stays green. Run them in the VM lane
(``tests/vm/vcan-pytest.sh``) or on Linux with a vcan0 (docs/socketcan.md):

    .venv/bin/python -m pytest -m socketcan -o addopts='' tests/test_socketcan.py

Nothing is mocked: the kernel's vcan driver carries the frames, ``candump`` (can-utils) captures
them, ``cantools decode`` reads the capture, and diagd and virtual-ecu run as separate processes.
"""

from __future__ import annotations

import os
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

from diagd.can.busconfig import BusOpenError, open_bus, resolve_bus_config
from diagd.can.dbc import (
    ACTUATION_ID,
    AIRPATH_ID,
    RESIDUALS_ID,
    default_dbc_path,
    e2e_profiles,
    load_database,
)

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


# --- diagd and virtual-ecu as two processes on the real vcan0 ---------------------------------
#
# One live run serves all the tests below (under emulation each Python process costs ~15 s to
# start): candump captures vcan0 while diagd runs and virtual-ecu plays a fault scenario; when
# the ECU is done a udsoncan client reads the DTCs, then diagd is stopped with SIGINT. The tests
# then check the capture, the events, a replay of the capture and the UDS answer.

# Under the VM lane's emulation the daemon's whole pipeline costs ~10 ms a sample (0.2 ms
# natively), and it shares one CPU with the ECU: the paper scenario's 6000 samples would need
# minutes at less than real time. So by default the ECU plays a short scenario of our own, in the
# documented TOML schema (docs/scenarios.md), in real time: two of the paper's faults.
# DIAGD_VCAN_SCENARIO=paper (and DIAGD_VCAN_SPEED=realtime|max|K) run the paper's instead.
SHORT_SCENARIO = """\
name = "vcan-short"
description = "Two of the paper's faults in 30 s: speed sensor +10 %, then MAP sensor +20 %."
samples = 1500
sample_time = 0.02
seed = 1
[excitation]
throttle_deg = [20.0, 60.0]
hold_s = [0.2, 2.0]
fuel = "feedforward"
[noise]
sensor_rel_sd = 0.002
[[fault]]
kind = "speed_sensor"
start = 600
stop = 900
magnitude = 0.1
[[fault]]
kind = "map_sensor"
start = 1100
stop = 1400
magnitude = 0.2
"""
SCENARIO = os.environ.get("DIAGD_VCAN_SCENARIO", "short")
SPEED = os.environ.get("DIAGD_VCAN_SPEED", "1" if SCENARIO == "short" else "realtime")
# Issue 4's DTC per fault kind; the scenario's faults must be confirmed, nothing else but U0100
# (the ECU stops at the end, and diagd reports the silence).
DTC_OF_FAULT = {
    "speed_sensor": "P0336",
    "map_sensor": "P0106",
    "mat_sensor": "P0111",
    "injector": "P026C",
    "air_leak": "P2279",
}
EXPECTED_DTCS = (
    {"P0336", "P0106"} if SCENARIO == "short" else set(DTC_OF_FAULT.values())
)  # paper: all five
CONFIRMED = 0x08  # ISO 14229-1 status bit 3, confirmedDTC
UDS_PHYSICAL_REQUEST_ID = 0x7E1
UDS_RESPONSE_ID = 0x7E9
# What a command that is not there yet prints: diagd's placeholders, argparse on an unknown
# option or subcommand. Anything else that fails is a failure, not a skip.
NOT_BUILT = re.compile(r"not built yet|unrecognized arguments|invalid choice|No module named")


def console_script(name: str) -> str:
    """The project's console script next to this interpreter, else on PATH; skip if neither."""
    here = Path(sys.executable).parent / name
    found = str(here) if here.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -e .)")
    return found


def skip_or_fail(what: str, rc: int, output: str) -> None:
    """A command ended badly: skip if it says it is not built yet, else fail with its output."""
    tail = output.strip()[-2000:]
    if rc == 2 and NOT_BUILT.search(output):
        pytest.skip(f"{what} is not ready yet: {tail.splitlines()[-1] if tail else rc}")
    pytest.fail(f"{what} exited with {rc}:\n{tail}")


def j2012(dtc: int) -> str:
    """SAE J2012 text of a 3-byte DTC (2 bits letter, 2 + 12 bits digits, failure type byte)."""
    code = dtc >> 8
    return f"{'PCBU'[code >> 14]}{(code >> 12) & 3}{code & 0xFFF:03X}"


def read_events(path: Path) -> list[dict]:
    import json

    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def confirmed_codes(events: list[dict], until_s: float = float("inf")) -> set[str]:
    """Codes whose status had confirmedDTC set by a ``dtc_status`` event up to ``until_s``."""
    status: dict[str, int] = {}
    for ev in events:
        if ev.get("event") == "dtc_status" and ev.get("time_s", 0.0) <= until_s:
            status[ev["code"]] = int(ev["new_status"])
    return {code for code, st in status.items() if st & CONFIRMED}


def wait_for_event(path: Path, kind: str, proc: subprocess.Popen, limit_s: float) -> dict:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        for ev in read_events(path):
            if ev.get("event") == kind:
                return ev
        if proc.poll() is not None:
            return {}
        time.sleep(0.2)
    return {}


def wait_for_residuals(capture: Path, quiet_s: float = 10.0, limit_s: float = 180.0) -> None:
    """Wait until the capture has a DIAG_Residuals frame per ECM_AirPath frame.

    Gives up when no residual frame has come for ``quiet_s`` seconds (the test then reports
    the samples that diagd did not diagnose) or after ``limit_s``.
    """
    start = last_change = time.monotonic()
    last = -1
    while time.monotonic() - start < limit_s:
        text = capture.read_text()
        samples, residuals = text.count(f" {AIRPATH_ID:03X}#"), text.count(f" {RESIDUALS_ID:03X}#")
        if residuals >= samples:
            return
        if residuals != last:
            last, last_change = residuals, time.monotonic()
        elif time.monotonic() - last_change > quiet_s:
            return
        time.sleep(0.25)


def uds_read_dtcs(timeout_s: float = 20.0) -> dict[str, int]:
    """ReadDTCInformation 0x19 0x02 (by status mask 0xFF) with udsoncan over vcan0.

    ISO-TP runs in user space (can-isotp), physical request 0x7E1, response 0x7E9.
    """
    import isotp
    import udsoncan.client
    import udsoncan.configs
    from udsoncan.connections import PythonIsoTpConnection

    with socketcan_bus() as bus:
        address = isotp.Address(
            isotp.AddressingMode.Normal_11bits,
            txid=UDS_PHYSICAL_REQUEST_ID,
            rxid=UDS_RESPONSE_ID,
        )
        # Every frame padded to 8 bytes, as ISO 15765-4 wants on classic CAN and as the DBC's
        # 8-byte UDS_PhysicalRequest says (cantools decode rejects shorter ones).
        stack = isotp.CanStack(
            bus, address=address, params={"tx_padding": 0xAA, "tx_data_min_length": 8}
        )
        # Lenient timing: under emulation a 50 ms P2 would fail a correct server.
        config = dict(udsoncan.configs.default_client_config)
        config.update(request_timeout=timeout_s, p2_timeout=5.0, p2_star_timeout=timeout_s)
        with udsoncan.client.Client(PythonIsoTpConnection(stack), config=config) as client:
            response = client.get_dtc_by_status_mask(0xFF)
    return {j2012(d.id): d.status.get_byte_as_int() for d in response.service_data.dtcs}


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """diagd and virtual-ecu on vcan0 with candump capturing; returns what each one left."""
    diagd_cmd = console_script("diagd")
    ecu_cmd = console_script("virtual-ecu")
    work = tmp_path_factory.mktemp("live")
    run = {
        "capture": work / "candump.log",
        "events": work / "live-events.jsonl",
        "store": work / "dtc.sqlite3",
        "diagd_log": work / "diagd.log",
    }
    with candump(run["capture"]), run["diagd_log"].open("w") as diagd_log:
        diagd = subprocess.Popen(
            [diagd_cmd, "--interface", "socketcan", "--channel", CHANNEL]
            + ["--events", str(run["events"]), "--store", str(run["store"])],
            stdout=diagd_log,
            stderr=subprocess.STDOUT,
        )
        try:
            # diagd's "started" event comes once its bus (and UDS server) is open.
            started = wait_for_event(run["events"], "started", diagd, PROC_TIMEOUT_S)
            if not started:
                if diagd.poll() is None:
                    pytest.fail(f"diagd wrote no 'started' event within {PROC_TIMEOUT_S} s")
                skip_or_fail("diagd (live)", diagd.returncode, run["diagd_log"].read_text())
            run["started"] = started
            scenario = SCENARIO
            if scenario == "short":
                scenario = str(work / "vcan-short.toml")
                Path(scenario).write_text(SHORT_SCENARIO)
            ecu = subprocess.run(
                [ecu_cmd, "run", "--interface", "socketcan", "--channel", CHANNEL]
                + ["--scenario", scenario, "--speed", SPEED],
                capture_output=True,
                text=True,
                timeout=PROC_TIMEOUT_S * 3,
            )
            run["ecu_rc"], run["ecu_output"] = ecu.returncode, ecu.stdout + ecu.stderr
            if ecu.returncode != 0:
                skip_or_fail("virtual-ecu run", ecu.returncode, run["ecu_output"])
            # Under emulation diagd may be seconds behind the bus: let it diagnose every sample
            # (one DIAG_Residuals frame each) before the UDS read and the stop.
            wait_for_residuals(run["capture"])
            time.sleep(1.5)  # and send a once-a-second DTC repeat
            assert diagd.poll() is None, (
                "diagd died during the run:\n" + run["diagd_log"].read_text()[-2000:]
            )
            run["uds_time_s"] = time.time()
            if started.get("uds"):
                try:
                    run["uds"] = uds_read_dtcs()
                except Exception as exc:  # reported by the UDS test, not here
                    run["uds"] = exc
        finally:
            diagd.send_signal(signal.SIGINT)
            try:
                run["diagd_rc"] = diagd.wait(timeout=60)
            except subprocess.TimeoutExpired:
                diagd.kill()
                run["diagd_rc"] = diagd.wait()
    run["live_events"] = read_events(run["events"])
    run["frames"] = read_candump_log(run["capture"])
    return run


def events_summary(events: list[dict]) -> str:
    """What a failed run's events say, in a line or two: each kind's count, the 'stopped'
    counters, the detections' times (CI keeps no files of the VM, only this message)."""
    kinds: dict[str, int] = {}
    for ev in events:
        kinds[ev.get("event", "?")] = kinds.get(ev.get("event", "?"), 0) + 1
    stopped = [ev for ev in events if ev.get("event") == "stopped"]
    det = [round(ev.get("elapsed_s", 0.0), 1) for ev in events if ev.get("event") == "detection"]
    return f"events {kinds}; stopped {stopped[-1] if stopped else None}; detections at {det}"


def test_live_daemon_on_vcan0_confirms_the_scenario_dtcs(live_run):
    assert live_run["diagd_rc"] == 0, live_run["diagd_log"].read_text()[-2000:]
    events = live_run["live_events"]
    confirmed = confirmed_codes(events)
    assert confirmed & EXPECTED_DTCS == EXPECTED_DTCS, (
        f"confirmed: {sorted(confirmed)}; {events_summary(events)}"
    )
    assert confirmed - EXPECTED_DTCS <= {"U0100"}, f"unexpected DTCs: {sorted(confirmed)}"
    # Every ECM frame the kernel carried reached diagd (none lost in its socket: it kept up),
    # and every accepted pair was diagnosed.
    frames = live_run["frames"]
    ecm = [m for m in frames if m.arbitration_id in (AIRPATH_ID, ACTUATION_ID)]
    stopped = [ev for ev in events if ev.get("event") == "stopped"]
    assert stopped, "diagd wrote no 'stopped' event"
    st = stopped[-1]
    bad = [ev.get("by_reason") for ev in events if ev.get("event") == "bad_frames"]
    assert st["frames_accepted"] + st["frames_rejected"] == len(ecm) > 0, (st, bad)
    assert st["samples"] == st["frames_accepted"] // 2, st
    # A loaded emulator can stall the ECU between a sample's two frames for longer than diagd's
    # pairing window; diagd then rightly rejects that pair (and so does a replay of the same
    # capture). Seen once here: 2 frames of 3000 rejected (the reason was not kept; the message
    # now counts late pairs). More than 1 % would be a problem of diagd or of the lane.
    late_pairs = sum(
        1
        for a, b in zip(ecm, ecm[1:], strict=False)
        if a.arbitration_id == AIRPATH_ID
        and b.arbitration_id == ACTUATION_ID
        and b.timestamp - a.timestamp > 0.1
    )
    assert st["frames_rejected"] <= 0.01 * len(ecm), (st, bad, f"{late_pairs} late pairs")


def test_daemon_dtc_frames_are_in_the_candump_capture(live_run):
    db = load_database()
    dtc_msg = db.get_message_by_name("DIAG_DTC")
    frames = live_run["frames"]
    on_bus: dict[str, int] = {}
    for m in frames:
        if m.arbitration_id == dtc_msg.frame_id:
            sig = dtc_msg.decode(m.data, decode_choices=False)
            on_bus[j2012(int(sig["DTC"]))] = int(sig["DTCStatus"])
    confirmed_on_bus = {code for code, st in on_bus.items() if st & CONFIRMED}
    assert confirmed_on_bus == confirmed_codes(live_run["live_events"])
    ids = {m.arbitration_id for m in frames}
    for name in ("DIAG_Residuals", "DIAG_Status"):
        assert db.get_message_by_name(name).frame_id in ids, f"no {name} frame in the capture"


def test_replay_of_the_capture_gives_the_live_dtcs(live_run, tmp_path):
    events = tmp_path / "replay-events.jsonl"
    done = subprocess.run(
        [console_script("diagd"), "replay", str(live_run["capture"]), "--events", str(events)],
        capture_output=True,
        text=True,
        timeout=PROC_TIMEOUT_S * 2,
    )
    if done.returncode != 0:
        skip_or_fail("diagd replay", done.returncode, done.stdout + done.stderr)
    assert confirmed_codes(read_events(events)) == confirmed_codes(live_run["live_events"])


def test_cantools_decodes_the_whole_capture(live_run):
    db = load_database()
    lines = cantools_decode(live_run["capture"])
    assert len(lines) == len(live_run["frames"])
    bad = undecoded_lines(lines, {m.name for m in db.messages})
    assert bad == [], f"{len(bad)} lines cantools could not decode, the first: {bad[:5]}"


def test_udsoncan_reads_the_dtcs_over_vcan0(live_run):
    if not live_run["started"].get("uds"):
        pytest.skip("diagd started without its UDS server ('started' event has uds=false)")
    result = live_run["uds"]
    if isinstance(result, Exception):
        pytest.fail(f"UDS ReadDTCInformation over vcan0 failed: {type(result).__name__}: {result}")
    by_uds = {code for code, st in result.items() if st & CONFIRMED}
    assert by_uds == confirmed_codes(live_run["live_events"], until_s=live_run["uds_time_s"])
    assert by_uds >= EXPECTED_DTCS, events_summary(live_run["live_events"])
