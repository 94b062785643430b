"""virtual-ecu --signals/--dbc: the engine in a foreign vehicle's messages (docs/examples/vehicle).

Real cantools, python-can and log files: every frame of a recorded log is decoded with
``db.decode_message`` and compared with the simulation; periods, counters, XOR and AUTOSAR
profile 2 CRCs, the multiplexer cycle, the truth grid; the default map reproduces engine.dbc's
bytes; CAN FD and extended IDs; the CLI's errors.
"""

import csv
import threading
import uuid
from collections import defaultdict
from functools import reduce
from operator import xor
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from diagd.can.signalmap import SignalMapError, load_signal_map, parse_signal_map
from tests.virtual_ecu.test_ecu_bus import receive
from virtual_ecu.broadcast import broadcast
from virtual_ecu.cli import main
from virtual_ecu.frames import DEFAULT_START_TIME
from virtual_ecu.mvem import SET_A
from virtual_ecu.record import record
from virtual_ecu.scenario import FaultSpec, Scenario
from virtual_ecu.vehicle import (
    VehicleEncoder,
    VehicleError,
    load_vehicle,
    scenario_messages,
    vehicle_messages,
)

ROOT = Path(__file__).resolve().parents[2]
VEH = ROOT / "docs" / "examples" / "vehicle"
DBC, SIGNALS = VEH / "vehicle.dbc", VEH / "vehicle.signals.toml"
ENGINE_DBC, ENGINE_SIGNALS = ROOT / "dbc" / "engine.dbc", ROOT / "dbc" / "engine.signals.toml"
IDS = {"EngineStatus": 0xC9, "EngineAir": 0x6F0, "Throttle": 0x7E1, "Fuel": 0x1A0}
SC = Scenario(  # 30 s of engine time with a sensor and an actuator fault
    name="veh",
    samples=1500,
    seed=5,
    faults=(FaultSpec("map_sensor", 400, 600, 0.2), FaultSpec("injector", 900, 1100, 0.15)),
)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(SIGNALS, DBC)


@pytest.fixture(scope="module")
def recorded(vehicle, tmp_path_factory):
    """The example vehicle's log and truth, the frames read back, the simulated run."""
    smap, db = vehicle
    d = tmp_path_factory.mktemp("veh")
    enc = VehicleEncoder(smap, db)
    summary = record(SC, d / "run.log", d / "truth.csv", vehicle=enc)
    frames = list(can.LogReader(str(d / "run.log")))
    run = VehicleEncoder(smap, db).simulate(SC)
    return summary, frames, run, enc, d


def _by_name(frames, db):
    out = defaultdict(list)
    for f in frames:
        out[db.get_message_by_frame_id(f.arbitration_id).name].append(f)
    return out


def _step(f, enc, name):
    slot = next(m.slot for m in enc.messages if m.name == name)
    return round((f.timestamp - DEFAULT_START_TIME - slot * enc.spacing_s) / enc.step_s)


def test_schedule_of_the_example_vehicle(vehicle):
    enc = VehicleEncoder(*vehicle)
    assert enc.step_s == 0.01 and enc.steps_per_sample == 2
    got = {m.name: (m.frame_id, m.period_s, m.every, m.slot) for m in enc.messages}
    assert got == {
        "EngineStatus": (0xC9, 0.01, 1, 0),
        "EngineAir": (0x6F0, 0.02, 2, 1),
        "Throttle": (0x7E1, 0.02, 2, 2),  # no GenMsgCycleTime: the map's sample_time
        "Fuel": (0x1A0, 0.02, 2, 3),
    }
    assert next(m for m in enc.messages if m.name == "EngineAir").mux_schedule == (0, 1)


