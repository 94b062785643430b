"""Cross-process: the diagnostic server in its own process, a udsoncan tester in this one, over
python-can's udp_multicast bus with diagd's loopback-only defaults (ff11:: group, hop limit 0).

Run as a script (``python tests/uds/test_uds_multicast.py serve ...``) it is the server process:
a real DtcManager on a real SQLite store, fed with the paper-like faults, behind UdsServer.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
from pathlib import Path

import can
import pytest
from udsoncan.exceptions import NegativeResponseException

from diagd.can.busconfig import open_bus, resolve_bus_config
from diagd.dtc.store import DtcStore
from diagd.uds.codecs import SNAPSHOT_DID_OF_FIELD
from diagd.uds.config import UdsConfig
from diagd.uds.security import SecurityConfig
from diagd.uds.tester import UdsTester

SECRET = b"multicast-secret-42"
HERE = Path(__file__).resolve().parent


def bus_config(channel: str, port: int) -> dict:
    return resolve_bus_config(interface="udp_multicast", channel=channel, port=port)


def serve(args: argparse.Namespace) -> int:
    """The server process: prints READY, serves until stdin closes, prints its stats."""
    from test_uds import paper_like_memory

    from diagd.dtc.manager import DtcManager
    from diagd.uds.server import UdsServer

    cfg = UdsConfig(security=SecurityConfig(secret=bytes.fromhex(args.secret), delay_s=args.delay))
    bus = open_bus(bus_config(args.channel, args.port))
    notifier = can.Notifier(bus, [], timeout=0.05)
    store = DtcStore(args.store, synchronous="NORMAL")
    dtc = DtcManager(store)
    paper_like_memory(dtc)
    live = {"samples": 4242, "fault": "map_sensor", "detected": False}
    server = UdsServer(bus, notifier, dtc, config=cfg, live_data=lambda: live).start()
    print("READY", flush=True)
    sys.stdin.read()  # the test closes our stdin to stop us
    server.stop()
    notifier.stop()
    bus.shutdown()
    store.close()
    print(
        json.dumps(
            {
                "requests": server.stats.requests,
                "errors": server.stats.isotp_errors,
                "internal": server.handler.stats.internal_errors,
            }
        ),
        flush=True,
    )
    return 0


def random_group() -> tuple[str, int]:
    channel = f"ff11::{random.randrange(1, 0xFFFF):x}:{random.randrange(1, 0xFFFF):x}"
    return channel, random.randrange(40000, 60000)


def spawn_server(channel: str, port: int, store, delay_s: float = 10.0) -> subprocess.Popen:
    """The server process, once it printed READY."""
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "test_uds_multicast.py"), "serve", "--channel", channel,
         "--port", str(port), "--store", str(store), "--secret", SECRET.hex(),
         "--delay", str(delay_s)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=env,
    )  # fmt: skip
    line = proc.stdout.readline()
    if line.strip() != "READY":
        proc.kill()
        pytest.fail(f"server process did not start: {line!r} {proc.stderr.read()}")
    return proc


def end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def server_process(tmp_path):
    channel, port = random_group()
    store = tmp_path / "dtc.sqlite3"
    proc = spawn_server(channel, port, store)
    try:
        yield channel, port, store, proc
    finally:
        end(proc)


def read_store(path, what):
    """Open the server's SQLite file from this process, read, close."""
    with DtcStore(path, synchronous="NORMAL") as st:
        return what(st)


