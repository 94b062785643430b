"""The diagnostic server driven by udsoncan's Client over python-can's virtual bus.

DTC content comes from the real DtcManager fed with real Verdicts, persisted in a real SQLite
store under tmp_path; every expectation is read back from that memory, not typed in.
"""

from __future__ import annotations

import itertools
import math
import time

import can
import pytest
import udsoncan
from udsoncan.exceptions import NegativeResponseException

from diagd.dtc.manager import DtcManager
from diagd.dtc.snapshot import SNAPSHOT_FIELDS
from diagd.dtc.store import DtcStore
from diagd.dtc.table import encode_dtc
from diagd.schema import FAULTS, NO_FAULT, Verdict
from diagd.uds.codecs import (
    DID_BY_NUMBER,
    DIDS,
    EXTENDED_DATA_RECORDS,
    SNAPSHOT_DID_OF_FIELD,
    SNAPSHOT_DIDS,
)
from diagd.uds.config import UdsConfig
from diagd.uds.handler import UdsHandler
from diagd.uds.security import SecurityConfig, compute_key
from diagd.uds.server import UdsServer
from diagd.uds.tester import UdsTester
from tests.uds.live_rig import TOLERANT_TIMING

SECRET = b"diagd-test-secret-0123"
_channels = itertools.count()

SIGNALS = {
    "map_kpa": 71.3,
    "mat_degc": 31.25,
    "speed_rpm": 2412.5,
    "throttle_deg": 18.4,
    "fuel_gps": 1.873,
}


def verdict(k: int, fault: str = NO_FAULT, *, conf: float = 0.9) -> Verdict:
    """A real Verdict for sample k: a detection isolated to ``fault`` or a healthy sample."""
    bad = fault != NO_FAULT
    res = (0.011 * (k % 7) - 0.03, 0.42 if bad else 0.02, -0.05)
    return Verdict(
        sample=k,
        time_s=1000.0 + 0.02 * k,
        residuals=res,
        combined=math.sqrt(sum(r * r for r in res)),
        detected=bad,
        fault=fault,
        confidence=conf if bad else 0.0,
    )


def drive(dtc: DtcManager, script: list[tuple[str, int]], start: int = 0) -> int:
    """Feed (fault, n_samples) runs to the manager; returns the next sample index."""
    k = start
    for fault, n in script:
        for _ in range(n):
            sig = {key: v + 0.01 * (k % 5) for key, v in SIGNALS.items()}
            dtc.update(verdict(k, fault), sig)
            k += 1
    return k


def paper_like_memory(dtc: DtcManager) -> None:
    """Faults as in the paper scenario: some confirmed and healed, one still failing, one
    only pending (too short to confirm)."""
    dtc.start_operation_cycle(1000.0)
    drive(
        dtc,
        [
            (NO_FAULT, 50),
            ("speed_sensor", 40),  # confirmed, then healed
            (NO_FAULT, 60),
            ("injector", 5),  # pending only
            (NO_FAULT, 30),
            ("map_sensor", 60),  # confirmed and still failing (last)
        ],
    )


class Rig:
    """Server (own bus object and notifier, as in the daemon) and tester on a virtual bus."""

    def __init__(
        self,
        tmp_path,
        *,
        config: UdsConfig | None = None,
        live=None,
        server_timing: bool = False,
        **kwargs,
    ):
        self.channel = f"uds-test-{next(_channels)}-{time.monotonic_ns()}"
        self.store = DtcStore(tmp_path / "dtc.sqlite3", synchronous="NORMAL")
        self.dtc = DtcManager(self.store)
        # a lock-out long enough that a stall of the suite's process cannot outlast it between
        # two requests (test_wrong_keys_lock_out_until_the_delay_expires waits it out)
        self.config = config or UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=1.0))
        self.live = live if live is not None else {}
        self.bus_s = can.Bus(interface="virtual", channel=self.channel)
        self.bus_t = can.Bus(interface="virtual", channel=self.channel)
        self.notifier_s = can.Notifier(self.bus_s, [], timeout=0.05)
        self.notifier_t = can.Notifier(self.bus_t, [], timeout=0.05)
        live_data = kwargs.pop("live_data", lambda: self.live)
        self.server = UdsServer(
            self.bus_s, self.notifier_s, self.dtc, config=self.config, live_data=live_data, **kwargs
        )
        timing = {} if server_timing else TOLERANT_TIMING  # the server's P2 only if asked
        self.tester = UdsTester(
            self.bus_t, self.notifier_t, config=self.config, secret=SECRET, **timing
        )

    def __enter__(self) -> Rig:
        self.server.start()
        self.tester.open()
        return self

    def __exit__(self, *exc) -> None:
        self.tester.close()
        self.server.stop()
        self.notifier_t.stop()
        self.notifier_s.stop()
        self.bus_t.shutdown()
        self.bus_s.shutdown()
        self.store.close()

    @property
    def client(self) -> udsoncan.client.Client:
        return self.tester.client


