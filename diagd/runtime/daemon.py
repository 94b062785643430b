"""The live daemon: a bus, a ``can.Notifier``, one ``DiagSession``, a clean stop.

Threads: the notifier's reader thread decodes and diagnoses each frame as it arrives (50 Hz,
well under a millisecond per sample); the main thread ticks the session's timers every 50 ms and
waits for SIGINT/SIGTERM. The UDS server, when enabled, shares the notifier. On stop the
notifier is stopped first, so no frame is half-processed, then the DTC store is closed.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from diagd.runtime.session import DiagSession

TICK_S = 0.05


class FrameListener(can.Listener):
    """Hands frames to the session; errors in processing are counted, never kill the thread."""

    def __init__(self, session: DiagSession, own_ids: frozenset[int]) -> None:
        self.session = session
        self.own_ids = own_ids
        self.errors = 0
        self.last_error: str = ""

    def on_message_received(self, msg: can.Message) -> None:
        # udp_multicast loops our own frames back to us; they are never inputs.
        if msg.arbitration_id in self.own_ids:
            return
        try:
            self.session.on_frame(msg)
        except Exception as exc:  # a bug or a bizarre frame must not stop the daemon
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def on_error(self, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"


class Daemon:
    def __init__(
        self,
        bus: can.BusABC,
        session: DiagSession,
        *,
        own_ids: frozenset[int] = frozenset(),
        clock: Callable[[], float] = time.time,
        extra_listeners: tuple[Any, ...] = (),
    ) -> None:
        self.bus = bus
        self.session = session
        self.clock = clock
        self.listener = FrameListener(session, own_ids)
        self.notifier = can.Notifier(bus, [self.listener, *extra_listeners], timeout=0.1)
        self.stop_event = threading.Event()
        self._stopped = False

    def install_signal_handlers(self) -> None:
        def _handler(signum: int, _frame: Any) -> None:
            self.stop_event.set()

        signal.signal(signal.SIGTERM, _handler)
        signal.signal(signal.SIGINT, _handler)

    def run(
        self, *, duration_s: float | None = None, until: Callable[[], bool] | None = None
    ) -> None:
        """Tick until stopped (signal, ``stop()``, ``duration_s`` elapsed or ``until()`` true)."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not self.stop_event.is_set():
            self.session.tick(self.clock())
            if t_end is not None and time.monotonic() >= t_end:
                break
            if until is not None and until():
                break
            self.stop_event.wait(TICK_S)

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.stop_event.set()
        self.notifier.stop(timeout=2.0)
        with self.session.lock:
            self.session.state = "stopping"