def test_udsoncan_client_in_another_process_reads_and_clears(server_process):
    channel, port, store_path, proc = server_process
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET))
    bus = open_bus(bus_config(channel, port))
    notifier = can.Notifier(bus, [], timeout=0.05)
    try:
        with UdsTester(bus, notifier, config=cfg, secret=SECRET) as t:
            c = t.client
            stored = read_store(store_path, DtcStore.load_dtcs)  # what the server's NVM holds
            resp = c.get_dtc_by_status_mask(0x08)
            got = {d.id: d.status.get_byte_as_int() for d in resp.service_data.dtcs}
            assert got == {k: s.status for k, s in stored.items() if s.status & 0x08}
            assert len(got) == 2
            p0106 = 0x010600
            snap = c.get_dtc_snapshot_by_dtc_number(p0106, 0x01).service_data.dtcs[0].snapshots
            by_did = {s.did: s.data for s in snap}
            for name, did in SNAPSHOT_DID_OF_FIELD.items():
                assert by_did[did] == pytest.approx(stored[p0106].snapshot[name], abs=0.01)
            ext = c.get_dtc_extended_data_by_dtc_number(p0106, 0x01).service_data.dtcs[0]
            assert ext.extended_data[0].raw_data[0] == stored[p0106].occurrence
            assert c.read_data_by_identifier(0xFD22).service_data.values[0xFD22] == 4242
            assert t.obd(b"\x03") == b"\x43\x02\x03\x36\x01\x06"

            # The security gate, across processes.
            c.change_session(0x03)
            with pytest.raises(NegativeResponseException) as e:
                c.write_data_by_identifier(0xFD80, 2.0)
            assert e.value.response.code == 0x33
            c.unlock_security_access(1)
            c.write_data_by_identifier(0xFD80, 2.0)
            scale = read_store(store_path, lambda st: st.get_setting("detection.threshold_scale"))
            assert scale == 2.0

            c.clear_dtc(0xFFFFFF)
            assert c.get_dtc_by_status_mask(0x2F).service_data.dtcs == []
            after = read_store(store_path, DtcStore.load_dtcs)
            assert all(s.status & 0x2F == 0 and s.snapshot is None for s in after.values())
    finally:
        notifier.stop()
        bus.shutdown()
    out, err = proc.communicate(timeout=10)  # closes its stdin: the server stops
    stats = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0, err
    assert stats["requests"] >= 12 and stats["internal"] == 0


def test_kill_9_in_the_middle_of_a_lockout_keeps_the_lockout(tmp_path):
    """Three wrong keys, then SIGKILL (no clean stop, no WAL checkpoint): the next server
    process on the same store answers requestSeed with NRC 0x37 straight away."""
    from diagd.uds.security import compute_key

    channel, port = random_group()
    store = tmp_path / "dtc.sqlite3"
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET))
    bus = open_bus(bus_config(channel, port))
    notifier = can.Notifier(bus, [], timeout=0.05)
    first = spawn_server(channel, port, store, delay_s=60.0)
    try:
        with UdsTester(bus, notifier, config=cfg, secret=SECRET) as t:
            c = t.client
            c.change_session(0x03)
            codes = []
            for _ in range(3):
                seed = c.request_seed(1).service_data.seed
                with pytest.raises(NegativeResponseException) as e:
                    c.send_key(2, bytes(b ^ 1 for b in compute_key(SECRET, seed)))
                codes.append(e.value.response.code)
            assert codes == [0x35, 0x35, 0x36]
            first.kill()  # SIGKILL right after the answer
            first.wait(timeout=10)
            attempts, until = read_store(store, DtcStore.load_security_state)
            assert attempts == 3 and until is not None
            second = spawn_server(channel, port, store, delay_s=60.0)
            try:
                c.change_session(0x03)
                with pytest.raises(NegativeResponseException) as e:
                    c.request_seed(1)
                assert e.value.response.code == 0x37
            finally:
                end(second)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
        notifier.stop()
        bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="UDS server process for the udp_multicast test")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve")
    s.add_argument("--channel", required=True)
    s.add_argument("--port", type=int, required=True)
    s.add_argument("--store", required=True)
    s.add_argument("--secret", required=True, help="hex")
    s.add_argument("--delay", type=float, default=10.0, help="SecurityAccess delay timer, s")
    args = p.parse_args(argv)
    return serve(args)


if __name__ == "__main__":
    sys.exit(main())