@pytest.fixture
def rig(tmp_path):
    with Rig(tmp_path) as r:
        paper_like_memory(r.dtc)
        yield r


def nrc_of(exc: NegativeResponseException) -> int:
    return exc.response.code


# -- reading DTCs ----------------------------------------------------------------------------------
def test_read_dtcs_by_status_mask_match_dtc_memory(rig):
    records = {r.dtc: r for r in rig.dtc.records()}
    assert records[encode_dtc("P0106")].status & 0x09 == 0x09  # the scenario did what we think
    assert records[encode_dtc("P026C")].status & 0x0C == 0x04
    for mask in (0x01, 0x04, 0x08, 0x2F, 0xFF):
        resp = rig.client.get_dtc_by_status_mask(mask)
        got = {d.id: d.status.get_byte_as_int() for d in resp.service_data.dtcs}
        want = {r.dtc: r.status for r in rig.dtc.by_status_mask(mask)}
        assert got == want, f"mask {mask:#04x}"
        count = rig.client.get_number_of_dtc_by_status_mask(mask).service_data.dtc_count
        assert count == len(want)
    confirmed = {d.id for d in rig.client.get_dtc_by_status_mask(0x08).service_data.dtcs}
    assert confirmed == {encode_dtc("P0106"), encode_dtc("P0336")}


def test_supported_dtcs_list_the_whole_table(rig):
    resp = rig.client.get_supported_dtc()
    got = [(d.id, d.status.get_byte_as_int()) for d in resp.service_data.dtcs]
    assert got == [(r.dtc, r.status) for r in rig.dtc.records()]
    assert resp.service_data.status_availability.get_byte_as_int() == 0xFF


def test_snapshot_is_the_freeze_frame(rig):
    assert set(SNAPSHOT_DID_OF_FIELD) == set(SNAPSHOT_FIELDS)  # no freeze-frame field dropped
    ids = rig.client.get_dtc_snapshot_identification().service_data.dtcs
    with_snapshot = {r.dtc for r in rig.dtc.records() if r.snapshot}
    assert {d.id for d in ids} == with_snapshot
    assert encode_dtc("P0106") in with_snapshot
    for code in with_snapshot:
        rec = rig.dtc.record(code)
        resp = rig.client.get_dtc_snapshot_by_dtc_number(code, record_number=0x01)
        (d,) = resp.service_data.dtcs
        assert d.status.get_byte_as_int() == rec.status
        got = {s.did: s.data for s in d.snapshots}
        assert list(got) == list(SNAPSHOT_DIDS)
        for name in SNAPSHOT_FIELDS:
            did = SNAPSHOT_DID_OF_FIELD[name]
            codec = DID_BY_NUMBER[did].codec
            want = rec.snapshot[name]
            assert want is not None
            assert got[did] == pytest.approx(want, abs=codec.scale / 2 + 1e-9), name


def test_snapshot_of_a_dtc_without_one_and_bad_numbers(rig):
    u0401 = encode_dtc("U0401")
    resp = rig.client.get_dtc_snapshot_by_dtc_number(u0401, record_number=0xFF)
    (d,) = resp.service_data.dtcs
    assert d.snapshots == [] and d.status.get_byte_as_int() == rig.dtc.record(u0401).status
    with pytest.raises(NegativeResponseException) as e:
        rig.client.get_dtc_snapshot_by_dtc_number(0x123456, record_number=0x01)
    assert nrc_of(e.value) == 0x31
    with pytest.raises(NegativeResponseException) as e:
        rig.client.get_dtc_snapshot_by_dtc_number(encode_dtc("P0106"), record_number=0x02)
    assert nrc_of(e.value) == 0x31


def test_extended_data_is_occurrence_and_fdc(rig):
    for rec in rig.dtc.records():
        resp = rig.client.get_dtc_extended_data_by_dtc_number(rec.dtc, record_number=0xFF)
        (d,) = resp.service_data.dtcs
        got = {x.record_number: x.raw_data for x in d.extended_data}
        assert sorted(got) == sorted(EXTENDED_DATA_RECORDS)
        assert got[0x01][0] == rec.occurrence
        assert int.from_bytes(got[0x02], "big", signed=True) == rec.fdc
        assert got[0x03][0] == rec.aging
        assert int.from_bytes(got[0x04], "big", signed=True) == rec.max_fdc_since_clear
    p0106 = rig.dtc.record("P0106")
    assert p0106.occurrence == 1 and p0106.fdc == 127
    one = rig.client.get_dtc_extended_data_by_dtc_number(p0106.dtc, record_number=0x02)
    assert [x.record_number for x in one.service_data.dtcs[0].extended_data] == [0x02]
    with pytest.raises(NegativeResponseException) as e:
        rig.client.get_dtc_extended_data_by_dtc_number(p0106.dtc, record_number=0x10)
    assert nrc_of(e.value) == 0x31


