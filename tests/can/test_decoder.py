"""FrameDecoder, frame by frame: checks, pairing, counters and fast decoding, on real frames.

The batch path is in test_batch_decode.py."""

from __future__ import annotations

import random

import can
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diagd.can.checks import DEFAULT_LIMITS, DROP_REASONS
from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from diagd.can.decoder import FrameDecoder
from diagd.can.e2e import crc8_autosar, profile2_crc, profile2_crc_array
from diagd.schema import Sample

DB = load_database()
PROF = e2e_profiles(DB)

TYPICAL = dict(map_kpa=55.0, mat_degc=30.0, speed_rpm=3000.0, throttle_deg=20.0, fuel_gps=0.8)


def airpath(counter, t, map_kpa=55.0, mat_degc=30.0, speed_rpm=3000.0, **kw) -> can.Message:
    payload = DB.encode_message(
        "ECM_AirPath",
        {
            "CRC": 0,
            "AliveCounter": 0,
            "ManifoldPressure": map_kpa,
            "ManifoldTemperature": mat_degc,
            "EngineSpeed": speed_rpm,
        },
        strict=kw.pop("strict", True),
    )
    data = PROF[AIRPATH_ID].protect(payload, counter)
    return can.Message(
        arbitration_id=AIRPATH_ID, data=data, timestamp=t, is_extended_id=False, **kw
    )


def actuation(counter, t, throttle_deg=20.0, fuel_gps=0.8, **kw) -> can.Message:
    payload = DB.encode_message(
        "ECM_Actuation",
        {"CRC": 0, "AliveCounter": 0, "ThrottleAngle": throttle_deg, "FuelMassFlow": fuel_gps},
        strict=kw.pop("strict", True),
    )
    data = PROF[ACTUATION_ID].protect(payload, counter)
    return can.Message(
        arbitration_id=ACTUATION_ID, data=data, timestamp=t, is_extended_id=False, **kw
    )


def good_stream(n, t0=0.0, c0=0, rng=None) -> list[can.Message]:
    rng = rng or random.Random(1)
    out = []
    for i in range(n):
        c, t = (c0 + i) & 0x0F, t0 + 0.02 * i
        out.append(
            airpath(
                c,
                t,
                map_kpa=round(rng.uniform(20, 100), 2),
                mat_degc=round(rng.uniform(0, 60), 2),
                speed_rpm=round(rng.uniform(800, 6000) * 4) / 4,
            )
        )
        out.append(
            actuation(
                c,
                t + 0.0005,
                throttle_deg=round(rng.uniform(5, 80), 2),
                fuel_gps=round(rng.uniform(0.1, 3), 4),
            )
        )
    return out


def feed_all(dec, msgs):
    return [s for s in (dec.feed(m) for m in msgs) if s is not None]


def check_invariant(stats):
    assert stats.frames == stats.accepted + stats.ignored + stats.rejected + stats.pending


# ----------------------------------------------------------------------------- CRC and layout


def test_crc_table_matches_cantools_over_random_payloads():
    rng = random.Random(7)
    rows = []
    for _ in range(3000):
        payload = bytes(rng.randrange(256) for _ in range(8))
        data_id = rng.randrange(256)
        want = compute_profile2_crc(payload, data_id)
        assert profile2_crc(payload, data_id) == want
        assert crc8_autosar(payload[1:] + bytes([data_id])) == want
        rows.append((payload, data_id, want))
    for data_id in (0x11, 0x12, 0x00, 0xFF):
        arr = np.frombuffer(b"".join(p for p, _, _ in rows), np.uint8).reshape(-1, 8)
        want = [compute_profile2_crc(bytes(r), data_id) for r in arr]
        assert profile2_crc_array(arr, data_id).tolist() == want


def test_struct_layout_matches_cantools_decode_on_random_payloads():
    rng = random.Random(3)
    dec = FrameDecoder(limits=dict.fromkeys(DEFAULT_LIMITS))  # DBC ranges only
    names = {"ECM_AirPath": AIRPATH_ID, "ECM_Actuation": ACTUATION_ID}
    for _ in range(2000):
        fid = rng.choice(list(names.values()))
        layout = dec.layouts[fid]
        payload = bytes(rng.randrange(256) for _ in range(8))
        want = DB.decode_message(fid, payload, decode_choices=False)
        got = layout.unpack(payload)
        for s, raw in zip(layout.signals, got, strict=True):
            assert raw * s.scale + s.offset == want[s.name]
        # the numpy view gives the same numbers
        row = np.frombuffer(payload, np.uint8).reshape(1, 8).view(layout.np_dtype).reshape(-1)[0]
        for s in layout.signals:
            assert float(row[s.field]) * s.scale + s.offset == want[s.name]


