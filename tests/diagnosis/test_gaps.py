"""Missing samples (dropped frames), bad time stamps and non-finite signals in the Diagnoser.

The gap handling's settings (input-step tolerance, filter hold) were chosen on removal seeds
0-5; these tests remove samples with other seeds.
"""

import math

import numpy as np
import pytest

from diagd.diagnosis.metrics import score
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import FAULTS, Sample

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario

FIELDS = ("time_s", "map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")


@pytest.fixture(scope="module")
def diag():
    return Diagnoser.from_file()


@pytest.fixture(scope="module")
def healthy():
    return simulate(load_scenario("healthy"))


@pytest.fixture(scope="module")
def paper():
    return simulate(load_scenario("paper"))


def _keep_random(n, frac, seed):
    keep = np.random.default_rng(seed).random(n) >= frac
    keep[0] = True
    return keep


def _keep_bursts(n, count, seed):
    rng = np.random.default_rng(seed)
    keep = np.ones(n, dtype=bool)
    for s in rng.choice(np.arange(1, n - 12), count, replace=False):
        keep[s : s + rng.integers(2, 11)] = False
    return keep


def _arrays(r, keep):
    """The kept samples, with the alive counters the ECU gave them (so the gaps show there too)."""
    a = {f: np.asarray(getattr(r, f), dtype=float)[keep] for f in FIELDS}
    a["counter"] = (np.arange(len(keep)) % 16)[keep]
    return a


def _samples(a):
    return [
        Sample(
            a["time_s"][k],
            int(a["counter"][k]),
            a["map_kpa"][k],
            a["mat_degc"][k],
            a["speed_rpm"][k],
            a["throttle_deg"][k],
            a["fuel_gps"][k],
        )
        for k in range(len(a["time_s"]))
    ]


def _agree(diag, a, restarts=None):
    batch = diag.run(a, restarts=restarts)
    diag.reset()
    cut = set(restarts or ())
    online = []
    for k, s in enumerate(_samples(a)):
        if k in cut:
            diag.reset()
        online.append(diag.step(s))
    for k, v in enumerate(online):
        w = batch.verdict(k)
        assert (v.sample, v.detected, v.fault, v.warming_up) == (
            w.sample,
            w.detected,
            w.fault,
            w.warming_up,
        ), k
        np.testing.assert_allclose(v.residuals, w.residuals, atol=1e-9)
        np.testing.assert_allclose(v.class_outputs, w.class_outputs, atol=1e-9)
        np.testing.assert_allclose(v.combined, w.combined, atol=1e-9)
    return batch


@pytest.mark.parametrize("seed", [11, 12])
def test_healthy_run_with_random_missing_samples_raises_no_alarm(diag, healthy, seed):
    keep = _keep_random(len(healthy), 0.03, seed)
    v = diag.run(_arrays(healthy, keep))
    assert (~keep).sum() > 100
    assert not v.detected.any()
    assert v.warming_up.sum() == diag.warmup_samples  # bridged, never restarted


@pytest.mark.parametrize("seed", [11, 12])
def test_healthy_run_with_bursts_of_missing_samples_raises_no_alarm(diag, healthy, seed):
    keep = _keep_bursts(len(healthy), 60, seed)
    v = diag.run(_arrays(healthy, keep))
    assert not v.detected.any()


def test_without_bridging_the_same_gaps_do_raise_alarms(diag, healthy):
    # the property above is not vacuous: a model stepping once per sample drifts off
    keep = _keep_bursts(len(healthy), 60, 11)
    a = _arrays(healthy, keep)
    a["time_s"] = healthy.time_s[0] + 0.02 * np.arange(len(a["time_s"]))  # gaps hidden
    a["counter"] = np.arange(len(a["time_s"])) % 16  # from the counter too
    assert diag.run(a).detected.sum() > 20


