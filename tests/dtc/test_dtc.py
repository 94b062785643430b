"""DTC memory: ISO 14229-1 status bits through a whole life, debouncing, freeze frames, U0100,
U0401, clearing, persistence across a restart and concurrent use. Real SQLite files."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diagd.dtc.debounce import Debounce
from diagd.dtc.manager import DtcManager
from diagd.dtc.snapshot import SNAPSHOT_FIELDS
from diagd.dtc.status import STATUS_AFTER_CLEAR, Status
from diagd.dtc.store import DtcStore
from diagd.dtc.table import DEFAULT_TABLE, GROUP_ALL, GROUP_EMISSIONS, DtcDef, encode_dtc
from diagd.schema import FAULTS, NO_FAULT, SAMPLE_TIME_S, Sample, Verdict

MAP = encode_dtc("P0106")
U0100 = encode_dtc("U0100")
U0401 = encode_dtc("U0401")
DEB = DEFAULT_TABLE[1].debounce
TO_FAIL = DEB.samples_to_fail(0)  # consecutive failing samples from FDC 0 to FAILED
TO_PASS = DEB.samples_to_pass(DEB.failed_threshold)  # passing samples from FAILED to PASSED


def verdict(i: int, fault: str = NO_FAULT, *, warming_up: bool = False, conf: float = 0.8):
    det = fault != NO_FAULT
    return Verdict(
        sample=i,
        time_s=i * SAMPLE_TIME_S,
        residuals=(0.01 * i, -0.02 * i, 0.5),
        combined=0.03 * i,
        detected=det,
        fault=fault,
        confidence=conf if det else 0.0,
        warming_up=warming_up,
    )


def signals(i: int) -> dict[str, float]:
    return {
        "map_kpa": 50.0 + i,
        "mat_degc": 30.0,
        "speed_rpm": 3000.0,
        "throttle_deg": 20.0,
        "fuel_gps": 0.8,
    }


class Driver:
    """Feeds a manager consecutive samples, keeping the sample index."""

    def __init__(self, mgr: DtcManager) -> None:
        self.mgr, self.i, self.changes = mgr, 0, []

    def run(self, n: int, fault: str = NO_FAULT, **kw) -> list:
        out = []
        for _ in range(n):
            out += self.mgr.update(verdict(self.i, fault, **kw), signals(self.i))
            self.i += 1
        self.changes += out
        return out


def status(mgr: DtcManager, dtc: int = MAP) -> int:
    return mgr.record(dtc).status


def check_invariants(s: int) -> None:
    """Relations between the eight bits that our state machine must always keep."""
    if s & Status.WARNING_INDICATOR_REQUESTED:
        assert s & Status.CONFIRMED_DTC and s & Status.TEST_FAILED, hex(s)
    if s & (
        Status.TEST_FAILED
        | Status.TEST_FAILED_THIS_OPERATION_CYCLE
        | Status.PENDING_DTC
        | Status.CONFIRMED_DTC
    ):
        assert s & Status.TEST_FAILED_SINCE_LAST_CLEAR, hex(s)
    if s & Status.TEST_FAILED_SINCE_LAST_CLEAR:
        assert not s & Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR, hex(s)
    if s & Status.TEST_FAILED_THIS_OPERATION_CYCLE:
        assert not s & Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE, hex(s)
    if s & Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR:
        assert s & Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE, hex(s)


# -- debouncing ----------------------------------------------------------------------------------
def test_debounce_confirms_in_documented_time():
    # 20 ms samples: 0.3-0.5 s of consistent failure confirms; healing takes 37 samples.
    assert 0.3 <= TO_FAIL * SAMPLE_TIME_S <= 0.5
    assert DEB.prefailed(-128) == DEB.jump_up_value + DEB.inc_step  # jump-up
    assert DEB.samples_to_fail(-128) == TO_FAIL
    with pytest.raises(ValueError):
        Debounce(failed_threshold=200)


# -- status byte through a whole life ----------------------------------------------------------
def test_status_bits_through_a_whole_life(tmp_path: Path):
    store = DtcStore(tmp_path / "dtc.sqlite3")
    mgr = DtcManager(store)
    assert all(r.status == STATUS_AFTER_CLEAR == 0x50 for r in mgr.records())
    mgr.start_operation_cycle()
    drv = Driver(mgr)

    drv.run(25)  # fault-free: tested and passed this cycle
    assert status(mgr) == 0x00

    # First failure: testFailed, testFailedThisOperationCycle, pending, testFailedSinceLastClear.
    ch = drv.run(1, "map_sensor")
    assert [c.code for c in ch] == ["P0106"] and ch[0].what == ("failed", "pending")
    assert status(mgr) == 0x27 and mgr.record(MAP).occurrence == 1
    # Sustained: confirmed (and warning indicator) exactly when the FDC reaches +127.
    drv.run(TO_FAIL - 2, "map_sensor")
    assert not mgr.record(MAP).confirmed and mgr.record(MAP).fdc < 127
    ch = drv.run(1, "map_sensor")
    assert ch[0].what == ("confirmed", "warning_on") and ch[0].fdc == 127
    assert status(mgr) == 0xAF
    drv.run(50, "map_sensor")  # staying failed changes nothing
    assert status(mgr) == 0xAF and mgr.record(MAP).occurrence == 1

    # Passing: testFailed clears at FDC -128; confirmed and pending stay.
    drv.run(TO_PASS - 1)
    assert status(mgr) == 0xAF
    ch = drv.run(1)
    assert ch[0].what == ("healed", "warning_off") and ch[0].fdc == -128
    assert status(mgr) == 0x2E

    # New operation cycle: bit 1 cleared, bit 6 set; pending stays (the cycle had a failure).
    ch = mgr.start_operation_cycle()
    assert status(mgr) == 0x6C and mgr.record(MAP).aging == 0
    assert any(c.code == "P0106" and c.what == ("cycle",) for c in ch)

    # A completed fault-free cycle clears pending and ages the confirmed DTC once.
    drv.run(TO_FAIL + 5)
    assert status(mgr) == 0x2C
    ch = mgr.start_operation_cycle()
    assert [c.what for c in ch if c.code == "P0106"] == [("pending_cleared", "cycle")]
    assert status(mgr) == 0x68 and mgr.record(MAP).aging == 1

    # Aging: confirmed is cleared after aging_cycles fault-free completed cycles.
    aging = DEFAULT_TABLE[1].aging_cycles
    for _ in range(aging - 2):
        drv.run(TO_FAIL + 5)
        mgr.start_operation_cycle()
    assert mgr.record(MAP).confirmed and mgr.record(MAP).aging == aging - 1
    drv.run(TO_FAIL + 5)
    ch = mgr.start_operation_cycle()
    assert [c.what for c in ch if c.code == "P0106"] == [("aged", "cycle")]
    assert status(mgr) == 0x60  # only testFailedSinceLastClear and not-completed-this-cycle
    assert mgr.operation_cycle == aging + 2

    # Clear all: every DTC back to 0x50, counters and freeze frame gone.
    drv.run(3, "air_leak")
    cleared = mgr.clear(GROUP_ALL)
    assert {c.code for c in cleared} >= {"P0106", "P2279"}
    for r in mgr.records():
        assert r.status == 0x50 and r.occurrence == 0 and r.snapshot is None and r.fdc == 0
    for c in drv.changes + ch + cleared:
        check_invariants(c.new_status)
    store.close()


def test_incomplete_cycle_neither_clears_pending_nor_ages():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(TO_FAIL, "map_sensor")
    drv.run(TO_PASS)
    mgr.start_operation_cycle()
    drv.run(100, warming_up=True)  # the model never trusted: no test result this cycle
    drv.run(TO_FAIL - 5)  # passing, but not yet qualified PASSED
    assert status(mgr) & Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    mgr.start_operation_cycle()
    r = mgr.record(MAP)
    assert r.pending and r.confirmed and r.aging == 0


def test_failure_resets_aging_and_reoccurrence_counts():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(TO_FAIL, "map_sensor")
    drv.run(TO_PASS)
    for _ in range(3):
        mgr.start_operation_cycle()
        drv.run(TO_PASS)
    assert mgr.record(MAP).aging == 2  # the first start closed the failing cycle
    mgr.start_operation_cycle()
    drv.run(1, "map_sensor")
    r = mgr.record(MAP)
    assert r.aging == 0 and r.occurrence == 2 and r.pending


def test_two_cycle_confirmation_when_configured():
    table = tuple(
        DtcDef(d.code, d.kind, d.fault_class, d.description, d.monitor, d.debounce, 2)
        for d in DEFAULT_TABLE
    )
    mgr = DtcManager(table=table)
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(3 * TO_FAIL, "map_sensor")
    assert mgr.record(MAP).pending and not mgr.record(MAP).confirmed
    mgr.start_operation_cycle()
    drv.run(3 * TO_FAIL, "map_sensor")
    assert mgr.record(MAP).confirmed and mgr.record(MAP).failed_cycles == 2
    # A fault-free cycle between two failing ones restarts the count.
    mgr.clear()
    drv.run(3 * TO_FAIL, "map_sensor")
    drv.run(TO_PASS)
    mgr.start_operation_cycle()
    drv.run(TO_PASS)
    mgr.start_operation_cycle()
    assert not mgr.record(MAP).pending and mgr.record(MAP).failed_cycles == 0
    drv.run(3 * TO_FAIL, "map_sensor")
    assert not mgr.record(MAP).confirmed


# -- debouncing --------------------------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=60))
def test_isolated_single_sample_glitches_never_confirm(gaps):
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    for gap in gaps:
        drv.run(1, "map_sensor")
        drv.run(gap)  # at least one passing sample between glitches
    r = mgr.record(MAP)
    assert not r.confirmed and r.max_fdc_since_clear <= DEB.jump_up_value + DEB.inc_step
    assert r.occurrence >= 1 and r.pending


def test_mostly_failing_verdicts_still_confirm():
    # Two failing samples in three (a flickering isolation) confirms, just later.
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    for _ in range(40):
        drv.run(2, "map_sensor")
        drv.run(1)
    assert mgr.record(MAP).confirmed


def test_warming_up_gives_no_test_result_and_other_kinds_pass():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(200, "map_sensor", warming_up=True)
    r = mgr.record(MAP)
    assert r.status == 0x50 and r.fdc == 0
    assert mgr.record(U0100).status == 0x00  # samples arrived: communication tested, passed
    drv.run(TO_FAIL, "air_leak")
    assert mgr.record("P2279").confirmed
    assert mgr.record(MAP).status == 0x00  # the air-leak samples were passes for P0106
    drv.run(TO_FAIL, "no_such_fault")
    assert mgr.unknown_faults == TO_FAIL and mgr.count_by_status_mask(Status.TEST_FAILED) == 1


# -- freeze frame ------------------------------------------------------------------------------
def test_freeze_frame_taken_once_at_first_detection():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(30)
    drv.run(TO_FAIL, "map_sensor", conf=0.9)
    snap = mgr.record(MAP).snapshot
    assert list(snap) == list(SNAPSHOT_FIELDS)
    assert snap["sample"] == 30 and snap["time_s"] == pytest.approx(30 * SAMPLE_TIME_S)
    assert snap["map_kpa"] == 80.0 and snap["speed_rpm"] == 3000.0
    assert snap["res_speed"] == pytest.approx(0.3) and snap["res_pressure"] == pytest.approx(-0.6)
    assert snap["res_combined"] == pytest.approx(0.9) and snap["confidence"] == 0.9
    drv.run(TO_PASS)
    drv.run(5, "map_sensor")  # second occurrence keeps the first freeze frame
    r = mgr.record(MAP)
    assert r.occurrence == 2 and r.snapshot == snap
    mgr.clear(MAP)
    drv.run(1, "map_sensor")
    assert mgr.record(MAP).snapshot["sample"] == drv.i - 1


def test_freeze_frame_from_a_sample_object_and_bad_values():
    mgr = DtcManager()
    s = Sample(1.0, 3, 55.5, 31.0, 2500.0, 12.0, float("nan"))
    mgr.update(verdict(7, "mat_sensor"), s)
    snap = mgr.record("P0111").snapshot
    assert snap["map_kpa"] == 55.5 and snap["fuel_gps"] is None and snap["sample"] == 7


# -- U0100, U0401 ------------------------------------------------------------------------------
def test_note_lazy_makes_the_latest_sample_only_for_a_freeze_frame():
    """Batch replay's note_lazy: the same freeze frame as note, and nothing made while no DTC
    fails (the sample and verdict of most ticks are never needed)."""
    eager, lazy = DtcManager(), DtcManager()
    made = []

    def latest(i):
        made.append(i)
        return verdict(i), signals(i)

    for mgr in (eager, lazy):
        mgr.start_operation_cycle()
        Driver(mgr).run(50)
    eager.note(verdict(60), signals(60))
    lazy.note_lazy(60 * SAMPLE_TIME_S, lambda: latest(60))
    assert made == []
    for mgr in (eager, lazy):
        assert mgr.communication_check(60 * SAMPLE_TIME_S + 0.45) == []
    assert made == []  # no DTC changed: never made
    for mgr in (eager, lazy):
        assert [c.code for c in mgr.communication_check(60 * SAMPLE_TIME_S + 0.55)] == ["U0100"]
    assert made == [60]
    assert lazy.record(U0100).snapshot == eager.record(U0100).snapshot
    assert lazy.record(U0100).snapshot["sample"] == 60


def test_u0100_lost_and_restored_communication():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(50)
    last_t = (drv.i - 1) * SAMPLE_TIME_S
    assert mgr.communication_check(last_t + 0.45) == []
    ch = mgr.communication_check(last_t + 0.55)
    assert [c.code for c in ch] == ["U0100"]
    assert ch[0].what == ("failed", "pending", "confirmed", "warning_on")
    assert mgr.record(U0100).status == 0xAF
    assert mgr.record(U0100).snapshot["sample"] == drv.i - 1  # the last sample before silence
    assert mgr.communication_check(last_t + 1.0) == []  # no repeated change
    ch = drv.run(1)  # a sample arrives: restored
    assert [c.what for c in ch if c.code == "U0100"] == [("healed", "warning_off")]
    assert mgr.communication_lost(10.0)[0].occurrence == 2
    event = json.loads(json.dumps(ch[0].to_dict()))
    assert (
        event["code"] == "U0100"
        and event["dtc"] == "C10000"
        and event["what"] == ["healed", "warning_off"]
    )
    assert event["status_bits"] == [  # 0x2E
        "testFailedThisOperationCycle",
        "pendingDTC",
        "confirmedDTC",
        "testFailedSinceLastClear",
    ]
    assert mgr.communication_restored(10.5)[0].new_status == 0x2E


def test_u0401_invalid_frame_ratio_over_window():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    acc = rej = 0
    t = 0.0

    def tick(n_acc: int, n_rej: int, seconds: float):
        nonlocal acc, rej, t
        out = []
        for _ in range(int(round(seconds / SAMPLE_TIME_S))):  # called once per sample
            t += SAMPLE_TIME_S
            acc += n_acc
            rej += n_rej
            out += mgr.frame_stats(t, acc, rej)
        return out

    assert mgr.frame_stats(0.0, 0, 0) == []
    tick(2, 0, 2.0)  # clean traffic
    assert mgr.record(U0401).status == 0x00
    # 3 % rejected sits inside the hysteresis band: no result, nothing changes.
    for _ in range(3):
        tick(2, 0, 0.32)
        tick(0, 1, 0.02)
    assert mgr.record(U0401).status == 0x00
    ch = tick(2, 1, 0.5)  # one rejected per two accepted: 33 %
    assert [c.what for c in ch] == [("failed", "pending", "confirmed", "warning_on")]
    ch = tick(2, 0, 0.9)
    assert ch == []  # the bad half-second is still inside the 1 s window
    ch = tick(2, 0, 0.5)
    assert [c.what for c in ch] == [("healed", "warning_off")]
    # Too few frames in the window: no test result at all.
    tick(0, 0, 1.0)  # silence drains the window
    mgr.clear(U0401)
    for _ in range(50):
        tick(0, 1, 0.02)  # one frame, rejected, every other sample: 25 frames a window
        tick(0, 0, 0.02)
    assert mgr.record(U0401).status == 0x50
    # A counter going backwards (decoder restarted) is a new baseline, not a negative count.
    tick(0, 0, 1.0)
    acc = rej = 0
    tick(2, 0, 0.9)  # 90 clean frames since the reset: enough for a PASSED
    assert mgr.record(U0401).status == 0x00
    assert mgr.frame_stats(t, "x", None) == []  # junk input: ignored


# -- clearing and queries ----------------------------------------------------------------------
def test_clear_by_group_and_queries():
    mgr = DtcManager()
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(TO_FAIL, "map_sensor")
    drv.run(TO_PASS, "air_leak")  # long enough for P0106 to heal
    mgr.communication_lost(100.0)
    assert mgr.count_by_status_mask(Status.CONFIRMED_DTC) == 3
    assert {r.code for r in mgr.by_status_mask(Status.CONFIRMED_DTC)} == {"P0106", "P2279", "U0100"}
    assert {r.code for r in mgr.by_status_mask(Status.TEST_FAILED)} == {"P2279", "U0100"}
    assert mgr.count_by_status_mask(0) == 0
    assert mgr.supported() == tuple(d.dtc for d in DEFAULT_TABLE)
    assert mgr.status_availability_mask == 0xFF
    assert mgr.record(0x123456) is None and mgr.record("junk") is None

    assert [c.code for c in mgr.clear(MAP)] == ["P0106"]  # exact DTC
    assert mgr.record(MAP).status == 0x50 and mgr.record("P2279").confirmed
    # Emissions group: the P codes (P0106 is already fresh: no change to report for it).
    assert [c.code for c in mgr.clear(GROUP_EMISSIONS)] == ["P0336", "P0111", "P026C", "P2279"]
    assert mgr.record(U0100).confirmed
    with pytest.raises(ValueError, match="not supported"):
        mgr.clear(0x123456)
    for junk in (b"\xff\xff\xff", None, -1, "P9999", 1.5):
        with pytest.raises(ValueError):
            mgr.clear(junk)
    assert mgr.record(b"\x01\x06\x00") is None and mgr.record([1]) is None
    assert [c.code for c in mgr.clear("U0100")] == ["U0100"]
    assert mgr.count_by_status_mask(0xAF) == 0
    assert mgr.count_by_status_mask(Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR) == 7  # all fresh
    mgr.clear()
    assert mgr.clear() == []  # nothing left to clear: no changes to report


# -- persistence and threads -------------------------------------------------------------------
def test_memory_survives_a_restart(tmp_path: Path):
    path = tmp_path / "state" / "dtc.sqlite3"
    store = DtcStore(path)
    mgr = DtcManager(store)
    mgr.start_operation_cycle()
    drv = Driver(mgr)
    drv.run(TO_FAIL + 3, "injector")
    drv.run(TO_PASS)
    mgr.set_setting("threshold.combined", 0.42)
    before = mgr.records()
    cycle = mgr.operation_cycle
    store.close()

    store = DtcStore(path)
    again = DtcManager(store)
    assert again.records() == before
    assert again.operation_cycle == cycle and again.cycle_open
    assert again.get_setting("threshold.combined") == 0.42
    r = again.record("P026C")
    assert r.confirmed and not r.test_failed and r.snapshot["sample"] == 0
    again.start_operation_cycle()  # closes the cycle that ran before the restart
    r = again.record("P026C")
    assert r.status == 0x6C and again.operation_cycle == cycle + 1  # it failed: still pending
    again.start_operation_cycle()  # nothing tested in that one: no aging, still pending
    assert again.record("P026C").status == 0x6C and again.record("P026C").aging == 0
    store.close()


def test_nothing_written_when_nothing_changes(tmp_path: Path):
    store = DtcStore(tmp_path / "dtc.sqlite3")
    mgr = DtcManager(store)
    mgr.start_operation_cycle()
    calls = []
    orig = store.save

    def counting_save(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    store.save = counting_save  # count transactions on the real store
    Driver(mgr).run(500)
    assert len(calls) == 2  # U0100 tested at sample 0; fault DTCs tested-passed at sample 18
    store.close()


def test_store_failure_does_not_stop_diagnosis(tmp_path: Path):
    store = DtcStore(tmp_path / "dtc.sqlite3")
    mgr = DtcManager(store)
    mgr.start_operation_cycle()
    store.close()  # the file goes away under the manager
    ch = Driver(mgr).run(TO_FAIL, "map_sensor")
    assert any("confirmed" in c.what for c in ch)
    assert mgr.persist_errors > 0 and "save failed" in mgr.last_persist_error
    assert not mgr.flush()


def test_thread_safety_smoke(tmp_path: Path):
    store = DtcStore(tmp_path / "dtc.sqlite3")
    mgr = DtcManager(store)
    mgr.start_operation_cycle()
    errors: list[BaseException] = []
    stop = threading.Event()

    def diagnose():
        try:
            drv = Driver(mgr)
            for k in range(60):
                drv.run(25, FAULTS[k % len(FAULTS)])
                drv.run(10)
                if k % 20 == 19:
                    mgr.start_operation_cycle()
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)
        finally:
            stop.set()

    def uds():
        try:
            while not stop.is_set():
                for r in mgr.by_status_mask(0xFF):
                    check_invariants(r.status)
                mgr.count_by_status_mask(Status.CONFIRMED_DTC)
                mgr.clear(GROUP_EMISSIONS)
                mgr.set_setting("k", 1)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=diagnose), threading.Thread(target=uds)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    assert not errors, errors
    assert mgr.persist_errors == 0
    store.close()
    store = DtcStore(tmp_path / "dtc.sqlite3")
    assert store.integrity_check() == "ok"
    assert DtcManager(store).records() == mgr.records()
    store.close()


# -- random operation sequences ----------------------------------------------------------------
OPS = st.one_of(
    st.tuples(
        st.just("samples"),
        st.integers(1, 60),
        st.sampled_from((*FAULTS, NO_FAULT, NO_FAULT, "bogus")),
        st.booleans(),
    ),
    st.tuples(st.sampled_from(("cycle", "end", "lost", "restored", "restart"))),
    st.tuples(st.just("clear"), st.sampled_from((GROUP_ALL, GROUP_EMISSIONS, MAP, U0401))),
    st.tuples(st.just("frames"), st.integers(0, 3), st.integers(0, 2), st.integers(1, 60)),
)
PERSISTED = ("status", "occurrence", "aging", "failed_cycles", "snapshot")


@settings(max_examples=40, deadline=None)
@given(st.lists(OPS, min_size=1, max_size=30))
def test_random_operations_keep_invariants_and_the_store_in_step(tmp_path_factory, ops):
    path = tmp_path_factory.mktemp("dtc") / "dtc.sqlite3"
    store = DtcStore(path, synchronous="NORMAL")  # logic under test, not fsync: keep it quick
    mgr = DtcManager(store)
    drv = Driver(mgr)
    acc = rej = 0
    for op in ops:
        t = drv.i * SAMPLE_TIME_S
        if op[0] == "samples":
            _, n, fault, warm = op
            changes = drv.run(n, fault, warming_up=warm and fault != "bogus")
        elif op[0] == "cycle":
            changes = mgr.start_operation_cycle(t)
        elif op[0] == "end":
            changes = mgr.end_operation_cycle(t)
        elif op[0] == "lost":
            changes = mgr.communication_lost(t)
        elif op[0] == "restored":
            changes = mgr.communication_restored(t)
        elif op[0] == "clear":
            changes = mgr.clear(op[1], t)
        elif op[0] == "frames":
            changes = []
            for _ in range(op[3]):
                acc, rej = acc + op[1], rej + op[2]
                changes += mgr.frame_stats(drv.i * SAMPLE_TIME_S, acc, rej)
                drv.i += 1
        else:  # restart: what was saved is what comes back
            before = mgr.records()
            store.close()
            store = DtcStore(path, synchronous="NORMAL")
            mgr = DtcManager(store)
            drv.mgr = mgr
            for a, b in zip(before, mgr.records(), strict=True):
                assert [getattr(a, f) for f in PERSISTED] == [getattr(b, f) for f in PERSISTED]
            changes = []
        for c in changes:
            assert c.old_status != c.new_status or c.what == ("cleared",)
            check_invariants(c.new_status)
        saved = store.load_dtcs()
        for r in mgr.records():
            check_invariants(r.status)
            assert -128 <= r.fdc <= 127 and 0 <= r.occurrence <= 255
            assert (r.snapshot is None) == (r.occurrence == 0)
            if r.dtc in saved:  # never-changed DTCs have no row yet
                s = saved[r.dtc]
                assert [getattr(s, f) for f in PERSISTED] == [getattr(r, f) for f in PERSISTED]
            else:
                assert r.status == 0x50 and r.occurrence == 0
    assert mgr.persist_errors == 0
    store.close()
