"""The live daemon: a bus, one receive thread, one ``DiagSession``, a clean stop.

Threads: one reader thread (`Receiver`, a ``can.Notifier``) receives, decodes and diagnoses each
frame as it arrives and, while `Daemon.run` runs, also ticks the session's timers (U0100 on
silence, the 1 s DIAG_Status and DTC repeat) every ``TICK_S`` between frames, so a bus at 50 Hz
wakes the daemon only for its frames; the main thread waits for SIGINT/SIGTERM/SIGHUP, the
duration, and systemd's watchdog. The UDS server, when enabled, shares the reader (its ISO-TP
stack listens on the same notifier). On stop the reader is stopped first, so no frame is
half-processed, then the DTC store is closed.

The diagnosis of a sample runs compiled when the daemon is made with ``compiled=True`` (the live
daemon; `Diagnoser.use_compiled`, numba): numpy when numba is missing or ``DIAGD_NO_JIT=1``. Each
sample's latency in the process, its last frame received to its verdict (decode, model,
filters, classifier, DTC bookkeeping, the DIAG frame encoded; the transport not included), is
kept in ``Daemon.latency`` (and to the DIAG frame sent in ``latency_sent``).

Frames the bus itself refused (`diagd.can.reconnect.ResilientBus.rejected`: udp_multicast
datagrams that are no frame) count as rejected frames toward U0401, beside the decoder's.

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
from array import array
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from diagd.dtc.status import Status
from diagd.dtc.table import decode_dtc
from diagd.runtime.notify import SystemdNotify, status_line
from diagd.runtime.session import DiagSession, FrameCounts

TICK_S = 0.05
STATUS_PERIOD_S = 1.0  # STATUS= to systemd
MAX_WAIT_S = 1.0  # the main loop's longest sleep (signals wake it sooner)
BAD_DATAGRAM = "bad_datagram"  # the reason of a frame the bus refused, in by_reason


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


class LatencyLog:
    """The last ``size`` latencies (s) of one kind, oldest overwritten; percentiles on demand."""

    def __init__(self, size: int = 1 << 16) -> None:
        self._buf = array("d", bytes(8 * size))
        self._size = size
        self.count = 0

    def add(self, seconds: float) -> None:
        self._buf[self.count % self._size] = seconds
        self.count += 1

    def values(self) -> list[float]:
        """The kept latencies, oldest first."""
        n, size = self.count, self._size
        if n <= size:
            return list(self._buf[:n])
        i = n % size
        return list(self._buf[i:]) + list(self._buf[:i])

    def percentile(self, q: float) -> float | None:
        """The q-th percentile (0..100, nearest rank) of the kept latencies; None without any."""
        v = sorted(self.values())
        if not v:
            return None
        return v[min(len(v) - 1, max(0, round(q / 100 * len(v) + 0.5) - 1))]


class FrameListener(can.Listener):
    """Hands frames to the session; errors in processing are counted, never kill the thread.

    ``latency``: a sample's last frame received to its verdict (everything the daemon does for
    it but sending: the time its DIAG frame is handed to the bus); ``latency_sent``: to when the
    sending returned. ``on_latency`` sees the first of the two."""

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
        self.on_latency = on_latency
        self.latency = LatencyLog()
        self.latency_sent = LatencyLog()
        self._t_out = 0.0  # when the current sample's first DIAG frame was handed to the bus
        self.errors = 0
        self.last_error: str = ""
        self.other_daemon_frames = 0

    def stamped(self, send: Callable[[can.Message], None]) -> Callable[[can.Message], None]:
        """``send`` that notes when the current sample's first frame went to the bus."""

        def stamped_send(msg: can.Message) -> None:
            if not self._t_out:
                self._t_out = time.perf_counter()
            send(msg)

        return stamped_send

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
            self._t_out = 0.0
            t0 = time.perf_counter()
            if self.session.on_frame(msg) is None:
                return
            t1 = time.perf_counter()
            to_verdict = (self._t_out or t1) - t0
            self.latency.add(to_verdict)
            self.latency_sent.add(t1 - t0)
            if self.on_latency is not None:
                self.on_latency(to_verdict)
        except Exception as exc:  # a bug or a bizarre frame must not stop the daemon
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def on_error(self, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"


class Receiver(can.Notifier):
    """A ``can.Notifier`` whose reader thread also runs ``on_tick`` every ``tick_s`` (when set):
    between frames when they flow, after a receive timeout of ``tick_s`` when the bus is silent.
    The timers then need no thread of their own and wake nobody while frames arrive."""

    def __init__(self, bus: can.BusABC, listeners: list[Any], *, timeout: float = 0.1) -> None:
        self.on_tick: Callable[[], None] | None = None
        self.tick_s = TICK_S
        self._last_tick = 0.0
        self._halt = False  # our own flag: python-can's is _running (<= 4.5) or _stopped
        super().__init__(bus, listeners, timeout=timeout)

    def stop(self, timeout: float = 5.0) -> None:
        self._halt = True
        super().stop(timeout)

    def _rx_thread(self, bus: can.BusABC) -> None:  # can.Notifier's (4.3-4.6), plus the tick
        while not self._halt:
            tick = self.on_tick
            try:
                msg = bus.recv(self.timeout if tick is None else min(self.timeout, self.tick_s))
                if msg is not None:
                    with self._lock:
                        self._on_message_received(msg)
                if tick is not None and time.monotonic() - self._last_tick >= self.tick_s:
                    self._last_tick = time.monotonic()
                    tick()
            except Exception as exc:  # as can.Notifier: the listeners' on_error decide
                self.exception = exc
                if not self._on_error(exc):
                    raise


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
        compiled: bool = False,
    ) -> None:
        self.bus = bus
        self.session = session
        self.clock = clock
        self.listener = FrameListener(session, own_ids, own, on_latency)
        self.latency = self.listener.latency
        self.latency_sent = self.listener.latency_sent
        with session.lock:
            if session.send is not None:
                session.send = self.listener.stamped(session.send)
            self._want_compiled = compiled
            self.compiled = self._use_compiled()
        self._bad_seen = (0, 0)  # (bus-rejected, decoder-rejected) at the last tick
        self._bad_last = False  # the latest rejection was the bus's
        self.notifier = Receiver(bus, [self.listener, *extra_listeners], timeout=0.1)
        self.stop_event = threading.Event()
        self.reload_event = threading.Event()
        self._wake = threading.Event()  # the main loop: stop, reload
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
            self._wake.set()

        signal.signal(signal.SIGTERM, _handler)
        signal.signal(signal.SIGINT, _handler)
        if self.on_reload is not None:
            signal.signal(signal.SIGHUP, lambda _s, _f: self.request_reload())

    def _use_compiled(self) -> bool:
        """The session's diagnoser on its compiled step if this daemon wants it (under the
        session lock); False: the numpy step (not wanted, or numba unavailable)."""
        use = getattr(self.session.diagnoser, "use_compiled", None)
        if not self._want_compiled or use is None:
            return False
        return bool(use())

    # -- the timers ------------------------------------------------------------------------------
    def tick(self) -> None:
        """The session's timers, with the frames the bus refused counted as rejected frames."""
        with self.session.lock:
            self.session.tick(self.clock(), self._frame_counts())

    def _frame_counts(self) -> FrameCounts | None:
        """The decoder's counters plus the bus's rejected datagrams (``rejected`` of a
        `ResilientBus`) under ``bad_datagram``; None while the bus refused none (the session
        then reads the decoder's own)."""
        bad = getattr(self.bus, "rejected", 0)
        if not isinstance(bad, int) or bad <= 0:
            return None
        dec = self.session.decoder
        st = dec.stats
        if bad != self._bad_seen[0]:
            self._bad_last = True
        elif st.rejected != self._bad_seen[1]:
            self._bad_last = False
        self._bad_seen = (bad, st.rejected)
        by_reason = dict(st.rejected_by_reason)
        by_reason[BAD_DATAGRAM] = bad
        last = str(dec.last_rejection or "")
        if self._bad_last:
            last = f"datagram: {getattr(self.bus, 'last_rejected', '') or 'not a frame'}"
        return FrameCounts(st.accepted, st.rejected + bad, by_reason, last)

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
        """Run until stopped (signal, ``stop()``, ``duration_s`` elapsed or ``until()`` true).

        The session's timers tick on the receive thread meanwhile; this thread sleeps until
        the next thing it has to do: a reload, the watchdog, STATUS=, the end, or polling
        ``until`` (every ``TICK_S``)."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        sd = self.service if self.service is not None and self.service.enabled else None
        wd = sd.watchdog_interval_s if sd is not None else None
        next_wd = next_status = time.monotonic()
        self.tick()
        self.notifier.on_tick = self.tick
        try:
            while not self.stop_event.is_set():
                if self.reload_event.is_set():
                    self.reload_event.clear()
                    self._reload()
                now = time.monotonic()
                wake = [now + (TICK_S if until is not None else MAX_WAIT_S)]
                if sd is not None:
                    if wd is not None and now >= next_wd:
                        sd.watchdog()
                        next_wd = now + wd
                    if now >= next_status:
                        sd.status(self.status_text())
                        next_status = now + STATUS_PERIOD_S
                    wake += [next_status] + ([next_wd] if wd is not None else [])
                if t_end is not None:
                    if now >= t_end:
                        break
                    wake.append(t_end)
                if until is not None and until():
                    break
                self._wake.wait(max(0.0, min(wake) - time.monotonic()))
                self._wake.clear()
        finally:
            self.notifier.on_tick = None

    def request_reload(self) -> None:
        """What SIGHUP does: ``on_reload`` runs in the main loop, woken for it."""
        self.reload_event.set()
        self._wake.set()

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
        with self.session.lock:  # a new model comes on numpy: put it on the compiled step
            self.compiled = self._use_compiled()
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
        self._wake.set()
        self.notifier.stop(timeout=2.0)
        with self.session.lock:
            self.session.state = "stopping"
