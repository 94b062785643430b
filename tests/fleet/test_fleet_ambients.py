"""`--ambients` and the fixed `--ambient-kpa/--ambient-degc` of `diagd fleet`: the CSV's rules
and errors (unit), and end to end on the shared cluster: a model trained for other ambients,
a log driven at 1,500 m, the fleet's verdicts those of `diagd replay --ambient-kpa`."""

from __future__ import annotations

import dataclasses
import json

import pytest

from diagd.cli import main
from diagd.fleet.ambients import Ambient, AmbientTable
from diagd.fleet.deps import FleetError
from tests.fleet.test_fleet_run import PATTERN, fleet, rows


def table(tmp_path, text: str, **kw) -> AmbientTable:
    p = tmp_path / "amb.csv"
    p.write_text(text)
    return AmbientTable(p, **kw)


def test_a_log_takes_its_own_row_then_its_vehicles_then_the_fixed_value(tmp_path):
    t = table(
        tmp_path,
        "vehicle,log,ambient_kpa,ambient_degc\n"
        "van-07,,84.5,\n"
        ",uploads/van-07/a.log,,-4\n"
        ",b.log,95,30\n"
        "\n",  # a blank line is no row
        default=Ambient(101.3, 20.0),
    )
    assert t.for_log("uploads/van-07/a.log", "van-07") == Ambient(84.5, -4.0)
    assert t.for_log("s3://bucket/van-07/b.log", "van-07") == Ambient(95.0, 30.0)  # by name
    assert t.for_log("uploads/van-07/c.log", "van-07") == Ambient(84.5, 20.0)
    assert t.for_log("uploads/car-01/c.log", "car-01") == Ambient(101.3, 20.0)
    assert AmbientTable().for_log("x.log", "v") == Ambient()  # nothing known


def test_columns_in_any_order_and_some_left_out(tmp_path):
    t = table(tmp_path, "ambient_degc , vehicle\n-10,van-07\n")
    assert t.for_log("x.log", "van-07") == Ambient(None, -10.0)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty"),
        ("vehicle,pressure\nv,84\n", "line 1: the header names"),
        ("vehicle,vehicle,ambient_kpa\n", "each once"),
        ("ambient_kpa,ambient_degc\n84,3\n", "needs a vehicle or log column"),
        ("vehicle,log\nv,\n", "needs a vehicle or log column and ambient_kpa"),
        ("vehicle,ambient_kpa\nv\n", "line 2: 1 cells, the header has 2"),
        ("vehicle,log,ambient_kpa\nv,a.log,84\n", "line 2: name a vehicle or a log"),
        ("vehicle,log,ambient_kpa\n,,84\n", "line 2: name a vehicle or a log"),
        ("vehicle,ambient_kpa\nv,84\nw,eighty\n", "line 3: ambient_kpa 'eighty' is not a number"),
        ("vehicle,ambient_kpa\nv,120\n", "in 50..110 kPa"),
        ("vehicle,ambient_degc\nv,nan\n", "in -50..60 degC"),
        ("vehicle,ambient_kpa\nv,84\nv,90\n", "line 3: 'v' given twice"),
    ],
)
def test_a_bad_file_names_the_line_and_what_is_wrong(tmp_path, text, message):
    with pytest.raises(FleetError, match=message):
        table(tmp_path, text)


