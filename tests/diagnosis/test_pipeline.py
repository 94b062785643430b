"""The Diagnoser: online step and batch run agree; warm-up, reset, independence; paper faults."""

import dataclasses

import numpy as np
import pytest

from diagd.diagnosis.metrics import score
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import FAULTS, NO_FAULT, Sample, Verdict

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


@pytest.fixture(scope="module")
def paper_run():
    return simulate(load_scenario("paper"))


@pytest.fixture(scope="module")
def diag():
    return Diagnoser.from_file()


def _samples(r, a=0, b=None):
    b = len(r) if b is None else b
    return [
        Sample(
            float(r.time_s[k]),
            k % 16,
            float(r.map_kpa[k]),
            float(r.mat_degc[k]),
            float(r.speed_rpm[k]),
            float(r.throttle_deg[k]),
            float(r.fuel_gps[k]),
        )
        for k in range(a, b)
    ]


def _same(v: Verdict, w: Verdict):
    assert (v.sample, v.detected, v.fault, v.warming_up) == (
        w.sample,
        w.detected,
        w.fault,
        w.warming_up,
    )
    np.testing.assert_allclose(v.residuals, w.residuals, atol=1e-9)
    np.testing.assert_allclose(v.combined, w.combined, atol=1e-9)
    np.testing.assert_allclose(v.confidence, w.confidence, atol=1e-9)
    np.testing.assert_allclose(v.class_outputs, w.class_outputs, atol=1e-9)


def test_step_and_run_give_the_same_verdicts(diag, paper_run):
    batch = diag.run(paper_run)
    diag.reset()
    online = [diag.step(s) for s in _samples(paper_run)]
    assert len(online) == len(batch)
    for k, v in enumerate(online):
        _same(v, batch.verdict(k))
    # the run holds detections and isolations of every kind, so the comparison meant something
    assert set(batch.fault[batch.detected]) >= set(FAULTS)


def test_warm_up_is_flagged_and_never_detected(diag, paper_run):
    diag.reset()
    vs = [diag.step(s) for s in _samples(paper_run, 0, diag.warmup_samples + 5)]
    assert all(v.warming_up and not v.detected for v in vs[: diag.warmup_samples])
    assert not any(v.warming_up for v in vs[diag.warmup_samples :])


def test_reset_restarts_the_model_like_run_with_restarts(diag, paper_run):
    cut = 1234
    batch = diag.run(paper_run, restarts=[cut])
    diag.reset()
    samples = _samples(paper_run, 0, 1600)
    online = [diag.step(s) for s in samples[:cut]]
    diag.reset()
    online += [diag.step(s) for s in samples[cut:]]
    assert online[cut].warming_up and online[cut].sample == cut
    for k in range(0, 1600, 7):
        _same(online[k], batch.verdict(k))


def test_model_never_sees_the_measured_outputs_after_the_start(diag, paper_run):
    bent = dataclasses.replace(
        paper_run,
        speed_rpm=paper_run.speed_rpm * np.where(np.arange(len(paper_run)) > 10, 1.3, 1.0),
        map_kpa=paper_run.map_kpa + np.where(np.arange(len(paper_run)) > 10, 7.0, 0.0),
    )
    a, b = diag.run(paper_run), diag.run(bent)
    np.testing.assert_array_equal(a.predicted, b.predicted)
    assert b.detected[diag.warmup_samples :].all()  # and the bent measurements are all flagged


def test_default_model_detects_and_isolates_the_paper_faults(diag, paper_run):
    v = diag.run(paper_run)
    s = score(v, paper_run.fault, paper_run.magnitude)
    for ev in s["events"]:
        assert ev["detected"] and ev["delay_s"] < 1.0, ev
        assert ev["isolation"] > 0.5, ev
    assert s["far_settled"] == 0.0  # no false alarm outside the fault windows and their settling
    # what is detected outside the windows are tails: within the 3 s after a fault ends (the
    # engine's speed still recovering; diagd.dtc.manager counts them for that fault)
    f = paper_run.fault
    ends = [k for k in range(1, len(f)) if f[k] == NO_FAULT and f[k - 1] != NO_FAULT]
    out = np.flatnonzero(v.detected & (f == NO_FAULT))
    since_end = [min((k - e for e in ends if k >= e), default=None) for k in out]
    assert all(d is not None and d < 150 for d in since_end), since_end


def test_score_counts_false_alarm_episodes_per_hour_of_fault_free_driving():
    from types import SimpleNamespace

    from diagd.diagnosis.metrics import detection_episodes, score

    n = 18000  # 6 minutes of 20 ms samples, a 200-sample fault in the middle
    det = np.zeros(n, dtype=bool)
    det[[100, 110, 140]] = True  # 100 and 110 one episode, 140 (30 samples on) another
    det[5000:5200] = True  # the fault: a detection, not a false alarm
    det[5210] = True  # within the settle time after it: not counted either
    det[9000:9400] = True  # one long episode
    labels = np.array(["none"] * n, dtype=object)
    labels[5000:5200] = "sensor_speed"

    class V(SimpleNamespace):  # the VerdictArrays fields score reads
        def __len__(self):
            return n

    v = V(
        warming_up=np.zeros(n, dtype=bool),
        detected=det,
        fault=np.where(det, "sensor_speed", "none").astype(object),
        time_s=np.arange(n) * 0.02,
        raw_residuals=np.zeros((n, 3)),
    )
    s = score(v, labels)
    assert detection_episodes(det[:200]) == 2
    assert s["false_alarm_episodes"] == 3
    settled_h = (n - 200 - 150) * 0.02 / 3600
    assert s["false_alarm_episodes_per_hour"] == pytest.approx(3 / settled_h)