def test_fault_detection_counter_report_lists_prefailed_dtcs(rig):
    drive(rig.dtc, [("air_leak", 3)], start=10_000)
    resp = rig.client.get_dtc_fault_counter()
    got = {d.id: d.fault_counter for d in resp.service_data.dtcs}
    want = {r.dtc: r.fdc for r in rig.dtc.records() if 0 < r.fdc < 127}
    assert got == want and encode_dtc("P2279") in got


# -- clearing ----------------------------------------------------------------------------------------
def test_clear_all_removes_them_from_uds_and_the_store(rig, tmp_path):
    assert rig.client.get_dtc_by_status_mask(0x2F).service_data.dtcs
    assert any(s.snapshot for s in rig.store.load_dtcs().values())
    rig.client.clear_dtc(0xFFFFFF)
    assert rig.client.get_dtc_by_status_mask(0x2F).service_data.dtcs == []
    assert rig.client.get_dtc_snapshot_identification().service_data.dtcs == []
    stored = rig.store.load_dtcs()
    assert stored and all(s.status & 0x2F == 0 and s.snapshot is None for s in stored.values())
    # A second reader of the file (what a restarted daemon would load) agrees.
    with DtcStore(tmp_path / "dtc.sqlite3") as again:
        fresh = DtcManager(again)
        assert fresh.by_status_mask(0x2F) == []


def test_clear_by_group_and_single_dtc(rig):
    rig.dtc.communication_lost(5000.0)
    u0100 = encode_dtc("U0100")
    assert rig.dtc.record(u0100).status & 0x08
    rig.client.clear_dtc(encode_dtc("P0336"))  # one DTC
    left = {d.id for d in rig.client.get_dtc_by_status_mask(0x08).service_data.dtcs}
    assert left == {encode_dtc("P0106"), u0100}
    rig.client.clear_dtc(0xFFFF33)  # the emissions group: P codes only
    left = {d.id for d in rig.client.get_dtc_by_status_mask(0x2F).service_data.dtcs}
    assert left == {u0100}
    assert rig.store.load_dtcs()[u0100].status & 0x08
    with pytest.raises(NegativeResponseException) as e:
        rig.client.clear_dtc(0x123456)
    assert nrc_of(e.value) == 0x31


# -- OBD-II on the functional address --------------------------------------------------------------
def test_obd_modes_03_07_04_show_the_same_codes(rig):
    def codes(resp: bytes) -> set[int]:
        n = resp[1]
        assert len(resp) == 2 + 2 * n
        return {int.from_bytes(resp[2 + 2 * i : 4 + 2 * i], "big") for i in range(n)}

    stored = rig.tester.obd(b"\x03")
    assert stored[0] == 0x43
    want = {r.dtc >> 8 for r in rig.dtc.records() if r.confirmed and r.code[0] == "P"}
    assert codes(stored) == want == {0x0106, 0x0336}
    pending = rig.tester.obd(b"\x07")
    assert pending[0] == 0x47
    assert codes(pending) == {r.dtc >> 8 for r in rig.dtc.records() if r.pending}
    assert 0x026C in codes(pending)
    assert rig.tester.obd(b"\x04") == b"\x44"
    assert rig.tester.obd(b"\x03") == b"\x43\x00"
    assert rig.dtc.by_status_mask(0x2F) == []


def test_obd_current_data_and_unsupported_modes(rig):
    rig.live.update(map_kpa=71.6, speed_rpm=2412.5, mat_degc=31.4)
    resp = rig.tester.obd(b"\x01\x00\x01\x0c\x0b")
    assert resp[0] == 0x41
    i = resp.index(0x0C, 6)
    assert int.from_bytes(resp[i + 1 : i + 3], "big") / 4 == 2412.5
    mil_count = resp[resp.index(0x01, 1) + 1]
    assert mil_count & 0x7F == rig.dtc.count_by_status_mask(0x08)
    assert mil_count & 0x80  # P0106 is confirmed and failing: warning indicator
    # A mode we do not support: silence on the functional address, NRC 0x11 physically.
    assert rig.tester.obd(b"\x09\x02", timeout=0.3) is None
    rig.tester.connection.send(b"\x09\x02")
    assert rig.tester.connection.wait_frame(timeout=1.0) == b"\x7f\x09\x11"


