"""`diagd replay` on inputs that hold no engine sample, or are no CAN log: one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import pytest

BIN = Path(sys.executable).parent
FORMATS = [".log", ".asc", ".blf", ".csv", ".trc", ".db", ".log.gz", ".asc.gz"]


def _replay(*args, cwd=None):
    return subprocess.run(
        [BIN / "diagd", "replay", *map(str, args)],
        capture_output=True, text=True, timeout=120, cwd=cwd,
    )  # fmt: skip


@pytest.fixture(scope="module")
def foreign_logs(tmp_path_factory):
    """Logs in every format python-can writes, with CAN FD, error, remote and extended frames,
    and no engine frame."""
    d = tmp_path_factory.mktemp("foreign")
    msgs = [
        can.Message(timestamp=1.0 + i * 0.01, arbitration_id=0x123, data=[1, 2, 3])
        for i in range(5)
    ]
    msgs += [
        can.Message(timestamp=2.0, arbitration_id=0x1ABCDEF, is_extended_id=True, data=[0] * 8),
        can.Message(timestamp=2.1, arbitration_id=0x200, is_fd=True, data=bytes(range(20))),
        can.Message(timestamp=2.2, arbitration_id=0x201, is_remote_frame=True, dlc=4),
        can.Message(timestamp=2.3, arbitration_id=0, is_error_frame=True),
    ]
    out = {}
    for ext in FORMATS:
        p = d / f"foreign{ext}"
        w = can.Logger(str(p))
        for m in msgs:
            w(m)
        w.stop()
        out[ext] = p
    return out


@pytest.mark.parametrize("ext", FORMATS)
@pytest.mark.parametrize("mode", ["bulk", "stream"])
def test_log_without_engine_frames_says_so(foreign_logs, ext, mode):
    r = _replay(foreign_logs[ext], *(["--stream"] if mode == "stream" else []))
    assert r.returncode == 2, r.stdout + r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and "Traceback" not in r.stderr
    assert line.startswith("diagd: error: no complete engine sample")
    assert "0x123" in line and "ECM_AirPath (0x100)" in line and "ECM_Actuation (0x101)" in line


def test_a_truth_csv_is_not_a_can_log(tmp_path):
    truth = tmp_path / "truth.csv"
    truth.write_text("sample,time_s,fault,magnitude\n0,0.0,none,0\n1,0.02,none,0\n")
    r = _replay(truth)
    assert r.returncode == 2
    assert r.stderr.startswith(f"diagd: error: {truth}: not a CAN log")
    assert "unpack" not in r.stderr and "Traceback" not in r.stderr  # no Python internals
    assert r.stderr.count("\n") == 1


def test_keep_going_warns_and_goes_on(tmp_path, foreign_logs):
    text = tmp_path / "notes.log"
    text.write_text("hello world\n")
    r = _replay("--keep-going", text, foreign_logs[".log"])
    assert "diagd: warning:" in r.stderr and "not a CAN log" in r.stderr
    assert r.returncode == 2 and "no complete engine sample" in r.stderr  # the other has none


def test_help_documents_every_exit_code():
    r = subprocess.run([BIN / "diagd", "replay", "--help"], capture_output=True, text=True)
    for code in ("0 ", "1 ", "2 ", "130"):
        assert f"\n  {code}" in r.stdout