def test_every_frame_decodes_to_the_simulated_values(recorded, vehicle):
    summary, frames, run, enc, _ = recorded
    smap, db = vehicle
    assert summary.clipped == 0 and summary.frames == len(frames) == 3000 + 3 * 1500
    assert summary.samples == 1500 and summary.step_s == 0.01
    assert {f.arbitration_id for f in frames} == set(IDS.values())  # not Ambient, not CCVS
    assert not any(f.is_extended_id or f.is_fd for f in frames)
    checked = defaultdict(int)
    for f in frames:
        msg = db.get_message_by_frame_id(f.arbitration_id)
        j = _step(f, enc, msg.name)
        dec = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
        for role, ref in smap.roles.items():
            if ref.message != msg.name or ref.signal not in dec:
                continue
            phys = dec[ref.signal] * ref.scale + ref.offset
            want = float(getattr(run, role)[j])
            res = msg.get_signal_by_name(ref.signal).scale * abs(ref.scale)
            assert abs(phys - want) <= 0.5 * res + 1e-9, (msg.name, role, j, phys, want)
            checked[role] += 1
        # the signals no role reads carry 0 clipped into their range
        for name, v in dec.items():
            if name in ("CoolantTemp", "EngRunning", "AirFilterDp", "PedalPos", "InjTiming"):
                assert v == 0, (name, v)
    assert checked == {
        "speed_rpm": 3000, "map_kpa": 1500, "mat_degc": 750, "throttle_deg": 1500,
        "fuel_gps": 1500,
    }  # fmt: skip
    # the run really varies (not a constant engine)
    assert np.ptp(run.speed_rpm) > 500 and np.ptp(run.throttle_deg) > 20


def test_periods_per_message_from_the_log(recorded):
    _, frames, _, enc, _ = recorded
    stamps = defaultdict(list)
    for f in frames:
        stamps[f.arbitration_id].append(f.timestamp)
    want = {"EngineStatus": 0.01, "EngineAir": 0.02, "Throttle": 0.02, "Fuel": 0.02}
    for name, period in want.items():
        d = np.diff(stamps[IDS[name]])
        assert np.allclose(d, period, atol=2e-6), (name, d.min(), d.max())
    # frames of one step: in the map's order, 300 us apart
    assert [f.arbitration_id for f in frames[:5]] == [0xC9, 0x6F0, 0x7E1, 0x1A0, 0xC9]
    assert [round((f.timestamp - DEFAULT_START_TIME) * 1e6) for f in frames[:5]] == [
        0, 300, 600, 900, 10000,
    ]  # fmt: skip


def test_counters_xor_and_profile2_crc(recorded, vehicle):
    _, frames, _, _, _ = recorded
    smap, db = vehicle
    by = _by_name(frames, db)
    status = [db.decode_message(0xC9, f.data) for f in by["EngineStatus"]]
    assert [d["EngStatusCounter"] for d in status] == [k % 16 for k in range(len(status))]
    for f in by["EngineStatus"]:
        assert f.data[7] == reduce(xor, f.data[:7], 0)
    ids = smap.checks("Fuel").crc.data_id
    fuel_msg = db.get_message_by_name("Fuel")
    for k, f in enumerate(by["Fuel"]):
        d = fuel_msg.decode(f.data)
        assert d["FuelCounter"] == k % 16 == f.data[1] & 0x0F
        assert f.data[0] == compute_profile2_crc(bytes(f.data), ids[k % 16])
        assert d["FuelCrc"] == f.data[0]
    # a wrong data ID would not verify: the 16 IDs are really used
    assert any(f.data[0] != compute_profile2_crc(bytes(f.data), ids[0]) for f in by["Fuel"])


def test_multiplexer_alternates_and_every_mapped_signal_comes_every_other_frame(recorded, vehicle):
    _, frames, _, _, _ = recorded
    _, db = vehicle
    air = [db.decode_message(0x6F0, f.data) for f in _by_name(frames, db)["EngineAir"]]
    assert [d["AirMux"] for d in air] == [k % 2 for k in range(len(air))]
    assert all("ManifoldPress" in d for d in air)
    assert all(("IntakeAirTemp" in d) == (d["AirMux"] == 0) for d in air)
    assert all(("AirFilterDp" in d) == (d["AirMux"] == 1) for d in air)