# -- live data -------------------------------------------------------------------------------------
def test_read_live_data(rig):
    rig.live.update(
        residuals=(0.0123, -0.4567, 0.2),
        combined=0.5012,
        detected=True,
        fault="mat_sensor",
        confidence=0.8765,
        frames_accepted=123456,
        frames_rejected=7,
        samples=61728,
        model_version="rbf-12-v1",
        model_hash="ab" * 32,
        state="running",
    )
    vals = rig.client.read_data_by_identifier(
        [0xFD00, 0xFD10, 0xFD11, 0xFD12, 0xFD20, 0xFD21, 0xFD22, 0xFD13]
    ).service_data.values
    assert vals[0xFD00] == pytest.approx((0.0123, -0.4567, 0.2, 0.5012), abs=5e-5)
    assert vals[0xFD10] == "mat_sensor" and FAULTS.index("mat_sensor") + 1 == 3
    assert vals[0xFD11] == pytest.approx(0.8765, abs=5e-5)
    assert (vals[0xFD12], vals[0xFD20], vals[0xFD21], vals[0xFD22]) == (1, 123456, 7, 61728)
    assert vals[0xFD13] == "running"
    vals = rig.client.read_data_by_identifier([0xFD30, 0xFD31, 0xF195, 0xF186]).service_data.values
    assert vals == {0xFD30: "rbf-12-v1", 0xFD31: "ab" * 32, 0xF195: "0.1.0", 0xF186: 1}
    # Not provided yet: the "not available" value, not a made-up zero.
    assert rig.client.read_data_by_identifier(0xFD50).service_data.values[0xFD50] is None
    with pytest.raises(NegativeResponseException) as e:
        rig.client.test_data_identifier(0x1234)
    assert nrc_of(e.value) == 0x31


def test_every_did_decodes_what_it_encodes():
    samples = {"B": 3, "H": 1.2345, "h": -1.2345, "I": 4_000_000, "Q": 1.7e9}
    for d in DIDS:
        c = d.codec
        if hasattr(c, "fmt"):
            x = samples[c.fmt[-1]] * (1 if c.integer else 1)
            x = round(x) if c.integer else x
            assert c.decode(c.encode(x)) == pytest.approx(x, abs=c.scale / 2 + 1e-9), hex(d.did)
            assert c.decode(c.encode(None)) is None
            assert c.decode(c.encode(float("nan"))) is None
            assert c.decode(c.encode(1e30)) == pytest.approx(c.hi)  # saturates, not wraps
        assert len(c.encode(None) if hasattr(c, "fmt") else c.encode("x" * 40)) == len(c)


# -- sessions, timing, suppression -------------------------------------------------------------------
def test_session_control_advertises_timing_and_tester_present_suppression(rig):
    resp = rig.client.change_session(0x03)
    assert resp.service_data.p2_server_max == pytest.approx(rig.config.p2_ms / 1000)
    assert resp.service_data.p2_star_server_max == pytest.approx(rig.config.p2_star_ms / 1000)
    with pytest.raises(NegativeResponseException) as e:
        rig.client.change_session(0x04)  # safetySystemDiagnosticSession: not here
    assert nrc_of(e.value) == 0x12
    sent = rig.server.stats.responses
    with rig.client.suppress_positive_response:
        rig.client.tester_present()
    deadline = time.monotonic() + 1.0
    while rig.server.stats.suppressed == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rig.server.stats.suppressed == 1 and rig.server.stats.responses == sent
    assert rig.client.tester_present().positive  # and it keeps serving
    assert rig.client.read_data_by_identifier(0xF186).service_data.values[0xF186] == 3


def test_functional_tester_present_is_silent_and_functional_nrcs_suppressed(rig):
    assert rig.tester.obd(b"\x3e\x80", timeout=0.3) is None
    assert rig.tester.obd(b"\x3e\x00") == b"\x7e\x00"
    assert rig.tester.obd(b"\x23\x01", timeout=0.3) is None  # NRC 0x11: not on functional
    assert rig.tester.obd(b"\x3e\x00\x00") == b"\x7f\x3e\x13"  # 0x13 is not suppressed
    stats = rig.server.handler.stats
    assert stats.negative[0x11] == 1 and stats.negative[0x13] == 1
    assert (
        stats.last_negative
        == "3e 00 00 -> NRC 0x13 incorrectMessageLengthOrInvalidFormat (functional)"
    )
    # udsoncan's Client itself on the functional address (answer from the physical ID)
    f = rig.tester.functional
    assert f.tester_present().positive
    got = {d.id for d in f.get_dtc_by_status_mask(0x08).service_data.dtcs}
    assert got == {r.dtc for r in rig.dtc.by_status_mask(0x08)}


def test_slow_answer_sends_response_pending_first(tmp_path):
    slow_s = 0.12  # longer than the advertised P2 (50 ms here)

    def slow_live():
        time.sleep(slow_s)
        return {"samples": 42}

    cfg = UdsConfig(p2_ms=50, pending_after_ms=20, security=SecurityConfig(secret=SECRET))
    with Rig(tmp_path, live_data=slow_live, config=cfg, server_timing=True) as r:
        r.client.change_session(0x01)  # the client now uses our P2 = 50 ms
        assert r.client.get_session_timing().p2_server_max == pytest.approx(0.050)
        t0 = time.perf_counter()
        vals = r.client.read_data_by_identifier(0xFD22).service_data.values
        took = time.perf_counter() - t0
        assert vals[0xFD22] == 42 and took >= slow_s
        assert r.server.stats.pending_sent >= 1
        # A fast request right after gets no 0x78.
        before = r.server.stats.pending_sent
        r.client.tester_present()
        assert r.server.stats.pending_sent == before


