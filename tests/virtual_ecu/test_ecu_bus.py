"""Frames on a real python-can virtual bus, received by a second bus object."""

import threading
import time
import uuid

import can
import numpy as np
import pytest

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from virtual_ecu.broadcast import broadcast
from virtual_ecu.cli import main
from virtual_ecu.frames import messages
from virtual_ecu.scenario import Scenario
from virtual_ecu.simulate import simulate

PROF = e2e_profiles(load_database())


def channel():
    return f"vecu-{uuid.uuid4().hex[:8]}"


def receive(bus, n, timeout=10.0):
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(0.2)
        if m is not None:
            out.append(m)
    return out


def check_stream(msgs, samples, loop: int | None = None):
    """Paired frames with valid CRCs, the alive counter +1 a sample (back at 0 at each start
    of a loop of ``loop`` samples: the ECU restarts)."""
    assert len(msgs) == 2 * samples
    assert [m.arbitration_id for m in msgs] == [AIRPATH_ID, ACTUATION_ID] * samples
    for k in range(samples):
        ap, ac = msgs[2 * k], msgs[2 * k + 1]
        assert PROF[AIRPATH_ID].check(ap.data) and PROF[ACTUATION_ID].check(ac.data)
        want = (k % loop if loop else k) % 16
        assert ap.data[1] & 0x0F == ac.data[1] & 0x0F == want


def test_max_speed_frames_in_order_with_valid_crcs_and_bytes():
    ch = channel()
    sc = Scenario(name="bus", samples=150, seed=3)
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        stats = broadcast(tx, sc, speed=None)
        msgs = receive(rx, 300)
    assert stats.samples == 150 and stats.frames == 300 and stats.send_errors == 0
    check_stream(msgs, 150)
    want = [bytes(m.data) for m in messages(simulate(sc))]
    assert [bytes(m.data) for m in msgs] == want


def test_realtime_pacing_20ms_period_without_drift():
    ch = channel()
    samples = 30
    sc = Scenario(name="rt", samples=samples, seed=3)
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        t0 = time.monotonic()
        stats = broadcast(tx, sc, speed=1.0)
        wall = time.monotonic() - t0
        msgs = receive(rx, 2 * samples)
    check_stream(msgs, samples)
    stamps = np.array([m.timestamp for m in msgs[::2]])
    period = np.diff(stamps)
    assert np.mean(period) == pytest.approx(0.02, abs=0.002)
    assert np.median(period) == pytest.approx(0.02, abs=0.003)
    # absolute deadlines: the last sample is due at 29 * 20 ms; no accumulated lag
    assert stamps[-1] - stamps[0] == pytest.approx(0.58, abs=0.03)
    # wall time: 29 periods after the first sample plus start-up; generous for a loaded machine
    assert 0.55 < wall < 1.0, wall
    assert stats.late_samples <= 5, stats


def test_stop_event_stops_promptly_and_loop_restarts_counter():
    ch = channel()
    sc = Scenario(name="loop", samples=20, seed=3)
    stop = threading.Event()
    result = {}
    with (
        can.Bus(interface="virtual", channel=ch) as rx,
        can.Bus(interface="virtual", channel=ch) as tx,
    ):
        th = threading.Thread(
            target=lambda: result.update(stats=broadcast(tx, sc, speed=4.0, loop=True, stop=stop))
        )
        th.start()
        msgs = receive(rx, 2 * 45, timeout=5.0)  # more than two loops of 20 samples
        stop.set()
        th.join(timeout=2.0)
        assert not th.is_alive()
    stats = result["stats"]
    assert stats.stopped and stats.loops >= 2
    check_stream(msgs, 45, loop=20)  # each loop an ECU start: the counter back at 0


def test_cli_run_on_virtual_bus(tmp_path, capsys):
    ch = channel()
    toml = tmp_path / "s.toml"
    toml.write_text('name = "cli"\nsamples = 50\nseed = 9\n')
    with can.Bus(interface="virtual", channel=ch) as rx:
        rc = {}
        th = threading.Thread(
            target=lambda: rc.update(
                v=main(
                    [
                        "run",
                        "--interface",
                        "virtual",
                        "--channel",
                        ch,
                        "--speed",
                        "max",
                        "--scenario",
                        str(toml),
                    ]
                )
            )
        )
        th.start()
        th.join(timeout=10)
        msgs = receive(rx, 100, timeout=2.0)
    assert rc["v"] == 0
    check_stream(msgs, 50)
    err = capsys.readouterr().err
    assert "sent 100 frames (50 samples)" in err


@pytest.mark.socketcan
def test_socketcan_vcan0_round_trip():
    """On a machine with vcan0 (the VM lane): the same checks over real SocketCAN."""
    sc = Scenario(name="vcan", samples=100, seed=3)
    with (
        can.Bus(interface="socketcan", channel="vcan0") as rx,
        can.Bus(interface="socketcan", channel="vcan0") as tx,
    ):
        stats = broadcast(tx, sc, speed=5.0)
        msgs = [m for m in receive(rx, 200) if m.arbitration_id in (AIRPATH_ID, ACTUATION_ID)]
    assert stats.send_errors == 0
    check_stream(msgs, 100)
    assert [bytes(m.data) for m in msgs] == [bytes(m.data) for m in messages(simulate(sc))]
