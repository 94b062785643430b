"""`diagd config clear-settings`: UDS-written settings leave the store; nothing else does."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from diagd.dtc.store import DtcStore

BIN = Path(sys.executable).parent


def test_clear_settings_removes_only_the_settings(tmp_path):
    path = tmp_path / "s.sqlite3"
    with DtcStore(path) as s:
        s.set_setting("detection.filter_x", 0.95)
        s.set_setting("isolation.threshold", 0.6)
        s.save(state={"operation_cycle": 4})
    r = subprocess.run(
        [BIN / "diagd", "config", "clear-settings", "--store", path, "detection.filter_x"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "removed 1 setting(s): detection.filter_x" in r.stdout
    with DtcStore(path) as s:
        assert s.settings() == {"isolation.threshold": 0.6}
        assert s.load_state()["operation_cycle"] == 4
    r = subprocess.run(
        [BIN / "diagd", "config", "clear-settings", "--store", path],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "removed 1 setting(s)" in r.stdout
    with DtcStore(path) as s:
        assert s.settings() == {}