# -- security gate -----------------------------------------------------------------------------------
def test_write_needs_extended_session_and_the_key(rig, tmp_path):
    c = rig.client
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD80, 1.5)
    assert nrc_of(e.value) == 0x7F  # default session
    with pytest.raises(NegativeResponseException) as e:
        c.request_seed(1)
    assert nrc_of(e.value) == 0x7F
    c.change_session(0x03)
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD80, 1.5)
    assert nrc_of(e.value) == 0x33  # locked
    with pytest.raises(NegativeResponseException) as e:
        c.send_key(2, bytes(16))
    assert nrc_of(e.value) == 0x24  # no seed asked for
    c.unlock_security_access(1)
    assert c.request_seed(1).service_data.seed == bytes(16)  # already unlocked
    c.write_data_by_identifier(0xFD80, 1.5)
    c.write_data_by_identifier(0xFD82, 0.9)
    assert rig.store.get_setting("detection.threshold_scale") == 1.5
    vals = c.read_data_by_identifier([0xFD80, 0xFD82]).service_data.values
    assert vals == {0xFD80: pytest.approx(1.5), 0xFD82: pytest.approx(0.9)}
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD80, 20.0)  # above 10
    assert nrc_of(e.value) == 0x31
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD22, 5)  # read-only DID
    assert nrc_of(e.value) == 0x31
    rig.live["detected"] = True
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD80, 2.0)
    assert nrc_of(e.value) == 0x22  # no threshold change while a fault is detected
    rig.live["detected"] = False
    c.change_session(0x01)  # leaving the session locks again
    c.change_session(0x03)
    with pytest.raises(NegativeResponseException) as e:
        c.write_data_by_identifier(0xFD80, 2.0)
    assert nrc_of(e.value) == 0x33
    with DtcStore(tmp_path / "dtc.sqlite3") as again:  # persisted, for the daemon to apply
        assert again.get_setting("detection.threshold_scale") == 1.5
        assert again.get_setting("detection.filter_x") == 0.9


def test_wrong_keys_lock_out_until_the_delay_expires(rig):
    c = rig.client
    c.change_session(0x03)
    attempts = rig.config.security.max_attempts
    for i in range(attempts):
        seed = c.request_seed(1).service_data.seed
        assert len(seed) == 16 and any(seed)
        wrong = bytes(b ^ 0xFF for b in compute_key(SECRET, seed))
        with pytest.raises(NegativeResponseException) as e:
            c.send_key(2, wrong)
        assert nrc_of(e.value) == (0x36 if i == attempts - 1 else 0x35)
    with pytest.raises(NegativeResponseException) as e:
        c.request_seed(1)
    assert nrc_of(e.value) == 0x37
    time.sleep(rig.config.security.delay_s + 0.05)
    seed = c.request_seed(1).service_data.seed
    c.send_key(2, compute_key(SECRET, seed))  # the right key works again
    c.write_data_by_identifier(0xFD83, 0.6)
    assert rig.dtc.get_setting("isolation.threshold") == 0.6


def test_on_setting_callback_sees_the_write(tmp_path):
    seen = []
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, seed_len=8, key_len=8))
    with Rig(tmp_path, config=cfg, on_setting=lambda k, v: seen.append((k, v))) as r:
        r.client.change_session(0x03)
        assert len(r.client.request_seed(1).service_data.seed) == 8
        r.client.unlock_security_access(1)  # an 8-byte key this time
        r.client.write_data_by_identifier(0xFD81, 0.18)
    assert seen == [("detection.combined_threshold", 0.18)]


def test_a_write_the_server_accepts_is_applied_to_the_diagnoser(tmp_path):
    """One range for a setting: docs/uds.md's filter_x 0..0.9999. 0.9995 is inside, so the write
    is answered positively, persisted and applied; 1.0 is outside and refused with NRC 0x31."""
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.runtime.settings import SettingsApplier

    diagnoser = Diagnoser.from_file()
    applier = SettingsApplier(diagnoser)  # what the live daemon's on_setting calls
    with Rig(tmp_path, on_setting=applier.set) as r:
        c = r.client
        c.change_session(0x03)
        c.unlock_security_access(1)
        c.write_data_by_identifier(0xFD82, 0.9995)
        assert r.store.get_setting("detection.filter_x") == 0.9995
        assert diagnoser.detector.filter_x == 0.9995
        assert r.server.handler.stats.last_error == ""  # on_setting did not fail
        with pytest.raises(NegativeResponseException) as e:
            c.write_data_by_identifier(0xFD82, 1.0)
        assert nrc_of(e.value) == 0x31
        assert r.store.get_setting("detection.filter_x") == 0.9995
        assert diagnoser.detector.filter_x == 0.9995


