"""A plain `pip install .` carries the DBC and the default model (not only a checkout has them)."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_wheel_contains_the_dbc_and_the_default_model(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp_path, ROOT],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("diagd-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for need in (
        "diagd/dbc_files/engine.dbc",
        "diagd/dbc_files/engine.signals.toml",  # the default signal map, beside its DBC
        "diagd/models/default.npz",
        "diagd/models/default.json",
        "virtual_ecu/mvem.py",
    ):
        assert need in names, need
    # the packaged DBC is the checkout's, byte for byte
    data = zipfile.ZipFile(wheel).read("diagd/dbc_files/engine.dbc")
    assert data == (ROOT / "dbc" / "engine.dbc").read_bytes()
