"""The batch path (FrameDecoder.decode_arrays): same samples, counters and state as feed()."""

from __future__ import annotations

import random

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diagd.can.arrays import SampleArrays
from diagd.can.checks import (
    DROP_REASONS,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    OUTCOMES,
)
from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID
from diagd.can.decoder import FrameDecoder
from tests.can.test_decoder import (
    PROF,
    actuation,
    airpath,
    check_invariant,
    feed_all,
    good_stream,
)


def _arrays(msgs):
    ids = np.array([m.arbitration_id for m in msgs], dtype=np.int64)
    data = np.zeros((len(msgs), 8), dtype=np.uint8)
    lengths = np.zeros(len(msgs), dtype=np.int64)
    flags = np.zeros(len(msgs), dtype=np.int64)
    for i, m in enumerate(msgs):
        d = bytes(m.data)[:8]
        data[i, : len(d)] = list(d)
        lengths[i] = len(m.data)
        flags[i] = (
            FLAG_EXTENDED * m.is_extended_id
            + FLAG_REMOTE * m.is_remote_frame
            + FLAG_ERROR * m.is_error_frame
            + FLAG_FD * m.is_fd
        )
    ts = np.array([m.timestamp for m in msgs], dtype=np.float64)
    return ids, data, ts, lengths, flags


def messy_stream(n, seed):
    """Good frames with every kind of damage sprinkled in (all with dlc == len(data))."""
    rng = random.Random(seed)
    out = []
    for m in good_stream(n, rng=rng):
        r = rng.random()
        if r < 0.04:
            continue  # lost frame -> unpaired / counter jump
        if r < 0.07:
            m.data = bytearray(m.data)
            m.data[rng.randrange(8)] ^= 1 << rng.randrange(8)  # CRC
        elif r < 0.09:
            m = can.Message(
                arbitration_id=m.arbitration_id,
                data=bytes(m.data)[: rng.randrange(8)],
                timestamp=m.timestamp,
                is_extended_id=False,
            )
        elif r < 0.10:
            m = can.Message(
                arbitration_id=m.arbitration_id,
                timestamp=m.timestamp,
                is_extended_id=False,
                is_remote_frame=True,
            )
        elif r < 0.11:
            m = airpath((m.data[1] & 15), m.timestamp, speed_rpm=9999.0)  # range
        elif r < 0.13:
            out.append(
                can.Message(arbitration_id=0x6F1, data=bytes(8), timestamp=m.timestamp)
            )  # ignored
        elif r < 0.14:
            out.append(m)  # duplicate frame
        elif r < 0.15:
            out.append(can.Message(is_error_frame=True, timestamp=m.timestamp))
        out.append(m)
    return out


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_batch_equals_frame_by_frame(seed):
    msgs = messy_stream(400, seed)
    one = FrameDecoder()
    samples = feed_all(one, msgs)
    batch = FrameDecoder()
    ids, data, ts, lengths, flags = _arrays(msgs)
    arrays, st_ = batch.decode_arrays(ids, data, ts, lengths=lengths, flags=flags)
    assert arrays.to_samples() == samples
    assert st_ == one.stats
    assert sum(st_.rejected_by_reason[r] for r in DROP_REASONS) > 10  # the test bites
    assert batch.last_rejection == one.last_rejection
    assert batch.last_counter_jump == one.last_counter_jump
    check_invariant(st_)


@pytest.mark.parametrize("seed", [5, 6])
def test_batches_chain_like_one_stream(seed):
    msgs = messy_stream(300, seed)
    one = FrameDecoder()
    samples = feed_all(one, msgs)
    ids, data, ts, lengths, flags = _arrays(msgs)
    chained = FrameDecoder()
    rng = random.Random(seed)
    cuts = sorted({0, len(msgs), *(rng.randrange(len(msgs)) for _ in range(12))})
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        s, _ = chained.decode_arrays(
            ids[a:b], data[a:b], ts[a:b], lengths=lengths[a:b], flags=flags[a:b]
        )
        parts.append(s)
        # mixing in single frames keeps the same state machine
    joined = SampleArrays.concatenate(parts)
    assert joined.to_samples() == samples
    assert chained.stats == one.stats
    assert chained.last_counter_jump == one.last_counter_jump
    whole, _ = FrameDecoder().decode_arrays(ids, data, ts, lengths=lengths, flags=flags)
    assert np.array_equal(whole.counter_jump, joined.counter_jump)
    assert np.array_equal(whole.frame_index, joined.frame_index)


