"""record(): candump -L logs read back by python-can, other formats, truth CSV, determinism."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from diagd.schema import TRUTH_COLUMNS
from virtual_ecu.frames import DEFAULT_START_TIME, messages
from virtual_ecu.record import RecordError, record
from virtual_ecu.scenario import FaultSpec, Scenario, load_scenario
from virtual_ecu.simulate import simulate

SC = Scenario(
    name="rec",
    samples=200,
    seed=4,
    faults=(FaultSpec("map_sensor", 50, 80, 0.2), FaultSpec("injector", 120, 150, 0.1)),
)


def test_log_is_candump_L_and_reads_back_with_python_can(tmp_path):
    out = tmp_path / "run.log"
    summary = record(SC, out)
    assert summary.frames == 400 and summary.samples == 200 and summary.clipped == 0
    lines = out.read_text().splitlines()
    assert lines[0].startswith(f"({DEFAULT_START_TIME:.6f}) vcan0 100#")
    assert lines[1].startswith("(1700000000.000300) vcan0 101#")
    assert all(len(line.split("#")[1]) == 16 for line in lines)
    got = list(can.LogReader(str(out)))
    want = list(messages(simulate(SC)))
    assert len(got) == len(want) == 400
    prof = e2e_profiles(load_database())
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        assert g.arbitration_id == w.arbitration_id == (AIRPATH_ID if k % 2 == 0 else ACTUATION_ID)
        assert bytes(g.data) == bytes(w.data)
        assert g.timestamp == pytest.approx(w.timestamp, abs=1e-6)
        assert g.channel == "vcan0" and not g.is_extended_id
        assert prof[g.arbitration_id].check(g.data)


def test_same_scenario_and_seed_same_bytes(tmp_path):
    a, b, c = tmp_path / "a.log", tmp_path / "b.log", tmp_path / "c.log"
    record(SC, a, tmp_path / "a.csv")
    record(SC, b, tmp_path / "b.csv")
    record(SC.with_seed(5), c)
    assert a.read_bytes() == b.read_bytes()
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_truth_csv_columns_and_windows(tmp_path):
    truth = tmp_path / "truth.csv"
    record(SC, tmp_path / "run.log", truth)
    with open(truth, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == TRUTH_COLUMNS == ("sample", "time_s", "fault", "magnitude")
    assert len(rows) == 200
    assert [int(r["sample"]) for r in rows] == list(range(200))
    assert float(rows[10]["time_s"]) == pytest.approx(0.2)
    assert rows[49]["fault"] == "none" and rows[50]["fault"] == "map_sensor"
    assert rows[79]["fault"] == "map_sensor" and rows[80]["fault"] == "none"
    assert float(rows[60]["magnitude"]) == 0.2 and float(rows[130]["magnitude"]) == 0.1
    assert rows[130]["fault"] == "injector" and float(rows[0]["magnitude"]) == 0.0


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".trc"])
def test_other_python_can_formats(tmp_path, suffix):
    out = tmp_path / f"run{suffix}"
    record(SC, out)
    got = list(can.LogReader(str(out)))
    want = list(messages(simulate(SC)))
    assert len(got) == 400
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in want]
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in want]


def test_start_time_and_channel_options(tmp_path):
    out = tmp_path / "run.log"
    record(SC, out, start_time=10.0, channel="can1")
    first = out.read_text().splitlines()[0]
    assert first.startswith("(10.000000) can1 100#")


def test_unwritable_or_unknown_outputs(tmp_path):
    with pytest.raises(RecordError, match="nodir"):
        record(SC, tmp_path / "nodir" / "run.log")
    with pytest.raises(RecordError, match=r"run\.xyz"):
        record(SC, tmp_path / "run.xyz")


def test_paper_recording_matches_the_builtin(tmp_path):
    out = tmp_path / "paper.log"
    s = record(load_scenario("paper"), out)
    assert s.frames == 12000 and len(out.read_text().splitlines()) == 12000


@pytest.mark.slow
def test_console_script_record_is_identical_across_processes(tmp_path):
    script = Path(sys.executable).with_name("virtual-ecu")
    outs = []
    for i, hashseed in enumerate(("1", "2")):
        out = tmp_path / f"p{i}.log"
        subprocess.run(
            [str(script), "record", "--scenario", "paper", "--out", str(out)],
            check=True,
            capture_output=True,
            env={**os.environ, "PYTHONHASHSEED": hashseed},
            timeout=120,
        )
        outs.append(out.read_bytes())
    record(load_scenario("paper"), tmp_path / "lib.log")
    assert outs[0] == outs[1] == (tmp_path / "lib.log").read_bytes()


def test_log_gz_is_candump_and_reproducible(tmp_path):
    import gzip

    a, b, plain = tmp_path / "a.log.gz", tmp_path / "b.log.gz", tmp_path / "p.log"
    record(SC, a)
    record(SC, b)
    record(SC, plain)
    assert a.read_bytes() == b.read_bytes()
    assert gzip.decompress(a.read_bytes()) == plain.read_bytes()
    assert len(list(can.LogReader(str(a)))) == 400


def test_directory_and_missing_writer_are_record_errors(tmp_path):
    with pytest.raises(RecordError, match="directory"):
        record(SC, tmp_path)
    try:
        import asammdf  # noqa: F401
    except ImportError:
        with pytest.raises(RecordError, match=r"run\.mf4"):
            record(SC, tmp_path / "run.mf4")
