"""The whole chain on a vehicle's own DBC (docs/examples/vehicle): nothing like engine.dbc.

Big-endian signals, a multiplexed message, 10/20/100 ms periods and one without a declared
period, an XOR checksum, AUTOSAR profile 2 with 16 data IDs, a message without protection, bar
and %, and IDs colliding with diagd's defaults (0x6F0, 0x7E1), so the map's [tx] and [uds] move
them. Recorded by `virtual-ecu record --signals`, trained by `diagd train --signals`, replayed,
evaluated and run live on python-can's virtual bus: real logs, real cantools, real udsoncan.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from pathlib import Path

import can
import pytest

from diagd.cli import main
from diagd.dtc.table import decode_dtc

ecu_main = pytest.importorskip("virtual_ecu.cli").main

ROOT = Path(__file__).resolve().parents[2]
VEH = ROOT / "docs" / "examples" / "vehicle"
DBC = VEH / "vehicle.dbc"
SIGNALS = VEH / "vehicle.signals.toml"
FIVE = {"P0336", "P0106", "P0111", "P026C", "P2279"}
_channels = itertools.count()


def _record(out: Path, scenario: str, seed: int | None = None, truth: Path | None = None):
    argv = ["record", "--scenario", scenario, "--signals", str(SIGNALS), "--dbc", str(DBC)]
    argv += ["--out", str(out)] + (["--seed", str(seed)] if seed is not None else [])
    argv += ["--truth", str(truth)] if truth is not None else []
    assert ecu_main(argv) == 0


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """Five 2-minute healthy logs, the paper's five faults, and a model trained on them."""
    d = tmp_path_factory.mktemp("vehicle")
    for seed in (11, 12, 13, 14, 15):
        _record(d / f"h{seed}.log", "healthy", seed)
    _record(d / "run.log", "paper", truth=d / "truth.csv")
    argv = ["train", "--signals", str(SIGNALS), "--dbc", str(DBC), "--healthy"]
    argv += [str(d / f"h{s}.log") for s in (11, 12, 13, 14, 15)]
    argv += ["--faults", str(d / "run.log"), "--truth", str(d / "truth.csv")]
    argv += ["--out", str(d / "veh"), "--budget", "8"]
    assert main(argv) == 0
    return d


def _replay_json(capsys, *argv):
    rc = main(["replay", "--json", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if rc == 0 else None), err


def test_the_model_keeps_the_map_and_the_dbc(vehicle):
    import hashlib

    meta = json.loads((vehicle / "veh.json").read_text())
    assert meta["format_version"] == 3
    assert meta["signals"]["outputs"]["map_kpa"] == {
        "message": "EngineAir",
        "signal": "ManifoldPress",
        "scale": 100.0,
    }
    assert meta["dbc_sha256"] == hashlib.sha256(DBC.read_bytes()).hexdigest()


def test_replay_of_the_five_faults_sets_all_five_dtcs_and_no_other(vehicle, capsys, tmp_path):
    trace = tmp_path / "t.csv"
    rc, out, err = _replay_json(
        capsys, "--dbc", DBC, "--model", vehicle / "veh", vehicle / "run.log", "--trace", trace
    )
    assert rc == 0, err
    assert {d["code"] for d in out["dtcs"] if "confirmedDTC" in d["bits"]} == FIVE
    assert {d["code"] for d in out["dtcs"]} == FIVE
    assert out["decoder"]["rejected"] == 0 and out["samples"] == 6000
    # The trace is on the 20 ms grid from the first complete sample: it lines up with the
    # truth CSV row by row.
    rows = trace.read_text().splitlines()
    head = rows[0].split(",")
    first, last = (dict(zip(head, r.split(","), strict=False)) for r in (rows[1], rows[-1]))
    assert int(first["sample"]) == 0 and int(last["sample"]) == 5999
    step = (float(last["time_s"]) - float(first["time_s"])) / 5999
    assert step == pytest.approx(0.02, abs=1e-9)


def test_evaluate_on_the_vehicle_scores_like_the_field(vehicle, capsys):
    rc = main(
        ["evaluate", str(vehicle / "run.log"), "--truth", str(vehicle / "truth.csv"),
         "--model", str(vehicle / "veh"), "--dbc", str(DBC), "--json"]
    )  # fmt: skip
    out, err = capsys.readouterr()
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["tdr"] >= 0.9 and rep["far_settled"] <= 0.001
    # the detectability estimate train made on healthy data, shown by evaluate
    det = {c["channel"]: c for c in rep["detectability"]["channels"]}
    assert det["speed"]["min_fault"] is not None and 0 < det["speed"]["delay_s"] < 2.0
    assert rep["isolation_accuracy"] >= 0.9


def test_a_vehicle_model_refuses_another_dbc_in_one_line(vehicle, capsys):
    for argv in (
        ["replay", "--model", str(vehicle / "veh"), str(vehicle / "run.log")],  # engine.dbc
        ["evaluate", str(vehicle / "run.log"), "--truth", str(vehicle / "truth.csv"),
         "--model", str(vehicle / "veh")],
        ["monitor", "-i", "virtual", "-c", "refuse", "--model", str(vehicle / "veh"), "--once"],
        ["-i", "virtual", "-c", "refuse", "--model", str(vehicle / "veh"), "--duration", "1"],
    ):  # fmt: skip
        try:
            rc = main(argv)
        except SystemExit as exc:  # the run commands' start-up errors exit from deep inside
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2
        assert "made for another DBC" in err and "--dbc" in err and err.count("\n") == 1, err


@pytest.mark.slow
def test_twenty_healthy_minutes_raise_no_dtc(vehicle, capsys):
    (vehicle / "h20.toml").write_text('name = "healthy20"\nsamples = 60000\nseed = 99\n')
    _record(vehicle / "h20.log", str(vehicle / "h20.toml"))
    rc, out, err = _replay_json(
        capsys, "--dbc", DBC, "--model", vehicle / "veh", vehicle / "h20.log"
    )
    assert rc == 0, err
    assert out["samples"] == 60000 and out["dtcs"] == []


# --------------------------------------------------------------------------- bad maps


def _bad_map(tmp_path, old: str, new: str) -> Path:
    text = SIGNALS.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new))
    return p


