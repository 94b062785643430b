"""SecurityAccess state that no restart resets (the attempt counter and delay timer in the SQLite
store), and the secret file that must be private. udsoncan's Client over the virtual bus against
servers on a real `DtcStore`; the ``kill -9`` case is in test_uds_multicast.py (own process).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
from udsoncan.exceptions import NegativeResponseException

from diagd.dtc.manager import DtcManager
from diagd.dtc.store import DtcStore
from diagd.uds.config import UdsConfig
from diagd.uds.handler import UdsHandler
from diagd.uds.security import SecretFileError, SecurityConfig, compute_key, load_secret_file
from tests.uds.test_uds import SECRET, Rig


def nrc(call) -> int:
    with pytest.raises(NegativeResponseException) as e:
        call()
    return e.value.response.code


def wrong_key(client) -> int:
    seed = client.request_seed(1).service_data.seed
    return nrc(lambda: client.send_key(2, bytes(b ^ 0x5A for b in compute_key(SECRET, seed))))


CFG = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=1.5))


def test_a_restart_in_the_middle_of_a_lockout_keeps_the_lockout(tmp_path):
    with Rig(tmp_path, config=CFG) as r:
        c = r.client
        c.change_session(0x03)
        assert [wrong_key(c) for _ in range(3)] == [0x35, 0x35, 0x36]
        assert nrc(lambda: c.request_seed(1)) == 0x37
        locked_at = time.monotonic()
    # The daemon restarts (new server, new store object, same file): still locked out.
    with Rig(tmp_path, config=CFG) as r:
        c = r.client
        c.change_session(0x03)
        assert nrc(lambda: c.request_seed(1)) == 0x37
        # ... for what was left of the delay, not a fresh one.
        time.sleep(max(0.0, locked_at + CFG.security.delay_s + 0.05 - time.monotonic()))
        c.unlock_security_access(1)
        c.write_data_by_identifier(0xFD80, 1.1)
    with DtcStore(tmp_path / "dtc.sqlite3") as st:
        assert st.load_security_state() == (0, None)  # the right key reset the counter


def test_the_attempt_counter_survives_a_restart(tmp_path):
    with Rig(tmp_path, config=CFG) as r:
        r.client.change_session(0x03)
        assert [wrong_key(r.client) for _ in range(2)] == [0x35, 0x35]
    with DtcStore(tmp_path / "dtc.sqlite3") as st:
        assert st.load_security_state() == (2, None)
    with Rig(tmp_path, config=CFG) as r:
        r.client.change_session(0x03)
        assert wrong_key(r.client) == 0x36  # the third in a row, across the restart
        assert nrc(lambda: r.client.request_seed(1)) == 0x37


def test_an_ecu_reset_keeps_the_lockout_too(tmp_path):
    with Rig(tmp_path, config=CFG) as r:
        c = r.client
        c.change_session(0x03)
        for _ in range(3):
            wrong_key(c)
        c.ecu_reset(0x01)
        c.change_session(0x03)
        assert nrc(lambda: c.request_seed(1)) == 0x37


class WallClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_a_delay_read_back_is_capped_and_an_expired_one_resets_the_counter(tmp_path):
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=10.0))
    with DtcStore(tmp_path / "s.sqlite3") as store:
        wall, mono = WallClock(2e9), WallClock(50.0)
        dtc = DtcManager(store)
        h = UdsHandler(dtc, config=cfg, clock=mono, wall_clock=wall, settings={})
        h.handle(b"\x10\x03")
        for _ in range(3):
            h.handle(b"\x27\x01")
            last = h.handle(b"\x27\x02" + bytes(16))
        assert last == b"\x7f\x27\x36"
        assert store.load_security_state() == (3, pytest.approx(2e9 + 10.0))
        # Restarted with the wall clock set back an hour: still locked, but for 10 s only.
        h2 = UdsHandler(dtc, config=cfg, clock=mono, wall_clock=WallClock(2e9 - 3600), settings={})
        h2.handle(b"\x10\x03")
        assert h2.handle(b"\x27\x01") == b"\x7f\x27\x37"
        mono.t += 10.01
        h2.handle(b"\x10\x03")  # S3 ended the session meanwhile
        assert h2.handle(b"\x27\x01")[:2] == b"\x67\x01"
        # Restarted after the delay ran out while it was down: the counter starts again.
        store.save_security_state(3, 2e9 + 10.0)
        h3 = UdsHandler(dtc, config=cfg, clock=mono, wall_clock=WallClock(2e9 + 11), settings={})
        assert h3.security.failed_attempts == 0 and store.load_security_state() == (0, None)


def test_an_unreadable_security_state_starts_locked_out(tmp_path):
    store = DtcStore(tmp_path / "s.sqlite3")
    dtc = DtcManager(store)
    store.close()  # the store is gone: the handler cannot know the counter, so it is strict
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=10.0))
    h = UdsHandler(dtc, config=cfg, settings={})
    h.handle(b"\x10\x03")
    assert h.handle(b"\x27\x01") == b"\x7f\x27\x37"
    assert "security state load" in h.stats.last_error


# -- the secret file ------------------------------------------------------------------------------
def test_secret_file_must_be_private(tmp_path):
    f = tmp_path / "secret"
    f.write_bytes(b"  workshop-secret-123\n")
    f.chmod(0o644)
    with pytest.raises(SecretFileError) as e:
        load_secret_file(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "chmod 600" in msg and "0644" in msg
    f.chmod(0o640)
    with pytest.raises(SecretFileError):
        load_secret_file(f)
    f.chmod(0o600)
    assert load_secret_file(f) == b"workshop-secret-123"
    with pytest.raises(SecretFileError) as e:
        load_secret_file(tmp_path / "missing")
    assert str(tmp_path / "missing") in str(e.value)


def test_the_daemon_refuses_a_secret_file_others_can_read_in_one_line(tmp_path):
    f = tmp_path / "secret"
    f.write_bytes(b"workshop-secret-123")
    f.chmod(0o644)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)
    r = subprocess.run(
        [sys.executable, "-m", "diagd", "-i", "virtual", "-c", f"secret-{time.monotonic_ns()}",
         "--store", str(tmp_path / "dtc.sqlite3"), "--uds-secret-file", str(f), "-q"],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(f) in lines[0] and "chmod 600" in lines[0] and "Traceback" not in r.stderr
