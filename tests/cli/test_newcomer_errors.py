"""The errors a newcomer hits first: each is one clear line saying what to do, and a non-zero exit.

No vcan0, no model, a wrong DBC, a log in an unknown format, a scenario with a typo, an output
path that cannot be written.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    import dataclasses

    d = tmp_path_factory.mktemp("newcomer")
    log = d / "run.log"
    record(dataclasses.replace(load_scenario("healthy"), samples=300), log)
    return log


def run(*cmd, cwd=None):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    return subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, timeout=120, cwd=cwd, env=env
    )


def one_clear_line(r, *needles):
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.skipif(os.path.exists("/sys/class/net/vcan0"), reason="this machine has vcan0")
@pytest.mark.parametrize(
    "cmd",
    [
        ["virtual-ecu", "run", "--channel", "vcan0"],
        ["diagd", "monitor", "--channel", "vcan0", "--duration", "1"],
    ],
)
def test_no_vcan0(cmd, tmp_path):
    r = run(BIN / cmd[0], *cmd[1:], cwd=tmp_path)
    one_clear_line(r, "vcan0", "ip link add", "udp_multicast")


def test_no_model(small_log):
    r = run(BIN / "diagd", "replay", small_log, "--model", "no-such-model.npz")
    one_clear_line(r, "no-such-model")


def test_model_made_for_another_dbc(small_log, tmp_path):
    other = tmp_path / "other.dbc"
    text = (ROOT / "dbc" / "engine.dbc").read_text()
    other.write_text(text.replace('"Crankshaft speed."', '"Crankshaft speed, edited."'))
    r = run(BIN / "diagd", "replay", small_log, "--dbc", other)
    one_clear_line(r, "another DBC")


def test_not_a_dbc(small_log, tmp_path):
    bad = tmp_path / "broken.dbc"
    bad.write_text("this is not a DBC\n")
    r = run(BIN / "diagd", "replay", small_log, "--dbc", bad)
    one_clear_line(r, "broken.dbc")


def test_log_in_an_unknown_format(tmp_path):
    p = tmp_path / "capture.pcapng"
    p.write_bytes(b"\x0a\x0d\x0d\x0a")
    r = run(BIN / "diagd", "replay", p)
    one_clear_line(r, "capture.pcapng", ".log")


@pytest.mark.parametrize("prog", ["virtual-ecu record --out x.log", "diagd demo"])
def test_scenario_with_a_typo(prog, tmp_path):
    typo = tmp_path / "typo.toml"
    typo.write_text('name = "x"\nsamples = 600\n[excitaton]\nhold_s = [0.2, 2.0]\n')
    exe, *rest = prog.split()
    r = run(BIN / exe, *rest, "--scenario", typo, cwd=tmp_path)
    one_clear_line(r, "excitaton", "excitation")


def test_unknown_builtin_scenario(tmp_path):
    r = run(BIN / "diagd", "demo", "--scenario", "paperr", cwd=tmp_path)
    one_clear_line(r, "paperr", "paper")


def test_unwritable_store_events_and_trace(small_log, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where a folder would have to be
    r = run(BIN / "diagd", "-i", "virtual", "--store", blocker / "dtc.sqlite3")
    one_clear_line(r, "DTC store")
    for opt in ("--events", "--trace"):
        r = run(BIN / "diagd", "replay", small_log, opt, blocker / "out")
        one_clear_line(r, str(blocker))