def test_an_unreadable_file_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "amb.csv"
    bad.write_bytes(b"vehicle,ambient_kpa\n\xff\xfe,84\n")
    rc = main(["fleet", str(tmp_path), "--out", str(tmp_path / "r"), "--ambients", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and "--ambients" in err and "cannot read it" in err
    assert len(err.strip().splitlines()) == 1
    rc = main(["fleet", str(tmp_path), "--out", str(tmp_path / "r"), "--ambients",
               str(tmp_path / "missing.csv")])  # fmt: skip
    assert rc == 2 and "missing.csv" in capsys.readouterr().err


@pytest.fixture(scope="module")
def altitude(tmp_path_factory):
    """(model file trained at sea level with its ambient, folder veh09/day.log of a healthy
    drive held at 84.5 kPa, about 1,500 m)."""
    from diagd.diagnosis.train import train_diagnoser
    from virtual_ecu.cli import main as vecu
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    tmp = tmp_path_factory.mktemp("altitude")
    healthy = load_scenario("healthy")
    runs = [simulate(dataclasses.replace(healthy, seed=s)) for s in (61, 62)]
    diag, _ = train_diagnoser(runs, ambient_kpa=101.3)
    model = diag.save(tmp / "sea.npz")
    toml = tmp / "high.toml"
    toml.write_text(
        'name = "high"\nsamples = 3000\nsample_time = 0.02\nseed = 64\n'
        '[excitation]\nthrottle_deg = [20.0, 60.0]\nhold_s = [0.2, 2.0]\nfuel = "feedforward"\n'
        "fuel_gps = [0.5, 3.0]\nfuel_trim = 0.03\n"
        "[ambient]\npressure_kpa = [84.5, 84.5]\n"
    )
    logs = tmp / "logs"
    (logs / "veh09").mkdir(parents=True)
    assert vecu(["record", "-s", str(toml), "--out", str(logs / "veh09" / "day.log")]) == 0
    return model, logs


def _detections(out) -> int:
    return sum(r["detections"] for r in rows(out, "residuals"))


def test_the_fleet_replays_each_log_at_its_ambient(altitude, cluster, tmp_path, capsys):
    model, logs = altitude
    log = logs / "veh09" / "day.log"
    assert main(["replay", str(log), "--model", str(model), "--ambient-kpa", "84.5", "--json"]) == 0
    want = json.loads(capsys.readouterr().out)
    amb = tmp_path / "amb.csv"
    amb.write_text("vehicle,ambient_kpa\nveh09,84.5\n")
    runs = {}
    for name, extra in (("known", ["--ambients", amb]), ("unknown", [])):
        out = tmp_path / name
        rc, _, err = fleet(logs, "--out", out, "--scheduler", cluster[1], "--model", model,
                           "--vehicle-from", PATTERN, "-q", *extra, capsys=capsys)  # fmt: skip
        assert rc == 0, err
        (row,) = rows(out, "logs")
        assert row["error"] is None
        runs[name] = (row, _detections(out))
    known, unknown = runs["known"], runs["unknown"]
    assert (known[0]["ambient_kpa"], known[0]["ambient_degc"]) == (84.5, None)
    assert unknown[0]["ambient_kpa"] is None
    assert sorted(d["code"] for d in known[0]["dtcs"]) == sorted(d["code"] for d in want["dtcs"])
    assert known[0]["samples"] == want["samples"]
    # 17 % less manifold pressure reads as a fault unless the ambient is known
    assert known[1] < 0.2 * unknown[1] and unknown[1] > 100


def test_ambients_for_a_model_without_compensation_are_said_to_be_ignored(altitude, cluster,
                                                                          tmp_path, capsys):  # fmt: skip
    _, logs = altitude
    rc, _, err = fleet(logs, "--out", tmp_path / "r", "--scheduler", cluster[1],
                       "--ambient-kpa", "84.5", "-q", capsys=capsys)  # fmt: skip
    assert rc == 0
    assert "ignored for logs of the default model" in err


def test_results_of_a_diagd_before_the_ambient_columns_still_read(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from diagd.fleet.store import LOGS, ResultStore

    old = pa.schema([f for f in LOGS if f.name not in ("ambient_kpa", "ambient_degc")])
    (tmp_path / "logs.parquet").mkdir()
    row = {"run": "r0", "vehicle": "v", "path": "a.log", "sha256": "0" * 64, "frames": 3}
    pq.write_table(pa.Table.from_pylist([row], schema=old),
                   tmp_path / "logs.parquet" / "part-r0-00001.parquet")  # fmt: skip
    got = ResultStore(tmp_path, lock=False).read("logs").to_pylist()
    assert [(r["path"], r["frames"], r["ambient_kpa"], r["ambient_degc"]) for r in got] == [
        ("a.log", 3, None, None)
    ]