def test_batch_then_feed_share_state():
    msgs = good_stream(5)
    dec = FrameDecoder()
    ids, data, ts, lengths, flags = _arrays(msgs[:5])  # ends with a pending AirPath
    s, st_ = dec.decode_arrays(ids, data, ts, lengths=lengths, flags=flags)
    assert len(s) == 2 and st_.pending == 1
    out = feed_all(dec, msgs[5:])
    assert len(out) == 3 and out[0].counter == 2
    assert dec.stats.rejected == 0


def test_batch_counter_jump_flags_and_frame_index():
    msgs = good_stream(3) + good_stream(3, t0=0.2, c0=9)
    arr, st_ = FrameDecoder().decode_arrays(*_arrays(msgs)[:3])
    assert arr.counter_jump.tolist() == [False, False, False, True, False, False]
    assert arr.frame_index.tolist() == [1, 3, 5, 7, 9, 11]
    assert st_.rejected_by_reason["counter_jump"] == 1


def test_batch_empty_and_bad_shapes():
    arr, st_ = FrameDecoder().decode_arrays([], np.zeros((0, 8), np.uint8), [])
    assert len(arr) == 0 and st_.frames == 0
    with pytest.raises(ValueError):
        FrameDecoder().decode_arrays([1, 2], np.zeros((2, 7), np.uint8), [0.0, 1.0])


@pytest.mark.parametrize("seed", [7, 8])
def test_batch_outcome_per_frame_agrees_with_counters(seed):
    msgs = messy_stream(300, seed) + [airpath(3, 99.0)]  # ends with a pending AirPath
    ids, data, ts, lengths, flags = _arrays(msgs)
    oc = np.empty(len(msgs), dtype=np.int8)
    dec = FrameDecoder()
    arr, st_ = dec.decode_arrays(ids, data, ts, lengths=lengths, flags=flags, outcome=oc)
    counts = {name: int(np.count_nonzero(oc == k)) for k, name in enumerate(OUTCOMES)}
    assert counts["sample"] == st_.accepted == 2 * len(arr)
    assert counts["ignored"] == st_.ignored
    assert counts["pending"] == st_.pending == 1 and oc[-1] == OUTCOMES.index("pending")
    for r in DROP_REASONS:
        assert counts[r] == st_.rejected_by_reason[r], r
    # each sample's last frame is marked as part of a sample
    assert (oc[arr.frame_index] == 0).all()
    # the frame-by-frame decoder rejects exactly the frames marked with a check reason
    one = FrameDecoder()
    for m, code in zip(msgs, oc.tolist(), strict=True):
        before = one.stats.rejected_by_reason
        one.feed(m)
        after = one.stats.rejected_by_reason
        reason = OUTCOMES[code]
        if reason in ("kind", "length", "crc", "range"):
            assert after[reason] == before[reason] + 1