def test_step_and_run_agree_on_gapped_data(diag, paper):
    keep = _keep_bursts(len(paper), 40, 13) & _keep_random(len(paper), 0.03, 13)
    a = _arrays(paper, keep)
    a["time_s"][900] = a["time_s"][899]  # duplicated stamp
    a["time_s"][1500] = a["time_s"][1499] - 0.3  # backwards
    a["time_s"][2000:] += 0.8  # a gap longer than 25 samples (40 more missing): restart
    a["counter"][2000:] = (a["counter"][2000:] + 40) % 16
    a["speed_rpm"][2500] = np.nan
    a["throttle_deg"][2600:2603] = np.inf
    a["time_s"][2700] = np.nan
    v = _agree(diag, a, restarts=[1234, 3000])
    assert set(v.fault[v.detected]) >= set(FAULTS)
    assert v.warming_up[2000] and v.warming_up[1234] and v.warming_up[2500]


def test_paper_faults_still_detected_and_isolated_with_missing_samples(diag, paper):
    keep = _keep_bursts(len(paper), 60, 14) & _keep_random(len(paper), 0.03, 14)
    v = diag.run(_arrays(paper, keep))
    s = score(v, np.asarray(paper.fault)[keep], np.asarray(paper.magnitude)[keep])
    assert len(s["events"]) == len(FAULTS)
    for ev in s["events"]:
        assert ev["detected"] and ev["isolation"] > 0.5, ev
    assert s["far_settled"] == 0.0


def test_a_gap_longer_than_the_limit_restarts_with_warm_up(diag, healthy):
    n_max = diag.max_gap_samples
    keep = np.ones(len(healthy), dtype=bool)
    keep[400 : 400 + n_max + 1] = False  # n_max + 1 samples missing: restart
    keep[1000 : 1000 + n_max] = False  # n_max missing: bridged
    a = _arrays(healthy, keep)
    v = diag.run(a)
    w = diag.warmup_samples
    assert v.warming_up[400 : 400 + w].all() and not v.warming_up[400 + w :].any()
    assert not v.detected.any()
    diag.reset()
    vs = [diag.step(s) for s in _samples(a)[: 1000 + w]]
    assert vs[400].warming_up and not vs[399].warming_up
    assert not any(x.warming_up for x in vs[400 + w :])


def test_non_finite_signals_are_skipped_and_do_not_poison_the_model(diag, healthy):
    a = _arrays(healthy, np.ones(len(healthy), dtype=bool))
    clean = diag.run(a)
    b = {f: v.copy() for f, v in a.items()}
    b["map_kpa"][300] = np.nan
    b["fuel_gps"][301] = -np.inf
    b["speed_rpm"][302] = 1e308 * 10
    v = _agree(diag, b)
    assert v.warming_up[300:303].all() and not v.detected[300:303].any()
    assert np.isfinite(v.residuals).all()
    # the model bridged the three skipped samples as missing ones (inputs held, not the true
    # ones: a small difference) and carries on as before
    assert np.abs(v.predicted[303:] - clean.predicted[303:]).max() < 1e-3
    assert not v.detected.any()
    diag.reset()
    odd = Sample(math.nan, 0, math.nan, 20.0, 1000.0, "x", None)  # a library user's garbage
    assert diag.step(odd).warming_up


def test_faster_than_real_time_stream_with_pauses_is_not_a_gap(diag, healthy):
    """A stream replayed or generated 20x faster, pausing now and then (the demo, a busy bus):
    its time stamps say nothing about missing samples; the alive counter does."""
    a = _arrays(healthy, np.ones(len(healthy), dtype=bool))
    t = 0.001 * np.arange(len(a["time_s"]))
    t[2000:] += 0.03  # a pause that, in time, looks like a missing sample
    t[4000:] += 0.005
    a["time_s"] = t
    v = _agree(diag, a)
    assert not v.detected.any() and not v.warming_up[diag.warmup_samples :].any()
    # a long one (in time 24 missing samples, the counter going on) is frames held back and
    # sent late (a sender that stalled): the counter's word, no restart, no alarm
    t[3000:] += 0.5
    v = _agree(diag, a)
    w = diag.warmup_samples
    assert v.warming_up.sum() == w and not v.detected.any()
    # and with real samples missing, the counter shows them however fast the stream runs
    keep = _keep_bursts(len(healthy), 40, 21)
    b = _arrays(healthy, keep)
    b["time_s"] = 0.001 * np.arange(len(b["time_s"]))
    w = diag.run(b)
    assert not w.detected.any()


