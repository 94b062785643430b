"""Frames: struct encoding equals cantools + E2E profile 2, clipping, order, counters, stamps."""

import math

import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from virtual_ecu.frames import (
    ACTUATION_OFFSET_S,
    DEFAULT_START_TIME,
    FrameEncoder,
    messages,
    profile2_crc,
    sample_messages,
)
from virtual_ecu.scenario import Scenario
from virtual_ecu.simulate import simulate

DB = load_database()
AP = DB.get_message_by_name("ECM_AirPath")
AC = DB.get_message_by_name("ECM_Actuation")
PROF = e2e_profiles(DB)
ENC = FrameEncoder()


def reference_encode(k, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps):
    """cantools encoding (strict, range-checked) plus the DBC's E2E profile 2 protection."""
    ap = AP.encode(
        {
            "CRC": 0,
            "AliveCounter": k % 16,
            "ManifoldPressure": map_kpa,
            "ManifoldTemperature": mat_degc,
            "EngineSpeed": speed_rpm,
        }
    )
    ac = AC.encode(
        {"CRC": 0, "AliveCounter": k % 16, "ThrottleAngle": throttle_deg, "FuelMassFlow": fuel_gps}
    )
    return PROF[AIRPATH_ID].protect(ap, k % 16), PROF[ACTUATION_ID].protect(ac, k % 16)


def test_fast_path_is_used():
    assert ENC.fast


@settings(max_examples=300, deadline=None)
@given(
    k=st.integers(0, 10_000),
    map_kpa=st.floats(0, 250),
    mat_degc=st.floats(-50, 200),
    speed_rpm=st.floats(0, 10_000),
    throttle_deg=st.floats(0, 90),
    fuel_gps=st.floats(0, 6.5),
)
def test_struct_encoding_equals_cantools_plus_e2e(
    k, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps
):
    got = ENC.encode(k, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps)
    assert got == reference_encode(k, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 255))
def test_table_crc_equals_cantools(payload, data_id):
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


def test_simulated_run_encodes_like_cantools_and_decodes_back():
    r = simulate(Scenario(name="f", samples=300, seed=2))
    msgs = list(messages(r))
    assert len(msgs) == 600
    for k in range(300):
        ap, ac = msgs[2 * k], msgs[2 * k + 1]
        vals = (r.map_kpa[k], r.mat_degc[k], r.speed_rpm[k], r.throttle_deg[k], r.fuel_gps[k])
        ref = reference_encode(k, *vals)
        assert (bytes(ap.data), bytes(ac.data)) == ref
        d = DB.decode_message(AIRPATH_ID, bytes(ap.data))
        assert d["ManifoldPressure"] == pytest.approx(vals[0], abs=0.005 + 1e-9)
        assert d["ManifoldTemperature"] == pytest.approx(vals[1], abs=0.005 + 1e-9)
        assert d["EngineSpeed"] == pytest.approx(vals[2], abs=0.125 + 1e-9)
        d = DB.decode_message(ACTUATION_ID, bytes(ac.data))
        assert d["ThrottleAngle"] == pytest.approx(vals[3], abs=0.005 + 1e-9)
        assert d["FuelMassFlow"] == pytest.approx(vals[4], abs=0.00005 + 1e-12)


def test_message_order_counters_and_timestamps():
    r = simulate(Scenario(name="f", samples=40, seed=2))
    msgs = list(messages(r, start_time=100.0, channel="can7"))
    assert [m.arbitration_id for m in msgs] == [AIRPATH_ID, ACTUATION_ID] * 40
    for k in range(40):
        ap, ac = msgs[2 * k], msgs[2 * k + 1]
        assert ap.data[1] & 0x0F == ac.data[1] & 0x0F == k % 16
        assert PROF[AIRPATH_ID].check(ap.data) and PROF[ACTUATION_ID].check(ac.data)
        assert ap.timestamp == pytest.approx(100.0 + 0.02 * k, abs=1e-9)
        assert ac.timestamp - ap.timestamp == pytest.approx(ACTUATION_OFFSET_S, abs=1e-9)
        assert not ap.is_extended_id and ap.dlc == ac.dlc == 8 and ap.channel == "can7"
    assert next(messages(r)).timestamp == DEFAULT_START_TIME


@pytest.mark.parametrize(
    "values, expect",
    [
        ((-5.0, -80.0, -1.0, -3.0, -0.1), (0.0, -50.0, 0.0, 0.0, 0.0)),
        ((300.0, 250.0, 12_000.0, 100.0, 9.0), (250.0, 200.0, 10_000.0, 90.0, 6.5)),
        ((math.inf, -math.inf, math.inf, math.inf, math.inf), (250.0, -50.0, 10_000.0, 90.0, 6.5)),
        ((math.nan,) * 5, (0.0, -50.0, 0.0, 0.0, 0.0)),
    ],
)
def test_out_of_range_values_are_clipped_not_raised(values, expect):
    enc = FrameEncoder()
    ap, ac = enc.encode(3, *values)
    assert enc.clipped == 5
    assert (ap, ac) == reference_encode(3, *expect)
    d = {**DB.decode_message(AIRPATH_ID, ap), **DB.decode_message(ACTUATION_ID, ac)}
    got = (
        d["ManifoldPressure"],
        d["ManifoldTemperature"],
        d["EngineSpeed"],
        d["ThrottleAngle"],
        d["FuelMassFlow"],
    )
    assert got == pytest.approx(expect)


def test_sample_messages_single_sample():
    ap, ac = sample_messages(17, 50.0, 25.0, 3000.0, 30.0, 1.2, timestamp=5.0)
    assert ap.arbitration_id == AIRPATH_ID and ac.arbitration_id == ACTUATION_ID
    assert ap.data[1] & 0x0F == 1 and ac.timestamp == pytest.approx(5.0003)
    assert (bytes(ap.data), bytes(ac.data)) == reference_encode(17, 50.0, 25.0, 3000.0, 30.0, 1.2)


def test_cantools_fallback_path_gives_the_same_bytes():
    slow = FrameEncoder()
    slow.fast = False  # the path a DBC with another signal layout would take
    for vals in [
        (50.0, 25.0, 3000.0, 30.0, 1.2),
        (0.0, -50.0, 0.0, 0.0, 0.0),
        (250.0, 200.0, 10_000.0, 90.0, 6.5),
    ]:
        assert slow.encode(7, *vals) == ENC.encode(7, *vals) == reference_encode(7, *vals)
    clipped = slow.encode(7, 300.0, math.nan, -1.0, 95.0, 7.0)
    assert clipped == reference_encode(7, 250.0, -50.0, 0.0, 90.0, 6.5) and slow.clipped == 5
