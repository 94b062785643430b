"""The diagnostic server on a CAN bus: `UdsServer` runs a `diagd.uds.handler.UdsHandler` on one
ISO-TP receive path (`diagd.uds.transport.ServerStack`) sharing the daemon's ``can.Notifier``,
and the glue that serves a running daemon.

Physical requests arrive on 0x7E1, functional ones on 0x7DF, through one stack and one reader
thread, so they are served one at a time in the order they were received; every response
leaves from 0x7E9. A watchdog thread sends NRC 0x78 (responsePending) whenever an answer is not
ready ``pending_after_ms`` after the request arrived, repeated until it is. An ECUReset is
carried out after its positive response has been sent. `UdsServer.for_daemon` wires it to a
`diagd.runtime.daemon.Daemon`: live data from its session (`session_live_data`), the running
model's values as setting defaults (`diagnoser_setting_defaults`), the daemon as the
`EcuControl` (reset, DIAG frames, model restart), its DTC store for the SecurityAccess state,
and the self-test (routine 0xF000) over the samples the session diagnoses from now on.
docs/uds.md documents addresses, timing and threads.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can
import isotp

from diagd.diagnosis.detectability import SampleHistory
from diagd.uds.config import UdsConfig
from diagd.uds.constants import NEGATIVE_RESPONSE, NRC_RESPONSE_PENDING
from diagd.uds.handler import UdsHandler
from diagd.uds.ports import DaemonPort, DtcMemory, LiveSession, RunningDiagnoser
from diagd.uds.routines import DaemonSelfTest
from diagd.uds.transport import IDLE_POLL_S, FunctionalRequest, ServerStack, isotp_params


@dataclass
class ServerStats:
    requests: int = 0
    responses: int = 0
    pending_sent: int = 0  # NRC 0x78 frames
    suppressed: int = 0
    isotp_errors: int = 0
    tx_errors: int = 0
    max_handle_ms: float = 0.0
    last_error: str = ""


class UdsServer:
    """The diagnostic server on a bus shared with the daemon (its ``can.Notifier``).

    ``UdsServer(bus, notifier, dtc_manager, live_data=..., settings=..., config=UdsConfig())``
    then `start` / `stop` (or use it as a context manager). Extra keyword arguments go to
    `UdsHandler`. Threads: one ISO-TP stack (two threads), one reader, one watchdog.
    """

    def __init__(
        self,
        bus: can.BusABC,
        notifier: can.Notifier,
        dtc: DtcMemory,
        *,
        config: UdsConfig | None = None,
        handler: UdsHandler | None = None,
        **handler_kwargs: Any,
    ) -> None:
        self.bus = bus
        self.notifier = notifier
        self.config = config or (handler.config if handler is not None else UdsConfig())
        self.handler = handler or UdsHandler(dtc, config=self.config, **handler_kwargs)
        self.stats = ServerStats()
        self._stack: ServerStack | None = None
        self._detach: Callable[[], None] | None = None  # undoes for_daemon's history hook
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._serve_lock = threading.Lock()
        self._cond = threading.Condition()
        self._busy_sid: int | None = None
        self._deadline = 0.0
        self._pending_sent = False

    @classmethod
    def for_daemon(
        cls,
        daemon: DaemonPort,
        *,
        model_version: str = "",
        model_hash: str = "",
        config: UdsConfig | None = None,
        **handler_kwargs: Any,
    ) -> UdsServer:
        """The server for a `diagd.runtime.daemon.Daemon`: its bus and notifier, its session's DTC
        manager (also where settings and the SecurityAccess state persist), live data from the
        session, the daemon as the `EcuControl`, and the self-test over a `SampleHistory` of
        the session's samples (``config.self_test_window_s``). Not started."""
        session = daemon.session
        handler_kwargs.setdefault(
            "live_data",
            session_live_data(session, model_version=model_version, model_hash=model_hash),
        )
        config = config or UdsConfig()
        if not config.setting_defaults:
            config = dataclasses.replace(
                config, setting_defaults=diagnoser_setting_defaults(session.diagnoser)
            )
        handler_kwargs.setdefault("control", daemon)
        detach = None
        if "self_test" not in handler_kwargs:
            history = SampleHistory(config.self_test_window_s, session.diagnoser.sample_time_s)
            detach = record_samples(session, history)
            handler_kwargs["self_test"] = DaemonSelfTest(session, history, config)
        server = cls(daemon.bus, daemon.notifier, session.dtc, config=config, **handler_kwargs)
        server._detach = detach
        return server

    def start(self) -> UdsServer:
        if self._threads:
            raise RuntimeError("UdsServer already started")
        cfg = self.config
        # One stack for both request IDs: one receive path, requests in bus order. Functional
        # requests are single frames (ISO 15765-2); all answers go out physically.
        self._stack = ServerStack(
            self.bus,
            self.notifier,
            cfg.physical_rxid,
            cfg.functional_rxid,
            address=isotp.Address(
                isotp.AddressingMode.Normal_11bits, txid=cfg.physical_txid, rxid=cfg.physical_rxid
            ),
            params=isotp_params(cfg),
            error_handler=self._isotp_error,
            read_timeout=IDLE_POLL_S,
        )
        self._stop.clear()
        self._stack.start()
        self._threads = [
            threading.Thread(target=self._serve_loop, name="uds-serve", daemon=True),
            threading.Thread(target=self._watchdog, name="uds-pending", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._stack is not None:
            self._stack.wake_reader()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        if self._stack is not None:
            try:
                self._stack.stop()
            except Exception:
                pass
        self._stack = None
        if self._detach is not None:
            self._detach()
            self._detach = None

    def set_model(
        self,
        diagnoser: RunningDiagnoser,
        *,
        model_version: str = "",
        model_hash: str = "",
        setting_defaults: Mapping[str, float] | None = None,
    ) -> None:
        """The daemon swapped its model (SIGHUP reload): what the writable DIDs read before a
        write (the new model's values, ``setting_defaults`` over them) and the model identity
        DIDs follow the new one. The diagnostic session, the SecurityAccess state and the DTC
        memory are the handler's and are kept."""
        defaults = {**diagnoser_setting_defaults(diagnoser), **(setting_defaults or {})}
        cfg = dataclasses.replace(self.config, setting_defaults=defaults)
        self.config = cfg
        self.handler.config = cfg
        live = self.handler.live_data
        if isinstance(live, SessionLiveData):
            live.model_version, live.model_hash = model_version, model_hash

    def __enter__(self) -> UdsServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- internals ---------------------------------------------------------------------------
    def _isotp_error(self, error: Exception) -> None:
        self.stats.isotp_errors += 1
        self.stats.last_error = f"ISO-TP: {type(error).__name__}: {error}"

    def _send(self, payload: bytes) -> None:
        try:
            assert self._stack is not None
            self._stack.send(payload)
        except Exception as exc:  # counted; the tester will time out and retry
            self.stats.tx_errors += 1
            self.stats.last_error = f"TX: {type(exc).__name__}: {exc}"

    def _serve_loop(self) -> None:
        stack = self._stack
        assert stack is not None
        while not self._stop.is_set():
            try:
                payload = stack.recv(block=True, timeout=IDLE_POLL_S)
            except Exception as exc:
                self._isotp_error(exc)
                continue
            if payload is None or self._stop.is_set():
                self.handler.tick()  # idle: S3 runs out without a request too
                continue
            self._serve(bytes(payload), isinstance(payload, FunctionalRequest))

    def _serve(self, payload: bytes, functional: bool) -> None:
        with self._serve_lock:  # one request at a time, as an ECU does
            self.stats.requests += 1
            t0 = time.monotonic()
            with self._cond:
                self._busy_sid = payload[0] if payload else 0
                self._deadline = t0 + self.config.pending_after_ms / 1000.0
                self._pending_sent = False
                self._cond.notify_all()
            reply = self.handler.process(payload, functional=functional)
            with self._cond:
                self._busy_sid = None
                pending = self._pending_sent
                dt_ms = (time.monotonic() - t0) * 1000.0
                self.stats.max_handle_ms = max(self.stats.max_handle_ms, dt_ms)
                # After a 0x78 the final answer is due even if it would have been suppressed.
                if reply.payload is not None and (not reply.suppressed or pending):
                    self._send(reply.payload)
                    self.stats.responses += 1
                else:
                    self.stats.suppressed += 1
            if reply.after is not None:  # ECUReset: the answer is on its way, now reset
                self._wait_sent()
                reply.after()

    def _wait_sent(self, timeout_s: float = 1.0) -> None:
        """Until the stack has sent the answer (a multi-frame one waits for flow control)."""
        stack = self._stack
        deadline = time.monotonic() + timeout_s
        while stack is not None and stack.transmitting() and time.monotonic() < deadline:
            time.sleep(0.001)

    def _watchdog(self) -> None:
        """Sends 7F SID 78 whenever the running request passes its deadline."""
        with self._cond:
            while not self._stop.is_set():
                if self._busy_sid is None:
                    self._cond.wait(0.5)
                    continue
                now = time.monotonic()
                if now < self._deadline:
                    self._cond.wait(self._deadline - now)
                    continue
                self._send(bytes([NEGATIVE_RESPONSE, self._busy_sid, NRC_RESPONSE_PENDING]))
                self.stats.pending_sent += 1
                self._pending_sent = True
                # Repeat well inside P2*server so the tester never times out.
                self._deadline = now + self.config.p2_star_ms / 2000.0


# -- live data from the daemon's session ----------------------------------------------------------
def record_samples(session: LiveSession, history: SampleHistory) -> Callable[[], None]:
    """Append every sample the session diagnoses to ``history`` (chained onto its
    ``on_verdict``); returns the function that unchains it again."""
    previous = session.on_verdict

    def on_verdict(sample: Any, verdict: Any) -> None:
        history.append(sample)
        if previous is not None:
            previous(sample, verdict)

    with session.lock:
        session.on_verdict = on_verdict

    def detach() -> None:
        with session.lock:
            if session.on_verdict is on_verdict:
                session.on_verdict = previous

    return detach


def diagnoser_setting_defaults(diagnoser: RunningDiagnoser) -> dict[str, float]:
    """What the writable DIDs read before any write: the running model's own values
    (``diagd.diagnosis.pipeline.Diagnoser``: detector filter_x and combined threshold, classifier
    threshold; the threshold scale is 1). No classifier, or a value that is not a finite
    number: left out."""
    det, clf = diagnoser.detector, diagnoser.classifier
    values: dict[str, object] = {
        "detection.filter_x": det.filter_x,
        "detection.combined_threshold": det.combined,
    }
    if clf is not None:
        values["isolation.threshold"] = clf.threshold
    out: dict[str, float] = {"detection.threshold_scale": 1.0}
    for key, v in values.items():
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[key] = float(v)
    return out


def session_live_data(
    session: LiveSession, *, model_version: str = "", model_hash: str = ""
) -> SessionLiveData:
    """A ``live_data`` provider reading a `diagd.runtime.session.DiagSession` (under its lock)."""
    return SessionLiveData(session, model_version=model_version, model_hash=model_hash)


class SessionLiveData:
    """Callable ``live_data`` over a session; the model identity can change (`set_model`)."""

    def __init__(self, session: LiveSession, *, model_version: str = "", model_hash: str = ""):
        self.session = session
        self.model_version = model_version
        self.model_hash = model_hash

    def __call__(self) -> dict[str, Any]:
        session = self.session
        with session.lock:
            v = session.last_verdict
            s = session.last_sample
            st = session.decoder.stats
            accepted, rejected = st.accepted, st.rejected
            samples = session.stats.samples
            state = session.state
        d: dict[str, Any] = {
            "frames_accepted": int(accepted),
            "frames_rejected": int(rejected),
            "samples": samples,
            "state": state,
            "model_version": self.model_version,
            "model_hash": self.model_hash,
        }
        if v is not None:
            d.update(
                residuals=tuple(v.residuals),
                combined=v.combined,
                detected=v.detected,
                fault=v.fault,
                confidence=v.confidence,
                sample=v.sample,
                time_s=v.time_s,
            )
        if s is not None:
            d.update(
                map_kpa=s.map_kpa,
                mat_degc=s.mat_degc,
                speed_rpm=s.speed_rpm,
                throttle_deg=s.throttle_deg,
                fuel_gps=s.fuel_gps,
            )
        return d
