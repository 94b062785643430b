"""virtual-ecu command line: help that teaches, record, scenarios, one-line errors, clean stop."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from virtual_ecu.cli import main
from virtual_ecu.scenario import load_scenario

SCRIPT = Path(sys.executable).with_name("virtual-ecu")


@pytest.mark.parametrize("argv", [[], ["run"], ["record"], ["scenarios"]])
def test_help_has_examples(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "virtual-ecu" in out


def test_run_help_explains_bus_and_speed(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    for word in (
        "--interface",
        "--channel",
        "--bitrate",
        "--scenario",
        "--seed",
        "--speed",
        "--loop",
        "CAN_INTERFACE",
        "vcan0",
        "SIGTERM",
    ):
        assert word in out, word


def test_record_writes_log_and_truth(tmp_path, capsys):
    out, truth = tmp_path / "run.log", tmp_path / "truth.csv"
    toml = tmp_path / "s.toml"
    toml.write_text('name = "small"\nsamples = 100\nseed = 3\n')
    assert main(["record", "--scenario", str(toml), "--out", str(out), "--truth", str(truth)]) == 0
    assert len(out.read_text().splitlines()) == 200
    assert truth.read_text().splitlines()[0] == "sample,time_s,fault,magnitude"
    assert "wrote 200 frames" in capsys.readouterr().err
    assert out.read_text().startswith("(1700000000.000000) vcan0 100#")
    stamped = tmp_path / "stamped.log"
    assert (
        main(["record", "--scenario", str(toml), "--out", str(stamped), "--start-time", "12.5"])
        == 0
    )
    assert stamped.read_text().startswith("(12.500000) vcan0 100#")
    other = tmp_path / "other.log"
    assert main(["record", "--scenario", str(toml), "--seed", "4", "--out", str(other)]) == 0
    assert other.read_bytes() != out.read_bytes()


def test_scenarios_list_and_show(capsys, tmp_path):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "healthy" in out and "air_leak 5400-5700" in out
    assert main(["scenarios", "--show", "paper"]) == 0
    text = capsys.readouterr().out
    f = tmp_path / "p.toml"
    f.write_text(text)
    assert load_scenario(f) == load_scenario("paper")


def one_error_line(err):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_scenario_key_typo_is_one_line_exit_2(tmp_path, capsys):
    toml = tmp_path / "typo.toml"
    toml.write_text('name = "x"\nsamples = 100\n[excitation]\nthrotle_deg = [20.0, 60.0]\n')
    rc = main(["record", "--scenario", str(toml), "--out", str(tmp_path / "x.log")])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and "excitation.throtle_deg" in line and str(toml) in line
    assert not (tmp_path / "x.log").exists()
    rc = main(["run", "--interface", "virtual", "--scenario", str(toml)])
    assert rc == 2 and "throtle_deg" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--speed", "fast"],
        ["run", "--speed", "0"],
        ["run", "--seed", "-3"],
        ["record", "--scenario", "paper", "--out", "x.log", "--start-time", "yesterday"],
        ["record", "--scenario", "paper"],  # --out missing
        ["bogus"],
    ],
)
def test_usage_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_missing_socketcan_is_one_line_exit_1(capsys):
    rc = main(
        ["run", "--interface", "socketcan", "--channel", "vcan_nope", "--scenario", "healthy"]
    )
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and "vcan_nope" in line


def test_unwritable_output_is_one_line_exit_1(tmp_path, capsys):
    rc = main(["record", "--scenario", "healthy", "--out", str(tmp_path / "no" / "x.log")])
    assert rc == 1 and "cannot write" in one_error_line(capsys.readouterr().err)


def test_console_script_typo_and_sigterm(tmp_path):
    """The installed script: a scenario typo is one line and exit 2; SIGTERM stops cleanly."""
    if not SCRIPT.exists():
        pytest.skip("virtual-ecu console script not installed next to this python")
    toml = tmp_path / "typo.toml"
    toml.write_text('name = "x"\nsampels = 100\n')
    p = subprocess.run(
        [str(SCRIPT), "record", "--scenario", str(toml), "--out", str(tmp_path / "o.log")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "sampels" in one_error_line(p.stderr)

    env = {**os.environ, "CAN_INTERFACE": "virtual", "CAN_CHANNEL": "vecu-sigterm"}
    proc = subprocess.Popen(
        [str(SCRIPT), "run", "--scenario", "healthy"], stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        first = proc.stderr.readline()  # printed once the bus is open and pacing starts
        assert "on interface virtual, channel vecu-sigterm at realtime" in first
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=10)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "stopped" in rest and "Traceback" not in rest