def test_truth_is_on_the_maps_sample_time_grid(recorded):
    _, frames, run, _, d = recorded
    with open(d / "truth.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1500
    assert [int(r["sample"]) for r in rows] == list(range(1500))
    assert all(float(r["time_s"]) == pytest.approx(k * 0.02, abs=1e-9) for k, r in enumerate(rows))
    kinds = [r["fault"] for r in rows]
    assert kinds[399:401] == ["none", "map_sensor"] and kinds[599:601] == ["map_sensor", "none"]
    assert kinds[900] == "injector" and float(rows[900]["magnitude"]) == 0.15
    assert kinds.count("map_sensor") == 200 and kinds.count("injector") == 200
    # the run's fault windows sit at the same times on the 10 ms step
    assert list(run.fault[798:802]) == ["none", "none", "map_sensor", "map_sensor"]
    # truth row k is the step stamped start + k * 0.02 s (integer milliseconds)
    status_ms = {
        round((f.timestamp - DEFAULT_START_TIME) * 1000) for f in frames if f.arbitration_id == 0xC9
    }
    assert {20 * k for k in range(1500)} <= status_ms


def test_same_seed_same_bytes_and_records_reset_counters(tmp_path, vehicle):
    enc = VehicleEncoder(*vehicle)
    sc = Scenario(name="short", samples=100, seed=2)
    record(sc, tmp_path / "a.log", vehicle=enc)
    record(sc, tmp_path / "b.log", vehicle=enc)  # the same encoder again: counters restart
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    record(sc, tmp_path / "c.csv", vehicle=enc)  # python-can's writer, same frames
    got = list(can.LogReader(str(tmp_path / "c.csv")))
    want = list(can.LogReader(str(tmp_path / "a.log")))
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in want]
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in want]


def test_default_map_reproduces_engine_dbc_bytes(tmp_path):
    smap, db = load_vehicle(ENGINE_SIGNALS, ENGINE_DBC)
    enc = VehicleEncoder(smap, db)
    assert enc.step_s == 0.02 and [m.frame_id for m in enc.messages] == [0x100, 0x101]
    sc = Scenario(name="dflt", samples=400, seed=7, faults=(FaultSpec("air_leak", 100, 200, 0.2),))
    record(sc, tmp_path / "default.log", tmp_path / "default.csv")
    record(sc, tmp_path / "veh.log", tmp_path / "veh.csv", vehicle=enc)
    assert (tmp_path / "veh.log").read_bytes() == (tmp_path / "default.log").read_bytes()
    assert (tmp_path / "veh.csv").read_bytes() == (tmp_path / "default.csv").read_bytes()


def _fd_vehicle(tmp_path):
    """The example vehicle with Ambient as a 12-byte CAN FD frame and a map reading it and the
    extended-ID CCVS (an ambient role on a wheel speed: only the framing matters here)."""
    text = DBC.read_text().replace("BO_ 1008 Ambient: 4 BCM", "BO_ 1008 Ambient: 12 BCM")
    enum = ",".join(
        f'"{c}"'
        for c in ["StandardCAN", "ExtendedCAN", "reserved", "J1939PG"]
        + ["reserved"] * 10
        + ["StandardCAN_FD", "ExtendedCAN_FD"]
    )
    text = text.replace(
        'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
        f'BA_DEF_ BO_ "VFrameFormat" ENUM {enum};\n'
        'BA_DEF_DEF_ "GenMsgCycleTime" 0;\nBA_DEF_DEF_ "VFrameFormat" "StandardCAN";',
    )
    text = text.replace(
        'BA_ "GenMsgCycleTime" BO_ 1008 100;',
        'BA_ "GenMsgCycleTime" BO_ 1008 100;\nBA_ "VFrameFormat" BO_ 1008 14;\n'
        'BA_ "VFrameFormat" BO_ 2566844672 1;',
    )
    dbc = tmp_path / "fd.dbc"
    dbc.write_text(text)
    data = load_signal_map(SIGNALS).to_dict()
    data["inputs"]["ambient_kpa"] = {"message": "Ambient", "signal": "BaroPress"}
    data["inputs"]["ambient_degc"] = {"message": "CCVS", "signal": "WheelSpeed"}
    return parse_signal_map(data, "fd-map"), cantools.database.load_file(str(dbc)), dbc


