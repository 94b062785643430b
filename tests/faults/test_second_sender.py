"""A second ECU sending the engine's frames (two virtual ECU runs interleaved on one bus): the
second sender is reported, U0401 confirmed, and no engine DTC, not even pending; from the first
frame (the whole log) or joining mid-run and leaving again, its alive counter equal to the
first's, one ahead (the two sequences merge into one) or elsewhere; bulk and frame-by-frame
replay alike."""

from __future__ import annotations

import pytest

from tests.faults import logtools as lt


@pytest.fixture(scope="module")
def ecus(tmp_path_factory):
    d = tmp_path_factory.mktemp("senders")
    a = lt.read(lt.recorded(d / "a.log", seed=5))
    b = lt.read(lt.recorded(d / "b.log", seed=6))
    return d, a, b


def _replayed(d, name, frames):
    res = lt.replay_both(lt.write(d / f"{name}.log", frames), d)
    lt.same_both_ways(res)
    return res["bulk"]


def test_two_ecus_on_one_bus_set_u0401_and_no_engine_dtc(ecus):
    d, a, b = ecus
    r = _replayed(d, "two", lt.interleaved(a, [lt.shifted(f, 0.005) for f in b]))
    first = next(e for e in r["events"] if e["event"] == "second_sender")
    assert first["elapsed_s"] <= 1.0 + 1e-6
    assert lt.confirmed(r, "U0401")
    assert not lt.engine_dtcs(r), r["dtcs"]
    held = [e for e in r["events"] if e["event"] == "engine_tests_held"]  # said, not silent
    assert held and held[-1]["total"] > 10000 and "more than one sender" in held[-1]["why"]


@pytest.mark.parametrize("ahead, offset_s", [(0, 0.005), (1, 0.012), (5, 0.002)])
def test_a_second_ecu_for_a_while_sets_no_engine_dtc(ecus, ahead, offset_s):
    """From 40 s to 80 s, its counter ``ahead`` of the first ECU's, its frames ``offset_s``
    after the first's."""
    d, a, b = ecus
    joined = [
        lt.shifted(lt.with_counter(f, lt.counter(f) + ahead), offset_s)
        for f in b
        if 40.0 <= f[0] - 1.7e9 < 80.0
    ]
    r = _replayed(d, f"join{ahead}", lt.interleaved(a, joined))
    said = [(e["event"], e["elapsed_s"]) for e in r["events"] if "sender" in e["event"]]
    assert [k for k, _ in said] == ["second_sender", "second_sender_gone"]
    assert 40.0 < said[0][1] <= 42.0 and 80.0 < said[1][1] <= 82.0
    assert r["dtcs"]["U0401"][0] & 0x08  # confirmed while it sent (healed since)
    assert not lt.engine_dtcs(r), r["dtcs"]