def test_sample_values_equal_cantools_decode():
    msgs = good_stream(50)
    samples = feed_all(FrameDecoder(), msgs)
    assert len(samples) == 50
    for s, ap, act in zip(samples, msgs[0::2], msgs[1::2], strict=True):
        a = DB.decode_message(AIRPATH_ID, ap.data)
        b = DB.decode_message(ACTUATION_ID, act.data)
        assert (s.map_kpa, s.mat_degc, s.speed_rpm) == (
            a["ManifoldPressure"],
            a["ManifoldTemperature"],
            a["EngineSpeed"],
        )
        assert (s.throttle_deg, s.fuel_gps) == (b["ThrottleAngle"], b["FuelMassFlow"])
        assert s.counter == a["AliveCounter"] == b["AliveCounter"]
        assert s.time_s == act.timestamp


# ----------------------------------------------------------------------------- good path


def test_good_stream_pairs_into_samples():
    dec = FrameDecoder()
    samples = feed_all(dec, good_stream(40))
    st_ = dec.stats
    assert len(samples) == 40 == st_.samples
    assert st_.accepted == 80 and st_.rejected == 0 and st_.ignored == 0
    assert [s.counter for s in samples] == [i & 15 for i in range(40)]
    assert isinstance(samples[0], Sample)
    assert dec.last_rejection is None
    check_invariant(st_)


def test_own_diag_and_uds_frames_are_ignored_not_rejected():
    dec = FrameDecoder()
    msgs = good_stream(3)
    noise = [
        can.Message(arbitration_id=fid, data=bytes(8), timestamp=0.001, is_extended_id=False)
        for fid in (0x6F0, 0x6F1, 0x6F2, 0x7DF, 0x7E1, 0x7E9, 0x123)
    ]
    # extended 0x100 is a different identifier from standard 0x100
    noise.append(can.Message(arbitration_id=AIRPATH_ID, data=msgs[0].data, is_extended_id=True))
    mixed = msgs[:1] + noise + msgs[1:]
    samples = feed_all(dec, mixed)
    assert len(samples) == 3
    assert dec.stats.ignored == len(noise) and dec.stats.rejected == 0
    check_invariant(dec.stats)


# ----------------------------------------------------------------------------- bad frames


def _one_bad(msg, reason, *, before=(), after=()):
    dec = FrameDecoder()
    assert dec.feed(msg) is None or reason == "counter_jump"
    got = dec.stats.rejected_by_reason
    assert got[reason] == 1, got
    assert sum(got[r] for r in DROP_REASONS) == 1
    assert dec.last_rejection.reason == reason
    assert dec.last_rejection.frame_id == msg.arbitration_id
    assert f"0x{msg.arbitration_id:03X}" in str(dec.last_rejection)
    check_invariant(dec.stats)
    return dec


def test_corrupted_crc_rejected():
    m = airpath(3, 1.0)
    data = bytearray(m.data)
    data[4] ^= 0x10
    m.data = data
    dec = _one_bad(m, "crc")
    assert "CRC" in dec.last_rejection.detail


def test_crc_of_other_frame_rejected():
    # an AirPath payload protected with Actuation's data ID
    m = airpath(3, 1.0)
    m.data = PROF[ACTUATION_ID].protect(bytes(m.data), 3)
    _one_bad(m, "crc")


@pytest.mark.parametrize("n", [0, 1, 7, 9, 12])
def test_wrong_length_rejected(n):
    m = airpath(1, 1.0)
    data = (bytes(m.data) + bytes(8))[:n]
    msg = can.Message(arbitration_id=AIRPATH_ID, data=data, is_extended_id=False, check=False)
    dec = _one_bad(msg, "length")
    assert str(n) in dec.last_rejection.detail


def test_dlc_disagreeing_with_data_rejected():
    m = airpath(1, 1.0)
    m.dlc = 6
    _one_bad(m, "length")


