"""`diagd signals suggest` and `diagd signals check`: drafts that load, checks that tell.

The drafts: of engine.dbc the shipped map exactly, of the example vehicle a map that passes
check_against, unit conversions and exclusions on small DBCs, ``??`` lines where nothing fits.
The checks: names, files and DBCs that are wrong give one line and exit 2; logs of the example
vehicle (frames encoded with cantools, written by python-can in every format) give the table,
and a message never sent, a role always out of range or a CRC never right is an error.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from diagd.can.e2e import profile2_crc
from diagd.can.signalmap import load_signal_map, parse_signal_map
from diagd.can.suggest import suggest
from diagd.cli import main

ROOT = Path(__file__).resolve().parents[2]
VEHICLE = ROOT / "docs" / "examples" / "vehicle"
VDBC = VEHICLE / "vehicle.dbc"
VMAP = VEHICLE / "vehicle.signals.toml"
ENGINE_DBC = ROOT / "dbc" / "engine.dbc"


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc, err, *needles):
    assert rc == 2, err
    lines = [x for x in err.strip().splitlines() if not x.startswith("diagd: warning:")]
    assert len(lines) == 1 and lines[0].startswith("diagd: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------- logs


def vehicle_frames(seconds=3.0, drop=(), mux=(0, 1), map_bar=None, fuel_ids=0x30, stop=None):
    """Frames of the example vehicle as its DBC describes them: EngineStatus and Throttle every
    10 ms, EngineAir (AirMux alternating) and Fuel every 20 ms, Ambient and CCVS every 100 ms.
    ``stop``: message -> time after which it is no longer sent."""
    db = cantools.database.load_file(VDBC)
    out = []
    counters = {"EngineStatus": 0, "Fuel": 0}
    t0 = 1700000000.0
    for k in range(int(round(seconds / 0.01))):
        x = k * 0.01
        t = t0 + x

        def add(name, data, t=t, x=x):
            if name in drop or (stop and name in stop and x > stop[name]):
                return
            m = db.get_message_by_name(name)
            out.append(can.Message(timestamp=t, arbitration_id=m.frame_id, data=bytes(data),
                                   is_extended_id=m.is_extended_frame, channel="can0"))  # fmt: skip

        m = db.get_message_by_name("EngineStatus")
        data = bytearray(m.encode({"EngSpeed": 1500 + 500 * math.sin(x), "CoolantTemp": 90,
                                   "EngStatusCounter": counters["EngineStatus"], "EngRunning": 1,
                                   "EngStatusChk": 0}))  # fmt: skip
        data[7] = data[0] ^ data[1] ^ data[2] ^ data[3] ^ data[4] ^ data[5] ^ data[6]
        counters["EngineStatus"] = (counters["EngineStatus"] + 1) % 16
        add("EngineStatus", data)
        pos = 20 + 5 * math.sin(x)
        add("Throttle", db.get_message_by_name("Throttle").encode({"ThrottlePos": pos,
                                                                   "PedalPos": 20}))  # fmt: skip
        if k % 2 == 0:
            sel = mux[(k // 2) % len(mux)]
            bar = map_bar if map_bar is not None else 0.6 + 0.1 * math.sin(x)
            sig = {"AirMux": sel, "ManifoldPress": bar}
            sig["IntakeAirTemp" if sel == 0 else "AirFilterDp"] = 35.0 if sel == 0 else 2.0
            add("EngineAir", db.get_message_by_name("EngineAir").encode(sig))
            c = counters["Fuel"]
            data = bytearray(db.get_message_by_name("Fuel").encode(
                {"FuelCrc": 0, "FuelCounter": c, "FuelFlow": 1500.0, "InjTiming": -10}))  # fmt: skip
            data[0] = profile2_crc(data, fuel_ids + c)
            counters["Fuel"] = (c + 1) % 16
            add("Fuel", data)
        if k % 10 == 0:
            add("Ambient", db.get_message_by_name("Ambient").encode({"BaroPress": 98.5,
                                                                     "AmbientTemp": 20}))  # fmt: skip
            add("CCVS", db.get_message_by_name("CCVS").encode({"WheelSpeed": 50}))
    return out


def write_log(path: Path, frames) -> Path:
    with can.Logger(str(path)) as w:
        for m in frames:
            w.on_message_received(m)
    return path


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return write_log(tmp_path_factory.mktemp("signals") / "drive.log", vehicle_frames())


def with_map(tmp_path: Path, old: str, new: str, src: Path = VMAP) -> Path:
    text = src.read_text()
    assert old in text
    p = tmp_path / "edited.signals.toml"
    p.write_text(text.replace(old, new))
    return p


# --------------------------------------------------------------------------- suggest


def test_suggest_engine_dbc_is_the_shipped_map(tmp_path, capsys):
    out = tmp_path / "engine.signals.toml"
    rc, stdout, err = run(capsys, "signals", "suggest", "--dbc", ENGINE_DBC, "--out", out)
    assert rc == 0 and stdout == ""
    assert (
        load_signal_map(out).to_dict()
        == load_signal_map(ROOT / "dbc/engine.signals.toml").to_dict()
    )
    assert "2 unresolved: ambient_kpa, ambient_degc" in err and len(err.strip().splitlines()) == 1
    assert '# ambient_kpa = { message = "??", signal = "??" }' in out.read_text()


def test_suggest_example_vehicle_passes_check_against(capsys):
    rc, text, err = run(capsys, "signals", "suggest", "--dbc", VDBC)
    assert rc == 0 and "all 7 roles found" in err
    smap = parse_signal_map(tomllib.loads(text))
    smap.check_against(cantools.database.load_file(VDBC))
    d = smap.to_dict()
    assert d["outputs"]["map_kpa"] == {"message": "EngineAir", "signal": "ManifoldPress",
                                       "scale": 100.0}  # fmt: skip
    assert d["outputs"]["mat_degc"]["signal"] == "IntakeAirTemp"  # not CoolantTemp
    assert d["inputs"]["throttle_deg"] == {
        "message": "Throttle",
        "signal": "ThrottlePos",
        "scale": 0.9,
    }  # fmt: skip (not PedalPos)
    assert d["inputs"]["fuel_gps"]["scale"] == 0.001
    assert d["inputs"]["ambient_kpa"]["signal"] == "BaroPress"  # and BaroPress is not map_kpa
    assert d["messages"]["EngineStatus"] == {"counter": "EngStatusCounter",
                                             "crc": {"kind": "xor8", "signal": "EngStatusChk"}}  # fmt: skip
    assert d["messages"]["Fuel"] == {"counter": "FuelCounter"}  # the data IDs are not in the DBC
    assert '# crc = { kind = "autosar-p2", data_id = ?? }' in text
    assert "# max_age_s = ??" in text  # Throttle declares no cycle time
    assert 0x6F0 not in d["tx"].values() and d["uds"]["physical_rx"] != 0x7E1
    assert d["uds"]["physical_tx"] == d["uds"]["physical_rx"] + 8
    for line in text.splitlines():
        if "=" in line and not line.startswith("#"):
            assert "   # " in line, f"no reason given: {line}"
    assert "unit bar -> kPa x100" in text and "only when AirMux = 0" in text


DBC_HEAD = 'VERSION ""\nNS_ :\nBS_:\nBU_: ECU\n'


def dbc(*messages: str) -> cantools.database.can.Database:
    return cantools.database.load_string(DBC_HEAD + "\n".join(messages), "dbc")


def msg(frame_id: int, name: str, *sigs: tuple[str, str]) -> str:
    lines = [f"BO_ {frame_id} {name}: 8 ECU"]
    for i, (sig, unit) in enumerate(sigs):
        lines.append(f' SG_ {sig} : {16 * i}|16@1+ (0.1,0) [0|0] "{unit}" ECU')
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "role,sig,unit,scale,offset",
    [
        ("speed_rpm", "N_Eng", "1/min", 1.0, 0.0),
        ("map_kpa", "BoostPressure", "psi", 6.894757, 0.0),
        ("map_kpa", "MAP", "hPa", 0.1, 0.0),
        ("map_kpa", "IntakePress", "mbar", 0.1, 0.0),
        ("mat_degc", "IAT", "K", 1.0, -273.15),
        ("mat_degc", "ManifoldAirTemp", "degF", 5 / 9, -160 / 9),
        ("mat_degc", "MAT", "°C", 1.0, 0.0),
        ("fuel_gps", "FuelRate", "kg/h", 1 / 3.6, 0.0),
        ("fuel_gps", "InjQuantity", "mg/stroke", 1.0, 0.0),
    ],
)
def test_suggest_converts_units(role, sig, unit, scale, offset):
    base = {"speed_rpm": ("EngSpeed", "rpm"), "map_kpa": ("ManifoldPress", "kPa"),
            "mat_degc": ("IntakeTemp", "degC"), "throttle_deg": ("Throttle", "%")}  # fmt: skip
    base = [b for r, b in base.items() if r != role]
    draft = suggest(dbc(msg(0x100, "Engine", *base), msg(0x101, "Other", (sig, unit))))
    ref = draft.found[role]
    assert (ref.signal, ref.conversion.scale, ref.conversion.offset) == (sig, scale, offset)
    if unit == "mg/stroke":
        assert "model scales its inputs" in draft.text


def test_suggest_leaves_what_does_not_fit_as_comments():
    draft = suggest(dbc(msg(0x100, "Engine", ("EngSpeed", "rpm"), ("OilPressure", "kPa"),
                            ("CoolantTemp", "degC"), ("PedalPos", "%")),
                        msg(0x101, "Body", ("BaroPress", "kPa"))))  # fmt: skip
    assert set(draft.found) == {"speed_rpm", "ambient_kpa"}
    assert '# map_kpa = { message = "??", signal = "??" }' in draft.text
    assert "no intake/manifold air temperature signal found" in draft.text
    assert "map_kpa (required)" in draft.summary()
    assert "the map loads once the required ones are set" in draft.summary()


def test_suggest_moves_tx_and_uds_off_the_vehicle_ids():
    ids = [0x6F0, 0x6F1, 0x6F2, 0x7E0, 0x7E1, 0x7E8, 0x7DF]
    draft = suggest(dbc(*(msg(i, f"M{i:X}", ("X", "")) for i in ids)))
    d = tomllib.loads(draft.text)
    chosen = list(d["tx"].values()) + list(d["uds"].values())
    assert not set(chosen) & set(ids) and len(set(chosen)) == 6
    tx = sorted(d["tx"].values())
    assert tx == [tx[0], tx[0] + 1, tx[0] + 2]
    assert d["uds"]["physical_tx"] == d["uds"]["physical_rx"] + 8
    assert "0x7E1 is the vehicle's M7E1" in draft.text


def test_suggest_out_does_not_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "map.toml"
    out.write_text("mine")
    rc, _, err = run(capsys, "signals", "suggest", "--dbc", VDBC, "--out", out)
    one_line_error(rc, err, "exists", "--force")
    assert out.read_text() == "mine"
    rc, _, _ = run(capsys, "signals", "suggest", "--dbc", VDBC, "--out", out, "--force")
    assert rc == 0 and out.read_text().startswith("# Draft signal map")


# --------------------------------------------------------------------------- check, no log


def test_check_the_example_map(capsys):
    rc, out, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC)
    assert rc == 0 and err == ""
    assert "fits" in out and "5 roles in 4 messages" in out and "dtc_id 0x5F0" in out


@pytest.mark.parametrize(
    "old,new,needles",
    [
        ('signal = "IntakeAirTemp"', 'signal = "IntakeAirTmp"', ["no signal 'IntakeAirTmp'",
                                                                 "nearest signals: IntakeAirTemp"]),
        ('message = "Fuel"', 'message = "Fuels"', ["no message 'Fuels'", "Fuel"]),
        ("physical_rx = 0x7E0", "physical_rx = 0x7E1", ["0x7E1 is the vehicle's message Throttle"]),
        ("sample_time = 0.02", "sample_time = [", ["not valid TOML"]),
        ('scale = 0.9', 'scale = 0', ["scale is 0"]),
    ],
)  # fmt: skip
def test_check_bad_map_one_line(tmp_path, capsys, old, new, needles):
    rc, _, err = run(capsys, "signals", "check", "--signals", with_map(tmp_path, old, new),
                     "--dbc", VDBC)  # fmt: skip
    one_line_error(rc, err, *needles)


def test_check_bad_files_one_line(tmp_path, capsys):
    rc, _, err = run(capsys, "signals", "check", "--signals", tmp_path / "no.toml", "--dbc", VDBC)
    one_line_error(rc, err, "signal map not found")
    rc, _, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", tmp_path / "no.dbc")
    one_line_error(rc, err, "DBC file not found")
    junk = tmp_path / "junk.dbc"
    junk.write_text("this is not a DBC\n")
    rc, _, err = run(capsys, "signals", "suggest", "--dbc", junk)
    one_line_error(rc, err, "cannot parse DBC file", "junk.dbc")
    (tmp_path / "logs.log").mkdir()
    rc, _, err = run(
        capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, tmp_path / "logs.log"
    )
    one_line_error(rc, err, "directory")
    rc, _, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, "x.pcap")
    one_line_error(rc, err, "unknown log format")


def test_check_lenient_dbc_warns_and_goes_on(tmp_path, capsys):
    lenient = tmp_path / "lenient.dbc"
    head = "BO_ 201 EngineStatus: 8 PCM\n"
    lenient.write_text(
        VDBC.read_text().replace(head, head + ' SG_ Overlap : 7|8@0+ (1,0) [0|255] "" BCM\n')
    )
    rc, out, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", lenient)
    assert rc == 0, err  # cantools loads an overlapping signal only with strict=False
    assert (
        err.count("\n") == 1 and "without cantools' strict checks" in err and "overlapping" in err
    )
    assert "fits" in out


def test_check_warns_when_the_unit_contradicts_the_scale(tmp_path, capsys):
    p = with_map(tmp_path, ", scale = 100.0 }", " }")
    rc, _, err = run(capsys, "signals", "check", "--signals", p, "--dbc", VDBC)
    assert rc == 0
    assert ("diagd: warning: outputs.map_kpa: EngineAir.ManifoldPress is in bar: bar -> kPa is "
            "scale = 100; the map has scale = 1") in err  # fmt: skip


# --------------------------------------------------------------------------- check with logs


@pytest.mark.parametrize("ext", [".log", ".asc", ".blf", ".trc", ".csv"])
def test_check_measures_each_role_in_any_format(tmp_path, capsys, ext):
    log = write_log(tmp_path / f"drive{ext}", vehicle_frames(seconds=2.0))
    rc, out, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log, "--json")
    assert rc == 0, err
    (rep,) = json.loads(out)["logs"]
    rows = {r["role"]: r for r in rep["roles"]}
    assert set(rows) == {"speed_rpm", "map_kpa", "mat_degc", "throttle_deg", "fuel_gps"}
    assert rows["speed_rpm"]["period_ms"] == pytest.approx(10, abs=0.01)
    assert rows["speed_rpm"]["dbc_cycle_ms"] == 10 and rows["throttle_deg"]["dbc_cycle_ms"] is None
    assert rows["map_kpa"]["min"] == pytest.approx(60) and rows["map_kpa"]["max"] == pytest.approx(
        70
    )
    assert rows["mat_degc"]["values"] * 2 == rows["mat_degc"]["frames"]  # AirMux 0 in every other
    assert rows["throttle_deg"]["max"] == pytest.approx(22.5, abs=0.01)  # 25 % x 0.9
    assert rows["fuel_gps"]["min"] == pytest.approx(1.5)
    for r in rows.values():
        assert r["out_dbc"] == 0 and r["out_plausible"] in (0, None)
        assert r["missing_share"] == 0.0
    checks = {m["message"]: m for m in rep["messages"]}
    assert checks["EngineStatus"]["crc_bad"] == 0 and checks["Fuel"]["crc_bad"] == 0
    assert checks["EngineStatus"]["counter_jumps"] == 0 and rep["problems"] == []
    assert rep["decoder"]["missing"] == 0 and rep["decoder"]["samples"] >= 95  # 2 s of 20 ms


def test_check_table_is_aligned(drive, capsys):
    rc, out, _ = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, drive)
    assert rc == 0
    lines = out.splitlines()
    head = next(i for i, x in enumerate(lines) if x.startswith("role "))
    table = lines[head : head + 6]
    assert table[1].startswith("speed_rpm") and table[5].startswith("fuel_gps")
    assert len({line.index("0x") for line in table[1:]}) == 1  # the ID column lines up
    assert "period ms" in table[0] and "missing" in table[0]
    assert "checks: EngineStatus counter EngStatusCounter: 0 jumps, xor8: 0 bad" in out


def test_check_missing_share_and_max_age(tmp_path, capsys):
    log = write_log(tmp_path / "stops.log", vehicle_frames(seconds=4.0, stop={"Throttle": 2.0}))
    rc, out, _ = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log, "--json")
    assert rc == 0
    rows = {r["role"]: r for r in json.loads(out)["logs"][0]["roles"]}
    assert rows["throttle_deg"]["max_age_s"] == 0.05  # the map's, Throttle declares no cycle
    assert rows["throttle_deg"]["missing_share"] == pytest.approx(0.5, abs=0.03)
    assert rows["speed_rpm"]["max_age_s"] == pytest.approx(0.03)  # 3 x 10 ms
    assert rows["speed_rpm"]["missing_share"] == 0.0
    assert json.loads(out)["logs"][0]["decoder"]["missing"] > 0  # diagd's decoder agrees


def test_check_message_never_in_the_log(tmp_path, capsys):
    log = write_log(tmp_path / "nofuel.asc", vehicle_frames(seconds=1.0, drop=("Fuel",)))
    rc, out, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log)
    one_line_error(rc, err, f"message Fuel (0x1A0) never appears in {log}")
    assert "problem: message Fuel (0x1A0) never appears" in out


def test_check_multiplexed_value_never_present(tmp_path, capsys):
    log = write_log(tmp_path / "mux1.log", vehicle_frames(seconds=1.0, mux=(1,)))
    rc, _, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log)
    one_line_error(rc, err, "EngineAir.IntakeAirTemp (mat_degc) is in none of the 50",
                   "AirMux = 0 never comes")  # fmt: skip


def test_check_role_always_out_of_range(drive, tmp_path, capsys):
    p = with_map(tmp_path, ", scale = 100.0 }", " }")  # bar read as kPa: 0.5..0.7 kPa
    rc, _, err = run(capsys, "signals", "check", "--signals", p, "--dbc", VDBC, drive)
    one_line_error(rc, err, "every value of EngineAir.ManifoldPress (map_kpa)",
                   "outside the plausible 10..200 kPa")  # fmt: skip
    assert "warning: outputs.map_kpa" in err


def test_check_crc_never_right(tmp_path, capsys):
    log = write_log(tmp_path / "ids.log", vehicle_frames(seconds=1.0, fuel_ids=0x40))
    rc, _, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log)
    one_line_error(rc, err, "every Fuel frame", "fails its autosar-p2 check")


def test_check_counts_counter_jumps_and_bad_lines(tmp_path, capsys):
    frames = vehicle_frames(seconds=1.0)
    status = [i for i, m in enumerate(frames) if m.arbitration_id == 0xC9]
    del frames[status[10]]  # one EngineStatus lost: its counter jumps once
    log = write_log(tmp_path / "jump.log", frames)
    with log.open("a") as f:
        f.write("(1700000002.000000) can0 0C9#NOTHEX\n")
    rc, out, err = run(capsys, "signals", "check", "--signals", VMAP, "--dbc", VDBC, log, "--json")
    assert rc == 0, err
    rep = json.loads(out)["logs"][0]
    assert {m["message"]: m for m in rep["messages"]}["EngineStatus"]["counter_jumps"] == 1
    assert "1 bad line(s) skipped" in err


def test_check_extended_ids_match(tmp_path, drive, capsys):
    p = with_map(tmp_path, "[messages.EngineStatus]",
                 'ambient_degc = { message = "CCVS", signal = "WheelSpeed" }\n\n'
                 "[messages.EngineStatus]")  # fmt: skip
    rc, out, err = run(capsys, "signals", "check", "--signals", p, "--dbc", VDBC, drive, "--json")
    assert rc == 0, err
    rows = {r["role"]: r for r in json.loads(out)["logs"][0]["roles"]}
    assert rows["ambient_degc"]["id"] == "0x18FEF100" and rows["ambient_degc"]["frames"] == 30


def test_no_traceback_from_the_command_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe not utf-8")
    for argv in (
        ["signals", "check", "--signals", str(bad), "--dbc", str(VDBC)],
        ["signals", "suggest", "--dbc", str(tmp_path)],
        ["signals"],
    ):
        r = subprocess.run([sys.executable, "-m", "diagd", *argv], capture_output=True,
                           text=True, timeout=60, env=env)  # fmt: skip
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr and "error:" in r.stderr


def test_draft_map_checks_clean_on_the_virtual_ecu_log(tmp_path, capsys):
    import dataclasses

    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.vehicle import load_vehicle, scenario_messages

    draft = tmp_path / "draft.signals.toml"
    assert run(capsys, "signals", "suggest", "--dbc", VDBC, "--out", draft)[0] == 0
    smap, db = load_vehicle(draft, VDBC)
    _, msgs = scenario_messages(
        dataclasses.replace(load_scenario("healthy"), samples=500), smap, db
    )
    log = write_log(tmp_path / "ecu.log", msgs)
    rc, out, err = run(capsys, "signals", "check", "--signals", draft, "--dbc", VDBC, log, "--json")
    assert rc == 0, err
    rep = json.loads(out)["logs"][0]
    assert {r["role"] for r in rep["roles"]} == {"speed_rpm", "map_kpa", "mat_degc", "throttle_deg",
                                                "fuel_gps", "ambient_kpa", "ambient_degc"}  # fmt: skip
    assert all(r["missing_share"] == 0.0 and r["out_plausible"] in (0, None) for r in rep["roles"])
    assert rep["decoder"]["missing"] == 0 and rep["decoder"]["samples"] >= 490
