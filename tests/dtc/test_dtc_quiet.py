"""The DTC manager's quiet fast path changes nothing: same records as the full path, always."""

from __future__ import annotations

from hypothesis import example, given, settings
from hypothesis import strategies as st

from diagd.dtc.manager import DtcManager
from diagd.schema import FAULTS, NO_FAULT, Verdict

op = st.one_of(
    st.tuples(st.just("ok"), st.integers(1, 120)),
    st.tuples(st.just("fault"), st.sampled_from(FAULTS), st.integers(1, 40)),
    st.tuples(st.just("unisolated"), st.integers(1, 10)),
    st.tuples(st.just("warm"), st.integers(1, 10)),
    st.tuples(st.sampled_from(["cycle", "clear", "lost", "restored"])),
    st.tuples(st.just("frames"), st.integers(0, 400)),  # a tick's U0401 test: rejected frames
)


def _verdict(k, detected=False, fault=NO_FAULT, warm=False):
    return Verdict(k, k * 0.02, (0.0, 0.0, 0.0), 0.0, detected, fault, 0.9 if detected else 0.0,
                   warming_up=warm)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(st.lists(op, min_size=1, max_size=25))
# found by hypothesis (2026-12-25): the quiet path skipped the unisolated detections that keep
# the MAP fault's tail going, so the next speed detection set P0336 instead of counting for P0106
@example(
    [("fault", "map_sensor", 11), ("fault", "map_sensor", 40), ("ok", 40), ("unisolated", 10),
     ("fault", "speed_sensor", 1)]
)  # fmt: skip
def test_quiet_fast_path_equals_full_path(ops):
    fast, full = DtcManager(), DtcManager()
    full._compute_quiet = lambda: False  # never quiet: every sample takes the full path
    k = 0
    frames = [0, 0]  # the decoder's cumulative accepted, rejected
    for m in (fast, full):
        m.start_operation_cycle(0.0)
    for o in ops:
        for m in (fast, full):
            kk = k
            if o[0] == "ok":
                for _ in range(o[1]):
                    m.update(_verdict(kk))
                    kk += 1
            elif o[0] == "fault":
                for _ in range(o[2]):
                    m.update(_verdict(kk, True, o[1]))
                    kk += 1
            elif o[0] == "unisolated":
                for _ in range(o[1]):
                    m.update(_verdict(kk, True, NO_FAULT))
                    kk += 1
            elif o[0] == "warm":
                for _ in range(o[1]):
                    m.update(_verdict(kk, warm=True))
                    kk += 1
            elif o[0] == "cycle":
                m.start_operation_cycle(kk * 0.02)
            elif o[0] == "clear":
                m.clear()
            elif o[0] == "frames":
                if m is fast:
                    frames[0] += 1000
                    frames[1] += o[1]
                m.frame_stats(kk * 0.02, *frames)
            elif o[0] == "lost":
                m.communication_lost(kk * 0.02)
            else:
                m.communication_restored(kk * 0.02)
        k = kk
        assert fast.records() == full.records()


def test_a_passed_frame_test_keeps_the_memory_quiet():
    """Batch replay ticks once a second; a U0401 result that changes nothing must leave the next
    sample on the quiet path (it sent each tick's next sample through the full one)."""
    m = DtcManager()
    m.start_operation_cycle(0.0)
    for k in range(200):
        m.update(_verdict(k))
    assert m.quiet
    for s in range(1, 4):
        m.frame_stats(4.0 + s, 1000 * s, 0)  # U0401 passed
        assert m.quiet
    m.frame_stats(8.0, 4000, 3000)  # most frames rejected: U0401 fails, the faults stay quiet
    assert m.quiet
    m.communication_lost(9.0)  # U0100 failed: the next sample passes it again, so not quiet
    assert not m.quiet
