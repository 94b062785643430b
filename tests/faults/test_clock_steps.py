"""The logger's clock stepping mid-log (NTP, an RTC set): frame time is the only clock a replay
has. Forward, the step reads as a silence: U0100 (communication lost, then restored) and the
model restarts, no engine DTC. Back, a new operation cycle (two recordings in one file): the
model and decoder restart, no DTC at all. Bulk and frame-by-frame replay agree."""

from __future__ import annotations

import pytest

from tests.faults import logtools as lt


@pytest.fixture(scope="module")
def healthy(tmp_path_factory):
    d = tmp_path_factory.mktemp("clock")
    return d, lt.samples(lt.read(lt.recorded(d / "healthy.log", seed=21)))


@pytest.mark.parametrize("step_s", [3600.0, 5.0, -1.0, -3600.0])
def test_a_clock_step_sets_no_engine_dtc(healthy, step_s):
    d, pairs = healthy
    frames = [lt.shifted(f, step_s if k >= 3000 else 0.0) for k, p in enumerate(pairs) for f in p]
    res = lt.replay_both(lt.write(d / f"step{step_s:+.0f}.log", frames), d)
    lt.same_both_ways(res)
    r = res["bulk"]
    assert r["samples"] == len(pairs)
    assert not lt.engine_dtcs(r), r["dtcs"]
    kinds = [e["event"] for e in r["events"]]
    if step_s > 0:  # what the log shows: a silence
        assert lt.confirmed(r, "U0100") and "communication_restored" in kinds
    else:  # time going back: a new cycle, nothing to report
        assert not any(st & 0x0C for st, _, _ in r["dtcs"].values()), r["dtcs"]
        assert "communication_lost" not in kinds
