"""The diagnostic server's RoutineControl (0x31): routine 0xF000 (self-test: the detectability
estimate of `diagd.diagnosis.detectability` on the recent samples) and 0xF001 (restart the
model from the measurements), the layout of their status records, and `DaemonSelfTest`, the
self-test source over a running daemon's session.

`RoutineServices` is a part of `diagd.uds.handler.UdsHandler` (a base class). Routine 0xF000
runs in the background (``self.spawn``, a thread by default): start answers at once with status
"running", requestResults reports it until the result is there, stop cancels it. Which routine
needs which session and security level is `diagd.uds.access.ROUTINES`.
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from diagd.diagnosis.detectability import (
    MIN_EVALUATED,
    Cancelled,
    DetectabilityError,
    DetectabilityReport,
    SampleHistory,
    estimate_detectability,
)
from diagd.schema import CHANNELS
from diagd.uds.access import ROUTINE_BY_ID, ROUTINE_RESTART_MODEL, ROUTINE_SELF_TEST
from diagd.uds.config import HandlerStats, UdsConfig
from diagd.uds.constants import (
    NRC_CONDITIONS_NOT_CORRECT,
    NRC_INCORRECT_MESSAGE_LENGTH,
    NRC_REQUEST_OUT_OF_RANGE,
    NRC_REQUEST_SEQUENCE_ERROR,
    NRC_SECURITY_ACCESS_DENIED,
    NRC_SUBFUNCTION_NOT_SUPPORTED,
    Nrc,
)
from diagd.uds.ports import EcuControl, LiveSession
from diagd.uds.security import SecurityAccess

START, STOP, RESULTS = 0x01, 0x02, 0x03
STATUS_RUNNING = 0x01
STATUS_COMPLETED = 0x02
STATUS_STOPPED = 0x03
STATUS_FAILED = 0x04  # e.g. not enough samples without a gap
STATUS_NAMES = {1: "running", 2: "completed", 3: "stopped", 4: "failed"}
NO_FAULT_FOUND = 0xFF  # min_fault byte: none of the magnitudes is detected
STOP_WAIT_S = 2.0  # stop waits this long for the estimate to notice (0x78 covers the wait)

# Per channel in the 0xF000 result: p99 (uint16, 1e-4), threshold (uint16, 1e-4), margin
# (sint16, 1e-3), side (0 hi, 1 lo), min_fault (uint8, percent; 0xFF none).
_CHANNEL = struct.Struct(">HHhBB")
_HEAD = struct.Struct(">BH")  # status, samples used


class SelfTestSource(Protocol):
    """What routine 0xF000 estimates from (`DaemonSelfTest` for a daemon)."""

    def ready(self) -> bool: ...  # enough recent samples to start

    def run(self, cancelled: Callable[[], bool]) -> DetectabilityReport: ...


def _u16(x: float, scale: float) -> int:
    return max(0, min(0xFFFE, round(x / scale)))


def encode_self_test(status: int, report: DetectabilityReport | None = None) -> bytes:
    """The routineStatusRecord of 0xF000: status, then (completed) samples and per channel."""
    if report is None:
        return bytes([status])
    out = bytearray(_HEAD.pack(status, min(report.samples, 0xFFFF)))
    for ch in report.channels:
        margin = max(-32.767, min(32.767, ch.margin))
        pct = NO_FAULT_FOUND if ch.min_fault is None else round(ch.min_fault * 100)
        out += _CHANNEL.pack(
            _u16(ch.p99, 1e-4),
            _u16(ch.threshold, 1e-4),
            round(margin * 1000),
            0 if ch.side == "hi" else 1,
            pct,
        )
    return bytes(out)


def decode_self_test(record: bytes) -> dict[str, Any]:
    """A 0xF000 routineStatusRecord as a dict: status, and when completed samples and channels
    (each: p99, threshold, margin, side, min_fault in 0..1 or None)."""
    status = record[0]
    out: dict[str, Any] = {"status": STATUS_NAMES.get(status, f"0x{status:02X}")}
    if len(record) < _HEAD.size:
        return out
    _, out["samples"] = _HEAD.unpack_from(record)
    chans = {}
    for i, name in enumerate(CHANNELS):
        p99, thr, margin, side, pct = _CHANNEL.unpack_from(record, _HEAD.size + i * _CHANNEL.size)
        chans[name] = {
            "p99": p99 * 1e-4,
            "threshold": thr * 1e-4,
            "margin": margin / 1000,
            "side": "hi" if side == 0 else "lo",
            "min_fault": None if pct == NO_FAULT_FOUND else pct / 100,
        }
    out["channels"] = chans
    return out


@dataclass
class _SelfTestRun:
    status: int
    cancel: threading.Event
    done: threading.Event
    lock: threading.Lock
    report: DetectabilityReport | None = None
    error: str = ""

    def finish(self, status: int, report: DetectabilityReport | None = None) -> None:
        """The first final status wins (the worker's result or a stop)."""
        with self.lock:
            if self.status == STATUS_RUNNING:
                self.report = report
                self.status = status

    def state(self) -> tuple[int, DetectabilityReport | None]:
        with self.lock:
            return self.status, self.report


def _spawn_thread(fn: Callable[[], None]) -> None:
    threading.Thread(target=fn, name="uds-routine", daemon=True).start()


class RoutineServices:
    """0x31 over ``self.self_test`` (routine 0xF000) and ``self.control`` (0xF001)."""

    config: UdsConfig
    control: EcuControl | None
    self_test: SelfTestSource | None
    security: SecurityAccess
    stats: HandlerStats
    spawn: Callable[[Callable[[], None]], None]
    _self_test_run: _SelfTestRun | None
    _model_restarts: int

    def _offered(self, rid: int) -> bool:
        if rid == ROUTINE_SELF_TEST:
            return self.self_test is not None
        if rid == ROUTINE_RESTART_MODEL:
            return self.control is not None
        return False

    def _routine_control(self, p: bytes) -> bytes:
        if len(p) < 4:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub not in (START, STOP, RESULTS):
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        rid = int.from_bytes(p[2:4], "big")
        routine = ROUTINE_BY_ID.get(rid)
        if routine is None or not self._offered(rid):
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        if sub not in routine.control_types:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if len(p) != 4:  # neither routine takes a routineControlOptionRecord
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if routine.unlock and not self.security.is_unlocked():
            raise Nrc(NRC_SECURITY_ACCESS_DENIED)
        head = bytes([0x71, sub]) + p[2:4]
        if rid == ROUTINE_SELF_TEST:
            return head + self._self_test_control(sub)
        return head + self._restart_model_control(sub)

    # -- 0xF000 self-test ----------------------------------------------------------------------
    def _self_test_control(self, sub: int) -> bytes:
        run = self._self_test_run
        if sub == START:
            if run is not None and run.status == STATUS_RUNNING:
                raise Nrc(NRC_REQUEST_SEQUENCE_ERROR)  # already running
            assert self.self_test is not None
            if not self.self_test.ready():
                raise Nrc(NRC_CONDITIONS_NOT_CORRECT)  # not enough recent samples yet
            run = _SelfTestRun(
                STATUS_RUNNING, threading.Event(), threading.Event(), threading.Lock()
            )
            self._self_test_run = run
            # "running" whatever the worker does before this returns: a short estimate could
            # complete first under load, and a start's answer must not depend on the scheduler
            answer = encode_self_test(STATUS_RUNNING)
            self.spawn(lambda: self._self_test_worker(run))
            return answer
        if run is None:
            raise Nrc(NRC_REQUEST_SEQUENCE_ERROR)  # never started (since the last reset)
        if sub == STOP:
            if run.status != STATUS_RUNNING:
                raise Nrc(NRC_REQUEST_SEQUENCE_ERROR)
            self._cancel_self_test(wait=True)
            return encode_self_test(run.status)  # stopped (or completed just before)
        status, report = run.state()
        return encode_self_test(status, report if status == STATUS_COMPLETED else None)

    def _self_test_worker(self, run: _SelfTestRun) -> None:
        assert self.self_test is not None
        try:
            report = self.self_test.run(run.cancel.is_set)
        except Cancelled:
            report = None
        except DetectabilityError as exc:
            run.error, report = str(exc), None
        except Exception as exc:  # a bug: reported as a failed routine, noted
            run.error, report = f"{type(exc).__name__}: {exc}", None
            self.stats.last_error = f"routine 0xF000: {run.error}"
        if run.cancel.is_set():
            run.finish(STATUS_STOPPED)
        elif report is None:
            run.finish(STATUS_FAILED)
        else:
            run.finish(STATUS_COMPLETED, report)
        run.done.set()

    def _cancel_self_test(self, *, wait: bool) -> None:
        run = self._self_test_run
        if run is None or run.status != STATUS_RUNNING:
            return
        run.cancel.set()
        if wait:
            run.done.wait(STOP_WAIT_S)
        run.finish(STATUS_STOPPED)

    # -- 0xF001 restart the model --------------------------------------------------------------
    def _restart_model_control(self, sub: int) -> bytes:
        if sub == START:
            assert self.control is not None
            self.control.restart_model()
            self._model_restarts += 1
            return bytes([STATUS_COMPLETED])
        if not self._model_restarts:
            raise Nrc(NRC_REQUEST_SEQUENCE_ERROR)
        return bytes([STATUS_COMPLETED]) + min(self._model_restarts, 0xFFFF).to_bytes(2, "big")


class DaemonSelfTest:
    """`SelfTestSource` over a daemon's session: its running model and detector settings (the
    ones UDS writes changed too) and ``history``, the samples it saw (see
    `diagd.uds.server.UdsServer.for_daemon`)."""

    def __init__(self, session: LiveSession, history: SampleHistory, config: UdsConfig) -> None:
        self.session = session
        self.history = history
        self.magnitudes = tuple(config.self_test_magnitudes)

    def ready(self) -> bool:
        with self.session.lock:
            warmup = int(self.session.diagnoser.warmup_samples)
        return len(self.history) >= warmup + MIN_EVALUATED

    def run(self, cancelled: Callable[[], bool]) -> DetectabilityReport:
        with self.session.lock:  # the settings of this moment; the samples are copied
            d = self.session.diagnoser
            model, detector, envelope = d.model, d.detector, d.envelope
            warmup, step = int(d.warmup_samples), float(d.sample_time_s)
        return estimate_detectability(
            model,
            detector,  # type: ignore[arg-type]
            self.history.arrays(),
            warmup_samples=warmup,
            sample_time_s=step,
            magnitudes=self.magnitudes,
            cancelled=cancelled,
            envelope=envelope,
        )
