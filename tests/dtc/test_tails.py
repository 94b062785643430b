"""A fault's tail: what is detected while the engine settles after a fault counts for that fault.

After an air leak ends, engine speed takes seconds to recover while manifold pressure is back
at once: a speed-only residual, the injector fault's signature. Without the tail rule every
air-leak run also confirmed P026C (injector) with the shipped model.
"""

from __future__ import annotations

import dataclasses

import pytest

from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.dtc.status import Status
from diagd.schema import NO_FAULT, Verdict
from virtual_ecu.scenario import FaultSpec, load_scenario
from virtual_ecu.simulate import simulate

DT = 0.02


def _feed(
    m: DtcManager, spans: list[tuple[str, float]], stamp_s: float = DT, sample_s: float = DT
) -> None:
    """A sample every ``sample_s`` of engine time, stamped every ``stamp_s`` (less: a replay
    faster than real time): each span is (isolated fault or NO_FAULT, seconds of engine time)."""
    k = 0
    for fault, seconds in spans:
        for _ in range(round(seconds / sample_s)):
            detected = fault != NO_FAULT
            conf = 0.9 if detected else 0.0
            m.update(Verdict(k, k * stamp_s, (0.0, 0.0, 0.0), 0.0, detected, fault, conf))
            k += 1


def _confirmed(m: DtcManager) -> set[str]:
    return {r.code for r in m.records() if r.status & Status.CONFIRMED_DTC}


def test_a_fault_isolated_as_another_right_after_a_fault_counts_for_the_first():
    m = DtcManager()
    _feed(m, [(NO_FAULT, 1.0), ("air_leak", 5.0), ("injector", 3.0), (NO_FAULT, 2.0)])
    assert _confirmed(m) == {"P2279"}
    assert m.tail_results == 150
    plain = DtcManager(tail_s=0)
    _feed(plain, [(NO_FAULT, 1.0), ("air_leak", 5.0), ("injector", 3.0), (NO_FAULT, 2.0)])
    assert _confirmed(plain) == {"P2279", "P026C"} and plain.tail_results == 0


def test_the_tail_ends_and_a_moment_at_an_onset_takes_nothing_over():
    # the injector goes on past the tail window: from there on it is its own
    m = DtcManager(tail_s=2.0)
    _feed(m, [(NO_FAULT, 1.0), ("air_leak", 5.0), ("injector", 6.0)])
    assert _confirmed(m) == {"P2279", "P026C"}
    assert m.tail_results == 100
    # a fault isolated for a moment at another's onset is not established: no tail
    m = DtcManager()
    _feed(m, [(NO_FAULT, 1.0), ("speed_sensor", 0.3), ("mat_sensor", 5.0)])
    assert _confirmed(m) == {"P0111"} and m.tail_results == 0
    # a new fault after the engine settled (a second without a detection) is its own, even
    # within tail_s of the last one (the paper scenario: its faults 6 s apart)
    for quiet_s in (1.5, 5.0):
        m = DtcManager()
        _feed(m, [(NO_FAULT, 1.0), ("injector", 5.0), (NO_FAULT, quiet_s), ("air_leak", 5.0)])
        assert _confirmed(m) == {"P2279", "P026C"} and m.tail_results == 0
        assert m.record("P026C").occurrence == 1
    # short gaps in a tail do not end it
    m = DtcManager()
    _feed(m, [("air_leak", 5.0), ("injector", 1.0), (NO_FAULT, 0.1), ("injector", 1.0)])
    assert _confirmed(m) == {"P2279"} and m.tail_results == 100


def test_unisolated_detections_do_not_carry_a_tail_into_the_next_fault():
    """The paper log: between the injector's tail and the air leak's onset the residual stays
    above its threshold, unisolated; the leak is its own fault, P026C fails once."""
    m = DtcManager()
    k = 0
    for fault, detected, seconds in (
        (NO_FAULT, False, 1.0), ("injector", True, 5.0), (NO_FAULT, True, 1.5),
        ("air_leak", True, 5.0),
    ):  # fmt: skip
        for _ in range(round(seconds / DT)):
            m.update(Verdict(k, k * DT, (0.0, 0.0, 0.0), 0.0, detected, fault, 0.9))
            k += 1
    assert _confirmed(m) == {"P2279", "P026C"} and m.tail_results == 0
    assert m.record("P026C").occurrence == 1


def test_the_tail_is_engine_time_in_a_replay_faster_than_real_time():
    """At 20x (verdicts stamped 1 ms apart) the windows are the engine's seconds, counted in
    samples, as at real time: the paper scenario's faults 6 s apart stay apart."""
    spans = [(NO_FAULT, 1.0), ("injector", 5.0), (NO_FAULT, 3.0), ("air_leak", 5.0),
             ("injector", 2.0), (NO_FAULT, 2.0)]  # fmt: skip
    for stamp_s, sample_s in ((DT, DT), (DT / 20, DT), (0.1, 0.1), (0.005, 0.1)):
        m = DtcManager(sample_time_s=sample_s)  # (0.1: a vehicle sampled every 100 ms)
        _feed(m, spans, stamp_s, sample_s)
        assert _confirmed(m) == {"P026C", "P2279"}, (stamp_s, sample_s)
        assert m.record("P026C").occurrence == 1 and m.tail_results > 0
    # windows counted in the stamps of a 20x replay (as a manager told 1 ms samples counts
    # them) cover 20 times the engine's time: the faults run together
    m = DtcManager(sample_time_s=DT / 20)
    _feed(m, spans, DT / 20)
    assert (_confirmed(m), m.record("P026C").occurrence) != ({"P026C", "P2279"}, 1)
    with pytest.raises(ValueError, match="sample_time_s"):
        DtcManager(sample_time_s=0)


def test_a_cleared_fault_has_no_tail():
    m = DtcManager()
    _feed(m, [(NO_FAULT, 1.0), ("air_leak", 5.0)])
    m.clear()  # a tester clears the memory while the leak goes away
    k0 = 300
    for k in range(150):  # 3 s more isolated as the injector: its own now
        m.update(Verdict(k0 + k, (k0 + k) * DT, (0.0, 0.0, 0.0), 0.0, True, "injector", 0.9))
    assert _confirmed(m) == {"P026C"} and m.tail_results == 0


def test_tail_s_is_checked():
    for bad in (-1.0, float("nan"), "4"):
        with pytest.raises(ValueError, match="tail_s"):
            DtcManager(tail_s=bad)


@pytest.mark.parametrize("seed", [5000, 5001])
def test_an_air_leak_alone_confirms_the_air_leak_only(seed):
    """The shipped model on the simulated engine: the speed recovering after the leak is
    isolated as the injector fault, and the tail rule keeps P026C out."""
    sc = dataclasses.replace(
        load_scenario("healthy"),
        seed=seed,
        samples=3000,
        faults=(FaultSpec("air_leak", 1000, 1300, 0.10 + 0.05 * (seed % 3)),),
    )
    r = simulate(sc)
    v = Diagnoser.from_file(None).run(r)
    after = v.detected[1300:1500] & (v.fault[1300:1500] == "injector")
    assert after.any()  # the tail is there, isolated as the injector
    for tail_s, want in ((4.0, {"P2279"}), (0.0, {"P2279", "P026C"})):
        m = DtcManager(tail_s=tail_s)
        for k in range(len(r)):
            m.update(v.verdict(k))
        assert _confirmed(m) == want, tail_s