@pytest.mark.parametrize(
    "kw, word",
    [
        ({"is_remote_frame": True}, "remote"),
        ({"is_fd": True}, "FD"),
        ({"is_error_frame": True}, "error"),
    ],
)
def test_remote_fd_error_frames_rejected_as_kind(kw, word):
    m = airpath(1, 1.0)
    msg = can.Message(
        arbitration_id=AIRPATH_ID,
        data=b"" if "is_remote_frame" in kw else m.data,
        is_extended_id=False,
        **kw,
    )
    dec = _one_bad(msg, "kind")
    assert word in dec.last_rejection.detail


@pytest.mark.parametrize(
    "make, field, value",
    [
        (airpath, "speed_rpm", 9500.0),  # inside the DBC range, above plausibility
        (airpath, "speed_rpm", 100.0),
        (airpath, "map_kpa", 5.0),
        (airpath, "map_kpa", 240.0),
        (airpath, "mat_degc", -45.0),
        (airpath, "mat_degc", 180.0),
        (actuation, "throttle_deg", 95.0),  # above DBC max: needs strict=False to encode
        (actuation, "fuel_gps", 6.55),  # raw 65500 still fits 16 bits
    ],
)
def test_out_of_range_values_rejected(make, field, value):
    msg = make(2, 1.0, **{field: value}, strict=False)
    dec = _one_bad(msg, "range")
    assert dec.last_rejection.detail.split(".")[1].split(" ")[0] in {
        "EngineSpeed",
        "ManifoldPressure",
        "ManifoldTemperature",
        "ThrottleAngle",
        "FuelMassFlow",
    }


def test_raw_values_beyond_the_dbc_range_rejected_even_without_limits():
    dec = FrameDecoder(limits=dict.fromkeys(DEFAULT_LIMITS))
    # raw 0xFFFF speed = 16383.75 rpm, above the DBC max of 10000
    data = bytearray(airpath(0, 0.0).data)
    data[6:8] = b"\xff\xff"
    msg = can.Message(
        arbitration_id=AIRPATH_ID, data=PROF[AIRPATH_ID].protect(data, 0), is_extended_id=False
    )
    assert dec.feed(msg) is None
    assert dec.stats.rejected_by_reason["range"] == 1
    assert "16383.8" in dec.last_rejection.detail or "16383.75" in dec.last_rejection.detail


def test_limits_are_configurable():
    msg = airpath(0, 0.0, speed_rpm=9500.0)
    dec = FrameDecoder(limits={"speed_rpm": (0.0, 10000.0)})
    dec.feed(msg)
    assert dec.stats.rejected == 0 and dec.stats.pending == 1
    with pytest.raises(ValueError, match="unknown plausibility"):
        FrameDecoder(limits={"rpm": (0, 1)})


def test_bad_frames_never_make_samples_and_do_not_break_pairing():
    msgs = good_stream(10)
    bad_crc = airpath(4, 0.07)
    bad_crc.data = bytearray(bad_crc.data)
    bad_crc.data[0] ^= 0xFF
    # bad frames between the two frames of sample 3 are skipped without dropping it
    mixed = msgs[:7] + [bad_crc] + msgs[7:]
    dec = FrameDecoder()
    samples = feed_all(dec, mixed)
    assert len(samples) == 10
    assert dec.stats.rejected_by_reason["crc"] == 1


# ----------------------------------------------------------------------------- pairing, counters


def test_lone_airpath_dropped_as_unpaired():
    msgs = good_stream(4)
    del msgs[3]  # Actuation of sample 1
    dec = FrameDecoder()
    samples = feed_all(dec, msgs)
    assert [s.counter for s in samples] == [0, 2, 3]
    assert dec.stats.rejected_by_reason["unpaired"] == 1
    assert dec.stats.rejected_by_reason["counter_jump"] == 0
    assert dec.last_rejection.reason == "unpaired" and dec.last_rejection.frame_id == AIRPATH_ID
    check_invariant(dec.stats)


def test_lone_actuation_dropped_as_unpaired():
    msgs = good_stream(4)
    del msgs[2]  # AirPath of sample 1
    dec = FrameDecoder()
    samples = feed_all(dec, msgs)
    assert [s.counter for s in samples] == [0, 2, 3]
    assert dec.stats.rejected_by_reason["unpaired"] == 1
    assert dec.stats.rejected_by_reason["counter_jump"] == 1  # AirPath counter 0 -> 2
    assert dec.last_counter_jump.reason == "counter_jump"
    assert "0 -> 2" in dec.last_counter_jump.detail
    check_invariant(dec.stats)


