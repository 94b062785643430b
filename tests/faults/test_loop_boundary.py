"""``virtual-ecu run --loop``: each loop is a new simulation, so the engine jumps at a boundary;
the ECU restarts there (0.1 s of silence, its counter running on) and diagd restarts its model:
no DTC at all at the boundaries. The broadcast's own frames, taken off python-can's virtual bus
(three loops, as fast as the bus takes them), replayed as received and stamped in real time;
the same frames without the silence (a seamless boundary) do set an engine DTC."""

from __future__ import annotations

import dataclasses
import threading
import uuid

import can
import pytest

from diagd.can.checks import DEFAULT_MAX_PAIR_GAP_S
from tests.faults import logtools as lt
from virtual_ecu.broadcast import RESTART_SILENCE_S, broadcast
from virtual_ecu.scenario import load_scenario

# samples a loop (30 s of engine time); with 1504 a loop ends on counter 15, so the next one's
# 0 continues the count: only the time after the silence shows the restart (gaps.py, rule 6)
LOOPS = (1500, 1504)


@pytest.fixture(scope="module", params=LOOPS, ids=lambda n: f"loop{n}")
def looped(tmp_path_factory, request):
    """The frames of three loops of the healthy scenario, as received."""
    loop = request.param
    ch = f"loop-{uuid.uuid4().hex[:8]}"
    sc = dataclasses.replace(load_scenario("healthy"), samples=loop, seed=7)
    stop = threading.Event()
    got = []
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        stats = broadcast(tx, sc, speed=None, loop=True, stop=stop,
                          on_loop=lambda i, _: i == 3 and stop.set())  # fmt: skip
        while (m := rx.recv(0.5)) is not None:
            got.append((m.timestamp, "vcan0", m.arbitration_id, bytes(m.data)))
    assert stats.loops == 3 and len(got) == 2 * 3 * loop
    return tmp_path_factory.mktemp("loop"), got, loop


def _restamped(frames, keep_silences: bool):
    """The frames 20 ms a sample from 1.7e9 s, the silences longer than 90 ms kept (or not:
    then the alive counter runs on too, as if the ECU had never restarted)."""
    pairs = lt.samples(frames)
    out, t = [], 1.7e9
    for k, (ap, ac) in enumerate(pairs):
        if k:
            gap = ap[0] - pairs[k - 1][0][0]
            t += gap if keep_silences and gap > 0.09 else 0.02
        if not keep_silences:
            ap, ac = lt.with_counter(ap, k % 16), lt.with_counter(ac, k % 16)
        out += [(t, *ap[1:]), (t + 0.0003, *ac[1:])]
    return out


def test_the_boundaries_are_silences_with_the_counter_back_at_0(looped):
    _, frames, loop = looped
    pairs = lt.samples(frames)
    assert [lt.counter(p[0]) for p in pairs] == [(k % loop) % 16 for k in range(len(pairs))]
    for k in (loop, 2 * loop):
        assert pairs[k][0][0] - pairs[k - 1][0][0] >= RESTART_SILENCE_S


@pytest.mark.parametrize("stamps", ["as received", "real time"])
def test_a_looped_broadcast_sets_no_dtc(looped, stamps):
    d, frames, loop = looped
    if stamps == "real time":
        frames = _restamped(frames, keep_silences=True)
    res = lt.replay_both(lt.write(d / f"{stamps.replace(' ', '_')}.log", frames), d)
    lt.same_both_ways(res)
    r = res["bulk"]
    # A sample whose two frames came more than the pair gap apart is no sample: the broadcast
    # thread, descheduled between them on a loaded machine, can do that to a real-time capture.
    split = sum(abs(ac[0] - ap[0]) > DEFAULT_MAX_PAIR_GAP_S for ap, ac in lt.samples(frames))
    assert split <= 2, split  # a stall now and then, not a broken pairing
    assert r["samples"] == 3 * loop - split
    assert not any(st & 0x0C for st, _, _ in r["dtcs"].values()), r["dtcs"]


def test_without_the_silence_the_boundary_sets_an_engine_dtc(looped):
    """Not vacuous: the engine does jump at the boundaries."""
    d, frames, _ = looped
    res = lt.replay_both(lt.write(d / "seamless.log", _restamped(frames, keep_silences=False)), d)
    assert lt.engine_dtcs(res["bulk"]) and lt.engine_dtcs(res["stream"])