def test_can_fd_and_extended_ids_as_the_dbc_declares(tmp_path):
    smap, db, _ = _fd_vehicle(tmp_path)
    assert db.get_message_by_name("Ambient").is_fd
    enc = VehicleEncoder(smap, db)
    sc = Scenario(name="fd", samples=100, seed=1)  # 2 s
    summary = record(sc, tmp_path / "fd.log", vehicle=enc)
    lines = (tmp_path / "fd.log").read_text().splitlines()
    assert any(" 3F0##1" in ln for ln in lines) and any(" 18FEF100#" in ln for ln in lines)
    frames = list(can.LogReader(str(tmp_path / "fd.log")))
    assert len(frames) == summary.frames
    amb = [f for f in frames if f.arbitration_id == 0x3F0]
    ccvs = [f for f in frames if f.arbitration_id == 0x18FEF100]
    assert len(amb) == len(ccvs) == 20  # 100 ms over 2 s
    assert all(f.is_fd and f.bitrate_switch and len(f.data) == 12 for f in amb)
    assert all(f.is_extended_id and not f.is_fd for f in ccvs)
    assert np.allclose(np.diff([f.timestamp for f in amb]), 0.1, atol=2e-6)
    baro = db.decode_message(0x3F0, amb[0].data)["BaroPress"]
    assert baro == pytest.approx(SET_A.p_a_bar * 100, abs=0.005)
    wheel = db.decode_message(0x18FEF100, ccvs[0].data)["WheelSpeed"]
    assert wheel == pytest.approx(SET_A.t_a_k - 273.15, abs=0.002)
    assert db.decode_message(0x3F0, amb[0].data)["AmbientTemp"] == 0  # unmapped: 0


def test_values_outside_the_dbc_range_are_clipped_and_counted(vehicle):
    smap, db = vehicle
    data = smap.to_dict()
    data["outputs"]["map_kpa"]["scale"] = 10.0  # "bar" x 10: 100 kPa would be 10 bar > 3 bar
    enc = VehicleEncoder(parse_signal_map(data), db)
    msgs = list(vehicle_messages(enc.simulate(Scenario(name="clip", samples=50, seed=1)), enc))
    air = [db.decode_message(0x6F0, m.data) for m in msgs if m.arbitration_id == 0x6F0]
    assert len(air) == 50 and all(d["ManifoldPress"] == 3.0 for d in air)
    assert enc.clipped == 50  # one per EngineAir frame


def test_step_is_the_gcd_and_a_sub_millisecond_step_is_refused(vehicle):
    smap, db = vehicle
    data = smap.to_dict()
    data["sample_time"] = 0.05  # periods 10, 20, 50 (Throttle), 20 ms: 10 ms step
    enc = VehicleEncoder(parse_signal_map(data), db)
    assert enc.step_s == 0.01 and enc.steps_per_sample == 5
    sc = Scenario(name="fine", samples=100, seed=1, faults=(FaultSpec("mat_sensor", 10, 20, 0.1),))
    fine = enc.fine_scenario(sc)
    assert (fine.samples, fine.sample_time, fine.faults[0].start, fine.faults[0].stop) == (
        200, 0.01, 20, 40,
    )  # fmt: skip
    data["sample_time"] = 0.0105
    with pytest.raises(VehicleError, match="0.5 ms step"):
        VehicleEncoder(parse_signal_map(data), db)


