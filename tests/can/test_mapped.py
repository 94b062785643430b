"""The grid-sampling decoder of a vehicle's DBC, on frames the virtual ECU encodes into it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import can
import numpy as np
import pytest

from diagd.can.dbc import load_database
from diagd.can.decoder import FrameDecoder
from diagd.can.mapped import MappedDecoder
from diagd.can.signalmap import default_signal_map, load_signal_map
from diagd.can.sources import bus_ids, decoder_for

vehicle = pytest.importorskip("virtual_ecu.vehicle")
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario

ROOT = Path(__file__).resolve().parents[2]
VEH = ROOT / "docs" / "examples" / "vehicle"
DBC = VEH / "vehicle.dbc"
SIGNALS = VEH / "vehicle.signals.toml"


@pytest.fixture(scope="module")
def frames():
    """10 s of the example vehicle (EngineStatus 10 ms, the others 20 ms), and the run."""
    sc = dataclasses.replace(load_scenario("healthy"), samples=500)
    run, msgs = vehicle.scenario_messages(sc, *vehicle.load_vehicle(SIGNALS, DBC))
    return list(msgs), run


def _decoder():
    return MappedDecoder(load_database(DBC), load_signal_map(SIGNALS))


def _all(dec, msgs):
    out = []
    for m in msgs:
        out += dec.feed_all(m)
    return out


def _copy(m: can.Message, **kw) -> can.Message:
    d = dict(
        arbitration_id=m.arbitration_id, data=bytes(m.data), timestamp=m.timestamp,
        is_extended_id=m.is_extended_id, is_fd=m.is_fd,
    )  # fmt: skip
    d.update(kw)
    return can.Message(**d)


def test_samples_on_the_grid_carry_the_vehicles_values_in_role_units(frames):
    msgs, _ = frames
    dec = _decoder()
    samples = _all(dec, msgs)
    assert dec.stats.rejected == 0 and dec.missing_samples == 0
    assert len(samples) >= 498
    t = np.array([s.time_s for s in samples])
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-6)  # epoch times: float64 resolution
    assert [s.counter for s in samples[:18]] == [k & 15 for k in range(18)]
    sp = np.array([s.speed_rpm for s in samples])
    mp = np.array([s.map_kpa for s in samples])
    assert sp.min() > 500 and sp.max() < 8000  # rpm, not raw
    assert mp.min() > 10 and mp.max() < 110  # kPa from bar x 100
    # the multiplexed temperature arrives every other EngineAir frame and is never missing
    assert dec.period_s("mat_degc") == pytest.approx(0.04, abs=1e-6)
    assert dec.period_s("speed_rpm") == pytest.approx(0.01)  # GenMsgCycleTime


def test_the_shipped_map_read_on_a_grid_matches_the_paired_decoder():
    """engine.dbc's frames through the grid decoder give the paired decoder's values."""
    from virtual_ecu.frames import FrameEncoder, iter_payloads  # noqa: F401
    from virtual_ecu.simulate import simulate

    sc = dataclasses.replace(load_scenario("healthy"), samples=300)
    run = simulate(sc)
    enc = vehicle.VehicleEncoder(default_signal_map(), load_database())
    msgs = list(vehicle.vehicle_messages(run, enc, 0.0, "vcan0"))
    paired = FrameDecoder(load_database())
    a = [s for m in msgs if (s := paired.feed(m)) is not None]
    grid = MappedDecoder(load_database(), default_signal_map())
    b = _all(grid, msgs)
    assert len(a) == 300 and len(b) == 299  # the last sample waits for a later frame
    for f in ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps"):
        np.testing.assert_array_equal([getattr(s, f) for s in a[:299]], [getattr(s, f) for s in b])
    assert isinstance(decoder_for(load_database()), FrameDecoder)  # the default stays paired


@pytest.mark.parametrize(
    "name, spoil, reason",
    [
        ("EngineStatus", lambda m: _copy(m, data=m.data[:7] + bytes([m.data[7] ^ 1])), "crc"),
        ("Fuel", lambda m: _copy(m, data=bytes([m.data[0] ^ 0x55]) + m.data[1:]), "crc"),
        ("EngineAir", lambda m: _copy(m, data=m.data[:6]), "length"),
        ("Throttle", lambda m: _copy(m, is_remote_frame=True, data=b""), "kind"),
        ("Throttle", lambda m: _copy(m, is_fd=True), "kind"),
        ("EngineAir", lambda m: _copy(m, data=b"\x07" + m.data[1:]), "decode"),
    ],
)
def test_each_check_rejects_and_names_the_message(frames, name, spoil, reason):
    msgs, _ = frames
    db = load_database(DBC)
    fid = db.get_message_by_name(name).frame_id
    idx = [i for i, m in enumerate(msgs) if m.arbitration_id == fid][50]
    bad = list(msgs)
    bad[idx] = spoil(msgs[idx])
    dec = _decoder()
    _all(dec, bad)
    by = dec.stats.rejected_by_reason
    assert by[reason] == 1 and dec.stats.rejected == 1, by
    assert name in dec.last_rejection.detail
    assert dec.stats.frames == dec.stats.accepted + dec.stats.ignored + dec.stats.rejected


def test_a_repeated_counter_is_not_fresh_data_and_a_silent_message_makes_samples_missing(frames):
    msgs, _ = frames
    db = load_database(DBC)
    es = db.get_message_by_name("EngineStatus").frame_id
    air = db.get_message_by_name("EngineAir").frame_id
    t0 = msgs[0].timestamp
    # EngineAir silent from 4.0 to 4.5 s: its values age past 3 periods (60 ms)
    cut = [m for m in msgs if not (m.arbitration_id == air and 4.0 <= m.timestamp - t0 < 4.5)]
    dec = _decoder()
    samples = _all(dec, cut)
    assert 20 <= dec.missing_samples <= 25
    # pressure aged first; the last step still lacks the multiplexed temperature
    assert dec.missing_by_role["map_kpa"] >= dec.missing_samples - 2
    assert dec.missing_by_role["speed_rpm"] == 0
    gap = np.diff([s.time_s for s in samples]).max()
    assert gap == pytest.approx(0.02 * (dec.missing_samples + 1), abs=1e-6)
    # EngineStatus frozen (same counter, same data) for 0.3 s: counted, and speed goes missing
    es_idx = [i for i, m in enumerate(msgs) if m.arbitration_id == es]
    frozen = list(msgs)
    k0 = es_idx[300]
    for i in es_idx[301:331]:
        frozen[i] = _copy(msgs[k0], timestamp=msgs[i].timestamp)
    dec = _decoder()
    _all(dec, frozen)
    assert dec.stats.counter_jumps >= 30
    assert dec.missing_by_role["speed_rpm"] >= 10
    assert "repeated" in dec.last_counter_jump.detail or "lost" in dec.last_counter_jump.detail


def test_batch_path_gives_the_stream_path_samples(frames):
    from diagd.can.bulk import read_samples

    msgs, _ = frames
    stream = _all(_decoder(), msgs)
    path = Path(__import__("tempfile").mkdtemp()) / "v.log"
    with can.Logger(str(path)) as log:
        for m in msgs:
            log.on_message_received(m)
    arrays, stats = read_samples([str(path)], decoder=_decoder())
    assert len(arrays) == len(stream)
    np.testing.assert_array_equal(arrays.speed_rpm, [s.speed_rpm for s in stream])
    np.testing.assert_allclose(arrays.time_s, [s.time_s for s in stream], rtol=0, atol=2e-6)


def test_command_line_ids_win_over_the_map_and_the_map_over_the_defaults():
    smap = load_signal_map(SIGNALS)
    ids = bus_ids(smap, {"physical_rx": None, "physical_tx": 0x7EF})
    assert ids["physical_rx"] == 0x7E0 and ids["physical_tx"] == 0x7EF  # map, command line
    assert ids["dtc_id"] == 0x5F0
    assert bus_ids(default_signal_map())["dtc_id"] == 0x6F0


def test_a_dbc_cantools_loads_only_leniently_warns_and_loads(tmp_path):
    text = DBC.read_text().replace(
        ' SG_ PedalPos : 23|8@0+ (0.4,0) [0|100] "%" BCM',
        ' SG_ PedalPos : 23|8@0+ (0.4,0) [0|100] "%" BCM\n'
        ' SG_ PedalOverlap : 20|8@0+ (1,0) [0|255] "" BCM',
    )
    p = tmp_path / "overlap.dbc"
    p.write_text(text)
    said: list[str] = []
    db = load_database(p, warn=said.append)
    assert db.get_message_by_name("Throttle").get_signal_by_name("PedalOverlap")
    assert len(said) == 1 and "overlap.dbc" in said[0] and "strict" in said[0]
    assert "\n" not in said[0]


def test_monitor_shows_a_vehicles_signals_and_diagds_moved_frames(frames):
    from diagd.can.txframes import TxEncoder
    from diagd.views.monitor import BusMonitor

    msgs, _ = frames
    smap = load_signal_map(SIGNALS)
    db = load_database(DBC)
    mon = BusMonitor(db, signals=smap)
    for m in msgs[:400]:
        mon.feed(m, m.timestamp)
    tx = TxEncoder(db, bus_ids(smap))
    mon.feed(tx.dtc(0x033600, 0x2F, "speed_sensor", 0.9, 1, 127, 1.0), 1.0)
    st = mon.state
    assert st.bad_frames == 0 and st.signals["EngineSpeed"] > 500
    assert 10 < st.signals["ManifoldPressure"] < 110
    assert 0x033600 in st.dtcs


def test_can_fd_and_extended_ids_read_as_the_dbc_declares_them_from_a_log(tmp_path):
    """A 12-byte CAN FD message and an extended (29-bit) one in the map: read from a recorded
    log frame by frame, whole (the batch arrays hold 8 bytes: not used for such maps)."""
    from diagd.can.bulk import read_samples
    from tests.virtual_ecu.test_vehicle_frames import _fd_vehicle
    from virtual_ecu.record import record
    from virtual_ecu.scenario import Scenario

    smap, _, dbc = _fd_vehicle(tmp_path)
    record(Scenario(name="fd", samples=250, seed=1), tmp_path / "fd.log",
           vehicle=vehicle.VehicleEncoder(smap, load_database(dbc)))  # fmt: skip
    dec = MappedDecoder(load_database(dbc), smap)
    arrays, stats = read_samples([str(tmp_path / "fd.log")], decoder=dec)
    assert stats.decoder.rejected == 0 and dec.used["Ambient"] == dec.seen["Ambient"] == 50
    assert dec.used["CCVS"] == 50 and len(arrays) >= 240
    assert dec.consumes(0x18FEF100, True) and not dec.consumes(0x18FEF100, False)