@pytest.mark.parametrize(
    "dt, counter, last_c, want, why",
    [
        (0.02, 6, 5, 0, "the next sample"),
        (0.06, 8, 5, 2, "two lost: time and counter agree"),
        (0.07, 8, 5, 2, "two lost, 10 ms of jitter"),
        (0.02, 10, 5, 0, "+5 on a frame on time: a counter glitch, nothing lost"),
        (0.028, 10, 5, 0, "... 8 ms late: still on time"),
        (0.06, 15, 5, 26, "the counter says 9 lost, time 2: they disagree, restart"),
        (0.12, 6, 5, 0, "0.1 s of silence, the counter going on: frames late, the counter's word"),
        (0.12, 0, 12, 26, "0.1 s of silence, the counter back at 0: the ECU restarted"),
        (0.01, 5, 5, 0, "the same counter 10 ms later: a repeat"),
        (0.02, 0, 9, 26, "a jump to 0 on time: the ECU restarted"),
        (0.12, 0, 15, 0, "0 after 15 after a silence: a stall or a restart, the session's call"),
        (0.04, 0, 15, 0, "0 after 15, 20 ms late: a delay"),
        (0.04, 7, 6, 0, "20 ms late: a delay"),
        (0.06, 0, 13, 2, "two lost, landing on 0: time agrees"),
        (0.005, 9, 5, 3, "5 ms: faster than any real-time schedule, the counter's word"),
        (0.005, 0, 5, 26, "... where a jump to 0 is an ECU restart"),
        (0.34, 5, 4, 16, "16 lost: time decides, agreeing modulo 16"),
        (0.70, 5, 4, 26, "more than 32 by time: restart"),
        (-0.01, 9, 5, 0, "a stamp going back: taken as consecutive"),
        (-0.02, 4, 5, 0, "a frame after a later one: its counter went back, not 14 lost"),
    ],
)
def test_time_and_counter_reconciled(dt, counter, last_c, want, why):
    from diagd.diagnosis.gaps import batch_gaps, missing_before

    assert missing_before(1.0 + dt, counter, 1.0, last_c, 0.02, 25) == want, why
    got = batch_gaps(np.array([1.0, 1.0 + dt]), np.array([last_c, counter]), 0.02, 25)
    assert got.tolist() == [0, want], why


def _glitched(r):
    """A healthy run's samples with alive-counter faults on frames that come on time: a +5
    jump (the counter goes on from there), a single corrupted counter, a jump to 0 (an ECU
    restart), and a counter back at 0 after 0.1 s of silence (an ECU restarting from 11)."""
    a = _arrays(r, np.ones(len(r), dtype=bool))
    c = a["counter"]
    c[1000:] = (c[1000:] + 5) % 16
    c[1500] = (c[1500] + 7) % 16
    c[2500:] = (c[2500:] - c[2500]) % 16
    c[3600:] = (c[3600:] - c[3600]) % 16  # 3600 is a 0 that does not continue the count ...
    a["time_s"][3600:] += 0.1  # ... after a silence
    assert c[3599] not in (0, 15) and c[3600] == 0 and c[1500] != 0 and c[1499] != 15
    return a


def test_a_counter_glitch_on_time_bridges_nothing_and_an_ecu_restart_restarts(diag, healthy):
    clean = diag.run(_arrays(healthy, np.ones(len(healthy), dtype=bool)))
    a = _glitched(healthy)
    v = _agree(diag, a)
    assert not v.detected.any()
    w = diag.warmup_samples
    # the glitches moved the model not at all: the same predictions as without them
    # (to the last bits: numpy's SIMD sums may round differently with the arrays' alignment)
    np.testing.assert_allclose(v.predicted[:2500], clean.predicted[:2500], rtol=0, atol=1e-12)
    # the ECU restarts restarted the model: a warm-up each, nothing else
    assert v.warming_up[2500 : 2500 + w].all() and v.warming_up[3600 : 3600 + w].all()
    assert v.warming_up.sum() == 3 * w
