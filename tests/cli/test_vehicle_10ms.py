"""A second vehicle, nothing like the example one (tests/cli/data/vehicle10ms.*): every message
every 10 ms and a 10 ms diagnosis period, a float32 speed, hPa with an offset, kelvin, a
throttle fraction, kg/h fuel, an extended ID, alive counters and no CRC. The default preset's
settings are in 20 ms samples; at 10 ms the filters keep their time constants and the warm-up
and the false-alarm calibration count seconds, not samples. Measured before that: per-sample
detection 0.84 with the MAP fault found after 5 s, false alarms 0.011 after settling, the
healthy data taken for twice its length; after: 0.96, 0.21 s, 0. The structure search starts
from the default lags stretched to the same time span: with 8 candidates detection 0.93 (from
the 20 ms lags: 0.78)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from diagd.cli import main
from diagd.diagnosis.train import DefaultSettings, train_diagnoser
from virtual_ecu.cli import main as ecu_main
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

DATA = Path(__file__).resolve().parent / "data"
DBC, SIGNALS = DATA / "vehicle10ms.dbc", DATA / "vehicle10ms.signals.toml"
FIVE = {"P0336", "P0106", "P0111", "P026C", "P2279"}
HEALTHY = 'name = "h10ms"\nsamples = 12000\nsample_time = 0.01\nseed = 1\n'
FAULTS = 'name = "f10ms"\nsamples = 12000\nsample_time = 0.01\nseed = SEED\n' + "".join(
    f'[[fault]]\nkind = "{k}"\nstart = {a}\nstop = {a + 600}\nmagnitude = {m}\n'
    for k, a, m in (("speed_sensor", 6000, 0.1), ("map_sensor", 7200, 0.1),
                    ("mat_sensor", 8400, 0.1), ("injector", 9600, 0.15),
                    ("air_leak", 10800, 0.15))
)  # fmt: skip


def test_at_10_ms_the_settings_keep_their_time_constants():
    sc = load_scenario("healthy")
    runs = [simulate(sc.with_seed(s)) for s in (1, 2)]
    d20, _ = train_diagnoser(runs)
    d10, rep = train_diagnoser(runs, sample_time_s=0.01)
    s = DefaultSettings()
    assert d20.detector.filter_x == s.filter_x and d20.warmup_samples == s.warmup_samples
    assert d10.detector.filter_x == pytest.approx(s.filter_x**0.5)
    assert d10.class_filter_x == pytest.approx(s.class_filter_x**0.5)
    assert d10.warmup_samples == 2 * s.warmup_samples  # 3 s either way
    # the regressors reach as far back in time: speed's output lag 2 (40 ms) -> 2..4, its first
    # lag kept (no output one sample back)
    assert d20.model.config.y_lags[0] == (2,) and d10.model.config.y_lags[0] == (2, 3, 4)
    assert d10.model.config.u_lags[0] == (1, 2, 3, 4)
    assert d10.model.config.u_lags[1] == (0, 1, 2)


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    d = tmp_path_factory.mktemp("veh10")
    (d / "h.toml").write_text(HEALTHY)
    for name, seed in (("f", 7), ("g", 8)):
        (d / f"{name}.toml").write_text(FAULTS.replace("SEED", str(seed)))
    base = ["record", "--signals", str(SIGNALS), "--dbc", str(DBC)]
    for seed in (11, 12, 13, 14, 15):
        argv = base + ["-s", str(d / "h.toml"), "--seed", str(seed), "-o", str(d / f"h{seed}.log")]
        assert ecu_main(argv) == 0
    for name in ("f", "g"):
        argv = base + ["-s", str(d / f"{name}.toml"), "-o", str(d / f"{name}.log")]
        assert ecu_main(argv + ["--truth", str(d / f"{name}.csv")]) == 0
    argv = ["train", "--signals", str(SIGNALS), "--dbc", str(DBC), "--healthy"]
    argv += [str(d / f"h{s}.log") for s in (11, 12, 13, 14, 15)]
    argv += ["--faults", str(d / "f.log"), "--truth", str(d / "f.csv")]
    assert main(argv + ["--out", str(d / "veh"), "--budget", "8"]) == 0
    return d


@pytest.mark.slow
def test_a_10_ms_vehicle_trains_and_scores_like_the_20_ms_one(vehicle, capsys):
    meta = json.loads((vehicle / "veh.json").read_text())
    cal = meta["info"]["calibration"]
    # five 2-minute logs (less the warm-ups) of the running model's residuals: not the 20
    # minutes that 20 ms samples would make of them
    assert 0.15 < cal["healthy_hours"] < 0.17, cal
    capsys.readouterr()
    rc = main(["evaluate", str(vehicle / "g.log"), "--truth", str(vehicle / "g.csv"),
               "--model", str(vehicle / "veh"), "--dbc", str(DBC), "--json"])  # fmt: skip
    out, err = capsys.readouterr()
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["tdr"] >= 0.9 and rep["far_settled"] <= 0.001 and rep["isolation_accuracy"] >= 0.9
    assert rep["settle_samples"] == 300  # 3 s at 10 ms
    starts = {e["fault"]: e["start_s"] for e in rep["events"]}
    assert starts["speed_sensor"] == pytest.approx(60.0)  # sample 6000 at 10 ms
    mapf = next(e for e in rep["events"] if e["fault"] == "map_sensor")
    assert mapf["delay_s"] < 1.0
    rc = main(["replay", "--json", "--model", str(vehicle / "veh"), "--dbc", str(DBC),
               str(vehicle / "g.log")])  # fmt: skip
    out, err = capsys.readouterr()
    assert rc == 0, err
    dtcs = json.loads(out)["dtcs"]
    assert {x["code"] for x in dtcs if "confirmedDTC" in x["bits"]} == FIVE
    assert np.isfinite(meta["signals"]["sample_time"]) and meta["signals"]["sample_time"] == 0.01
