"""Routine 0xF000, the self-test: `diagd.diagnosis.detectability` checked against the real
diagnosis pipeline with the sensor fault actually injected, then the routine over the bus
against the live daemon (udsoncan's Client), with the settings a tester wrote."""

from __future__ import annotations

import time

import numpy as np
import pytest

from diagd.diagnosis.detect import alarms
from diagd.diagnosis.detectability import (
    DetectabilityError,
    SampleHistory,
    contiguous_stretches,
    estimate_detectability,
)
from diagd.diagnosis.pipeline import Diagnoser
from diagd.runtime.settings import SettingsApplier
from diagd.schema import CHANNELS, MEASURED_FIELDS, Sample
from diagd.uds.routines import decode_self_test
from tests.uds.live_rig import LiveRig, model_parts

N = 2900  # the paper scenario is healthy up to sample 3000


@pytest.fixture(scope="module")
def healthy():
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    r = simulate(load_scenario("paper"))
    fields = ("time_s", "throttle_deg", "fuel_gps", *MEASURED_FIELDS)
    return {f: np.asarray(getattr(r, f), dtype=float)[:N] for f in fields}


def pipeline_residuals(arrays, channel: int | None = None, m: float = 0.0):
    """The real batch diagnosis (Diagnoser.run) of ``arrays``, with ``channel``'s measured value
    x (1 + m) from the end of the warm-up on."""
    d = Diagnoser(**model_parts())
    a = {k: v.copy() for k, v in arrays.items()}
    if channel is not None:
        a[MEASURED_FIELDS[channel]][d.warmup_samples :] *= 1.0 + m
    v = d.run(a)
    return d, v.residuals[d.warmup_samples :], v.detected[d.warmup_samples :]


def test_the_estimate_is_what_the_pipeline_does_with_the_fault_injected(healthy):
    d = Diagnoser(**model_parts())
    rep = estimate_detectability(
        d.model, d.detector, healthy, warmup_samples=d.warmup_samples, sample_time_s=0.02
    )
    assert rep.samples == N - d.warmup_samples and rep.stretches == 1
    _, e, _ = pipeline_residuals(healthy)
    det = d.detector
    for c, ch in enumerate(rep.channels):
        assert ch.channel == CHANNELS[c]
        side = e[:, c] if ch.side == "hi" else -e[:, c]
        assert ch.p99 == pytest.approx(np.quantile(np.maximum(side, 0), 0.99), rel=1e-9)
        assert ch.threshold == (det.hi[c] if ch.side == "hi" else det.lo[c])
        assert 0 < ch.margin < 1  # healthy data stays inside the band (shipped thresholds)
        assert ch.min_fault is not None
        # The reported size is detected by the real pipeline in at least half of the samples,
        # the next smaller one is not.
        _, _, detected = pipeline_residuals(healthy, c, ch.min_fault)
        assert detected.mean() >= 0.5, (ch.channel, ch.min_fault)
        smaller = [m for m in rep.magnitudes if m < ch.min_fault]
        if smaller:
            _, _, detected = pipeline_residuals(healthy, c, smaller[-1])
            assert detected.mean() < 0.5, (ch.channel, smaller[-1])
    # The shortcut (healthy filtered residual + m x filtered shift) is the pipeline's residual.
    _, e_inj, det_inj = pipeline_residuals(healthy, 1, 0.1)
    from diagd.diagnosis.detect import combined_residual

    assert alarms(det, e_inj, combined_residual(e_inj)).tolist() == det_inj.tolist()
    assert {ch.channel: ch.min_fault for ch in rep.channels} == {
        "speed": 0.05,
        "pressure": 0.05,
        "temperature": 0.1,
    }


def test_gaps_split_the_data_and_too_little_is_refused(healthy):
    t = healthy["time_s"].copy()
    counter = np.arange(len(t)) % 16
    ok = np.ones(len(t), dtype=bool)
    assert contiguous_stretches(t, counter, ok, 0.02) == [(0, N)]
    t2 = t.copy()
    t2[1000:] += 0.06  # two samples missing in time
    assert contiguous_stretches(t2, None, ok, 0.02) == [(0, 1000), (1000, N)]
    c2 = counter.copy()
    c2[2000:] = (c2[2000:] + 3) % 16  # the counter says samples are missing
    assert contiguous_stretches(t, c2, ok, 0.02) == [(0, 2000), (2000, N)]
    ok[500] = False
    assert contiguous_stretches(t, counter, ok, 0.02) == [(0, 500), (501, N)]
    d = Diagnoser(**model_parts())
    short = {k: v[:300] for k, v in healthy.items()}
    with pytest.raises(DetectabilityError, match="150 diagnosed samples"):
        estimate_detectability(d.model, d.detector, short, warmup_samples=150)


def test_sample_history_keeps_the_last_window():
    h = SampleHistory(window_s=1.0, sample_time_s=0.02)
    for k in range(200):
        h.append(Sample(100.0 + 0.02 * k, k % 16, 60.0, 25.0, 3000.0, 20.0, 2.0))
    a = h.arrays()
    assert len(a["time_s"]) == 51 and a["time_s"][-1] == pytest.approx(100.0 + 0.02 * 199)
    assert a["time_s"][0] >= a["time_s"][-1] - 1.0 and set(a["counter"]) <= set(range(16))
    h.append(Sample(500.0, 0, 60.0, 25.0, 3000.0, 20.0, 2.0))  # after a long silence
    assert len(h.arrays()["time_s"]) == 1


def run_self_test(client, timeout_s: float = 30.0) -> dict:
    assert client.start_routine(0xF000).service_data.routine_status_record == b"\x01"
    deadline = time.monotonic() + timeout_s
    while True:
        rec = client.get_routine_result(0xF000).service_data.routine_status_record
        if rec[0] != 0x01 or time.monotonic() > deadline:
            return decode_self_test(rec)
        time.sleep(0.02)


def test_self_test_routine_over_the_bus_reports_the_live_estimate(tmp_path):
    with LiveRig(tmp_path) as r:
        applier = SettingsApplier(r.diagnoser)
        r.server.handler.on_setting = applier.set  # as the live daemon applies writes
        r.feed(1500)
        c = r.client
        c.change_session(0x03)
        got = run_self_test(c)
        assert got["status"] == "completed"
        # Same numbers as the estimator on the samples the server recorded.
        history = r.server.handler.self_test.history
        want = estimate_detectability(
            r.diagnoser.model, r.diagnoser.detector, history.arrays(), warmup_samples=150
        )
        assert got["samples"] == want.samples == 1500 - 150
        for ch in want.channels:
            g = got["channels"][ch.channel]
            assert g["p99"] == pytest.approx(ch.p99, abs=5e-5)
            assert g["threshold"] == pytest.approx(ch.threshold, abs=5e-5)
            assert g["margin"] == pytest.approx(ch.margin, abs=5e-4)
            assert g["side"] == ch.side and g["min_fault"] == ch.min_fault
        # A tester doubles the thresholds: the next self-test uses them.
        c.unlock_security_access(1)
        c.write_data_by_identifier(0xFD80, 2.0)
        again = run_self_test(c)
        for ch in want.channels:
            g = again["channels"][ch.channel]
            assert g["threshold"] == pytest.approx(2 * ch.threshold, abs=5e-5)
            assert g["min_fault"] is None or g["min_fault"] >= ch.min_fault
        assert r.server.handler.stats.internal_errors == 0
