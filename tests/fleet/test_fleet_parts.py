"""The fleet's pieces without a cluster: vehicle names, model choice, the Parquet store (batches,
orphans, the lock), per-minute statistics and drift."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from diagd.fleet.deps import FleetError
from diagd.fleet.minutes import STAT_COLUMNS, MinuteStats
from diagd.fleet.sources import LogSource, ModelChoice, VehiclePattern, stem, vehicle_of
from diagd.fleet.store import ResultStore
from diagd.fleet.summary import drifting, log_shares


def test_vehicle_from_the_last_path_segments():
    p = VehiclePattern("{vehicle}/{date}.log")
    assert p.vehicle("/data/fleet/veh7/2024-01-01.log") == "veh7"
    assert p.fields("s3/bucket/veh7/2024-01-01.log") == {"vehicle": "veh7", "date": "2024-01-01"}
    assert p.vehicle("/data/veh7/2024-01-01.asc") is None  # the literal .log must match
    assert p.vehicle("2024-01-01.log") is None  # too few segments
    q = VehiclePattern("trucks/{vehicle}_*.log")
    assert q.vehicle("/up/trucks/KA-123_morning.log") == "KA-123"
    assert q.vehicle("/up/vans/KA-123_morning.log") is None
    src = LogSource("/up/veh9.log.gz", "file", "/up/veh9.log.gz")
    assert vehicle_of(src, None) == "veh9" == stem("veh9.log.gz")
    for bad in ("{date}.log", "{vehicle}/{vehicle}.log", "{veh icle}.log", "/"):
        with pytest.raises(FleetError):
            VehiclePattern(bad)


def test_models_dir_picks_the_vehicles_own_model(tmp_path):
    from diagd.resources import default_model_path

    npz = default_model_path()
    shutil.copy(npz, tmp_path / "veh01.npz")
    shutil.copy(npz.with_suffix(".json"), tmp_path / "veh01.json")
    (tmp_path / "veh02.npz").write_bytes(b"half a pair")  # no .json: the default
    mc = ModelChoice(None, tmp_path)
    assert mc.for_vehicle("veh01").name == "veh01"
    assert mc.for_vehicle("veh02").name == "default" == mc.for_vehicle("veh03").name
    assert mc.for_vehicle("veh01").sha256 == mc.default.sha256  # same bytes, same hash
    with pytest.raises(FleetError, match="not a folder"):
        ModelChoice(None, tmp_path / "nope")


def result(vehicle, path, sha, *, t0=1.7e9, minutes=(), error=None):
    """A task result as diagd.fleet.task.run_job returns it."""
    log = {
        "vehicle": vehicle, "path": path, "sha256": sha, "size_bytes": 10, "format": ".log",
        "first_time_s": t0, "last_time_s": t0 + 60 * max(len(minutes), 1), "frames": 100,
        "samples": 50, "frames_accepted": 100, "frames_rejected": 0, "frames_ignored": 0,
        "bad_lines": 0, "cycles": 1, "dtcs": [], "model": "default", "model_sha256": "m",
        "dbc_sha256": "d", "error": error, "wall_s": 0.1, "worker": "w",
    }  # fmt: skip
    rows = []
    for k, share in enumerate(minutes):
        row = {"cycle": 1, "minute": k, "elapsed_s": 60.0 * k, "samples": 3000, "trusted": 3000,
               "detections": 0, **dict.fromkeys(STAT_COLUMNS, 0.1)}  # fmt: skip
        row["pressure_share_hi"] = share
        row["max_share"] = max(share, 0.1)
        rows.append(row)
    return {"log": log, "events": [], "minutes": rows, "skipped": False}


def test_store_batches_orphans_and_the_lock(tmp_path):
    out = tmp_path / "res"
    with ResultStore(out) as st:
        st.write([result("a", "/l/a1.log", "h1", minutes=[0.2])], "run1")
        st.write([result("a", "/l/a2.log", None, error="setup: boom")], "run1")
        with pytest.raises(FleetError, match="in use by another diagd fleet run"):
            ResultStore(out)
    # a run killed between two renames: a residuals part without its logs part, a temp file
    (out / "residuals.parquet/part-run9-00001.parquet").write_bytes(b"partial")
    (out / "logs.parquet/.part-run9-00001.parquet.tmp").write_bytes(b"partial")
    with ResultStore(out) as st:
        assert not (out / "residuals.parquet/part-run9-00001.parquet").exists()
        assert not (out / "logs.parquet/.part-run9-00001.parquet.tmp").exists()
        shas, by_path = st.done_index()
        assert shas == {"h1"} and by_path == {"/l/a1.log": (10, "h1")}  # errors w/o hash: redo
        st.write([result("a", "/l/a2.log", "h2", minutes=[0.3])], "run2")
        cur = st.current_logs(["path", "error"]).to_pylist()
        assert sorted((r["path"], r["error"]) for r in cur) == [("/l/a1.log", None),
                                                                ("/l/a2.log", None)]  # fmt: skip
        assert st.read("logs").num_rows == 3  # every attempt is kept
    import pyarrow.parquet as pq

    t = pq.read_table(out / "residuals.parquet")
    assert t.num_rows == 2 and str(t.schema.field("time").type) == "timestamp[us, tz=UTC]"


def test_drift_is_a_share_rising_over_the_logs(tmp_path):
    with ResultStore(tmp_path / "res") as st:
        for k, share in enumerate([0.2, 0.35, 0.5, 0.7]):
            st.write([result("drifter", f"/d/{k}.log", f"d{k}", t0=1.7e9 + 86400 * k,
                             minutes=[share, share + 0.02])], "r")  # fmt: skip
        for k, share in enumerate([0.4, 0.3, 0.45, 0.35]):
            st.write([result("steady", f"/s/{k}.log", f"s{k}", t0=1.7e9 + 86400 * k,
                             minutes=[share])], "r")  # fmt: skip
        st.write([result("young", "/y/0.log", "y0", minutes=[0.9])], "r")  # one log: no trend
        shares = log_shares(st)
        assert [r["path"] for r in shares["drifter"]] == [f"/d/{k}.log" for k in range(4)]
        got = drifting(shares)
    assert [d["vehicle"] for d in got] == ["drifter"]
    assert got[0]["share"] == "pressure_share_hi" and got[0]["logs"] == 4
    assert got[0]["rise"] == pytest.approx(0.5, abs=0.1)


def test_minute_stats_split_minutes_and_cycles():
    ms = MinuteStats(hi=[0.1, 0.1, 0.1], lo=[0.2, 0.2, 0.2], combined=0.5)

    class V:  # VerdictArrays' fields used
        def __init__(self, n, value):
            self.residuals = np.full((n, 3), value)
            self.combined = np.full(n, abs(value) * 3**0.5)
            self.detected = np.zeros(n, bool)
            self.warming_up = np.arange(n) < 5

    ms.set_origin(100.0)
    t = 100.0 + 0.02 * np.arange(4000)  # 80 s: minutes 0 and 1
    ms.write_arrays(t, V(4000, 0.05))
    ms.set_origin(50.0)  # time went back: a new cycle, its own rows
    ms.write_arrays(50.0 + 0.02 * np.arange(100), V(100, -0.1))
    rows = ms.close()
    assert [(r["cycle"], r["minute"], r["samples"]) for r in rows] == [
        (1, 0, 3000), (1, 1, 1000), (2, -1, 100)
    ]  # fmt: skip
    assert rows[0]["trusted"] == 2995 and rows[1]["trusted"] == 1000
    assert rows[0]["speed_share_hi"] == pytest.approx(0.5)
    assert rows[0]["speed_share_lo"] == 0.0
    assert rows[2]["speed_share_lo"] == pytest.approx(0.5)
    assert rows[2]["trusted"] == 95


def test_plan_names_a_path_outside_the_pattern_as_a_setup_error():
    from diagd.fleet import runner, sources

    srcs = [
        LogSource("/up/trucks/t1.log", "file", "/up/trucks/t1.log", 5),
        LogSource("/up/vans/v1.log", "file", "/up/vans/v1.log", 5),
    ]
    items = list(
        runner.plan(
            srcs,
            pattern=VehiclePattern("trucks/{vehicle}.log"),
            models=sources.ModelChoice(None, None),
            dbc=sources.dbc_blob(None),
            done=set(),
            by_path={"/up/trucks/t1.log": (5, "abc")},
        )
    )
    job, row = items
    assert job.vehicle == "t1" and job.expected_sha256 == "abc"  # hashed again, skipped if equal
    assert row["log"]["sha256"] is None  # no hash: the next run tries again
    assert "does not match --vehicle-from 'trucks/{vehicle}.log'" in row["log"]["error"]


def test_listing_problems_are_one_fleet_error(tmp_path):
    import importlib.util

    from diagd.fleet.sources import expand_sources

    with pytest.raises(FleetError, match="no such log or folder"):
        expand_sources([str(tmp_path / "nope.log")])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(FleetError, match="no logs in"):
        expand_sources([str(tmp_path)])  # a folder holds logs by suffix only
    if importlib.util.find_spec("s3fs") is None:
        with pytest.raises(FleetError, match="s3fs"):
            expand_sources(["s3://bucket/logs/"])