# -- the handler alone (fast, with a fake clock) -------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def handler():
    clock = FakeClock()
    dtc = DtcManager()
    paper_like_memory(dtc)
    cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=10.0))
    h = UdsHandler(dtc, live_data=dict, config=cfg, clock=clock, settings={})
    h.fake_clock = clock
    return h


@pytest.mark.parametrize(
    "request_hex, nrc",
    [
        ("23 00", 0x11),  # ReadMemoryByAddress: not supported
        ("34 00", 0x11),
        ("85 02", 0x7F),  # ControlDTCSetting: not in the default session
        ("28 01 01", 0x7F),
        ("31 01 f0 00", 0x7F),
        ("10", 0x13),
        ("10 01 00", 0x13),
        ("10 02", 0x7E),  # programming only from extended
        ("10 04", 0x12),
        ("10 40", 0x12),
        ("3e", 0x13),
        ("3e 01", 0x12),
        ("3e 00 00", 0x13),
        ("19", 0x13),
        ("19 05 01", 0x12),
        ("19 02", 0x13),
        ("19 02 ff 00", 0x13),
        ("19 04 01 06 00", 0x13),
        ("19 04 12 34 56 01", 0x31),
        ("19 06 01 06 00 09", 0x31),
        ("14 ff ff", 0x13),
        ("14 12 34 56", 0x31),
        ("22", 0x13),
        ("22 fd", 0x13),
        ("22 12 34", 0x31),
        ("22 " + "fd 01 " * 9, 0x13),  # more DIDs than max_read_dids
        ("27 01", 0x7F),  # default session
        ("2e fd 80 03 e8", 0x7F),
        ("03 00", 0x13),
        ("01", 0x13),
        ("01 42", 0x12),
    ],
)
def test_malformed_requests_get_the_right_nrc(handler, request_hex, nrc):
    req = bytes.fromhex(request_hex)
    assert handler.handle(req) == bytes([0x7F, req[0], nrc])
    assert handler.handle(b"\x3e\x00") == b"\x7e\x00"


@pytest.mark.parametrize(
    "request_hex, nrc",
    [
        ("27", 0x13),
        ("27 03", 0x12),  # level 3 not offered
        ("27 00", 0x12),
        ("27 02 00", 0x13),  # a key of the wrong length, before any sequence check
        ("27 02", 0x13),
        ("2e fd", 0x13),
        ("2e fd 80", 0x13),
        ("2e 12 34 00", 0x31),
        ("2e fd 80 01", 0x13),  # DID is 2 bytes
        ("2e fd 80 03 e8", 0x33),
    ],
)
def test_malformed_requests_in_extended_session(handler, request_hex, nrc):
    assert handler.handle(b"\x10\x03")[:2] == b"\x50\x03"
    req = bytes.fromhex(request_hex)
    assert handler.handle(req) == bytes([0x7F, req[0], nrc])
    assert handler.handle(b"\x27\x02" + bytes(16)) == b"\x7f\x27\x24"  # no seed yet


def test_setting_dids_accept_exactly_the_calibration_ranges(handler):
    """Both ends of every documented range are written (0.95 = 950 x 0.001 too), one
    resolution step outside is NRC 0x31, and every accepted value passes the daemon's check."""
    from diagd.diagnosis.calibration import KEYS, RANGES, check
    from diagd.uds.codecs import SETTING_DIDS

    h = handler
    assert set(SETTING_DIDS) == set(KEYS)
    h.handle(b"\x10\x03")
    seed = h.handle(b"\x27\x01")[2:]
    assert h.handle(b"\x27\x02" + compute_key(SECRET, seed)) == b"\x67\x02"
    for key, d in SETTING_DIDS.items():
        lo, hi = RANGES[key]
        assert (d.lo, d.hi) == (lo, hi)
        assert d.codec.lo <= lo and hi <= d.codec.hi  # the codec can carry the whole range
        step = d.codec.scale
        for value, ok in ((lo, True), (hi, True), (lo - step, False), (hi + step, False)):
            if not d.codec.lo <= value <= d.codec.hi:
                continue  # not encodable (below 0 in an unsigned DID)
            req = b"\x2e" + d.did.to_bytes(2, "big") + d.codec.encode(value)
            answer = h.handle(req)
            if ok:
                assert answer == b"\x6e" + req[1:3], (key, value)
                assert check(key, h.settings.get_setting(key)) == pytest.approx(value)
            else:
                assert answer == b"\x7f\x2e\x31", (key, value)


