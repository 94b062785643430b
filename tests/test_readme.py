"""The README's commands, run as written, so the README cannot rot.

Every ```sh block runs in order in one scratch folder (so later blocks see earlier blocks'
files), as one bash script with `set -e`, with `.venv` there linked to this test run's
environment. The two setup commands are checked differently: the test command must be the one
`.ci/run` runs (CI executes it on a fresh clone), and of the main-job command the part after the
venv/pip setup is run. A block preceded by `<!-- readme-test: needs vcan0 -->` runs only where a
vcan0 exists (the VM lane). Background jobs (`&`) are ended when their block ends. Bus traffic
goes to a port of this test's own (CAN_CONFIG), so parallel runs never meet.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from diagd.diagnosis.envelope import BINS

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
SETUP = re.compile(r"^python3 -m venv \.venv && \.venv/bin/pip install -q -e \S+ && ")


def blocks() -> list[tuple[str, str]]:
    """(marker, code) of every ```sh block, marker '' when none."""
    text = README.read_text()
    out = []
    for m in re.finditer(r"(<!-- readme-test: ([^>]*?) -->\s*\n)?```sh\n(.*?)```", text, re.S):
        out.append(((m.group(2) or "").strip(), m.group(3)))
    return out


def test_readme_test_command_is_what_ci_runs():
    code = [c for _, c in blocks() if "pytest" in c]
    assert len(code) == 1
    cmd = code[0].strip()
    assert SETUP.match(cmd) and "[test]" in cmd
    assert cmd in (ROOT / ".ci" / "run").read_text().splitlines()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    (d / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)
    # The checkout's files the README names (docs/examples, dbc/) as a user would have them.
    shutil.copytree(ROOT / "docs", d / "docs")
    shutil.copytree(ROOT / "dbc", d / "dbc")
    return d


def _env(tmp: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["CAN_CONFIG"] = json.dumps({"port": random.randint(40000, 60000)})
    env["HOME"] = str(tmp)
    env["XDG_STATE_HOME"] = str(tmp / "state")
    return env


def _run_block(code: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    script = "set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + code
    return subprocess.run(
        ["bash", "-c", script], cwd=cwd, env=_env(cwd), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


def test_readme_blocks_run_as_written(scratch):
    ran = 0
    for marker, code in blocks():
        if "pytest" in code:
            continue  # checked above; running the suite from inside itself would recurse
        if marker == "needs vcan0" and not (
            os.path.exists("/sys/class/net/vcan0") and shutil.which("sudo")
        ):
            continue
        if SETUP.match(code.strip()):
            code = SETUP.sub("", code.strip()) + "\n"
        r = _run_block(code, scratch)
        assert r.returncode == 0, (
            f"README block failed:\n{code}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}"
        )
        assert "Traceback" not in r.stderr, r.stderr
        ran += 1
    assert ran >= 4
    # What the blocks claim to produce is there.
    for name in ("diagd-demo/bus.log", "run.log", "truth.csv", "trace.csv", "my-model.npz"):
        assert (scratch / name).exists(), name
    assert (scratch / "figures").is_dir() and any((scratch / "figures").glob("*.png"))
    # the recipe's model calibrated its thresholds, per operating cell (diagd.diagnosis.envelope)
    meta = json.loads((scratch / "my-model.json").read_text())
    assert meta["info"]["calibration"]["false_alarms_per_hour"] == 0.1
    assert meta["envelope"]["bins"] == BINS
