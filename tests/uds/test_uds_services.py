"""ECUReset, CommunicationControl, ControlDTCSetting, RoutineControl and the session table, driven
by udsoncan's Client over python-can's virtual bus against the real daemon (`live_rig`), plus
every NRC each service can raise, and the order in which physical and functional requests are
answered.
"""

from __future__ import annotations

import threading
import time

import can
import pytest
from udsoncan import CommunicationType, Request
from udsoncan.exceptions import NegativeResponseException

from diagd.dtc.store import DtcStore
from diagd.schema import NO_FAULT
from diagd.uds.access import ROUTINES, SERVICES, access_table_markdown
from diagd.uds.constants import SESSION_NAMES
from diagd.uds.routines import decode_self_test
from tests.uds.live_rig import SECRET, LiveRig
from tests.uds.test_uds import Rig, drive, paper_like_memory

NORMAL = CommunicationType(subnet=0, normal_msg=True)


def nrc(call) -> int:
    with pytest.raises(NegativeResponseException) as e:
        call()
    return e.value.response.code


def raw(client, hex_payload: str):
    """One request given as bytes, through udsoncan's Client (send_request)."""
    return client.send_request(Request.from_payload(bytes.fromhex(hex_payload)))


def wait_until(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture
def live(tmp_path):
    with LiveRig(tmp_path) as r:
        r.feed(400)  # past the model's warm-up (150 samples), healthy
        yield r


def dtc_memory(rig) -> list[tuple]:
    return [(r.dtc, r.status, r.occurrence, r.fdc, r.snapshot) for r in rig.dtc.records()]


# -- ECUReset ----------------------------------------------------------------------------------
@pytest.mark.parametrize("reset_type, kind", [(0x01, "hard"), (0x03, "soft")])
def test_ecu_reset_restarts_the_diagnoser_and_keeps_the_dtc_memory(tmp_path, reset_type, kind):
    with LiveRig(tmp_path) as r:
        r.feed(3100)  # the paper scenario's speed-sensor fault starts at 3000
        assert r.dtc.record("P0336").status & 0x01  # failing now
        before = dtc_memory(r)
        c = r.client
        c.change_session(0x03)
        c.unlock_security_access(1)
        c.control_dtc_setting(0x02)
        resp = c.ecu_reset(reset_type)
        assert resp.service_data.reset_type_echo == reset_type
        assert wait_until(lambda: r.server.handler.stats.resets == 1)
        # The server is as after a start: default session, locked, DTC setting back on.
        vals = c.read_data_by_identifier([0xF186, 0xFD14]).service_data.values
        assert vals == {0xF186: 0x01, 0xFD14: 1}
        assert r.dtc.status_updates
        assert nrc(lambda: c.write_data_by_identifier(0xFD80, 1.2)) == 0x7F
        # DTC memory kept, in RAM and on disk (the hard reset writes it out).
        assert dtc_memory(r) == before
        with DtcStore(r.store.path) as again:
            stored = again.load_dtcs()
        assert {k: v.status for k, v in stored.items()} == {d[0]: d[1] for d in before}
        # The diagnoser restarts from the measurements: the next samples are a warm-up.
        n = r.session.stats.samples
        r.feed(5)
        v = r.session.last_verdict
        assert v.warming_up and not v.detected and v.sample == n + 4  # indices keep counting
        r.feed(r.diagnoser.warmup_samples)
        assert not r.session.last_verdict.warming_up
        assert r.session.last_verdict.detected  # the fault is still there, seen again
        assert r.server.handler.stats.hook_errors == 0


def test_positive_response_is_sent_before_the_reset(tmp_path):
    """The reset happens after the answer left: the answer still reports the session the
    request was served in, and the server's reset counter moves only after it was sent."""
    with LiveRig(tmp_path) as r:
        c = r.client
        c.change_session(0x03)
        sent_before = r.server.stats.responses
        c.ecu_reset(0x01)
        assert r.server.stats.responses == sent_before + 1
        assert wait_until(lambda: r.server.handler.stats.resets == 1)
        assert c.read_data_by_identifier(0xF186).service_data.values[0xF186] == 0x01
        with c.suppress_positive_response:  # suppressed: no answer, but the reset happens
            c.ecu_reset(0x03)
        assert wait_until(lambda: r.server.handler.stats.resets == 2)
        assert r.server.stats.responses == sent_before + 2


def test_functional_ecu_reset_resets_and_answers_physically(tmp_path):
    with LiveRig(tmp_path) as r:
        assert r.tester.obd(b"\x11\x01") == b"\x51\x01"
        assert wait_until(lambda: r.server.handler.stats.resets == 1)
        assert r.tester.obd(b"\x11\x81", timeout=0.3) is None  # suppressed, still a reset
        assert wait_until(lambda: r.server.handler.stats.resets == 2)


# -- CommunicationControl ------------------------------------------------------------------------
def test_communication_control_switches_diag_frames_and_keeps_reception(live):
    c = live.client
    c.change_session(0x03)
    seen = live.frames_seen
    n0 = seen.diag
    live.feed(60)
    assert wait_until(lambda: seen.diag >= n0 + 60)  # one DIAG_Residuals per sample, at least
    assert c.communication_control(0x01, NORMAL).service_data.control_type_echo == 0x01
    assert c.read_data_by_identifier(0xFD15).service_data.values[0xFD15] == 0
    time.sleep(0.1)
    n1, samples = seen.diag, live.session.stats.samples
    live.feed(120)  # 2.4 s of frame time: residuals and periodic status would be due
    time.sleep(0.2)
    assert seen.diag == n1  # nothing of ours on the bus
    assert live.session.stats.samples == samples + 120  # but every sample was diagnosed
    assert c.tester_present().positive  # and UDS answers, of course
    c.communication_control(
        0x00, CommunicationType(0, normal_msg=True, network_management_msg=True)
    )
    live.feed(30)
    assert wait_until(lambda: seen.diag >= n1 + 30)
    assert c.read_data_by_identifier(0xFD15).service_data.values[0xFD15] == 1


def test_leaving_to_default_switches_frames_and_dtc_setting_back_on(live):
    c = live.client
    c.change_session(0x03)
    c.communication_control(0x01, NORMAL)
    c.control_dtc_setting(0x02)
    c.change_session(0x02)  # programming keeps both off (non-default to non-default)
    assert c.read_data_by_identifier([0xFD14, 0xFD15]).service_data.values == {
        0xFD14: 0,
        0xFD15: 0,
    }
    c.change_session(0x01)
    assert c.read_data_by_identifier([0xFD14, 0xFD15]).service_data.values == {
        0xFD14: 1,
        0xFD15: 1,
    }
    n = live.frames_seen.diag
    live.feed(20)
    assert wait_until(lambda: live.frames_seen.diag >= n + 20)
    assert live.dtc.status_updates


def test_s3_timeout_switches_everything_back_on(tmp_path):
    from diagd.uds.config import UdsConfig
    from diagd.uds.security import SecurityConfig

    # 1 s: long enough that a stall of the suite's process between the three requests below
    # does not run S3 out before the tester has gone away
    cfg = UdsConfig(s3_ms=1000, security=SecurityConfig(secret=SECRET))
    with LiveRig(tmp_path, config=cfg) as r:
        c = r.client
        c.change_session(0x03)
        c.communication_control(0x01, NORMAL)
        c.control_dtc_setting(0x02)
        assert not r.dtc.status_updates and r.session.send is None
        # The tester goes away: S3 runs out with no further request, and all is back on.
        assert wait_until(lambda: r.dtc.status_updates and r.session.send is not None, 4.0)
        assert r.server.handler.session == 0x01
        vals = c.read_data_by_identifier([0xF186, 0xFD14, 0xFD15]).service_data.values
        assert vals == {0xF186: 1, 0xFD14: 1, 0xFD15: 1}
        assert r.dtc.status_updates and r.session.send is not None


# -- ControlDTCSetting ----------------------------------------------------------------------------
def test_dtc_setting_off_freezes_every_dtc_status(tmp_path):
    with Rig(tmp_path) as r:
        paper_like_memory(r.dtc)
        c = r.client
        c.change_session(0x03)
        before = [(x.dtc, x.status, x.fdc, x.occurrence) for x in r.dtc.records()]
        assert c.control_dtc_setting(0x02).service_data.setting_type_echo == 0x02
        assert c.read_data_by_identifier(0xFD14).service_data.values[0xFD14] == 0
        # A workshop flashing another ECU: faults come and go, communication drops.
        drive(r.dtc, [("air_leak", 80), (NO_FAULT, 40), ("map_sensor", 30)], start=20_000)
        r.dtc.communication_lost(9e9)
        after = [(x.dtc, x.status, x.fdc, x.occurrence) for x in r.dtc.records()]
        assert after == before
        assert {k: s.status for k, s in r.store.load_dtcs().items()} == {d[0]: d[1] for d in before}
        # With the group record, back on: results count again.
        c.control_dtc_setting(0x01, data=b"\xff\xff\xff")
        drive(r.dtc, [("air_leak", 80)], start=30_000)
        assert r.dtc.record("P2279").status & 0x09 == 0x09


# -- RoutineControl ----------------------------------------------------------------------------------
def test_restart_model_routine_needs_the_key_and_restarts(live):
    c = live.client
    c.change_session(0x03)
    assert nrc(lambda: c.start_routine(0xF001)) == 0x33
    assert nrc(lambda: c.get_routine_result(0xF001)) == 0x33  # the whole routine needs it
    c.unlock_security_access(1)
    assert nrc(lambda: c.get_routine_result(0xF001)) == 0x24  # never started
    resp = c.start_routine(0xF001)
    assert resp.service_data.routine_status_record == b"\x02"
    live.feed(3)
    assert live.session.last_verdict.warming_up
    assert c.get_routine_result(0xF001).service_data.routine_status_record == b"\x02\x00\x01"
    assert nrc(lambda: c.stop_routine(0xF001)) == 0x12  # not a routine one can stop


def test_self_test_needs_enough_samples(tmp_path):
    with LiveRig(tmp_path) as r:
        c = r.client
        c.change_session(0x03)
        r.feed(200)  # fewer than warm-up (150) + 250
        assert nrc(lambda: c.start_routine(0xF000)) == 0x22
        r.feed(250)
        assert c.start_routine(0xF000).service_data.routine_status_record == b"\x01"


def test_a_start_answers_running_even_when_the_estimate_finishes_first(tmp_path):
    """Under load the worker may finish a short estimate before the start is answered (seen
    once in CI: 0x02, completed); the answer to a start is "running" whatever the scheduler
    did. Here the worker runs to its end inside the start request."""

    def spawn_now(fn):
        fn()

    with LiveRig(tmp_path, spawn=spawn_now) as r:
        r.feed(600)
        c = r.client
        c.change_session(0x03)
        assert c.start_routine(0xF000).service_data.routine_status_record == b"\x01"
        got = decode_self_test(c.get_routine_result(0xF000).service_data.routine_status_record)
        assert got["status"] == "completed"


def gated_spawn():
    """A spawn that starts the routine's thread only when ``gate`` is set."""
    gate = threading.Event()

    def spawn(fn):
        threading.Thread(target=lambda: (gate.wait(10), fn()), daemon=True).start()

    return gate, spawn


def test_self_test_start_results_and_sequence_errors(tmp_path):
    gate, spawn = gated_spawn()
    with LiveRig(tmp_path, spawn=spawn) as r:
        r.feed(1200)
        c = r.client
        c.change_session(0x03)
        assert nrc(lambda: c.get_routine_result(0xF000)) == 0x24
        assert nrc(lambda: c.stop_routine(0xF000)) == 0x24
        assert c.start_routine(0xF000).service_data.routine_status_record == b"\x01"
        assert nrc(lambda: c.start_routine(0xF000)) == 0x24  # already running
        assert c.get_routine_result(0xF000).service_data.routine_status_record == b"\x01"
        gate.set()

        def result():
            return c.get_routine_result(0xF000).service_data.routine_status_record

        assert wait_until(lambda: result()[0] != 0x01, 20)
        got = decode_self_test(result())
        assert got["status"] == "completed" and got["samples"] > 1000
        assert nrc(lambda: c.stop_routine(0xF000)) == 0x24  # not running any more
        c.ecu_reset(0x03)  # a reset forgets it
        c.change_session(0x03)
        assert nrc(lambda: c.get_routine_result(0xF000)) == 0x24


def test_self_test_stop_cancels_and_waits_with_response_pending(tmp_path):
    gate, spawn = gated_spawn()
    with LiveRig(tmp_path, spawn=spawn) as r:
        r.feed(600)
        c = r.client
        c.change_session(0x03)
        c.start_routine(0xF000)
        threading.Timer(0.3, gate.set).start()  # the estimate notices the stop after 0.3 s
        pending = r.server.stats.pending_sent
        t0 = time.perf_counter()
        resp = c.stop_routine(0xF000)  # udsoncan waits through the 0x78s
        assert time.perf_counter() - t0 >= 0.25
        assert resp.service_data.routine_status_record == b"\x03"
        assert r.server.stats.pending_sent > pending  # NRC 0x78 while it waited
        assert decode_self_test(
            c.get_routine_result(0xF000).service_data.routine_status_record
        ) == {"status": "stopped"}


# -- every NRC of every service, through udsoncan's Client ----------------------------------------
def _setup(client, steps: str) -> None:
    if "extended" in steps or "unlock" in steps or "programming" in steps:
        client.change_session(0x03)
    if "unlock" in steps:
        client.unlock_security_access(1)
    if "programming" in steps:
        client.change_session(0x02)


NRC_CASES = [
    # (setup, request, NRC)
    ("", lambda c: raw(c, "23 00"), 0x11),  # ReadMemoryByAddress: not offered
    ("", lambda c: raw(c, "34 00"), 0x11),
    ("", lambda c: c.change_session(0x04), 0x12),
    ("", lambda c: raw(c, "10 01 00"), 0x13),
    ("", lambda c: c.change_session(0x02), 0x7E),  # programming only from extended
    ("programming", lambda c: c.change_session(0x03), 0x7E),
    ("", lambda c: c.ecu_reset(0x02), 0x12),  # keyOffOnReset
    ("", lambda c: c.ecu_reset(0x04), 0x12),
    ("", lambda c: raw(c, "11 01 00"), 0x13),
    ("", lambda c: raw(c, "14 ff ff"), 0x13),
    ("", lambda c: c.clear_dtc(0x123456), 0x31),
    ("programming", lambda c: c.clear_dtc(0xFFFFFF), 0x7F),
    ("", lambda c: raw(c, "19 05 01"), 0x12),
    ("", lambda c: raw(c, "19 02"), 0x13),
    ("", lambda c: c.get_dtc_snapshot_by_dtc_number(0x123456, 1), 0x31),
    ("programming", lambda c: c.get_dtc_by_status_mask(0x08), 0x7F),
    ("", lambda c: raw(c, "22 fd"), 0x13),
    ("", lambda c: raw(c, "22" + " fd 01" * 9), 0x13),
    ("", lambda c: c.test_data_identifier(0x1234), 0x31),
    ("", lambda c: c.request_seed(1), 0x7F),
    ("extended", lambda c: c.request_seed(3), 0x12),
    ("extended", lambda c: raw(c, "27 02 00"), 0x13),
    ("extended", lambda c: c.send_key(2, bytes(16)), 0x24),
    ("", lambda c: c.communication_control(0x01, NORMAL), 0x7F),
    ("extended", lambda c: c.communication_control(0x02, NORMAL), 0x12),  # Rx off: never
    ("extended", lambda c: c.communication_control(0x03, NORMAL), 0x12),
    ("extended", lambda c: raw(c, "28 01"), 0x13),
    ("extended", lambda c: raw(c, "28 01 00"), 0x31),  # no message type
    ("extended", lambda c: c.communication_control(0x01, CommunicationType(3, True)), 0x31),
    ("", lambda c: c.write_data_by_identifier(0xFD80, 1.5), 0x7F),
    ("programming", lambda c: c.write_data_by_identifier(0xFD80, 1.5), 0x7F),
    ("extended", lambda c: c.write_data_by_identifier(0xFD80, 1.5), 0x33),
    ("unlock", lambda c: raw(c, "2e fd 80 01"), 0x13),
    ("unlock", lambda c: c.write_data_by_identifier(0xFD22, 5), 0x31),  # read-only
    ("unlock", lambda c: c.write_data_by_identifier(0xFD80, 20.0), 0x31),  # above 10
    ("", lambda c: c.start_routine(0xF000), 0x7F),
    ("programming", lambda c: c.start_routine(0xF000), 0x7F),
    ("extended", lambda c: raw(c, "31 01 f0"), 0x13),
    ("extended", lambda c: raw(c, "31 04 f0 00"), 0x12),
    ("extended", lambda c: c.stop_routine(0xF001), 0x12),
    ("extended", lambda c: c.start_routine(0x1234), 0x31),
    ("extended", lambda c: c.start_routine(0xF000, data=b"\x00"), 0x13),
    ("extended", lambda c: c.start_routine(0xF001), 0x33),
    ("extended", lambda c: c.get_routine_result(0xF000), 0x24),
    ("extended", lambda c: c.stop_routine(0xF000), 0x24),
    ("unlock", lambda c: c.get_routine_result(0xF001), 0x24),
    ("", lambda c: raw(c, "3e 01"), 0x12),
    ("", lambda c: raw(c, "3e 00 00"), 0x13),
    ("", lambda c: c.control_dtc_setting(0x02), 0x7F),
    ("extended", lambda c: c.control_dtc_setting(0x03), 0x12),
    ("extended", lambda c: raw(c, "85 02 ff"), 0x13),
    ("extended", lambda c: c.control_dtc_setting(0x02, data=b"\x01\x02\x03"), 0x31),
]


@pytest.fixture(scope="module")
def shared_live(tmp_path_factory):
    with LiveRig(tmp_path_factory.mktemp("nrc")) as r:
        r.feed(420)
        yield r


@pytest.mark.parametrize(
    "setup, call, code", NRC_CASES, ids=[f"{i:02d}-0x{c[2]:02X}" for i, c in enumerate(NRC_CASES)]
)
def test_every_nrc_through_udsoncan(shared_live, setup, call, code):
    c = shared_live.client
    c.ecu_reset(0x01)  # a fresh server state for each case (the counters here stay at 0)
    assert wait_until(lambda: shared_live.server.handler.session == 0x01)
    _setup(c, setup)
    assert nrc(lambda: call(c)) == code
    assert c.tester_present().positive
    assert shared_live.server.handler.stats.internal_errors == 0


def test_nrcs_of_the_obd_modes_and_the_missing_secret(tmp_path):
    from diagd.uds.config import UdsConfig

    with Rig(tmp_path, config=UdsConfig()) as r:  # no SecurityAccess secret configured
        c = r.client
        c.change_session(0x03)
        assert nrc(lambda: c.request_seed(1)) == 0x22
        c.change_session(0x02)
        conn = r.tester.connection
        for req in (b"\x03", b"\x07", b"\x04", b"\x01\x00"):  # OBD-II: not in programming
            conn.send(req)
            assert conn.wait_frame(timeout=1.0) == bytes([0x7F, req[0], 0x7F])
        assert r.tester.obd(b"\x03", timeout=0.3) is None  # functionally: silence (0x7F)


def test_conditions_not_correct_for_reads_and_writes(tmp_path):
    def broken():
        raise RuntimeError("no session")

    with Rig(tmp_path, live_data=broken) as r:
        assert nrc(lambda: r.client.read_data_by_identifier(0xFD01)) == 0x22
    with Rig(tmp_path / "b") as r:
        r.live["detected"] = True
        c = r.client
        c.change_session(0x03)
        c.unlock_security_access(1)
        assert nrc(lambda: c.write_data_by_identifier(0xFD80, 2.0)) == 0x22


# -- one receive path -------------------------------------------------------------------------------
def test_physical_and_functional_requests_are_answered_in_arrival_order(tmp_path):
    """Back-to-back requests, alternately physical first and functional first, sent as raw
    frames with nothing in between: the answers come in the order the requests were sent."""
    with Rig(tmp_path) as r:
        cfg = r.config
        phys = can.Message(
            arbitration_id=cfg.physical_rxid, data=b"\x03\x22\xf1\x86" + b"\xaa" * 4,
            is_extended_id=False,
        )  # fmt: skip
        func = can.Message(
            arbitration_id=cfg.functional_rxid, data=b"\x02\x3e\x00" + b"\xaa" * 5,
            is_extended_id=False,
        )  # fmt: skip
        answer = {id(phys): b"\x62\xf1\x86\x01", id(func): b"\x7e\x00"}
        conn = r.tester.connection
        conn.empty_rxqueue()
        for i in range(150):
            order = (phys, func) if i % 2 else (func, phys)
            for m in order:
                r.bus_t.send(m)
            got = [conn.wait_frame(timeout=2.0, exception=True) for _ in order]
            assert got == [answer[id(m)] for m in order], i
        assert r.server.stats.isotp_errors == 0


def test_a_functional_frame_that_is_no_single_frame_is_an_isotp_error(tmp_path):
    with Rig(tmp_path) as r:
        r.bus_t.send(
            can.Message(arbitration_id=0x7DF, data=b"\x10\x09\x22\xf1\x86\xf1\x97\xf1",
                        is_extended_id=False)
        )  # fmt: skip
        assert wait_until(lambda: r.server.stats.isotp_errors == 1)
        assert r.tester.obd(b"\x3e\x00") == b"\x7e\x00"


def test_a_first_frame_of_a_single_frames_length_is_an_isotp_error(tmp_path):
    """FF_DL 5: ISO 15765-2 has the receiver ignore it; no flow control, no answer, counted;
    the next request is answered as usual."""
    with Rig(tmp_path) as r, can.Bus(interface="virtual", channel=r.channel) as spy:
        r.bus_t.send(
            can.Message(arbitration_id=0x7E1, data=b"\x10\x05\x22\xf1\x86\xf1\x97\xf1",
                        is_extended_id=False)
        )  # fmt: skip
        assert wait_until(lambda: r.server.stats.isotp_errors == 1)
        time.sleep(0.2)  # no flow control came back for it, and no request was served
        assert r.server.stats.requests == 0
        seen = iter(lambda: spy.recv(0.05), None)
        assert [m.arbitration_id for m in seen] == [0x7E1]  # the first frame only
        assert r.client.tester_present().positive
        assert r.server.stats.requests == 1


# -- the table -------------------------------------------------------------------------------------
def test_the_session_table_is_what_the_handler_does(tmp_path):
    """Each service is answered with NRC 0x7F exactly in the sessions the table leaves out."""
    from diagd.dtc.manager import DtcManager
    from diagd.uds.handler import UdsHandler

    dtc = DtcManager()
    paper_like_memory(dtc)
    for svc in SERVICES:
        for session in SESSION_NAMES:
            h = UdsHandler(dtc, live_data=dict)
            if session != 0x01:
                h.handle(b"\x10\x03")
            if session == 0x02:
                h.handle(b"\x10\x02")
            assert h.session == session
            answer = h.handle(bytes([svc.sid, 0x01]))
            refused = answer == bytes([0x7F, svc.sid, 0x7F])
            assert refused == (session not in svc.sessions), (hex(svc.sid), session, answer)
    assert {r.rid for r in ROUTINES} == {0xF000, 0xF001}


def test_docs_hold_the_current_access_table():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "uds.md").read_text(encoding="utf-8")
    m = re.search(
        r"<!-- BEGIN generated by `python -m diagd.uds.docs --access` -->\n(.*?)"
        r"<!-- END generated -->",
        text,
        re.S,
    )
    assert m is not None
    assert m.group(1) == access_table_markdown(), "stale: python -m diagd.uds.docs --access"