def test_cli_record_with_a_vehicle(tmp_path, capsys):
    out, truth = tmp_path / "v.log", tmp_path / "v.csv"
    toml = tmp_path / "s.toml"
    toml.write_text('name = "cli"\nsamples = 50\nseed = 3\n')
    argv = ["record", "--scenario", str(toml), "--out", str(out), "--truth", str(truth)]
    assert main([*argv, "--signals", str(SIGNALS), "--dbc", str(DBC)]) == 0
    err = capsys.readouterr().err
    assert "wrote 250 frames (50 samples" in err and "10 ms step" in err
    assert len(truth.read_text().splitlines()) == 51
    assert out.read_text().startswith("(1700000000.000000) vcan0 0C9#")


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--signals", str(SIGNALS)], "--signals needs --dbc"),
        (["--dbc", str(DBC)], "--dbc needs --signals"),
        (["--signals", str(SIGNALS), "--dbc", str(ENGINE_DBC)], "has no message 'EngineStatus'"),
        (["--signals", str(SIGNALS), "--dbc", "nope.dbc"], "DBC file not found"),
        (["--signals", "nope.toml", "--dbc", str(DBC)], "signal map not found"),
    ],
)
@pytest.mark.parametrize("command", ["record", "run"])
def test_cli_vehicle_errors_are_one_line_exit_2(command, extra, words, tmp_path, capsys):
    argv = [command, *extra]
    if command == "record":
        argv += ["--out", str(tmp_path / "x.log")]
    else:
        argv += ["--interface", "virtual", "--channel", "never-opened"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("virtual-ecu: error: ") and words in err
    assert not (tmp_path / "x.log").exists()


def test_help_names_the_vehicle_options(capsys):
    for cmd in ("run", "record"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = capsys.readouterr().out
        assert "--signals FILE" in out and "--dbc DBC" in out


def test_map_that_does_not_fit_raises_signal_map_error():
    with pytest.raises(SignalMapError, match="EngineStatus"):
        load_vehicle(SIGNALS, ENGINE_DBC)


def test_broadcast_sends_the_recorded_frames_paced_per_step(vehicle):
    ch = f"vveh-{uuid.uuid4().hex[:8]}"
    sc = Scenario(name="live", samples=25, seed=3)  # 0.5 s, 50 steps, 125 frames
    enc = VehicleEncoder(*vehicle)
    _, msgs = scenario_messages(sc, *vehicle)  # the one-call API the diagd side uses
    want = list(msgs)
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        stats = broadcast(tx, sc, speed=1.0, vehicle=enc)
        got = receive(rx, len(want))
    assert stats.frames == len(want) == 125 and stats.samples == 50 and stats.send_errors == 0
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in want
    ]
    status = np.array([m.timestamp for m in got if m.arbitration_id == 0xC9])
    assert np.mean(np.diff(status)) == pytest.approx(0.01, abs=0.002)
    assert status[-1] - status[0] == pytest.approx(0.49, abs=0.03)


def test_cli_run_loops_with_counters_running_on(vehicle):
    ch = f"vveh-{uuid.uuid4().hex[:8]}"
    _, db = vehicle
    stop = threading.Event()
    out = {}
    sc = Scenario(name="loop", samples=10, seed=3)  # 20 steps a loop
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        enc = VehicleEncoder(*vehicle)
        th = threading.Thread(
            target=lambda: out.update(
                s=broadcast(tx, sc, speed=None, loop=True, stop=stop, vehicle=enc)
            )
        )
        th.start()
        got = receive(rx, 200, timeout=5.0)
        stop.set()
        th.join(timeout=5.0)
    assert out["s"].loops >= 3
    ctr = [
        db.decode_message(0xC9, m.data)["EngStatusCounter"] for m in got if m.arbitration_id == 0xC9
    ]
    assert len(ctr) >= 70 and ctr == [k % 16 for k in range(len(ctr))]
    mux = [db.decode_message(0x6F0, m.data)["AirMux"] for m in got if m.arbitration_id == 0x6F0]
    assert mux == [k % 2 for k in range(len(mux))]