def test_s3_timeout_falls_back_to_default_and_locks(handler):
    h, clock = handler, handler.fake_clock
    h.handle(b"\x10\x03")
    seed = h.handle(b"\x27\x01")[2:]
    assert h.handle(b"\x27\x02" + compute_key(SECRET, seed)) == b"\x67\x02"
    clock.t += 4.9
    assert h.handle(b"\x22\xf1\x86") == b"\x62\xf1\x86\x03"  # still extended
    clock.t += 5.1
    assert h.handle(b"\x22\xf1\x86") == b"\x62\xf1\x86\x01"  # S3 expired
    assert not h.security.is_unlocked()


def test_delay_timer_with_a_fake_clock(handler):
    h, clock = handler, handler.fake_clock
    h.handle(b"\x10\x03")
    for _ in range(3):
        h.handle(b"\x27\x01")
        last = h.handle(b"\x27\x02" + bytes(16))
    assert last == b"\x7f\x27\x36"
    clock.t += 3.0
    h.handle(b"\x3e\x00")  # keep the session alive
    clock.t += 3.0
    h.handle(b"\x3e\x00")
    assert h.handle(b"\x27\x01") == b"\x7f\x27\x37"
    clock.t += 4.1
    assert h.handle(b"\x27\x01")[:2] == b"\x67\x01"
    # Switching sessions does not reset the counter mid-lockout either.
    for _ in range(3):
        h.handle(b"\x27\x01")
        h.handle(b"\x27\x02" + bytes(16))
    h.handle(b"\x10\x01")
    h.handle(b"\x10\x03")
    assert h.handle(b"\x27\x01") == b"\x7f\x27\x37"


def test_suppression_rules(handler):
    h = handler
    assert h.handle(b"\x3e\x80") is None
    assert h.handle(b"\x10\x81") is None and h.session == 0x01
    assert h.handle(b"\x3e\x81") == b"\x7f\x3e\x12"  # NRCs are never suppressed physically
    assert h.handle(b"\x3e\x81", functional=True) is None  # but 0x12 is functionally
    assert h.handle(b"\x22\x12\x34", functional=True) is None  # 0x31
    assert h.handle(b"\x22\x12", functional=True) == b"\x7f\x22\x13"
    assert h.handle(b"") is None  # ISO-TP cannot deliver an empty request


def test_store_failure_on_clear_is_reported(tmp_path):
    store = DtcStore(tmp_path / "dtc.sqlite3")
    dtc = DtcManager(store)
    paper_like_memory(dtc)
    h = UdsHandler(dtc, live_data=dict)
    store.close()  # the NVM is gone: the clear cannot be made durable
    assert h.handle(b"\x14\xff\xff\xff") == b"\x7f\x14\x72"
    assert h.handle(b"\x3e\x00") == b"\x7e\x00"


def test_live_data_failure_is_conditions_not_correct():
    def broken():
        raise RuntimeError("session lock poisoned")

    h = UdsHandler(DtcManager(), live_data=broken)
    assert h.handle(b"\x22\xfd\x01") == b"\x7f\x22\x22"
    assert h.handle(b"\x22\xf1\x95")[:3] == b"\x62\xf1\x95"  # server DIDs need no live data
    assert "session lock poisoned" in h.stats.last_error


# -- through the real daemon: paper scenario from the virtual ECU -------------------------------------
class DaemonRig:
    """Virtual ECU frames -> Daemon (decoder, shipped model, DtcManager on SQLite) with its
    UdsServer (for_daemon) -> a UdsTester on a third bus object, as the live daemon runs it."""

    def __init__(self, tmp_path) -> None:
        from diagd.can.decoder import FrameDecoder
        from diagd.diagnosis.pipeline import Diagnoser
        from diagd.runtime.daemon import Daemon
        from diagd.runtime.session import DiagSession

        channel = f"uds-daemon-{time.monotonic_ns()}"
        self.bus_d = can.Bus(interface="virtual", channel=channel)
        self.bus_e = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.bus_t = can.Bus(interface="virtual", channel=channel)
        self.store = DtcStore(tmp_path / "dtc.sqlite3", synchronous="NORMAL")
        self.dtc = DtcManager(self.store)
        self.dtc.start_operation_cycle(time.time())
        self.session = DiagSession(
            decoder=FrameDecoder(), diagnoser=Diagnoser.from_file(), dtc=self.dtc
        )
        self.daemon = Daemon(self.bus_d, self.session)
        self.server = UdsServer.for_daemon(
            self.daemon, model_version="default", model_hash="5a" * 32
        ).start()
        self.notifier_t = can.Notifier(self.bus_t, [], timeout=0.05)
        self.tester = UdsTester(self.bus_t, self.notifier_t).open()

    def run(self, scenario: str, samples: int | None = None):
        """Send the scenario's frames faster than real time, stamped from now on (so the UDS
        frames never look like a gap), and wait until the daemon has diagnosed them."""
        from virtual_ecu.frames import messages
        from virtual_ecu.scenario import load_scenario
        from virtual_ecu.simulate import simulate

        result = simulate(load_scenario(scenario))
        n = result.scenario.samples if samples is None else samples
        for i, msg in enumerate(messages(result, start_time=time.time())):
            if i >= 2 * n:
                break
            self.bus_e.send(msg)
            if i % 400 == 0:
                time.sleep(0.001)
        deadline = time.monotonic() + 30
        while self.session.stats.samples < n and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.session.stats.samples == n
        return result, n

    def close(self) -> None:
        self.tester.close()
        self.server.stop()
        self.daemon.stop()
        self.notifier_t.stop()
        for b in (self.bus_d, self.bus_e, self.bus_t):
            b.shutdown()
        self.store.close()


