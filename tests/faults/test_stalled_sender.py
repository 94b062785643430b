"""A sender that stalls (a loaded ECU, a gateway that buffers, the VM lane's emulated CPU) and
then sends what it held at once: nothing is lost, the counter runs on, and the frames come late
and then in a burst. Each stall here ends on counter 0 after 15, which an ECU restart (counter
back at 0 after a silence) also shows: the burst after it tells the two apart, so the model is
not restarted mid-fault (in CI's VM those restarts hid the speed sensor fault), and the paper
scenario's DTCs are those of the same log sent on time, in bulk and frame-by-frame replay."""

from __future__ import annotations

import pytest

from tests.faults import logtools as lt

STALL_S = 0.2  # each stall: 10 samples held, then sent 1 ms apart


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    d = tmp_path_factory.mktemp("stall")
    return d, lt.samples(lt.read(lt.recorded(d / "paper.log", scenario="paper", seed=3)))


def _stalled(pairs, every: int):
    """The pairs with a stall before every ``every``-th sample whose counter is 0."""
    out, late_until, burst_t = [], -1, 0.0
    zeros = [k for k, p in enumerate(pairs) if k and lt.counter(p[0]) == 0]
    stalls = set(zeros[::every])
    for k, pair in enumerate(pairs):
        t_due = pair[0][0]
        if k in stalls:
            late_until, burst_t = k + int(STALL_S / 0.02), t_due + STALL_S - 0.02
        if k < late_until:  # held during the stall, sent in a burst after it
            burst_t += 0.001
            out.append([lt.shifted(f, burst_t - t_due) for f in pair])
        else:
            out.append(pair)
    return out


def test_stalls_on_counter_0_keep_the_faults_dtcs(paper):
    d, pairs = paper
    clean = lt.replay_both(lt.write(d / "clean.log", [f for p in pairs for f in p]), d)
    stalled = _stalled(pairs, every=2)
    assert (
        sum(1 for a, b in zip(stalled, stalled[1:], strict=False) if b[0][0] - a[0][0] > 0.15) >= 10
    )
    res = lt.replay_both(lt.write(d / "stalled.log", [f for p in stalled for f in p]), d)
    lt.same_both_ways(res)
    want = lt.engine_dtcs(clean["bulk"])
    assert want == {"P0336", "P0106", "P0111", "P026C", "P2279"}
    assert lt.engine_dtcs(res["bulk"]) == want
    assert {c for c in want if lt.confirmed(res["bulk"], c)} == {
        c for c in want if lt.confirmed(clean["bulk"], c)
    }
    assert res["bulk"]["samples"] == len(pairs)
