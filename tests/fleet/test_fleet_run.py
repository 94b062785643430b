"""`diagd fleet` end to end on a LocalCluster of 2 processes: the same DTCs and counts as
serial `diagd replay`, failing logs as error rows, resume, memory:// URLs, clear errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from diagd.cli import main

ROOT = Path(__file__).resolve().parents[2]
PATTERN = "{vehicle}/{date}.*"


def fleet(*args, capsys=None) -> tuple[int, str, str]:
    rc = main(["fleet", *map(str, args)])
    out, err = capsys.readouterr() if capsys is not None else ("", "")
    return rc, out, err


def replay_json(path: Path, capsys, events: Path | None = None) -> dict:
    extra = ["--events", str(events)] if events is not None else []
    assert main(["replay", str(path), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def rows(out: Path, table: str) -> list[dict]:
    return pq.read_table(out / f"{table}.parquet").to_pylist()


@pytest.fixture(scope="module")
def results(fleet_logs, cluster, tmp_path_factory):
    """One fleet run over the five logs on the shared cluster: (RESULTS, JSON output)."""
    out = tmp_path_factory.mktemp("results")
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["fleet", str(fleet_logs), "--out", str(out), "--scheduler", cluster[1],
                   "--vehicle-from", PATTERN, "--json"])  # fmt: skip
    assert rc == 0
    return out, json.loads(buf.getvalue())


def test_each_log_gives_what_serial_replay_gives(results, fleet_logs, capsys, tmp_path):
    out, js = results
    logs = {r["path"]: r for r in rows(out, "logs")}
    assert len(logs) == 5 and js["run"]["diagnosed"] == 5 and js["run"]["failed"] == 0
    events = rows(out, "dtc_events")
    serial_confirmed = set()
    for k, (path, row) in enumerate(logs.items()):
        ev_file = tmp_path / f"events{k}.jsonl"
        want = replay_json(Path(path), capsys, ev_file)
        assert row["error"] is None
        assert row["vehicle"] == Path(path).parent.name
        assert row["frames"] == want["frames"] and row["samples"] == want["samples"]
        assert row["frames_accepted"] == want["decoder"]["accepted"]
        assert row["frames_rejected"] == want["decoder"]["rejected"]
        assert [(d["code"], d["status"], d["occurrence"]) for d in row["dtcs"]] == [
            (d["code"], d["status"], d["occurrence"]) for d in want["dtcs"]
        ]
        serial = [json.loads(x) for x in ev_file.read_text().splitlines()]
        serial = [(e["code"], e["old_status"], e["new_status"], round(e["time_s"], 6))
                  for e in serial if e["event"] == "dtc_status"]  # fmt: skip
        mine = [(e["code"], e["old_status"], e["new_status"], round(e["time"].timestamp(), 6))
                for e in events if e["path"] == path]  # fmt: skip
        assert mine == serial
        serial_confirmed |= {d["code"] for d in want["dtcs"] if "confirmedDTC" in d["bits"]}
    # absolute stamps: UTC times; elapsed counts from the log's first frame
    first = next(iter(logs.values()))
    assert first["first_frame"].year == 2023 and first["duration_s"] == pytest.approx(29.98, 0.01)
    confirmed = [e for e in events if "confirmed" in e["what"]]
    assert {"P0106", "P0336", "P2279"} <= serial_confirmed  # the three faults of the logs
    assert {e["code"] for e in confirmed} == serial_confirmed
    assert all(e["ff_map_kpa"] is not None for e in confirmed)  # the freeze frame rides along


def test_residual_minutes_match_the_trace(results, fleet_logs, capsys, tmp_path):
    """Per-minute statistics equal those computed from `diagd replay --trace`."""
    import numpy as np

    from diagd.diagnosis.pipeline import Diagnoser

    out, _ = results
    log = fleet_logs / "veh01/2024-03-01.log"
    trace = tmp_path / "t.csv"
    assert main(["replay", str(log), "--trace", str(trace), "-q"]) == 0
    capsys.readouterr()
    t = np.genfromtxt(trace, delimiter=",", names=True, dtype=None, encoding="utf-8")
    mine = sorted((r for r in rows(out, "residuals") if r["path"] == str(log)),
                  key=lambda r: r["minute"])  # fmt: skip
    assert [r["minute"] for r in mine] == [0]  # 30 s: one minute
    det = Diagnoser.from_file().detector
    warm = Diagnoser.from_file().warmup_samples
    e = np.column_stack([t["res_pressure"]])[warm:, 0]
    assert mine[0]["samples"] == len(t) and mine[0]["detections"] == int(t["detected"].sum())
    assert mine[0]["pressure_mean"] == pytest.approx(e.mean(), rel=1e-4, abs=1e-9)
    p99 = np.quantile(e, 0.99)
    assert mine[0]["pressure_p99"] == pytest.approx(p99, rel=1e-4, abs=1e-9)
    assert mine[0]["pressure_share_hi"] == pytest.approx(max(p99, 0) / det.hi[1], rel=1e-4)


def test_bad_logs_are_error_rows_and_the_run_goes_on(logs_copy, cluster, tmp_path, capsys):
    """Corrupt, unknown and foreign logs among good ones."""
    import can

    (logs_copy / "veh04").mkdir()
    (logs_copy / "veh04/2024-03-01.log").write_text("this is\nnot candump\n")
    (logs_copy / "veh04/2024-03-02.blf").write_bytes(os.urandom(3000))
    (logs_copy / "veh04/2024-03-03.txt").write_text("notes")
    w = can.Logger(str(logs_copy / "veh04/2024-03-04.asc"))
    for i in range(50):
        w(can.Message(timestamp=1.0 + 0.01 * i, arbitration_id=0x123, data=[1, 2, 3]))
    w.stop()
    out = tmp_path / "res"
    rc, text, err = fleet(logs_copy, logs_copy / "veh04/2024-03-03.txt", "--out", out,
                          "--scheduler", cluster[1], "--vehicle-from", PATTERN,
                          capsys=capsys)  # fmt: skip
    assert rc == 0, err
    got = {Path(r["path"]).name: r for r in rows(out, "logs") if r["vehicle"] == "veh04"}
    assert set(got) == {"2024-03-01.log", "2024-03-02.blf", "2024-03-03.txt", "2024-03-04.asc"}
    assert "not a CAN log" in got["2024-03-01.log"]["error"]
    assert got["2024-03-02.blf"]["error"]
    assert "unknown log format .txt" in got["2024-03-03.txt"]["error"]
    assert "no complete engine sample" in got["2024-03-04.asc"]["error"]
    assert "0x123" in got["2024-03-04.asc"]["error"]
    assert all(r["sha256"] for r in got.values())  # the log's own fault: done, not retried
    good = [r for r in rows(out, "logs") if r["vehicle"] != "veh04"]
    assert len(good) == 5 and all(r["error"] is None for r in good)
    assert "4 failed" in text and "vehicles with confirmed DTCs: 3 of 4" in text


def test_resume_after_a_killed_run(logs_copy, cluster, tmp_path, capsys):
    """A run killed (SIGKILL) after its first part file; the same command finishes the rest
    and every log is in RESULTS exactly once."""
    for k in range(6):  # more logs, each its own content (a comment line)
        dst = logs_copy / f"veh05/2024-04-{k + 1:02d}.log"
        dst.parent.mkdir(exist_ok=True)
        dst.write_bytes(b"# copy %d\n" % k + (logs_copy / "veh01/2024-03-02.log").read_bytes())
    out = tmp_path / "res"
    args = [str(logs_copy), "--out", str(out), "--scheduler", cluster[1], "--vehicle-from",
            PATTERN, "--batch-logs", "1", "-q"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "diagd", "fleet", *args], cwd=ROOT, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    parts = out / "logs.parquet"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(parts.glob("part-*.parquet")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = rows(out, "logs")
    assert 1 <= len(first) < 11
    rc, text, err = fleet(*args[:-1], "--json", capsys=capsys)
    assert rc == 0, err
    run = json.loads(text)["run"]
    assert run["skipped"] == len(first) and run["diagnosed"] == 11 - len(first)
    done = rows(out, "logs")
    assert sorted(r["path"] for r in done) == sorted({r["path"] for r in done})
    assert len(done) == 11 and all(r["error"] is None for r in done)
    shas = {r["sha256"] for r in done}
    assert {r["sha256"] for r in rows(out, "residuals")} == shas  # no orphan, none missing


def test_memory_urls(fleet_logs, cluster, tmp_path, capsys):
    """memory:// lives in this process only: the client ships the bytes to the workers."""
    import fsspec

    fs = fsspec.filesystem("memory")
    for p in sorted(fleet_logs.rglob("*.log")):
        fs.pipe(f"/fleet-test/{p.parent.name}/{p.name}", p.read_bytes())
    out = tmp_path / "res"
    args = ["memory://fleet-test/*/*.log", "--out", out, "--scheduler", cluster[1],
            "--vehicle-from", PATTERN, "--json"]  # fmt: skip
    rc, text, err = fleet(*args, capsys=capsys)
    assert rc == 0, err
    got = {r["path"]: r for r in rows(out, "logs")}
    assert set(got) == {"memory:///fleet-test/veh01/2024-03-01.log",
                        "memory:///fleet-test/veh01/2024-03-02.log",
                        "memory:///fleet-test/veh02/2024-03-01.log"}  # fmt: skip
    for url, r in got.items():
        src = fleet_logs / url.split("/fleet-test/")[1]
        want = replay_json(src, capsys)
        assert r["error"] is None and r["frames"] == want["frames"]
        assert [d["code"] for d in r["dtcs"]] == [d["code"] for d in want["dtcs"]]
    rc, text, _ = fleet(*args, capsys=capsys)  # again: all done, by content hash
    assert rc == 0 and json.loads(text)["run"]["skipped"] == 3
    fs.rm("/fleet-test", recursive=True)


