"""The diagnostic server on a CAN bus: `UdsServer` runs a `diagd.uds.handler.UdsHandler` on two
ISO-TP stacks sharing the daemon's ``can.Notifier``, and the glue that serves a running daemon.

Physical requests arrive on 0x7E1, functional ones on 0x7DF; every response leaves from 0x7E9.
One request is served at a time, and a watchdog thread sends NRC 0x78 (responsePending)
whenever an answer is not ready ``pending_after_ms`` after the request arrived, repeated until
it is. `UdsServer.for_daemon` wires it to a `diagd.runtime.daemon.Daemon`: live data from its
session (`session_live_data`) and the running model's values as setting defaults
(`diagnoser_setting_defaults`). docs/uds.md documents addresses, timing and threads.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import isotp

from diagd.uds.config import UdsConfig
from diagd.uds.constants import NEGATIVE_RESPONSE, NRC_RESPONSE_PENDING
from diagd.uds.handler import UdsHandler
from diagd.uds.ports import DaemonPort, DtcMemory, LiveSession, RunningDiagnoser
from diagd.uds.transport import IDLE_POLL_S, IdFilteredStack, isotp_params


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
    `UdsHandler`. Threads: two ISO-TP stacks (two each), one reader per stack, one watchdog.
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
        self._physical: IdFilteredStack | None = None
        self._functional: IdFilteredStack | None = None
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
        manager (also where settings persist) and live data from the session. Not started."""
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
        return cls(daemon.bus, daemon.notifier, session.dtc, config=config, **handler_kwargs)

    def start(self) -> UdsServer:
        if self._threads:
            raise RuntimeError("UdsServer already started")
        cfg = self.config
        params = isotp_params(cfg)
        self._physical = IdFilteredStack(
            self.bus,
            self.notifier,
            cfg.physical_rxid,
            address=isotp.Address(
                isotp.AddressingMode.Normal_11bits, txid=cfg.physical_txid, rxid=cfg.physical_rxid
            ),
            params=params,
            error_handler=self._isotp_error,
            read_timeout=IDLE_POLL_S,
        )
        # Functional requests are single frames (ISO 15765-2); answers go out physically.
        self._functional = IdFilteredStack(
            self.bus,
            self.notifier,
            cfg.functional_rxid,
            address=isotp.Address(
                isotp.AddressingMode.Normal_11bits, txid=cfg.physical_txid, rxid=cfg.functional_rxid
            ),
            params=params,
            error_handler=self._isotp_error,
            read_timeout=IDLE_POLL_S,
        )
        self._stop.clear()
        self._physical.start()
        self._functional.start()
        self._threads = [
            threading.Thread(
                target=self._serve_loop,
                args=(self._physical, False),
                name="uds-physical",
                daemon=True,
            ),
            threading.Thread(
                target=self._serve_loop,
                args=(self._functional, True),
                name="uds-functional",
                daemon=True,
            ),
            threading.Thread(target=self._watchdog, name="uds-pending", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for stack in (self._physical, self._functional):
            if stack is not None:
                stack.wake_reader()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for stack in (self._physical, self._functional):
            if stack is not None:
                try:
                    stack.stop()
                except Exception:
                    pass
        self._physical = self._functional = None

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
            assert self._physical is not None
            self._physical.send(payload)
        except Exception as exc:  # counted; the tester will time out and retry
            self.stats.tx_errors += 1
            self.stats.last_error = f"TX: {type(exc).__name__}: {exc}"

    def _serve_loop(self, stack: isotp.NotifierBasedCanStack, functional: bool) -> None:
        while not self._stop.is_set():
            try:
                payload = stack.recv(block=True, timeout=IDLE_POLL_S)
            except Exception as exc:
                self._isotp_error(exc)
                continue
            if payload is None or self._stop.is_set():
                continue
            self._serve(bytes(payload), functional)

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
) -> Callable[[], dict[str, Any]]:
    """A ``live_data`` provider reading a `diagd.runtime.session.DiagSession` (under its lock)."""

    def live() -> dict[str, Any]:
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
            "model_version": model_version,
            "model_hash": model_hash,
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

    return live