_frame_st = st.one_of(
    # valid ECM frames with any counter and values, sometimes implausible
    st.tuples(
        st.sampled_from([AIRPATH_ID, ACTUATION_ID]),
        st.integers(0, 15),
        st.binary(min_size=8, max_size=8),
        st.just("protect"),
    ),
    # anything at all
    st.tuples(
        st.sampled_from([AIRPATH_ID, ACTUATION_ID, 0x6F1, 0x7E9]),
        st.integers(0, 15),
        st.binary(max_size=10),
        st.sampled_from(["raw", "remote", "fd", "ext", "error"]),
    ),
    # the frame before sent again (a duplicate when soon enough and nothing valid between)
    st.tuples(st.just(0), st.just(0), st.just(b""), st.just("again")),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frames=st.lists(st.tuples(_frame_st, st.floats(-0.01, 0.2)), max_size=60),
    cut=st.integers(0, 60),
)
def test_batch_equals_feed_on_random_frame_sequences(frames, cut):
    msgs, t = [], 0.0
    for (fid, counter, payload, how), dt in frames:
        t += dt
        kw = {"arbitration_id": fid, "timestamp": t, "is_extended_id": False, "check": False}
        if how == "again":
            if msgs:
                m = msgs[-1]
                msgs.append(can.Message(**{**kw, "arbitration_id": m.arbitration_id,
                                           "is_extended_id": m.is_extended_id,
                                           "is_remote_frame": m.is_remote_frame,
                                           "is_error_frame": m.is_error_frame,
                                           "is_fd": m.is_fd, "data": bytes(m.data)}))  # fmt: skip
        elif how == "protect":
            msgs.append(can.Message(data=PROF[fid].protect(payload, counter), **kw))
        elif how == "raw":
            msgs.append(can.Message(data=payload, **kw))
        elif how == "remote":
            msgs.append(can.Message(is_remote_frame=True, **kw))
        elif how == "fd":
            msgs.append(can.Message(is_fd=True, data=payload, **kw))
        elif how == "ext":
            kw["is_extended_id"] = True
            msgs.append(can.Message(data=payload, **kw))
        else:
            msgs.append(can.Message(is_error_frame=True, data=payload, **kw))
    one = FrameDecoder()
    want = feed_all(one, msgs)
    ids, data, ts, lengths, flags = _arrays(msgs)
    two = FrameDecoder()
    k = min(cut, len(msgs))
    a, _ = two.decode_arrays(ids[:k], data[:k], ts[:k], lengths=lengths[:k], flags=flags[:k])
    b, st_ = two.decode_arrays(ids[k:], data[k:], ts[k:], lengths=lengths[k:], flags=flags[k:])
    assert a.to_samples() + b.to_samples() == want
    assert st_ == one.stats
    assert two.last_rejection == one.last_rejection
    assert two.last_counter_jump == one.last_counter_jump
    assert (two.state.last_airpath, two.state.last_actuation) == (
        one.state.last_airpath,
        one.state.last_actuation,
    )
    check_invariant(st_)


@pytest.mark.parametrize("cut", range(9))
def test_a_repeated_sample_is_dropped_as_duplicate_in_both_paths(cut):
    """A sample sent twice (both frames, 10 ms later) is dropped and counted, at any batch cut;
    the same counter with other values (a second ECU) or 40 ms later is no duplicate."""
    msgs = [airpath(3, 0.0), actuation(3, 0.0003), airpath(3, 0.01), actuation(3, 0.0103),
            airpath(4, 0.02), actuation(4, 0.0203),
            airpath(4, 0.025, speed_rpm=3100.0), actuation(4, 0.0253),  # other values
            airpath(4, 0.065, speed_rpm=3100.0)]  # fmt: skip
    one = FrameDecoder()
    want = feed_all(one, msgs)
    assert [s.counter for s in want] == [3, 4, 4]  # the 2nd ECU's sample is one
    by = one.stats.rejected_by_reason
    assert by["duplicate"] == 2 and by["unpaired"] == 0 and one.stats.pending == 1, by
    ids, data, ts, lengths, flags = _arrays(msgs)
    two = FrameDecoder()
    oc = np.empty(len(msgs), dtype=np.int8)
    a, _ = two.decode_arrays(ids[:cut], data[:cut], ts[:cut], lengths=lengths[:cut],
                             flags=flags[:cut], outcome=oc[:cut])  # fmt: skip
    b, st_ = two.decode_arrays(ids[cut:], data[cut:], ts[cut:], lengths=lengths[cut:],
                               flags=flags[cut:], outcome=oc[cut:])  # fmt: skip
    assert a.to_samples() + b.to_samples() == want
    assert st_ == one.stats and two.last_rejection == one.last_rejection
    assert [OUTCOMES[k] for k in oc[2:4]] == ["duplicate", "duplicate"]
