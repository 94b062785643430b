"""Issue: every output tells the truth. Each test is a user's command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def run(*args, timeout=120, **kw):
    return subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kw
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("truth")
    for name, scen, seed, start in (
        ("paper", "paper", None, None),
        ("a", "healthy", 5, None),
        ("b", "healthy", 6, "1700000000.005"),
    ):
        cmd = [BIN / "virtual-ecu", "record", "-s", scen, "--out", d / f"{name}.log"]
        cmd += ["--truth", d / f"{name}.csv"]
        if seed is not None:
            cmd += ["--seed", str(seed)]
        if start is not None:
            cmd += ["--start-time", start]
        assert run(*cmd).returncode == 0
    # Two healthy ECUs on one bus: their frames interleaved in time order.
    lines = (d / "a.log").read_text().splitlines() + (d / "b.log").read_text().splitlines()
    lines.sort(key=lambda x: float(x.split(")")[0][1:]))
    (d / "two_ecus.log").write_text("\n".join(lines) + "\n")
    return d


def test_a_second_sender_is_reported_with_u0401(recorded, tmp_path):
    ev = tmp_path / "ev.jsonl"
    r = run(BIN / "diagd", "replay", recorded / "two_ecus.log", "--json", "--events", ev)
    assert r.returncode == 0, r.stderr
    assert "diagd: warning:" in r.stderr and "more than one sender" in r.stderr
    events = [json.loads(x) for x in ev.read_text().splitlines()]
    first = next(e for e in events if e["event"] == "second_sender")
    assert first["elapsed_s"] <= 1.0 + 1e-6  # within a second of the first frame
    codes = {d["code"]: d["status"] for d in json.loads(r.stdout)["dtcs"]}
    assert codes.get("U0401", 0) & 0x08  # confirmed invalid-data DTC for the bus


def test_one_ecu_is_not_a_second_sender(recorded, tmp_path):
    ev = tmp_path / "ev.jsonl"
    r = run(BIN / "diagd", "replay", recorded / "paper.log", "--events", ev)
    assert r.returncode == 0 and "more than one sender" not in r.stderr
    assert "second_sender" not in ev.read_text()


def test_replay_says_how_many_results_a_faults_tail_moved(recorded):
    """The paper log's air-leak tail is isolated as the injector fault; the DTC memory counts
    it for the leak, and replay says so: each DTC once, the count in the JSON and the text."""
    r = run(BIN / "diagd", "replay", recorded / "paper.log", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["dtc_tail_results"] > 0
    assert {d["code"]: d["occurrence"] for d in out["dtcs"]} == dict.fromkeys(
        ("P0336", "P0106", "P0111", "P026C", "P2279"), 1
    )
    text = run(BIN / "diagd", "replay", recorded / "paper.log").stdout
    assert f"fault tails: {out['dtc_tail_results']} detections" in text
    quiet = run(BIN / "diagd", "replay", recorded / "a.log", "--json")
    assert json.loads(quiet.stdout)["dtc_tail_results"] == 0


def test_events_to_a_closed_pipe_end_quietly(recorded):
    p = subprocess.run(
        f"'{BIN / 'diagd'}' replay '{recorded / 'paper.log'}' --events - --quiet | head -3",
        shell=True, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert len(p.stdout.splitlines()) == 3
    assert "Broken pipe" not in p.stderr and "Traceback" not in p.stderr


def test_trace_into_a_missing_folder_is_an_error_and_creates_nothing(recorded, tmp_path):
    target = tmp_path / "nonexistent" / "dir" / "t.csv"
    r = run(BIN / "diagd", "replay", recorded / "paper.log", "--trace", target)
    assert r.returncode == 2
    assert r.stderr.startswith("diagd: error: --trace") and "does not exist" in r.stderr
    assert not (tmp_path / "nonexistent").exists()


def test_replay_interrupted_keeps_a_consistent_trace(recorded, tmp_path):
    big = tmp_path / "big.log"
    big.write_text((recorded / "paper.log").read_text() * 1)
    trace = tmp_path / "t.csv"
    p = subprocess.Popen(
        [BIN / "diagd", "replay", big, "--stream", "--trace", trace],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    # interrupt once rows are being written (a loaded machine may take seconds to start)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        if trace.exists() and trace.read_text().count("\n") > 100:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    if p.returncode == 0:
        pytest.skip("the replay finished before the interrupt on this machine")
    assert p.returncode == 130, err
    assert "interrupted after" in err and "trace" in err
    rows = trace.read_text().splitlines()
    n = int(err.split("holds all ")[1].split()[0])
    assert len(rows) == n + 1 and n > 0  # header + every diagnosed sample, last row whole
    assert rows[-1].count(",") == rows[0].count(",")


def test_demo_interrupted_says_what_it_did(tmp_path):
    p = subprocess.Popen(
        [BIN / "diagd", "demo", "--speed", "5", "--out", tmp_path / "d"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    trace = tmp_path / "d" / "trace.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:  # wait until it diagnoses
        if trace.exists() and trace.stat().st_size > 4096:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    if p.returncode == 0:  # seen once on a loaded fresh clone: the first run compiles the kernels
        pytest.skip("the demo finished before the interrupt on this machine")
    assert p.returncode == 130, err
    assert "diagd: interrupted at t=" in err
    assert "not reached" in out and "MISSED" not in out


def test_demo_at_max_speed_diagnoses_every_sample(tmp_path):
    r = run(BIN / "diagd", "demo", "--speed", "max", "--out", tmp_path / "d", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "6000 samples diagnosed" in r.stdout


def test_evaluate_warns_when_truth_and_log_do_not_belong_together(recorded):
    r = run(BIN / "diagd", "evaluate", recorded / "a.log", "--truth", recorded / "paper.csv")
    assert r.returncode == 0
    assert "diagd: warning:" in r.stderr and "truth of this log" in r.stderr
    ok = run(BIN / "diagd", "evaluate", recorded / "paper.log", "--truth", recorded / "paper.csv")
    assert "warning" not in ok.stderr
    assert "rpm" in ok.stdout and "kPa" in ok.stdout and " K" in ok.stdout
    assert "starts at t=60.00 s" in ok.stdout  # elapsed time, not epoch


def test_evaluate_and_report_count_the_same_samples(recorded, tmp_path):
    trace = tmp_path / "t.csv"
    assert run(BIN / "diagd", "replay", recorded / "paper.log", "--trace", trace).returncode == 0
    ev = run(
        BIN / "diagd", "evaluate", "--log", recorded / "paper.log",
        "--truth", recorded / "paper.csv", "--json",
    )  # fmt: skip
    s = json.loads(ev.stdout)
    pytest.importorskip("matplotlib")
    rep = run(
        BIN / "diagd", "report", trace, "--truth", recorded / "paper.csv", "--out", tmp_path / "f"
    )
    assert rep.returncode == 0, rep.stderr
    assert f"{s['fault_free_samples']} fault-free, {s['false_alarms']} false-alarm" in rep.stdout


def test_trace_times_elapsed_and_physical_residuals(recorded, tmp_path):
    import csv

    trace = tmp_path / "t.csv"
    assert run(BIN / "diagd", "replay", recorded / "paper.log", "--trace", trace).returncode == 0
    rows = list(csv.DictReader(trace.open()))
    truth = list(csv.DictReader((recorded / "paper.csv").open()))
    assert float(rows[3000]["elapsed_s"]) == pytest.approx(float(truth[3000]["time_s"]), abs=0.03)
    assert float(rows[3000]["time_s"]) > 1e9  # the log's own stamps stay (a contract)
    # Scaled and physical residuals agree up to the model's span (a positive factor).
    r = [(float(x["res_speed"]), float(x["res_speed_rpm"])) for x in rows[200:]]
    k = [p / s for s, p in r if abs(s) > 1e-3]
    assert k and max(k) == pytest.approx(min(k), rel=1e-3) and k[0] > 100


def test_one_option_convention(tmp_path):
    for prog in ("diagd", "virtual-ecu"):
        v = run(BIN / prog, "--version")
        assert v.returncode == 0 and v.stdout.startswith(prog)
    for cmd in (
        ["diagd", "--help"],
        ["diagd", "monitor", "--help"],
        ["virtual-ecu", "run", "--help"],
    ):
        h = run(BIN / cmd[0], *cmd[1:]).stdout
        for opt in (
            "-i INTERFACE, --interface",
            "-c CHANNEL, --channel",
            "-b BITRATE, --bitrate",
            "--port PORT",
        ):
            assert opt in h, (cmd, opt)
    assert "--duration S" in run(BIN / "diagd", "--help").stdout
    assert "(default: default)" in run(BIN / "diagd", "train", "--help").stdout
    # bus options before or after the subcommand
    a = run(BIN / "diagd", "-i", "virtual", "-c", "x1", "monitor", "--once", "--duration", "0.2")
    b = run(BIN / "diagd", "monitor", "-i", "virtual", "-c", "x1", "--once", "--duration", "0.2")
    assert a.returncode == b.returncode == 0, a.stderr + b.stderr
    assert "channel x1" in a.stdout and "channel x1" in b.stdout
    # old spellings kept
    r = run(
        BIN / "diagd",
        "-i",
        "virtual",
        "--max-runtime",
        "0.3",
        "--no-uds",
        "--store",
        tmp_path / "s.db",
    )
    assert r.returncode == 0, r.stderr
    # one error prefix
    for cmd in (["diagd", "replay", "--bogus"], ["virtual-ecu", "run", "--speed", "x"]):
        e = run(BIN / cmd[0], *cmd[1:])
        assert e.returncode == 2 and f"{cmd[0]}: error:" in e.stderr


def test_virtual_ecu_takes_a_port_and_names_it(tmp_path):
    r = run(BIN / "virtual-ecu", "run", "-i", "udp_multicast", "--port", "45123", "--speed", "max",
            "-s", "healthy")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "interface udp_multicast, channel ff11::" in r.stderr and "port 45123" in r.stderr


def test_the_demo_output_folder_is_ignored_by_git():
    assert "/diagd-demo/" in (ROOT / ".gitignore").read_text().split()


@pytest.mark.slow
def test_live_daemon_prints_dtc_changes_and_monitor_sees_the_memory(tmp_path):
    port = str(45200 + os.getpid() % 500)
    env = {**os.environ, "CAN_INTERFACE": "udp_multicast"}
    d = subprocess.Popen(
        [BIN / "diagd", "--port", port, "--store", tmp_path / "s.db", "--no-uds",
         "--duration", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        time.sleep(1.5)
        ecu = run(BIN / "virtual-ecu", "run", "--port", port, "--speed", "10", timeout=60, env=env)
        assert ecu.returncode == 0, ecu.stderr
        time.sleep(0.3)
        mon = run(BIN / "diagd", "monitor", "--port", port, "--once", "--duration", "1.5", env=env)
        for code in ("P0336", "P0106", "P0111", "P026C", "P2279"):
            assert code in mon.stdout, mon.stdout
    finally:
        d.send_signal(signal.SIGTERM)
        out, err = d.communicate(timeout=30)
    assert d.returncode == 0, err
    assert err.count("confirmed") >= 5 and "P2279" in err


@pytest.mark.slow
def test_two_daemons_on_one_bus_are_reported(tmp_path):
    port = str(45800 + os.getpid() % 100)
    env = {**os.environ, "CAN_INTERFACE": "udp_multicast"}
    procs = [
        subprocess.Popen(
            [
                BIN / "diagd",
                "--port",
                port,
                "--store",
                tmp_path / f"s{i}.db",
                "--no-uds",
                "--duration",
                "4",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )  # fmt: skip
        for i in range(2)
    ]
    errs = [p.communicate(timeout=30)[1] for p in procs]
    assert all("another diagnostic daemon" in e for e in errs), errs


def test_a_model_option_naming_another_file_says_so(recorded):
    r = run(BIN / "diagd", "replay", recorded / "paper.log", "--model", recorded / "paper.csv")
    assert r.returncode == 2
    assert f"{recorded / 'paper.csv'}: not a model file" in r.stderr
    assert "paper.csv.npz" not in r.stderr


def test_the_uds_doc_example_calls_id_iso():
    text = (ROOT / "docs" / "uds.md").read_text()
    assert "d.id_iso," not in text and "d.id_iso()" in text