def _train_refused(vehicle, smap: Path, capsys) -> str:
    argv = ["train", "--signals", str(smap), "--dbc", str(DBC), "--healthy"]
    argv += [str(vehicle / "h11.log"), "--out", str(vehicle / "never"), "--budget", "0"]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("diagd: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert not (vehicle / "never.npz").exists()
    return err


def test_unknown_signal_is_named_with_its_nearest_matches(vehicle, tmp_path, capsys):
    p = _bad_map(tmp_path, 'signal = "EngSpeed"', 'signal = "EngineSpeed"')
    err = _train_refused(vehicle, p, capsys)
    assert "EngineStatus has no signal 'EngineSpeed'" in err and "EngSpeed" in err


def test_a_message_the_log_never_carries(vehicle, tmp_path, capsys):
    p = _bad_map(
        tmp_path,
        'fuel_gps = { message = "Fuel", signal = "FuelFlow", scale = 0.001 }',
        'fuel_gps = { message = "Ambient", signal = "BaroPress" }',
    )
    err = _train_refused(vehicle, p, capsys)
    assert "message Ambient (0x3F0) never appears" in err


def test_a_signal_always_out_of_range(vehicle, tmp_path, capsys):
    # kPa read as bar x 100 once more: 10,000 kPa, beyond the plausible range every time
    p = _bad_map(tmp_path, "scale = 100.0 }", "scale = 10000.0 }")
    err = _train_refused(vehicle, p, capsys)
    assert "EngineAir" in err and "ManifoldPress" in err and "outside" in err


def test_a_scale_of_zero(vehicle, tmp_path, capsys):
    p = _bad_map(tmp_path, "scale = 0.9 }", "scale = 0 }")
    err = _train_refused(vehicle, p, capsys)
    assert "inputs.throttle_deg.scale is 0" in err


# --------------------------------------------------------------------------- live

LIVE_SCENARIO = """name = "live"
samples = 900
seed = 3
[[fault]]
kind = "speed_sensor"
start = 400
stop = 850
magnitude = 0.1
"""


@pytest.mark.slow
def test_live_daemon_on_the_virtual_bus_speaks_the_moved_ids(vehicle, tmp_path):
    """`diagd` itself (the CLI's main) against the vehicle's frames sent in real time on
    python-can's virtual bus (grid sampling runs on frame time): the DTC on the map's 0x5F0,
    UDS on 0x7E0 -> 0x7E8 answered to udsoncan."""
    from diagd.uds.config import UdsConfig
    from diagd.uds.tester import UdsTester
    from virtual_ecu.broadcast import broadcast
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.vehicle import VehicleEncoder, load_vehicle

    (tmp_path / "live.toml").write_text(LIVE_SCENARIO)
    scenario = load_scenario(str(tmp_path / "live.toml"))
    channel = f"vehicle-live-{next(_channels)}"
    events = tmp_path / "events.jsonl"
    ecu = can.Bus(interface="virtual", channel=channel)
    tester_bus = can.Bus(interface="virtual", channel=channel)
    answers: dict = {}

    def drive():
        deadline = time.monotonic() + 20
        while not (events.is_file() and '"started"' in events.read_text()):
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
        broadcast(ecu, scenario, speed=1.0, vehicle=VehicleEncoder(*load_vehicle(SIGNALS, DBC)))
        notifier = can.Notifier(tester_bus, [])
        cfg = UdsConfig(physical_rxid=0x7E0, physical_txid=0x7E8, functional_rxid=0x7DF)
        with UdsTester(tester_bus, notifier, config=cfg) as t:
            resp = t.client.get_dtc_by_status_mask(0x08)
            answers["dtcs"] = {decode_dtc(d.id)[0] for d in resp.service_data.dtcs}
        notifier.stop()

    th = threading.Thread(target=drive)
    th.start()
    try:
        rc = main(
            ["-i", "virtual", "-c", channel, "--dbc", str(DBC), "--model", str(vehicle / "veh"),
             "--store", str(tmp_path / "dtc.sqlite3"), "--events", str(events),
             "--duration", "22", "-q"]
        )  # fmt: skip
    finally:
        th.join()
        ecu.shutdown()
        tester_bus.shutdown()
    assert rc == 0
    recs = [json.loads(line) for line in events.read_text().splitlines()]
    stopped = next(r for r in recs if r["event"] == "stopped")
    assert stopped["samples"] >= 880 and stopped["frames_rejected"] == 0
    assert stopped["bus_rejected"] == 0 and 0 <= stopped["samples_held"] < stopped["samples"]
    # while the engine ran: the speed sensor's DTC and nothing else; U0100 once it stopped
    lost = next(r["time_s"] for r in recs if r["event"] == "communication_lost")
    changes = [r for r in recs if r["event"] == "dtc_status" and r["time_s"] < lost]
    confirmed = {r["code"] for r in changes if r["new_status"] & 0x08}
    assert confirmed == {"P0336"}
    assert "P0336" in answers["dtcs"] and answers["dtcs"] <= {"P0336", "U0100"}  # U0100: a race
    assert not [r for r in recs if r["event"] == "bad_frames"]


def test_trace_counts_grid_steps_across_missing_samples(vehicle, capsys, tmp_path):
    """EngineAir silent for 0.5 s: those grid steps are missing, and the trace's ``sample``
    still counts grid steps, so it lines up with the truth CSV row for row."""
    lines = (vehicle / "run.log").read_text().splitlines()
    t0 = float(lines[0][1:18])
    keep = [ln for ln in lines if not (" 6F0#" in ln and 30.0 <= float(ln[1:18]) - t0 < 30.5)]
    (tmp_path / "gap.log").write_text("\n".join(keep) + "\n")
    trace = tmp_path / "t.csv"
    rc, out, err = _replay_json(
        capsys, "--dbc", DBC, "--model", vehicle / "veh", tmp_path / "gap.log", "--trace", trace
    )
    assert rc == 0, err
    rows = [r.split(",") for r in trace.read_text().splitlines()[1:]]
    samples = [int(r[0]) for r in rows]
    times = [float(r[1]) for r in rows]
    assert len(rows) < 6000 - 20 and samples[-1] == 5999  # steps missing, numbering kept
    assert all(k == round((t - times[0]) / 0.02) for k, t in zip(samples, times, strict=True))


def test_fleet_diagnoses_a_vehicle_log_with_its_model(vehicle):
    from diagd.fleet.diagnose import diagnose_log

    res = diagnose_log(vehicle / "run.log", model=vehicle / "veh", dbc=DBC)
    assert {d["code"] for d in res.dtcs} == FIVE and res.samples == 6000 and res.rejected == 0
    assert res.minutes  # the per-minute residual rows of the Parquet table
