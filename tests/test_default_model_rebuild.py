"""``python -m diagd.build_default_model --check``: the shipped model rebuilds (byte for byte, or
within the rounding of another CPU); a model file that was changed does not pass."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from diagd.build_default_model import compare
from diagd.resources import default_model_path


@pytest.mark.slow
def test_the_shipped_model_rebuilds():
    r = subprocess.run(
        [sys.executable, "-m", "diagd.build_default_model", "--check"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rebuilt" in r.stdout


def test_compare_tells_rounding_from_a_change(tmp_path):
    shipped = default_model_path()
    for s in (".npz", ".json"):
        shutil.copy(shipped.with_suffix(s), tmp_path / f"same{s}")
    assert compare(tmp_path / "same.npz", shipped) == (True, [])
    arrays = dict(np.load(shipped, allow_pickle=False))
    name = next(k for k in arrays if k.endswith(".W"))
    for tag, factor in (("rounded", 1 + 1e-9), ("changed", 1.01)):
        np.savez(tmp_path / f"{tag}.npz", **{**arrays, name: arrays[name] * factor})
        shutil.copy(shipped.with_suffix(".json"), tmp_path / f"{tag}.json")
        ok, lines = compare(tmp_path / f"{tag}.npz", shipped)
        assert ok == (tag == "rounded") and any(name in line for line in lines), lines
