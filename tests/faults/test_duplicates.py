"""A repeated sample (same alive counter and values, within 1.5 sample times) is a duplicate:
dropped and counted (``duplicate``), not 15 lost samples nor a second step of the model; bulk
and frame-by-frame replay of a healthy log with duplicates set no engine DTC. A second ECU
with the same counter but its own values is no duplicate (tests/faults/test_second_sender.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diagd.diagnosis.gaps import batch_gaps, missing_before
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

BIN = Path(sys.executable).parent


def test_a_repeat_counts_no_missing_sample_online_and_in_batch():
    assert missing_before(1.01, 5, 1.0, 5, 0.02, 25) == 0  # same counter 10 ms later
    assert missing_before(1.02, 6, 1.0, 5, 0.02, 25) == 0  # the next sample
    assert missing_before(1.06, 8, 1.0, 5, 0.02, 25) == 2  # two lost, time and counter agree
    t = np.array([1.0, 1.01, 1.02, 1.08])
    c = np.array([5, 5, 6, 9])
    assert batch_gaps(t, c, 0.02, 25).tolist() == [0, 0, 0, 2]


@pytest.fixture(scope="module")
def duplicated(tmp_path_factory):
    d = tmp_path_factory.mktemp("dup")
    log = d / "healthy.log"
    record(load_scenario("healthy").with_seed(21), log)
    lines = log.read_text().splitlines()
    out = []
    for i in range(0, len(lines), 2):
        pair = lines[i : i + 2]
        out += pair
        if i // 2 in (1000, 2500, 4000):  # one sample repeated 10 ms later, same counter
            for line in pair:
                ts, rest = line.split(" ", 1)
                out.append(f"({float(ts[1:-1]) + 0.01:.6f}) {rest}")
        if i // 2 == 5000:  # a burst of 10 duplicates
            for k in range(10):
                for line in pair:
                    ts, rest = line.split(" ", 1)
                    out.append(f"({float(ts[1:-1]) + 0.001 * (k + 1):.6f}) {rest}")
    p = d / "dups.log"
    p.write_text("\n".join(out) + "\n")
    return p


@pytest.mark.parametrize("mode", ["bulk", "stream"])
def test_duplicates_set_no_engine_dtc(duplicated, mode):
    r = subprocess.run(
        [BIN / "diagd", "replay", duplicated, "--json", *(["--stream"] if mode == "stream" else [])],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    codes = {d["code"] for d in out["dtcs"] if d["status"] & 0x0C}
    assert not {c for c in codes if c.startswith("P")}, codes
    # dropped and counted: 3 repeated samples and a burst of 10, two frames each; the model
    # saw each sample once, and the counter did not jump
    by = out["decoder"]["rejected_by_reason"]
    assert by["duplicate"] == 2 * (3 + 10) and by["counter_jump"] == 0 and by["unpaired"] == 0
    assert out["samples"] == 6000
