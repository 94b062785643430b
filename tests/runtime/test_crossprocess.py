"""`virtual-ecu run` and `diagd` as two processes over udp_multicast (loopback-only defaults).

Each test gets its own interface-local group and port (through python-can's CAN_CONFIG), so
parallel runs on one machine never hear each other.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from diagd.dtc.store import DtcStore

BIN = Path(sys.executable).parent
SCENARIO = """\
name = "xproc"
samples = 1500
sample_time = 0.02
seed = 4242
[excitation]
throttle_deg = [20.0, 60.0]
hold_s = [0.2, 2.0]
fuel = "feedforward"
[noise]
sensor_rel_sd = 0.002
[[fault]]
kind = "map_sensor"
start = 600
stop = 900
magnitude = 0.15
"""


def _bus_env() -> tuple[dict[str, str], str]:
    env = dict(os.environ)
    env["CAN_CONFIG"] = json.dumps({"port": random.randint(40000, 60000)})
    group = f"ff11::{random.randint(1, 0xFFFF):x}:{os.getpid() & 0xFFFF:x}"
    return env, group


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]


def _wait_for(pred, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_two_processes_over_udp_multicast_then_sigterm(tmp_path):
    env, group = _bus_env()
    scen = tmp_path / "xproc.toml"
    scen.write_text(SCENARIO)
    ev, store_path = tmp_path / "events.jsonl", tmp_path / "dtc.sqlite3"
    daemon = subprocess.Popen(
        [BIN / "diagd", "-i", "udp_multicast", "-c", group, "--events", ev, "--store", store_path,
         "--max-runtime", "120"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert _wait_for(lambda: any(e["event"] == "started" for e in _events(ev)), 30), (
            daemon.stderr.read() if daemon.poll() is not None else "diagd did not start"
        )
        ecu = subprocess.run(
            [BIN / "virtual-ecu", "run", "-i", "udp_multicast", "-c", group, "--scenario", scen,
             "--speed", "10", "--quiet"],
            env=env, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert ecu.returncode == 0, ecu.stderr
        time.sleep(0.3)  # let the daemon drain its socket
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=20)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0, err
    assert "Traceback" not in err
    events = _events(ev)
    kinds = [e["event"] for e in events]
    assert kinds[0] == "started" and kinds[-1] == "stopped"
    stopped = events[-1]
    assert stopped["samples"] == 1500 and stopped["frames_rejected"] == 0
    confirmed = {
        e["code"] for e in events if e["event"] == "dtc_status" and "confirmed" in e["what"]
    }
    # U0100 may follow the end of the run (the ECU stopped sending before SIGTERM arrived),
    # but never before the last sample.
    assert confirmed - {"U0100"} == {"P0106"}
    lost = [i for i, e in enumerate(events) if e["event"] == "communication_lost"]
    last_dtc = max(i for i, e in enumerate(events) if e["event"] in ("isolation", "detection"))
    assert all(i > last_dtc for i in lost)
    # SIGTERM flushed the store: the confirmed DTC is there for the next start.
    store = DtcStore(store_path)
    try:
        stored = store.load_dtcs()
        from diagd.dtc.table import encode_dtc

        assert stored[encode_dtc("P0106")].status & 0x08
        assert store.integrity_check() == "ok"
    finally:
        store.close()


def test_uds_client_reads_and_clears_the_daemons_dtcs_and_writes_with_the_key(tmp_path):
    """udsoncan (this process) against `diagd` (another process) over udp_multicast."""
    import can
    import udsoncan
    from udsoncan.exceptions import NegativeResponseException

    from diagd.can.busconfig import open_bus, resolve_bus_config
    from diagd.dtc.table import encode_dtc
    from diagd.uds.tester import UdsTester

    env, group = _bus_env()
    secret = tmp_path / "secret"
    secret.write_bytes(b"bench-secret-1234")
    secret.chmod(0o600)  # diagd refuses a secret file that group/others may read
    scen = tmp_path / "xproc.toml"
    scen.write_text(SCENARIO)
    ev, store_path = tmp_path / "events.jsonl", tmp_path / "dtc.sqlite3"
    daemon = subprocess.Popen(
        [BIN / "diagd", "-i", "udp_multicast", "-c", group, "--events", ev, "--store", store_path,
         "--uds-secret-file", secret, "--max-runtime", "120", "-q"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    port = json.loads(env["CAN_CONFIG"])["port"]
    bus = open_bus(resolve_bus_config(interface="udp_multicast", channel=group, port=port))
    notifier = can.Notifier(bus, [], timeout=0.1)
    try:
        assert _wait_for(lambda: any(e["event"] == "started" for e in _events(ev)), 30)
        ecu = subprocess.run(
            [BIN / "virtual-ecu", "run", "-i", "udp_multicast", "-c", group, "--scenario", scen,
             "--speed", "10", "--quiet"],
            env=env, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert ecu.returncode == 0, ecu.stderr
        with UdsTester(bus, notifier, secret=secret.read_bytes()) as t:
            c = t.client
            r = c.get_dtc_by_status_mask(0x08)
            codes = {d.id for d in r.service_data.dtcs}
            assert encode_dtc("P0106") in codes
            # The security gate: a write without the key is refused, with it accepted.
            c.change_session(
                udsoncan.services.DiagnosticSessionControl.Session.extendedDiagnosticSession
            )
            try:
                c.write_data_by_identifier(0xFD80, 1.2)
                raise AssertionError("write without SecurityAccess was accepted")
            except NegativeResponseException as exc:
                assert exc.response.code == 0x33
            c.unlock_security_access(1)
            c.write_data_by_identifier(0xFD80, 1.2)
            # Clear, and see it gone over UDS.
            c.clear_dtc(0xFFFFFF)
            r = c.get_dtc_by_status_mask(0x08)
            assert not r.service_data.dtcs
    finally:
        notifier.stop()
        bus.shutdown()
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=20)
    assert daemon.returncode == 0, err
    # ... and gone from the store; the written setting persisted and was applied.
    store = DtcStore(store_path)
    try:
        assert not any(s.status & 0x08 for s in store.load_dtcs().values())
        assert abs(store.get_setting("detection.threshold_scale") - 1.2) < 1e-3
    finally:
        store.close()
    assert any(e["event"] == "setting_written" for e in _events(ev))


def test_missing_socketcan_is_one_clear_line(tmp_path):
    if os.path.exists("/sys/class/net/vcan0"):
        pytest.skip("this machine has vcan0")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)
    r = subprocess.run(
        [BIN / "diagd", "--channel", "vcan0", "--store", tmp_path / "s.sqlite3"],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "udp_multicast" in r.stderr and "vcan0" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
