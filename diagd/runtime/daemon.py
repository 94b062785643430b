"""The live daemon: a bus, a ``can.Notifier``, one ``DiagSession``, a clean stop.

Threads: the notifier's reader thread decodes and diagnoses each frame as it arrives (50 Hz,
well under a millisecond per sample); the main thread ticks the session's timers every 50 ms and
waits for SIGINT/SIGTERM. The UDS server, when enabled, shares the notifier. On stop the
notifier is stopped first, so no frame is half-processed, then the DTC store is closed.

Under systemd (``service``, a `diagd.runtime.notify.SystemdNotify`) the main loop also sends
``WATCHDOG=1`` every half watchdog period and ``STATUS=`` once a second: a main loop that hangs
(a deadlock on the session lock included) stops the heartbeat and systemd restarts the daemon,
while a silent bus keeps it (that is U0100). SIGHUP asks for ``on_reload``, which runs in the
main loop between ticks, never in the signal handler, framed by ``RELOADING=1`` and ``READY=1``.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from diagd.dtc.status import Status
from diagd.dtc.table import decode_dtc
from diagd.runtime.notify import SystemdNotify, status_line
from diagd.runtime.session import DiagSession

TICK_S = 0.05
STATUS_PERIOD_S = 1.0  # STATUS= to systemd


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
        self,
        session: DiagSession,
        own_ids: frozenset[int],
        own: OwnFrames | None = None,
        on_latency: Callable[[float], None] | None = None,
    ) -> None:
        self.session = session
        self.own_ids = own_ids
        self.own = own
        self.on_latency = on_latency  # seconds from a sample's last frame to its verdict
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
            if self.on_latency is None:
                self.session.on_frame(msg)
                return
            t0 = time.perf_counter()
            if self.session.on_frame(msg) is not None:
                self.on_latency(time.perf_counter() - t0)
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
        service: SystemdNotify | None = None,
        on_reload: Callable[[], None] | None = None,
        on_latency: Callable[[float], None] | None = None,
    ) -> None:
        self.bus = bus
        self.session = session
        self.clock = clock
        self.listener = FrameListener(session, own_ids, own, on_latency)
        self.notifier = can.Notifier(bus, [self.listener, *extra_listeners], timeout=0.1)
        self.stop_event = threading.Event()
        self.reload_event = threading.Event()
        self.service = service
        self.on_reload = on_reload
        self.reloads = 0
        self._stopped = False
        self._diag_send: Callable[[can.Message], None] | None = None  # held while 0x28 has Tx off
        self._rate_mark = (time.monotonic(), session.stats.samples)
        self._rate = 0.0

    def install_signal_handlers(self) -> None:
        """SIGTERM/SIGINT stop; SIGHUP asks for a reload when there is an ``on_reload``."""

        def _handler(signum: int, _frame: Any) -> None:
            self.stop_event.set()

        signal.signal(signal.SIGTERM, _handler)
        signal.signal(signal.SIGINT, _handler)
        if self.on_reload is not None:
            signal.signal(signal.SIGHUP, lambda _s, _f: self.reload_event.set())

    # -- systemd --------------------------------------------------------------------------------
    def status_text(self) -> str:
        """samples/s since the last call (at most once a period), state and confirmed DTCs."""
        now = time.monotonic()
        t0, n0 = self._rate_mark
        with self.session.lock:
            n, state = self.session.stats.samples, self.session.state
            records = self.session.dtc.records()
        if now - t0 >= 0.5:
            self._rate = (n - n0) / (now - t0)
            self._rate_mark = (now, n)
        confirmed = [decode_dtc(r.dtc)[0] for r in records if r.status & Status.CONFIRMED_DTC]
        return status_line(state, self._rate, confirmed)

    def ready(self) -> None:
        """READY=1: the bus is open and the model loaded (the caller says when)."""
        if self.service is not None:
            self.service.ready(self.status_text())

    def run(
        self, *, duration_s: float | None = None, until: Callable[[], bool] | None = None
    ) -> None:
        """Tick until stopped (signal, ``stop()``, ``duration_s`` elapsed or ``until()`` true)."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        sd = self.service if self.service is not None and self.service.enabled else None
        wd = sd.watchdog_interval_s if sd is not None else None
        next_wd = next_status = time.monotonic()
        while not self.stop_event.is_set():
            self.session.tick(self.clock())
            if self.reload_event.is_set():
                self.reload_event.clear()
                self._reload()
            now = time.monotonic()
            if sd is not None:
                if wd is not None and now >= next_wd:
                    sd.watchdog()
                    next_wd = now + wd
                if now >= next_status:
                    sd.status(self.status_text())
                    next_status = now + STATUS_PERIOD_S
            if t_end is not None and now >= t_end:
                break
            if until is not None and until():
                break
            wait = TICK_S if wd is None else max(0.0, min(TICK_S, next_wd - time.monotonic()))
            self.stop_event.wait(wait)

    def request_reload(self) -> None:
        """What SIGHUP does: ``on_reload`` runs in the main loop at its next tick."""
        self.reload_event.set()

    def _reload(self) -> None:
        if self.on_reload is None:
            return
        sd = self.service
        if sd is not None:
            sd.reloading()
        try:
            self.on_reload()
        except Exception as exc:  # a reload that fails keeps what runs
            self.session.events.emit(
                "reload_refused", self.clock(), error=f"{type(exc).__name__}: {exc}"
            )
        self.reloads += 1
        if sd is not None:
            sd.ready(self.status_text())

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
        if self.service is not None:
            self.service.stopping()
        self.stop_event.set()
        self.notifier.stop(timeout=2.0)
        with self.session.lock:
            self.session.state = "stopping"
