"""Alive-counter faults in a healthy log (valid CRCs, so only the counter's story is wrong): no
engine DTC, no U0401, the same in bulk and frame-by-frame replay. Glitches on frames that come
on time bridge nothing; frames reordered; an ECU restart (counter back to 0, on time or after a
silence) restarts the model rather than counting a burst of faults; real losses are bridged."""

from __future__ import annotations

import numpy as np
import pytest

from tests.faults import logtools as lt


@pytest.fixture(scope="module")
def healthy(tmp_path_factory):
    d = tmp_path_factory.mktemp("counters")
    return d, lt.samples(lt.read(lt.recorded(d / "healthy.log", seed=21)))


def _replayed(d, name, pairs):
    log = lt.write(d / f"{name}.log", [f for p in pairs for f in p])
    res = lt.replay_both(log, d)
    lt.same_both_ways(res)
    return res["bulk"]


def _recounted(pair, c):
    return [lt.with_counter(f, c) for f in pair]


def test_counter_glitches_on_time_set_no_dtc(healthy):
    d, smp = healthy
    s = list(smp)
    for k in (1000, 2500, 4000):  # one sample's counter +5 (two jumps each)
        s[k] = _recounted(s[k], lt.counter(s[k][0]) + 5)
    for k in range(5000, len(s)):  # a +5 jump the counter goes on from
        s[k] = _recounted(s[k], lt.counter(s[k][0]) + 5)
    r = _replayed(d, "glitches", s)
    assert r["decoder"]["rejected_by_reason"]["counter_jump"] == 7  # each counted
    assert not lt.engine_dtcs(r), r["dtcs"]
    assert not r["dtcs"]["U0401"][0] & 0x0C


def test_reordered_samples_set_no_dtc(healthy):
    d, smp = healthy
    s = list(smp)
    for k in (1000, 3000, 4500):  # two samples swapped, each with its own time stamp
        s[k], s[k + 1] = s[k + 1], s[k]
    r = _replayed(d, "reordered", s)
    assert r["decoder"]["rejected_by_reason"]["counter_jump"] == 9
    assert not lt.engine_dtcs(r), r["dtcs"]


def test_an_ecu_restart_is_a_restart_not_a_burst_of_faults(healthy):
    d, smp = healthy
    s = [list(p) for p in smp]
    # at 2003 the ECU restarts on time: its counter begins again at 0; at 4015 after 0.2 s of
    # silence (the engine running on: those samples are missing)
    for k in range(2003, len(s)):
        s[k] = _recounted(s[k], k - 2003)
    for k in range(4015, len(s)):
        s[k] = _recounted(s[k], k - 4015)
    assert lt.counter(s[2002][0]) != 15 and lt.counter(s[4004][0]) != 15
    r = _replayed(d, "restarts", s[:4005] + s[4015:])
    assert r["decoder"]["rejected_by_reason"]["counter_jump"] == 2  # one event each
    assert not any(st & 0x0C for st, _, _ in r["dtcs"].values()), r["dtcs"]  # no U0100 either


def test_lost_samples_are_bridged(healthy):
    d, smp = healthy
    rng = np.random.default_rng(5)
    drop = set(rng.choice(np.arange(100, len(smp) - 20), 60, replace=False).tolist())
    for a in rng.choice(np.arange(100, len(smp) - 20), 15, replace=False).tolist():
        drop |= set(range(a, a + int(rng.integers(2, 9))))
    r = _replayed(d, "lost", [p for k, p in enumerate(smp) if k not in drop])
    assert r["samples"] == len(smp) - len(drop)
    assert not lt.engine_dtcs(r), r["dtcs"]
