"""The diagnostic server's request handler, free of I/O: one request payload in, the response
payload (or a documented silence) out.

``handle(payload, functional=...)`` takes one request (the ISO-TP payload) and returns the
response payload, or None when the standard says to stay silent (suppressPosRspMsgIndicationBit;
on functional requests the NRCs 0x11, 0x12, 0x31, 0x7E and 0x7F, ISO 14229-1 section 7.5). It
never raises: a request it cannot serve gets a negative response. Session, S3 timer and
SecurityAccess state live here; which service is served in which session is
`diagd.uds.access`, the services are in `diagd.uds.services_dtc`, `diagd.uds.services_data`,
`diagd.uds.services_ecu` and `diagd.uds.routines`. Effects outside the handler (ECU reset,
DIAG frames off, model restart) go through an `diagd.uds.ports.EcuControl`; ``process`` returns
the reset as ``Reply.after``, to be run once the response is out. Services, DIDs and NRCs are
documented in docs/uds.md.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Callable, Mapping, MutableMapping
from typing import Any

from diagd.uds.access import service_allowed, subfunction_allowed
from diagd.uds.config import HandlerStats, Reply, UdsConfig
from diagd.uds.constants import (
    DEFAULT_SESSION,
    FUNCTIONAL_SUPPRESSED_NRCS,
    ISOTP_MAX_PAYLOAD,
    NEGATIVE_RESPONSE,
    NRC_GENERAL_REJECT,
    NRC_INCORRECT_MESSAGE_LENGTH,
    NRC_NAMES,
    NRC_RESPONSE_TOO_LONG,
    NRC_SERVICE_NOT_SUPPORTED,
    NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION,
    NRC_SUBFUNCTION_NOT_SUPPORTED,
    NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION,
    OBD_CLEAR_DTCS,
    OBD_CURRENT_DATA,
    OBD_PENDING_DTCS,
    OBD_STORED_DTCS,
    SESSION_NAMES,
    SID_CLEAR_DIAGNOSTIC_INFORMATION,
    SID_COMMUNICATION_CONTROL,
    SID_CONTROL_DTC_SETTING,
    SID_DIAGNOSTIC_SESSION_CONTROL,
    SID_ECU_RESET,
    SID_READ_DATA_BY_IDENTIFIER,
    SID_READ_DTC_INFORMATION,
    SID_ROUTINE_CONTROL,
    SID_SECURITY_ACCESS,
    SID_TESTER_PRESENT,
    SID_WRITE_DATA_BY_IDENTIFIER,
    SUBFUNCTION_SERVICES,
    Nrc,
)
from diagd.uds.ports import DtcMemory, EcuControl, SecurityStateStore, SettingsStore
from diagd.uds.routines import RoutineServices, SelfTestSource, _spawn_thread
from diagd.uds.security import OK, SecurityAccess
from diagd.uds.services_data import DataServices
from diagd.uds.services_dtc import DtcServices
from diagd.uds.services_ecu import EcuServices


class MappingSettings:
    """A plain mapping as the `SettingsStore` (tests, scripts); a read-only one refuses writes."""

    def __init__(self, values: Mapping[str, Any]) -> None:
        self.values = values

    def get_setting(self, key: str, default: Any = None) -> Any:
        return self.values.get(key, default)

    def set_setting(self, key: str, value: Any) -> None:
        if not isinstance(self.values, MutableMapping):
            raise RuntimeError(f"settings target {type(self.values).__name__} is not writable")
        self.values[key] = value


class UdsHandler(DtcServices, DataServices, EcuServices, RoutineServices):
    """UDS + OBD-II request handler (no I/O). Thread-safe: one request at a time.

    ``dtc``: the `DtcMemory`, e.g. a `diagd.dtc.manager.DtcManager`. ``live_data``: callable
    returning the live-data dict (keys: the DID ``source`` names; ``residuals`` + ``combined``
    are accepted for the four residuals); see `diagd.uds.server.session_live_data`.
    ``settings``: where writes go, a `SettingsStore` (`DtcStore`/`DtcManager`) or a dict;
    default: ``dtc``. ``on_setting(key, value)`` is called after a successful write (the daemon
    applies it). ``control``: the `EcuControl` (the daemon) for 0x11, 0x28 and routine 0xF001;
    ``self_test``: the source of routine 0xF000 (`diagd.uds.routines.DaemonSelfTest`); without
    them those routines are not offered. ``security_state``: where the SecurityAccess counter
    and delay timer persist; default: ``dtc.store`` when the DTC memory has one (a
    `diagd.dtc.store.DtcStore`), else memory only. ``spawn(fn)`` runs the self-test in the
    background (default: a thread). The services are in `DtcServices` (0x14, 0x19, OBD-II
    03/04/07), `DataServices` (0x22, 0x2E, OBD-II 01), `EcuServices` (0x11, 0x28, 0x85) and
    `RoutineServices` (0x31); session control, SecurityAccess and TesterPresent are here.
    """

    def __init__(
        self,
        dtc: DtcMemory,
        *,
        live_data: Callable[[], Mapping[str, Any]] | None = None,
        settings: SettingsStore | Mapping[str, Any] | None = None,
        config: UdsConfig | None = None,
        on_setting: Callable[[str, float], None] | None = None,
        control: EcuControl | None = None,
        self_test: SelfTestSource | None = None,
        security_state: SecurityStateStore | None = None,
        spawn: Callable[[Callable[[], None]], None] = _spawn_thread,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        rng: Callable[[int], bytes] = os.urandom,
    ) -> None:
        self.dtc = dtc
        self.live_data = live_data
        self.config = config or UdsConfig()
        if settings is None:
            self.settings = dtc
        elif isinstance(settings, Mapping):
            self.settings = MappingSettings(settings)
        else:
            self.settings = settings
        self.on_setting = on_setting
        self.control = control
        self.self_test = self_test
        self.spawn = spawn
        self.clock = clock
        if security_state is None:
            store = getattr(dtc, "store", None)
            if hasattr(store, "load_security_state") and hasattr(store, "save_security_state"):
                security_state = store
        self.security = SecurityAccess(
            self.config.security,
            clock=clock,
            rng=rng,
            store=security_state,
            wall_clock=wall_clock,
        )
        self.session = DEFAULT_SESSION
        self.diag_tx_on = True
        self.dtc_setting_on = True
        self.stats = HandlerStats()
        self.stats.last_error = self.security.last_persist_error
        self._security_errors = self.security.persist_errors
        self._self_test_run = None
        self._model_restarts = 0
        self._after: Callable[[], None] | None = None
        self._last_request_s = clock()
        self._lock = threading.RLock()
        self._services: dict[int, Callable[[bytes], bytes]] = {
            SID_DIAGNOSTIC_SESSION_CONTROL: self._session_control,
            SID_ECU_RESET: self._ecu_reset,
            SID_CLEAR_DIAGNOSTIC_INFORMATION: self._clear,
            SID_READ_DTC_INFORMATION: self._read_dtc_information,
            SID_READ_DATA_BY_IDENTIFIER: self._read_data_by_identifier,
            SID_SECURITY_ACCESS: self._security_access,
            SID_COMMUNICATION_CONTROL: self._communication_control,
            SID_WRITE_DATA_BY_IDENTIFIER: self._write_data_by_identifier,
            SID_ROUTINE_CONTROL: self._routine_control,
            SID_TESTER_PRESENT: self._tester_present,
            SID_CONTROL_DTC_SETTING: self._control_dtc_setting,
            OBD_CURRENT_DATA: self._obd_current_data,
            OBD_STORED_DTCS: self._obd_stored,
            OBD_CLEAR_DTCS: self._obd_clear,
            OBD_PENDING_DTCS: self._obd_pending,
        }

    # -- entry points ------------------------------------------------------------------------
    def handle(self, payload: bytes, *, functional: bool = False) -> bytes | None:
        """The response payload to send, or None (suppressed, or an empty request). A reset
        the request asks for has happened when this returns."""
        reply = self.process(payload, functional=functional)
        if reply.after is not None:
            reply.after()
        return None if reply.suppressed else reply.payload

    def process(self, payload: bytes, *, functional: bool = False) -> Reply:
        """Handle one request; never raises."""
        with self._lock:
            payload = bytes(payload)
            if not payload:
                self.stats.ignored += 1
                return Reply(None, True)
            self.stats.requests += 1
            self._check_s3()
            sid = payload[0]
            self._after = None
            try:
                service = self._services.get(sid)
                if service is None:
                    raise Nrc(NRC_SERVICE_NOT_SUPPORTED)
                if not service_allowed(sid, self.session):
                    raise Nrc(NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
                response = service(payload)
            except Nrc as exc:
                response = bytes([NEGATIVE_RESPONSE, sid, exc.code])
            except Exception as exc:  # a bug must not take the server down: generalReject
                self.stats.internal_errors += 1
                self.stats.last_error = f"0x{sid:02X}: {type(exc).__name__}: {exc}"
                response = bytes([NEGATIVE_RESPONSE, sid, NRC_GENERAL_REJECT])
            if len(response) > ISOTP_MAX_PAYLOAD:
                response = bytes([NEGATIVE_RESPONSE, sid, NRC_RESPONSE_TOO_LONG])
            self._last_request_s = self.clock()
            if response[0] == NEGATIVE_RESPONSE:
                nrc = response[2]
                self.stats.negative[nrc] += 1
                shown = payload[:8].hex(" ") + (" ..." if len(payload) > 8 else "")
                self.stats.last_negative = (
                    f"{shown} -> NRC 0x{nrc:02X} {NRC_NAMES.get(nrc, '')}"
                    + (" (functional)" if functional else "")
                )
                suppressed = functional and nrc in FUNCTIONAL_SUPPRESSED_NRCS
            else:
                self.stats.positive += 1
                suppressed = sid in SUBFUNCTION_SERVICES and bool(payload[1] & 0x80)
            if suppressed:
                self.stats.suppressed += 1
            if self.security.persist_errors != self._security_errors:  # store trouble: noted
                self._security_errors = self.security.persist_errors
                self.stats.last_error = self.security.last_persist_error
            after = self._after if response[0] != NEGATIVE_RESPONSE else None
            self._after = None
            return Reply(response, suppressed, after)

    def tick(self) -> None:
        """Time-driven work without a request: the S3 timeout, so that a tester that goes away
        leaves no session, DTC setting off or DIAG frames off behind (the server calls it
        whenever it is idle)."""
        with self._lock:
            self._check_s3()

    # -- sessions ----------------------------------------------------------------------------
    def _check_s3(self) -> None:
        """S3server: a non-default session with no request for s3_ms falls back to default."""
        idle_ms = (self.clock() - self._last_request_s) * 1000.0
        if self.session != DEFAULT_SESSION and idle_ms > self.config.s3_ms:
            self._enter_session(DEFAULT_SESSION)

    def _enter_session(self, session: int) -> None:
        # ISO 14229-1: every transition except default -> default relocks security; going to
        # the default session also switches ControlDTCSetting and CommunicationControl back on.
        if not (self.session == DEFAULT_SESSION and session == DEFAULT_SESSION):
            self.security.lock()
        if session == DEFAULT_SESSION:
            self._restore_controls()
        self.session = session

    def _reset_state(self) -> None:
        """ECUReset: the state of a fresh start, except what must survive one (the
        SecurityAccess counter and delay timer, persisted; the DTC memory)."""
        self.security.boot()
        self.session = DEFAULT_SESSION
        self._cancel_self_test(wait=False)
        self._self_test_run = None
        self._model_restarts = 0
        self._last_request_s = self.clock()

    def _do_reset(self, kind: str) -> None:
        with self._lock:
            super()._do_reset(kind)

    def _session_control(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub not in SESSION_NAMES:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if not subfunction_allowed(SID_DIAGNOSTIC_SESSION_CONTROL, sub, self.session):
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION)
        if len(p) != 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        self._enter_session(sub)
        cfg = self.config
        return struct.pack(">BBHH", 0x50, sub, cfg.p2_ms, cfg.p2_star_ms // 10)

    def _tester_present(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if p[1] & 0x7F != 0x00:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if len(p) != 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        return b"\x7e\x00"

    # -- SecurityAccess ----------------------------------------------------------------------
    def _security_access(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub == 0 or sub > 0x42 or not self.security.supports(sub):
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if sub % 2:  # requestSeed; a securityAccessDataRecord, if any, is accepted and unused
            nrc, seed = self.security.request_seed(sub)
            if nrc != OK:
                raise Nrc(nrc)
            return bytes([0x67, sub]) + seed
        key = p[2:]
        if len(key) != self.config.security.key_len:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        nrc = self.security.send_key(sub - 1, key)
        if nrc != OK:
            raise Nrc(nrc)
        return bytes([0x67, sub])
