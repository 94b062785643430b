"""`diagd evaluate` lines a log up with its truth by the alive counters, so a log recorded faster
than real time (what `diagd demo` writes) scores the same as a real-time one."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from diagd.cli.evaluate import sample_numbers
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent


def test_sample_numbers_from_counters_and_time():
    c = np.array([3, 4, 5, 8, 9, 9])  # 2 missing before the 4th, a full wrap before the last
    fast = np.arange(6) * 0.001  # stamps say nothing
    assert sample_numbers(fast, c).tolist() == [0, 1, 2, 5, 6, 22]
    real = np.array([0, 1, 2, 5, 6, 22]) * 0.02
    assert sample_numbers(real, c).tolist() == [0, 1, 2, 5, 6, 22]
    # a long real-time gap (40 samples) that the counter agrees with modulo 16
    t = np.array([0.0, 0.02, 0.84])
    assert sample_numbers(t, np.array([0, 1, (1 + 41) % 16])).tolist() == [0, 1, 42]
    assert sample_numbers(t).tolist() == [0, 1, 42]


def test_compressed_log_scores_like_the_real_time_one(tmp_path):
    log, truth = tmp_path / "paper.log", tmp_path / "truth.csv"
    record(load_scenario("paper"), log, truth)
    fast = tmp_path / "fast.log"
    lines = []
    for line in log.read_text().splitlines():
        ts, rest = line.split(") ", 1)
        t = float(ts[1:])
        lines.append(f"({1.7e9 + (t - 1.7e9) / 20:.6f}) {rest}")
    fast.write_text("\n".join(lines) + "\n")
    out = []
    for p in (log, fast):
        r = subprocess.run(
            [BIN / "diagd", "evaluate", "--log", p, "--truth", truth, "--json"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        out.append(json.loads(r.stdout))
    a, b = out
    for key in ("tdr", "far", "isolation_accuracy"):
        if key in a:
            assert a[key] == b[key], key
    assert json.dumps(a.get("events"), sort_keys=True) == json.dumps(
        b.get("events"), sort_keys=True
    )
    assert a.get("confusion") == b.get("confusion")