def test_pairing_never_joins_different_counters():
    dec = FrameDecoder()
    assert dec.feed(airpath(5, 0.0)) is None
    assert dec.feed(actuation(6, 0.001)) is None
    assert dec.stats.samples == 0
    assert dec.stats.rejected_by_reason["unpaired"] == 2
    check_invariant(dec.stats)


def test_pairing_needs_frames_close_in_time():
    dec = FrameDecoder(max_pair_gap_s=0.05)
    dec.feed(airpath(5, 0.0))
    assert dec.feed(actuation(5, 0.32)) is None  # same counter one wrap later
    assert dec.stats.rejected_by_reason["unpaired"] == 2


def test_counter_jump_counted_and_sample_still_used():
    msgs = good_stream(3) + good_stream(3, t0=0.2, c0=9)
    dec = FrameDecoder()
    samples = feed_all(dec, msgs)
    assert len(samples) == 6
    assert dec.stats.rejected_by_reason["counter_jump"] == 1
    assert dec.stats.rejected == 0
    assert "2 -> 9" in dec.last_counter_jump.detail
    repeat = FrameDecoder()
    feed_all(repeat, good_stream(2) + good_stream(1, t0=0.1, c0=1))  # counter 1 repeated
    assert repeat.stats.rejected_by_reason["counter_jump"] == 1
    assert "repeated" in repeat.last_counter_jump.detail


def test_counter_wraps_without_jump():
    dec = FrameDecoder()
    feed_all(dec, good_stream(40, c0=10))
    assert dec.stats.rejected_by_reason["counter_jump"] == 0


# ----------------------------------------------------------------------------- never raises


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fid=st.one_of(st.sampled_from([AIRPATH_ID, ACTUATION_ID, 0x6F0]), st.integers(0, 0x1FFFFFFF)),
    data=st.binary(max_size=64),
    dlc=st.one_of(st.none(), st.integers(-1, 70)),
    ext=st.booleans(),
    remote=st.booleans(),
    err=st.booleans(),
    fd=st.booleans(),
    ts=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none()),
)
def test_feed_never_raises_and_never_samples_garbage(fid, data, dlc, ext, remote, err, fd, ts):
    dec = FrameDecoder()
    msg = can.Message(
        arbitration_id=fid,
        data=data,
        dlc=dlc,
        is_extended_id=ext,
        is_remote_frame=remote,
        is_error_frame=err,
        is_fd=fd,
        timestamp=ts if ts is not None else 0.0,
        check=False,
    )
    if ts is None:
        msg.timestamp = None
    dec.feed(airpath(0, 0.0))
    out = dec.feed(msg)
    st_ = dec.stats
    assert st_.frames == 2
    check_invariant(st_)
    if out is not None:  # only a genuine Actuation completing the pending AirPath
        assert fid == ACTUATION_ID and not (ext or remote or err or fd)
        assert PROF[ACTUATION_ID].check(data)


def test_feed_survives_non_message_objects():
    dec = FrameDecoder()
    for junk in (None, 42, "frame", object()):
        assert dec.feed(junk) is None
    assert dec.stats.rejected_by_reason["decode"] == 4
    check_invariant(dec.stats)


def test_typical_values_pass_default_limits():
    for f, v in TYPICAL.items():
        lo, hi = DEFAULT_LIMITS[f]
        assert lo <= v <= hi


def test_reset_drops_pending_airpath_as_unpaired_and_restarts_continuity():
    dec = FrameDecoder()
    feed_all(dec, good_stream(2) + [airpath(2, 0.04)])
    assert dec.stats.pending == 1
    dec.reset()
    st_ = dec.stats
    assert st_.pending == 0 and st_.rejected_by_reason["unpaired"] == 1
    check_invariant(st_)
    feed_all(dec, good_stream(2, t0=5.0, c0=9))  # no jump counted after a reset
    assert dec.stats.rejected_by_reason["counter_jump"] == 0 and dec.stats.samples == 4


def test_bad_limits_refused():
    with pytest.raises(ValueError, match="speed_rpm"):
        FrameDecoder(limits={"speed_rpm": (9000.0, 300.0)})
