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
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from diagd.runtime.session import DiagSession

TICK_S = 0.05


class OwnFrames:
    """Tells this daemon's frames on ``ids`` from another daemon's: two diagd on one bus both
    send DIAG_Status (and both answer UDS). Both see the same traffic, so their payloads can be
    equal; what tells them apart is the count. On a bus that loops our own frames back
    (``loopback``: udp_multicast) each frame we sent is matched once, within ``window_s``;
    a frame on ``ids`` beyond that is another daemon's. Elsewhere (SocketCAN, virtual) we never
    receive our own, so every such frame is another daemon's."""

    def __init__(
        self,
        send: Callable[[can.Message], None],
        ids: frozenset[int],
        *,
        loopback: bool,
        window_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._send = send
        self.ids = ids
        self.loopback = loopback
        self.window_s = window_s
        self._clock = clock
        self._sent: deque[tuple[float, int, bytes]] = deque(maxlen=64)
        self._lock = threading.Lock()

    def send(self, msg: can.Message) -> None:
        if self.loopback and msg.arbitration_id in self.ids:
            with self._lock:
                self._sent.append((self._clock(), msg.arbitration_id, bytes(msg.data)))
        self._send(msg)

    def is_own(self, msg: can.Message) -> bool:
        """True for the looped-back copy of a frame we sent (each copy matches once)."""
        if not self.loopback:
            return False
        key = (msg.arbitration_id, bytes(msg.data))
        now = self._clock()
        with self._lock:
            while self._sent and now - self._sent[0][0] > self.window_s:
                self._sent.popleft()
            for i, (_, fid, data) in enumerate(self._sent):
                if (fid, data) == key:
                    del self._sent[i]
                    return True
        return False


class FrameListener(can.Listener):
    """Hands frames to the session; errors in processing are counted, never kill the thread."""

    def __init__(
        self, session: DiagSession, own_ids: frozenset[int], own: OwnFrames | None = None
    ) -> None:
        self.session = session
        self.own_ids = own_ids
        self.own = own
        self.errors = 0
        self.last_error: str = ""
        self.other_daemon_frames = 0

    def on_message_received(self, msg: can.Message) -> None:
        # udp_multicast loops our own frames back to us; they are never inputs.
        if msg.arbitration_id in self.own_ids:
            own = self.own
            if own is not None and msg.arbitration_id in own.ids and not own.is_own(msg):
                self.other_daemon_frames += 1
                if self.other_daemon_frames == 1:
                    self.session.events.emit(
                        "second_daemon",
                        msg.timestamp,
                        frame_id=msg.arbitration_id,
                        what="another diagnostic daemon sends on this bus (its DIAG_Status or "
                        "UDS answers); stop one, or give each bench its own bus or --port",
                    )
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
        own: OwnFrames | None = None,
    ) -> None:
        self.bus = bus
        self.session = session
        self.clock = clock
        self.listener = FrameListener(session, own_ids, own)
        self.notifier = can.Notifier(bus, [self.listener, *extra_listeners], timeout=0.1)
        self.stop_event = threading.Event()
        self._stopped = False
        self._diag_send: Callable[[can.Message], None] | None = None  # held while 0x28 has Tx off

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

    # -- UDS hooks (diagd.uds.ports.EcuControl; the UDS server calls them) -----------------------
    def ecu_reset(self, kind: str) -> None:
        """ECUReset, after its positive answer: the diagnoser restarts from the measurements;
        ``"hard"`` also resets the frame decoder and writes the DTC memory out. The DTC memory
        and the operation cycle are kept (a reset is no ignition cycle)."""
        with self.session.lock:
            self.session.diagnoser.reset()
            if kind == "hard":
                self.session.decoder.reset()
                flush = getattr(self.session.dtc, "flush", None)
                if flush is not None:
                    flush()
            self.session.events.emit("ecu_reset", self.clock(), kind=kind)

    def set_diag_transmission(self, enabled: bool) -> None:
        """CommunicationControl: diagd's own DIAG frames off (False) or on again; reception
        (sensor frames, UDS) is never switched off."""
        with self.session.lock:
            if not enabled and self.session.send is not None:
                self._diag_send, self.session.send = self.session.send, None
            elif enabled and self._diag_send is not None:
                self.session.send, self._diag_send = self._diag_send, None
            else:
                return
            self.session.events.emit("diag_transmission", self.clock(), enabled=enabled)

    def restart_model(self) -> None:
        """RoutineControl 0xF001: the free-running model restarts from the measurements."""
        with self.session.lock:
            self.session.diagnoser.reset()
            self.session.events.emit("model_restarted", self.clock())

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.stop_event.set()
        self.notifier.stop(timeout=2.0)
        with self.session.lock:
            self.session.state = "stopping"