def test_live_data_from_the_daemon_session(tmp_path):
    rig = DaemonRig(tmp_path)
    try:
        result, n = rig.run("paper", samples=300)  # the healthy start of the scenario
        c = rig.tester.client
        vals = c.read_data_by_identifier(
            [0xFD20, 0xFD21, 0xFD22, 0xFD13, 0xFD10, 0xFD12, 0xFD50, 0xFD61]
        ).service_data.values
        assert vals[0xFD20] == rig.session.decoder.stats.accepted == 2 * n
        assert (vals[0xFD21], vals[0xFD22], vals[0xFD13]) == (0, n, "running")
        assert (vals[0xFD10], vals[0xFD12]) == ("none", 0)
        assert vals[0xFD50] == pytest.approx(rig.session.last_sample.map_kpa, abs=0.005)
        assert vals[0xFD61] == rig.session.last_verdict.sample == n - 1
        res = c.read_data_by_identifier(0xFD00).service_data.values[0xFD00]
        v = rig.session.last_verdict
        assert res == pytest.approx((*v.residuals, v.combined), abs=5e-5)
        assert c.read_data_by_identifier(0xFD31).service_data.values[0xFD31] == "5a" * 32
    finally:
        rig.close()


@pytest.mark.slow  # about 5 s: 6000 samples through the whole diagnosis
def test_paper_scenario_through_the_daemon(tmp_path):
    rig = DaemonRig(tmp_path)
    try:
        rig.run("paper")
        dtc, t = rig.dtc, rig.tester
        confirmed = t.client.get_dtc_by_status_mask(0x08).service_data.dtcs
        got = {d.id: d.status.get_byte_as_int() for d in confirmed}
        assert got == {r.dtc: r.status for r in dtc.by_status_mask(0x08)}
        codes = {r.code for r in dtc.by_status_mask(0x08)}
        assert codes == {"P0336", "P0106", "P0111", "P026C", "P2279"}
        for code in codes:
            rec = dtc.record(code)
            snap = t.client.get_dtc_snapshot_by_dtc_number(rec.dtc, 1).service_data
            data = {s.did: s.data for s in snap.dtcs[0].snapshots}
            assert data[0xFD50] == pytest.approx(rec.snapshot["map_kpa"], abs=0.005)
            assert data[0xFD61] == rec.snapshot["sample"]
            ext = t.client.get_dtc_extended_data_by_dtc_number(rec.dtc, 0x01).service_data
            assert ext.dtcs[0].extended_data[0].raw_data[0] == rec.occurrence >= 1
        vals = t.client.read_data_by_identifier([0xFD80, 0xFD81, 0xFD82]).service_data.values
        det = rig.session.diagnoser.detector
        assert vals[0xFD80] == 1.0
        assert vals[0xFD81] == pytest.approx(det.combined, abs=5e-5)
        assert vals[0xFD82] == pytest.approx(det.filter_x, abs=5e-5)
        assert t.obd(b"\x03")[1] == 5
        t.client.clear_dtc(0xFFFFFF)
        assert t.client.get_dtc_by_status_mask(0x2F).service_data.dtcs == []
        assert all(s.status & 0x2F == 0 for s in rig.store.load_dtcs().values())
    finally:
        rig.close()


def test_docs_hold_the_current_did_table():
    import re
    from pathlib import Path

    from diagd.uds.docs import did_table_markdown

    text = (Path(__file__).resolve().parents[2] / "docs" / "uds.md").read_text(encoding="utf-8")
    m = re.search(
        r"<!-- BEGIN generated by `python -m diagd.uds.docs` -->\n(.*?)<!-- END generated -->",
        text,
        re.S,
    )
    assert m is not None
    assert m.group(1) == did_table_markdown(), "docs/uds.md is stale: python -m diagd.uds.docs"


def test_key_is_the_documented_hmac():
    import hashlib
    import hmac

    seed = bytes(range(16))
    want = hmac.new(SECRET, b"\x01" + seed, hashlib.sha256).digest()[:16]
    assert compute_key(SECRET, seed) == compute_key(SECRET, seed, level=2) == want
    assert compute_key(SECRET, seed, key_len=8) == want[:8]
    assert compute_key(SECRET + b"x", seed) != want
    with pytest.raises(ValueError):
        SecurityConfig(secret=b"short")
