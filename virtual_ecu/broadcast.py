"""Send a scenario's frames on a live python-can bus, paced against absolute deadlines.

Sample k of the whole session (across loops) is due at ``t0 + k * sample_time / speed`` on the
monotonic clock, so pacing never drifts: a late sample is sent at once and the next one is due at
its own deadline again. ``speed=None`` sends as fast as the bus takes frames.

With ``loop`` the next loop is simulated in a background thread while the current one is sent
(0.15 to 0.3 s of CPU per 6000 samples). Under the GIL's default 5 ms switch interval that made
samples up to ~10 ms late while it ran; ``virtual-ecu run`` lowers the interval to 0.5 ms
(measured: within ~2.5 ms). Library callers wanting the same can call
``sys.setswitchinterval(0.0005)``.

With ``loop`` each loop is a new simulation that starts at the steady state of its first
throttle angle, so the engine jumps at a loop boundary: the ECU restarts there. It is silent
for ``RESTART_SILENCE_S`` (0.1 s, well inside a receiver's 0.5 s communication timeout) and
then starts again, its alive counter back at 0, as an ECU's does at start; diagd's gap rules
take a counter back at 0 after a silence for what it is, a restart (``diagd.diagnosis.gaps``:
the model restarts, no false DTC at the boundary). The deadlines after the silence are shifted
by it (no burst of late samples).

With a ``vehicle`` (:class:`virtual_ecu.vehicle.VehicleEncoder`) the frames are the vehicle's
messages: step j of the session (the encoder's ``step_s``, e.g. 10 ms) is due at
``t0 + j * step_s / speed`` and sends the messages due at that step, back to back in the map's
message order; ``BroadcastStats.samples`` then counts steps.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import can

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID
from diagd.errors import DiagdError
from virtual_ecu.engine import Engine
from virtual_ecu.frames import FrameEncoder, iter_payloads
from virtual_ecu.scenario import Scenario
from virtual_ecu.simulate import SimResult, simulate
from virtual_ecu.vehicle import VehicleEncoder, iter_steps, to_message

MAX_CONSECUTIVE_SEND_ERRORS = 50
RESTART_SILENCE_S = 0.1  # the ECU's silence at a loop boundary (module docstring)


@dataclass
class BroadcastStats:
    samples: int = 0
    frames: int = 0
    send_errors: int = 0
    loops: int = 0
    late_samples: int = 0  # samples sent more than one sample time after their deadline
    clipped: int = 0  # values clipped into their DBC range while encoding
    stopped: bool = False  # stopped by the stop event (not by the end of the scenario)
    last_error: str = field(default="", repr=False)


class BroadcastError(DiagdError):
    """The bus keeps refusing frames."""


def broadcast(
    bus: can.BusABC,
    scenario: Scenario,
    *,
    speed: float | None = 1.0,
    loop: bool = False,
    stop: threading.Event | None = None,
    on_loop: Callable[[int, Scenario], None] | None = None,
    engine: Engine | None = None,
    vehicle: VehicleEncoder | None = None,
) -> BroadcastStats:
    """Broadcast ``scenario`` on ``bus``; ``speed`` x real time (None = as fast as possible).

    With ``loop`` the scenario repeats forever, loop i using seed ``scenario.seed + i`` (fresh
    excitation, same faults) while the deadlines run on, the ECU silent for
    ``RESTART_SILENCE_S`` between loops and its alive counter back at 0 (a restart; module
    docstring). ``engine``: the
    engine's parameters and sensors (default: Set A, the scenario's sensors). Returns when the
    scenario ends or ``stop`` is set. Send errors (e.g. a full SocketCAN queue) are counted and
    the frame is dropped; ``MAX_CONSECUTIVE_SEND_ERRORS`` in a row raise BroadcastError.
    ``vehicle``: send a vehicle's messages instead of engine.dbc's (module docstring).
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0 or None, got {speed!r}")
    stop = stop if stop is not None else threading.Event()
    stats = BroadcastStats()
    enc = FrameEncoder() if vehicle is None else vehicle
    clipped0 = enc.clipped
    step = scenario.sample_time if vehicle is None else vehicle.step_s
    period = step / speed if speed is not None else 0.0
    # the next loop is simulated in the background so that a loop boundary does not stall pacing
    pool = ThreadPoolExecutor(max_workers=1) if loop else None
    sim: Callable[[Scenario], SimResult]
    frames: Callable[[SimResult, int], Iterator[Sequence[can.Message]]]
    try:
        if vehicle is not None:
            vehicle.reset()
            sim = partial(vehicle.simulate, engine=engine)
            frames = partial(_vehicle_steps, vehicle)
        else:
            sim = (
                partial(simulate, params=engine.params, sensors=engine.sensors)
                if engine
                else simulate
            )
            frames = partial(_default_steps, enc)
        args = (speed, period, loop, stop, on_loop, stats, pool, sim, frames)
        return _run(bus, scenario, *args)
    finally:
        stats.clipped = enc.clipped - clipped0
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


def _default_steps(enc, result, first):
    """Per sample the two engine.dbc frames."""
    for _k, ap, ac in iter_payloads(result, enc, first_sample=first):
        yield (
            can.Message(arbitration_id=AIRPATH_ID, is_extended_id=False, data=ap),
            can.Message(arbitration_id=ACTUATION_ID, is_extended_id=False, data=ac),
        )


def _vehicle_steps(vehicle, result, first):
    """Per step of a vehicle run the frames due (possibly none)."""
    for _j, frames in iter_steps(result, vehicle, first_step=first):
        yield [to_message(m, data) for m, data in frames]


def _run(bus, scenario, speed, period, loop, stop, on_loop, stats, pool, sim, frames):
    consecutive = 0
    i = 0
    sc = scenario
    result = sim(sc)
    t0 = time.monotonic()  # after the first simulation: sample (step) 0 is due now
    while True:
        if on_loop is not None:
            on_loop(i, sc)
        upcoming = None
        if pool is not None:
            nxt = scenario.with_seed(scenario.seed + i + 1)
            upcoming = (nxt, pool.submit(sim, nxt))
        # each loop is an ECU start: its alive counter begins at 0 (a multiple of 16 ahead)
        for step_frames in frames(result, stats.samples + (-stats.samples) % 16):
            if speed is not None:
                due = t0 + stats.samples * period
                delay = due - time.monotonic()
                if delay > 0:
                    if stop.wait(delay):
                        stats.stopped = True
                        return stats
                elif -delay > period:
                    stats.late_samples += 1
            if stop.is_set():
                stats.stopped = True
                return stats
            for fr in step_frames:
                try:
                    bus.send(fr)
                except can.CanError as exc:
                    stats.send_errors += 1
                    stats.last_error = str(exc)
                    consecutive += 1
                    if consecutive >= MAX_CONSECUTIVE_SEND_ERRORS:
                        raise BroadcastError(
                            f"the bus refused {consecutive} frames in a row: {exc}"
                        ) from None
                else:
                    consecutive = 0
                    stats.frames += 1
            stats.samples += 1
        stats.loops += 1
        i += 1
        if upcoming is None:
            return stats
        sc, fut = upcoming
        result = fut.result()
        # The ECU restarts: silent for a moment, then the next loop on deadlines shifted by it.
        if speed is not None:
            t0 += RESTART_SILENCE_S
        elif stop.wait(RESTART_SILENCE_S):
            stats.stopped = True
            return stats