def test_a_scheduler_that_does_not_answer_is_one_line(fleet_logs, tmp_path, capsys):
    rc, _, err = fleet(fleet_logs, "--out", tmp_path / "r", "--scheduler", "tcp://127.0.0.1:9",
                       "--connect-timeout", "1", capsys=capsys)  # fmt: skip
    assert rc == 2
    assert err.count("\n") == 1, err
    assert err.startswith("diagd: error: no Dask scheduler answers at tcp://127.0.0.1:9 within 1 s")


def test_without_the_extra_it_says_which_to_install(fleet_logs, tmp_path):
    code = (
        "import importlib.abc, sys\n"
        "class B(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in {'dask', 'distributed', 'pyarrow'}:\n"
        "            raise ImportError(name)\n"
        "sys.meta_path.insert(0, B())\n"
        "from diagd.cli import main\n"
        f"sys.exit(main(['fleet', {str(fleet_logs)!r}, '--out', {str(tmp_path / 'r')!r}]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "diagd: error: diagd fleet needs dask, dask[distributed], pyarrow: "
        "pip install 'diagd[fleet]'"
    )


def test_fleet_report_draws_three_figures(results, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out, _ = results
    assert main(["fleet-report", str(out), "--out", str(tmp_path / "fig")]) == 0
    printed = capsys.readouterr().out.split()
    assert [p.rsplit("/", 1)[1] for p in printed] == [
        "fleet_dtcs.png", "fleet_drift.png", "fleet_faults.png"
    ]  # fmt: skip
    for p in printed:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_models_dir_and_the_model_column(fleet_logs, cluster, tmp_path, capsys):
    import shutil

    from diagd.resources import default_model_path

    models = tmp_path / "models"
    models.mkdir()
    npz = default_model_path()
    shutil.copy(npz, models / "veh01.npz")
    shutil.copy(npz.with_suffix(".json"), models / "veh01.json")
    out = tmp_path / "res"
    rc, _, err = fleet(fleet_logs / "veh01", fleet_logs / "veh02/2024-03-01.log", "--out", out,
                       "--scheduler", cluster[1], "--vehicle-from", PATTERN, "--models", models,
                       "-q", capsys=capsys)  # fmt: skip
    assert rc == 0, err
    got = sorted((r["vehicle"], r["model"]) for r in rows(out, "logs"))
    assert got == [("veh01", "veh01"), ("veh01", "veh01"), ("veh02", "default")]


def test_a_worker_that_dies_mid_log_is_retried(fleet_logs, cluster, tmp_path):
    """Dask reruns the log on a fresh worker; a log that kills its worker every time is an error
    row without a content hash (so the next run tries it again)."""
    import shutil

    from diagd.fleet import runner, sources
    from diagd.fleet.store import ResultStore
    from tests.fleet.helpers import always_die, die_once

    client = cluster[0]
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(fleet_logs / "veh01/2024-03-01.log", logs / "die-once.log")
    shutil.copy(fleet_logs / "veh01/2024-03-02.log", logs / "fine.log")

    def run(task, names, out):
        with ResultStore(out) as st:
            srcs = sources.expand_sources([str(logs / n) for n in names])
            items = runner.plan(srcs, pattern=None, models=sources.ModelChoice(None, None),
                                dbc=sources.dbc_blob(None), done=set(), by_path={})  # fmt: skip
            stats = runner.run_fleet(items, total=len(srcs), client=client, store=st, done=set(),
                                     task=task)  # fmt: skip
        return stats, {Path(r["path"]).name: r for r in rows(out, "logs")}

    stats, got = run(die_once, ["die-once.log", "fine.log"], tmp_path / "r1")
    assert (logs / "die-once.log.died").exists()  # it did die once
    assert stats.diagnosed == 2 and all(r["error"] is None for r in got.values())
    client.run_on_scheduler(_set_allowed_failures, 0)  # KilledWorker at the first death
    try:
        stats, got = run(always_die, ["die-once.log"], tmp_path / "r2")
    finally:
        client.run_on_scheduler(_set_allowed_failures, 3)
    assert stats.failed == 1 and "worker died" in got["die-once.log"]["error"]
    assert got["die-once.log"]["sha256"] is None


def _set_allowed_failures(n, dask_scheduler=None):
    dask_scheduler.allowed_failures = n


@pytest.mark.slow
def test_ctrl_c_leaves_results_whole_and_the_run_resumes(logs_copy, tmp_path, capsys):
    """SIGINT to the process group, as a terminal sends it, with a local cluster of 2."""
    out = tmp_path / "res"
    args = [str(logs_copy), "--out", str(out), "--workers", "2", "--vehicle-from", PATTERN,
            "--batch-logs", "1"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "diagd", "fleet", *args], cwd=ROOT, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list((out / "logs.parquet").glob("part-*")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "run the same command again to resume" in err.splitlines()[-1]
    first = rows(out, "logs")
    rc, text, _ = fleet(*args, "--json", capsys=capsys)
    assert rc == 0
    assert json.loads(text)["run"]["skipped"] == len(first)
    assert sorted(r["path"] for r in rows(out, "logs")) == sorted(
        str(p) for p in logs_copy.rglob("*") if p.is_file()
    )
