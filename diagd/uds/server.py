"""The diagnostic server: UDS (ISO 14229-1) and OBD-II (SAE J1979) on ISO-TP (ISO 15765-2).

Two layers, as in an ECU:

- `UdsHandler` is the request handler, free of I/O: ``handle(payload, functional=...)`` takes one
  request (the ISO-TP payload) and returns the response payload, or None when the standard says
  to stay silent (suppressPosRspMsgIndicationBit; on functional requests the NRCs 0x11, 0x12,
  0x31, 0x7E and 0x7F, ISO 14229-1 section 7.5). It never raises: a request it cannot serve gets
  a negative response. Session, S3 timer and SecurityAccess state live here.
- `UdsServer` puts it on a CAN bus: two `isotp.NotifierBasedCanStack` s sharing the daemon's
  ``can.Notifier`` (physical requests on 0x7E1, functional on 0x7DF; every response from 0x7E9),
  one request at a time, and NRC 0x78 (responsePending) from a watchdog thread whenever an answer
  is not ready ``pending_after_ms`` after the request arrived, repeated until it is.

Services, DIDs, snapshot and extended-data layouts and NRCs are documented in docs/uds.md;
the DID table below is the single source the server encodes with and `client_config` hands to
udsoncan clients for decoding.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import isotp
import udsoncan
import udsoncan.client
import udsoncan.configs
import udsoncan.exceptions
from udsoncan import DidCodec
from udsoncan.connections import BaseConnection, PythonIsoTpConnection

import diagd
from diagd.dtc.manager import GROUP_ALL, GROUP_EMISSIONS, SNAPSHOT_FIELDS
from diagd.schema import FAULTS, NO_FAULT
from diagd.uds.security import OK, SecurityAccess, SecurityConfig, udsoncan_security_algo

# -- service identifiers --------------------------------------------------------------------------
SID_DIAGNOSTIC_SESSION_CONTROL = 0x10
SID_CLEAR_DIAGNOSTIC_INFORMATION = 0x14
SID_READ_DTC_INFORMATION = 0x19
SID_READ_DATA_BY_IDENTIFIER = 0x22
SID_SECURITY_ACCESS = 0x27
SID_WRITE_DATA_BY_IDENTIFIER = 0x2E
SID_TESTER_PRESENT = 0x3E
OBD_CURRENT_DATA = 0x01  # SAE J1979 modes share the SID byte with UDS (no overlap in use)
OBD_STORED_DTCS = 0x03
OBD_CLEAR_DTCS = 0x04
OBD_PENDING_DTCS = 0x07
NEGATIVE_RESPONSE = 0x7F
POSITIVE_OFFSET = 0x40

# Services whose second byte is a sub-function (bit 7 = suppressPosRspMsgIndicationBit).
SUBFUNCTION_SERVICES = frozenset(
    {
        SID_DIAGNOSTIC_SESSION_CONTROL,
        SID_READ_DTC_INFORMATION,
        SID_SECURITY_ACCESS,
        SID_TESTER_PRESENT,
    }
)

# -- negative response codes (ISO 14229-1 Table A.1) ----------------------------------------------
NRC_GENERAL_REJECT = 0x10
NRC_SERVICE_NOT_SUPPORTED = 0x11
NRC_SUBFUNCTION_NOT_SUPPORTED = 0x12
NRC_INCORRECT_MESSAGE_LENGTH = 0x13
NRC_RESPONSE_TOO_LONG = 0x14
NRC_CONDITIONS_NOT_CORRECT = 0x22
NRC_REQUEST_SEQUENCE_ERROR = 0x24
NRC_REQUEST_OUT_OF_RANGE = 0x31
NRC_SECURITY_ACCESS_DENIED = 0x33
NRC_INVALID_KEY = 0x35
NRC_EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37
NRC_GENERAL_PROGRAMMING_FAILURE = 0x72
NRC_RESPONSE_PENDING = 0x78
NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7E
NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7F

NRC_NAMES: dict[int, str] = {
    NRC_GENERAL_REJECT: "generalReject",
    NRC_SERVICE_NOT_SUPPORTED: "serviceNotSupported",
    NRC_SUBFUNCTION_NOT_SUPPORTED: "subFunctionNotSupported",
    NRC_INCORRECT_MESSAGE_LENGTH: "incorrectMessageLengthOrInvalidFormat",
    NRC_RESPONSE_TOO_LONG: "responseTooLong",
    NRC_CONDITIONS_NOT_CORRECT: "conditionsNotCorrect",
    NRC_REQUEST_SEQUENCE_ERROR: "requestSequenceError",
    NRC_REQUEST_OUT_OF_RANGE: "requestOutOfRange",
    NRC_SECURITY_ACCESS_DENIED: "securityAccessDenied",
    NRC_INVALID_KEY: "invalidKey",
    NRC_EXCEEDED_NUMBER_OF_ATTEMPTS: "exceededNumberOfAttempts",
    NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED: "requiredTimeDelayNotExpired",
    NRC_GENERAL_PROGRAMMING_FAILURE: "generalProgrammingFailure",
    NRC_RESPONSE_PENDING: "requestCorrectlyReceived-ResponsePending",
    NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION: "subFunctionNotSupportedInActiveSession",
    NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION: "serviceNotSupportedInActiveSession",
}

# ISO 14229-1 section 7.5: not sent for functionally addressed requests.
FUNCTIONAL_SUPPRESSED_NRCS = frozenset(
    {
        NRC_SERVICE_NOT_SUPPORTED,
        NRC_SUBFUNCTION_NOT_SUPPORTED,
        NRC_REQUEST_OUT_OF_RANGE,
        NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION,
        NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION,
    }
)

DEFAULT_SESSION = 0x01
EXTENDED_SESSION = 0x03
SESSION_NAMES = {DEFAULT_SESSION: "default", EXTENDED_SESSION: "extended"}

ISOTP_MAX_PAYLOAD = 4095  # classic ISO-TP: a larger response is NRC 0x14
# ISO-TP threads block on their queues and wake at once for a frame; this only sets how often
# an idle server wakes up (and how long stop() can take).
IDLE_POLL_S = 0.2


class Nrc(Exception):
    """Raised inside a service to answer with a negative response."""

    def __init__(self, code: int) -> None:
        super().__init__(f"NRC 0x{code:02X} {NRC_NAMES.get(code, '')}")
        self.code = code


# -- DID codecs ------------------------------------------------------------------------------------
class ScaledCodec(DidCodec):
    """One big-endian fixed-point number: raw = round((value - offset) / scale).

    None and NaN encode as "not available": all ones when unsigned, the minimum when signed
    (SAE J1939 style); other values saturate to the remaining raw range. `decode` returns a
    float (an int for unscaled integers), or None for "not available".
    """

    def __init__(self, fmt: str, scale: float = 1.0, offset: float = 0.0, unit: str = "") -> None:
        super().__init__()
        self.fmt = ">" + fmt
        self.scale, self.offset, self.unit = float(scale), float(offset), unit
        self.size = struct.calcsize(self.fmt)
        bits = 8 * self.size
        if fmt.islower():
            self.raw_na, self.raw_lo, self.raw_hi = (
                -(1 << (bits - 1)),
                -(1 << (bits - 1)) + 1,
                (1 << (bits - 1)) - 1,
            )
        else:
            self.raw_na, self.raw_lo, self.raw_hi = (1 << bits) - 1, 0, (1 << bits) - 2
        self.integer = self.scale == 1.0 and self.offset == 0.0

    @property
    def lo(self) -> float:
        return self.raw_lo * self.scale + self.offset

    @property
    def hi(self) -> float:
        return self.raw_hi * self.scale + self.offset

    def to_raw(self, value: Any) -> int:
        if value is None or isinstance(value, (str, bytes)):
            return self.raw_na
        try:
            x = float(value)
        except (TypeError, ValueError, OverflowError):
            return self.raw_na
        if not math.isfinite(x):
            return self.raw_na
        raw = round((x - self.offset) / self.scale)
        return min(max(raw, self.raw_lo), self.raw_hi)

    def encode(self, value: Any) -> bytes:  # type: ignore[override]
        return struct.pack(self.fmt, self.to_raw(value))

    def decode(self, payload: bytes) -> float | int | None:
        (raw,) = struct.unpack(self.fmt, bytes(payload))
        if raw == self.raw_na:
            return None
        if self.integer:
            return int(raw)
        return raw * self.scale + self.offset

    def __len__(self) -> int:
        return self.size


class VectorCodec(DidCodec):
    """Several `ScaledCodec` values back to back; encodes and decodes a tuple."""

    def __init__(self, codecs: Sequence[ScaledCodec]) -> None:
        super().__init__()
        self.codecs = tuple(codecs)

    def encode(self, values: Any) -> bytes:  # type: ignore[override]
        vals = list(values) if isinstance(values, (list, tuple)) else []
        vals += [None] * (len(self.codecs) - len(vals))
        return b"".join(c.encode(v) for c, v in zip(self.codecs, vals, strict=False))

    def decode(self, payload: bytes) -> tuple:
        out, i = [], 0
        for c in self.codecs:
            out.append(c.decode(payload[i : i + c.size]))
            i += c.size
        return tuple(out)

    def __len__(self) -> int:
        return sum(c.size for c in self.codecs)


class TextCodec(DidCodec):
    """Fixed-length ASCII, padded with spaces (truncated if longer); decodes stripped."""

    def __init__(self, length: int) -> None:
        super().__init__()
        self.length = length

    def encode(self, value: Any) -> bytes:  # type: ignore[override]
        text = "" if value is None else str(value)
        raw = text.encode("ascii", errors="replace")[: self.length]
        return raw.ljust(self.length, b" ")

    def decode(self, payload: bytes) -> str:
        return bytes(payload).decode("ascii", errors="replace").rstrip(" \x00")

    def __len__(self) -> int:
        return self.length


class HexCodec(DidCodec):
    """Fixed-length raw bytes given and returned as a hex string (e.g. a SHA-256 digest)."""

    def __init__(self, length: int) -> None:
        super().__init__()
        self.length = length

    def encode(self, value: Any) -> bytes:  # type: ignore[override]
        try:
            raw = bytes.fromhex(value) if isinstance(value, str) else bytes(value or b"")
        except (TypeError, ValueError):
            raw = b""
        return raw[: self.length].ljust(self.length, b"\x00")

    def decode(self, payload: bytes) -> str:
        return bytes(payload).hex()

    def __len__(self) -> int:
        return self.length


class EnumCodec(DidCodec):
    """One byte naming one of ``names`` (index); 0xFF for anything else; decodes to the name."""

    def __init__(self, names: Sequence[str]) -> None:
        super().__init__()
        self.names = tuple(names)

    def encode(self, value: Any) -> bytes:  # type: ignore[override]
        try:
            return bytes([self.names.index(value)])
        except ValueError:
            return b"\xff"

    def decode(self, payload: bytes) -> str | None:
        i = payload[0]
        return self.names[i] if i < len(self.names) else None

    def __len__(self) -> int:
        return 1


RESIDUAL = ScaledCodec("h", 1e-4)  # filtered scaled residual, dimensionless, +-3.2766
FAULT_NAMES: tuple[str, ...] = (NO_FAULT, *FAULTS)  # 0 none, then FAULTS order (DBC FaultClass)
STATE_NAMES: tuple[str, ...] = ("starting", "running", "no_communication", "stopping")


@dataclass(frozen=True)
class DidDef:
    """One data identifier. ``source`` is the live-data key, the setting key (``kind``
    "setting") or the name of a server value (``kind`` "server")."""

    did: int
    name: str
    codec: DidCodec
    source: str
    kind: str = "live"  # live | setting | server
    doc: str = ""
    lo: float | None = None  # writable range (settings), physical units
    hi: float | None = None

    @property
    def writable(self) -> bool:
        return self.kind == "setting"


DIDS: tuple[DidDef, ...] = (
    DidDef(
        0xF186,
        "active_session",
        ScaledCodec("B"),
        "session",
        "server",
        "ISO 14229-1 ActiveDiagnosticSessionDataIdentifier: 0x01 default, 0x03 extended",
    ),
    DidDef(
        0xF195,
        "software_version",
        TextCodec(16),
        "software_version",
        "server",
        "ISO 14229-1 systemSupplierECUSoftwareVersionNumber: diagd version, ASCII",
    ),
    DidDef(
        0xF197,
        "system_name",
        TextCodec(16),
        "system_name",
        "server",
        "ISO 14229-1 systemNameOrEngineType, ASCII",
    ),
    DidDef(
        0xFD00,
        "residual_vector",
        VectorCodec([RESIDUAL] * 4),
        "residual_vector",
        "live",
        "res_speed, res_pressure, res_temperature, res_combined: 4 x sint16, 1e-4",
    ),
    DidDef(0xFD01, "res_speed", RESIDUAL, "res_speed", doc="filtered speed residual, 1e-4"),
    DidDef(
        0xFD02, "res_pressure", RESIDUAL, "res_pressure", doc="filtered pressure residual, 1e-4"
    ),
    DidDef(
        0xFD03,
        "res_temperature",
        RESIDUAL,
        "res_temperature",
        doc="filtered temperature residual, 1e-4",
    ),
    DidDef(0xFD04, "res_combined", RESIDUAL, "res_combined", doc="combined residual (eq. 9), 1e-4"),
    DidDef(
        0xFD10,
        "fault",
        EnumCodec(FAULT_NAMES),
        "fault",
        doc="isolated fault class: 0 none, 1 speed_sensor, 2 map_sensor, 3 mat_sensor, "
        "4 injector, 5 air_leak (DBC DIAG_DTC FaultClass)",
    ),
    DidDef(
        0xFD11,
        "confidence",
        ScaledCodec("H", 1e-4),
        "confidence",
        doc="classifier confidence of the isolated fault, 0..1, 1e-4",
    ),
    DidDef(0xFD12, "detected", ScaledCodec("B"), "detected", doc="1 while a fault is detected"),
    DidDef(
        0xFD13,
        "daemon_state",
        EnumCodec(STATE_NAMES),
        "state",
        doc="0 starting, 1 running, 2 no_communication, 3 stopping",
    ),
    DidDef(
        0xFD20,
        "frames_accepted",
        ScaledCodec("I"),
        "frames_accepted",
        doc="sensor frames accepted since start",
    ),
    DidDef(
        0xFD21,
        "frames_rejected",
        ScaledCodec("I"),
        "frames_rejected",
        doc="sensor frames rejected (length, CRC, counter, range) since start",
    ),
    DidDef(0xFD22, "samples", ScaledCodec("I"), "samples", doc="complete samples diagnosed"),
    DidDef(
        0xFD30, "model_version", TextCodec(16), "model_version", doc="engine model version, ASCII"
    ),
    DidDef(0xFD31, "model_hash", HexCodec(32), "model_hash", doc="SHA-256 of the model file"),
    DidDef(
        0xFD50,
        "map_kpa",
        ScaledCodec("H", 0.01, unit="kPa"),
        "map_kpa",
        doc="manifold pressure, 0.01 kPa",
    ),
    DidDef(
        0xFD51,
        "mat_degc",
        ScaledCodec("h", 0.01, unit="degC"),
        "mat_degc",
        doc="manifold temperature, 0.01 degC",
    ),
    DidDef(
        0xFD52,
        "speed_rpm",
        ScaledCodec("H", 0.25, unit="rpm"),
        "speed_rpm",
        doc="engine speed, 0.25 rpm",
    ),
    DidDef(
        0xFD53,
        "throttle_deg",
        ScaledCodec("H", 0.01, unit="deg"),
        "throttle_deg",
        doc="throttle angle, 0.01 deg",
    ),
    DidDef(
        0xFD54,
        "fuel_gps",
        ScaledCodec("H", 0.001, unit="g/s"),
        "fuel_gps",
        doc="commanded fuel mass flow, 0.001 g/s",
    ),
    DidDef(
        0xFD60,
        "time_s",
        ScaledCodec("Q", 0.001, unit="s"),
        "time_s",
        doc="time of the last sample (frame timestamp), 1 ms",
    ),
    DidDef(
        0xFD61, "sample", ScaledCodec("I"), "sample", doc="sample index since the diagnoser started"
    ),
    DidDef(
        0xFD80,
        "threshold_scale",
        ScaledCodec("H", 0.001),
        "detection.threshold_scale",
        "setting",
        "factor on the per-channel detection thresholds, 0.1..10, 0.001",
        0.1,
        10.0,
    ),
    DidDef(
        0xFD81,
        "combined_threshold",
        ScaledCodec("H", 1e-4),
        "detection.combined_threshold",
        "setting",
        "combined-residual detection threshold (paper 0.18), 0.001..6, 1e-4",
        0.001,
        6.0,
    ),
    DidDef(
        0xFD82,
        "filter_x",
        ScaledCodec("H", 1e-4),
        "detection.filter_x",
        "setting",
        "residual filter constant X of E_AF = X E_AF-1 + (1-X) E_BF (paper eq. 8), 0..0.9999",
        0.0,
        0.9999,
    ),
    DidDef(
        0xFD83,
        "isolation_threshold",
        ScaledCodec("H", 0.001),
        "isolation.threshold",
        "setting",
        "classifier output needed to isolate a fault (paper 0.5), 0.05..0.95",
        0.05,
        0.95,
    ),
)
DID_BY_NUMBER: dict[int, DidDef] = {d.did: d for d in DIDS}
SETTING_DIDS: dict[str, DidDef] = {d.source: d for d in DIDS if d.kind == "setting"}

# Snapshot record 0x01 (the freeze frame): one DID per diagd.dtc.manager.SNAPSHOT_FIELDS entry, in order.
SNAPSHOT_RECORD = 0x01
SNAPSHOT_DID_OF_FIELD: dict[str, int] = {
    "time_s": 0xFD60,
    "sample": 0xFD61,
    "map_kpa": 0xFD50,
    "mat_degc": 0xFD51,
    "speed_rpm": 0xFD52,
    "throttle_deg": 0xFD53,
    "fuel_gps": 0xFD54,
    "res_speed": 0xFD01,
    "res_pressure": 0xFD02,
    "res_temperature": 0xFD03,
    "res_combined": 0xFD04,
    "confidence": 0xFD11,
}
SNAPSHOT_DIDS: tuple[int, ...] = tuple(SNAPSHOT_DID_OF_FIELD[f] for f in SNAPSHOT_FIELDS)

# Extended data records (one byte each): record number -> (name, DtcRecord attribute, signed).
EXTENDED_DATA_RECORDS: dict[int, tuple[str, str, bool]] = {
    0x01: ("occurrence_counter", "occurrence", False),
    0x02: ("fault_detection_counter", "fdc", True),
    0x03: ("aging_counter", "aging", False),
    0x04: ("max_fdc_since_clear", "max_fdc_since_clear", True),
}
EXTENDED_DATA_SIZE = 1

# OBD-II mode 0x01 PIDs we answer (besides 0x00, the support bitmap).
OBD_PIDS = (0x01, 0x0B, 0x0C, 0x0F)


# -- configuration and results --------------------------------------------------------------------
@dataclass(frozen=True)
class UdsConfig:
    """Addresses, timing and security of the diagnostic server. Times in milliseconds."""

    physical_rxid: int = 0x7E1  # tester -> diagd, physical requests
    physical_txid: int = 0x7E9  # diagd -> tester, every response
    functional_rxid: int = 0x7DF  # OBD-II / UDS functional requests (single frames)
    tx_padding: int | None = 0xAA  # pad every frame to 8 bytes (ISO 15765-4 wants full frames)
    # Advertised P2server_max. udsoncan applies it to the WHOLE (multi-frame) answer and we
    # share the daemon's notifier thread, so it has to cover thread hand-offs under load too:
    # bench/bench_uds.py measured outliers of 75-100 ms on a loaded 2-core machine.
    p2_ms: int = 150
    p2_star_ms: int = 5000  # advertised P2*server_max: after a 0x78
    pending_after_ms: float = 25.0  # send 0x78 when the answer is not ready by then
    s3_ms: int = 5000  # S3server: a non-default session without requests falls back
    max_read_dids: int = 8  # DIDs per ReadDataByIdentifier request
    security: SecurityConfig = field(default_factory=SecurityConfig)
    software_version: str = diagd.__version__
    system_name: str = "diagd air-path"
    setting_defaults: Mapping[str, float] = field(default_factory=dict)
    refuse_writes_while_detected: bool = True  # NRC 0x22: no threshold change mid-fault

    def __post_init__(self) -> None:
        for name in ("physical_rxid", "physical_txid", "functional_rxid"):
            v = getattr(self, name)
            if not 0 <= v <= 0x7FF:
                raise ValueError(f"UdsConfig.{name}={v:#x}: 11-bit CAN IDs only")
        if len({self.physical_rxid, self.physical_txid, self.functional_rxid}) != 3:
            raise ValueError("UdsConfig: the three CAN IDs must differ")
        if not 0 < self.pending_after_ms < self.p2_ms <= 0xFFFF:
            raise ValueError("UdsConfig: need 0 < pending_after_ms < p2_ms <= 65535")
        if not 0 < self.p2_star_ms <= 0xFFFF * 10:
            raise ValueError("UdsConfig: p2_star_ms outside 10..655350")


@dataclass(frozen=True, slots=True)
class Reply:
    """What the handler answers: ``payload`` (positive or negative response) and whether the
    standard says to keep it to ourselves (the server still sends it after a 0x78)."""

    payload: bytes | None
    suppressed: bool = False

    @property
    def nrc(self) -> int | None:
        p = self.payload
        return p[2] if p is not None and len(p) == 3 and p[0] == NEGATIVE_RESPONSE else None


@dataclass
class HandlerStats:
    requests: int = 0
    positive: int = 0
    negative: Counter = field(default_factory=Counter)  # NRC -> count
    suppressed: int = 0
    ignored: int = 0  # empty payloads (ISO-TP cannot produce them)
    internal_errors: int = 0  # a bug answered with NRC 0x10; see last_error
    settings_written: int = 0
    last_error: str = ""
    last_negative: str = ""  # e.g. "22 12 34 -> NRC 0x31 requestOutOfRange", for event logs


class _SettingsAdapter:
    """get/set over a DtcStore-like object (get_setting/set_setting) or a plain mapping."""

    def __init__(self, target: Any) -> None:
        self.target = target

    def get(self, key: str, default: Any = None) -> Any:
        t = self.target
        if t is None:
            return default
        if hasattr(t, "get_setting"):
            return t.get_setting(key, default)
        return t.get(key, default)

    def set(self, key: str, value: Any) -> None:
        t = self.target
        if t is None:
            raise RuntimeError("no settings store configured")
        if hasattr(t, "set_setting"):
            t.set_setting(key, value)
        elif isinstance(t, MutableMapping):
            t[key] = value
        else:
            raise RuntimeError(f"settings target {type(t).__name__} is not writable")


# -- the handler ----------------------------------------------------------------------------------
class UdsHandler:
    """UDS + OBD-II request handler (no I/O). Thread-safe: one request at a time.

    ``dtc``: a `diagd.dtc.manager.DtcManager` (records, by_status_mask, count_by_status_mask, record,
    supported, clear, status_availability_mask, persist_errors). ``live_data``: callable
    returning the live-data dict (keys: the DID ``source`` names; ``residuals`` + ``combined``
    are accepted for the four residuals); see `session_live_data`. ``settings``: where writes
    go, a `DtcStore`/`DtcManager` (get_setting/set_setting) or a dict; default: ``dtc``.
    ``on_setting(key, value)`` is called after a successful write (the daemon applies it).
    """

    def __init__(
        self,
        dtc: Any,
        *,
        live_data: Callable[[], Mapping[str, Any]] | None = None,
        settings: Any = None,
        config: UdsConfig | None = None,
        on_setting: Callable[[str, float], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        rng: Callable[[int], bytes] = os.urandom,
    ) -> None:
        self.dtc = dtc
        self.live_data = live_data
        self.config = config or UdsConfig()
        self.settings = _SettingsAdapter(settings if settings is not None else dtc)
        self.on_setting = on_setting
        self.clock = clock
        self.security = SecurityAccess(self.config.security, clock=clock, rng=rng)
        self.session = DEFAULT_SESSION
        self.stats = HandlerStats()
        self._last_request_s = clock()
        self._lock = threading.RLock()
        self._services: dict[int, Callable[[bytes], bytes]] = {
            SID_DIAGNOSTIC_SESSION_CONTROL: self._session_control,
            SID_CLEAR_DIAGNOSTIC_INFORMATION: self._clear,
            SID_READ_DTC_INFORMATION: self._read_dtc_information,
            SID_READ_DATA_BY_IDENTIFIER: self._read_data_by_identifier,
            SID_SECURITY_ACCESS: self._security_access,
            SID_WRITE_DATA_BY_IDENTIFIER: self._write_data_by_identifier,
            SID_TESTER_PRESENT: self._tester_present,
            OBD_CURRENT_DATA: self._obd_current_data,
            OBD_STORED_DTCS: self._obd_stored,
            OBD_CLEAR_DTCS: self._obd_clear,
            OBD_PENDING_DTCS: self._obd_pending,
        }
        self._dtc_subfunctions: dict[int, tuple[int, Callable[[bytes], bytes]]] = {
            0x01: (1, self._dtc_count_by_mask),
            0x02: (1, self._dtc_by_mask),
            0x03: (0, self._dtc_snapshot_identification),
            0x04: (4, self._dtc_snapshot),
            0x06: (4, self._dtc_extended_data),
            0x0A: (0, self._dtc_supported),
            0x14: (0, self._dtc_fault_detection_counters),
        }

    # -- entry points ------------------------------------------------------------------------
    def handle(self, payload: bytes, *, functional: bool = False) -> bytes | None:
        """The response payload to send, or None (suppressed, or an empty request)."""
        reply = self.process(payload, functional=functional)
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
            try:
                service = self._services.get(sid)
                if service is None:
                    raise Nrc(NRC_SERVICE_NOT_SUPPORTED)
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
            return Reply(response, suppressed)

    # -- sessions ----------------------------------------------------------------------------
    def _check_s3(self) -> None:
        """S3server: a non-default session with no request for s3_ms falls back to default."""
        idle_ms = (self.clock() - self._last_request_s) * 1000.0
        if self.session != DEFAULT_SESSION and idle_ms > self.config.s3_ms:
            self._enter_session(DEFAULT_SESSION)

    def _enter_session(self, session: int) -> None:
        # ISO 14229-1: every transition except default -> default relocks security.
        if not (self.session == DEFAULT_SESSION and session == DEFAULT_SESSION):
            self.security.lock()
        self.session = session

    def _session_control(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub not in SESSION_NAMES:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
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
        if self.session == DEFAULT_SESSION:
            raise Nrc(NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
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

    # -- ReadDataByIdentifier / WriteDataByIdentifier ----------------------------------------
    def _live(self) -> dict[str, Any]:
        """The live-data dict, normalised (residual keys); provider failure -> NRC 0x22."""
        if self.live_data is None:
            return {}
        try:
            raw = self.live_data()
        except Exception as exc:
            self.stats.last_error = f"live data: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT) from None
        live = dict(raw or {})
        res = live.get("residuals")
        if isinstance(res, (list, tuple)):
            for name, x in zip(("res_speed", "res_pressure", "res_temperature"), res, strict=False):
                live.setdefault(name, x)
        if "combined" in live:
            live.setdefault("res_combined", live["combined"])
        live["residual_vector"] = tuple(
            live.get(k) for k in ("res_speed", "res_pressure", "res_temperature", "res_combined")
        )
        if "detected" in live and live["detected"] is not None:
            live["detected"] = int(bool(live["detected"]))
        return live

    def _did_value(self, d: DidDef, live: Callable[[], dict[str, Any]]) -> Any:
        if d.kind == "server":
            if d.source == "session":
                return self.session
            return getattr(self.config, d.source)
        if d.kind == "setting":
            try:
                value = self.settings.get(d.source, None)
            except Exception:
                raise Nrc(NRC_CONDITIONS_NOT_CORRECT) from None
            return self.config.setting_defaults.get(d.source) if value is None else value
        return live().get(d.source)

    def _read_data_by_identifier(self, p: bytes) -> bytes:
        n = len(p) - 1
        if n < 2 or n % 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if n // 2 > self.config.max_read_dids:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        cache: dict[str, Any] = {}

        def live() -> dict[str, Any]:  # one provider call per request, and only if needed
            if "v" not in cache:
                cache["v"] = self._live()
            return cache["v"]

        out = bytearray([0x62])
        found = 0
        for i in range(1, len(p), 2):
            did = (p[i] << 8) | p[i + 1]
            d = DID_BY_NUMBER.get(did)
            if d is None:
                continue  # ISO 14229-1: unsupported DIDs are left out; all unsupported -> 0x31
            out += p[i : i + 2] + d.codec.encode(self._did_value(d, live))
            found += 1
        if not found:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        return bytes(out)

    def _write_data_by_identifier(self, p: bytes) -> bytes:
        if self.session == DEFAULT_SESSION:
            raise Nrc(NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
        if len(p) < 4:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        did = (p[1] << 8) | p[2]
        d = DID_BY_NUMBER.get(did)
        if d is None or not d.writable:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        data = p[3:]
        if len(data) != len(d.codec):
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if not self.security.is_unlocked():
            raise Nrc(NRC_SECURITY_ACCESS_DENIED)
        if self.config.refuse_writes_while_detected and self._live().get("detected"):
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT)
        value = d.codec.decode(data)
        if value is None or d.lo is None or d.hi is None or not d.lo <= value <= d.hi:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        value = round(float(value), 6)  # the codec's resolution, without binary noise
        try:
            self.settings.set(d.source, value)
        except Exception as exc:
            self.stats.last_error = f"write {d.source}: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_GENERAL_PROGRAMMING_FAILURE) from None
        self.stats.settings_written += 1
        if self.on_setting is not None:
            try:
                self.on_setting(d.source, value)
            except Exception as exc:  # persisted already; the daemon re-reads on restart
                self.stats.last_error = f"on_setting {d.source}: {type(exc).__name__}: {exc}"
        return bytes([0x6E]) + p[1:3]

    # -- ClearDiagnosticInformation ----------------------------------------------------------
    def _do_clear(self, group: int) -> None:
        before = getattr(self.dtc, "persist_errors", 0)
        try:
            self.dtc.clear(group)
        except ValueError:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE) from None
        except Exception as exc:
            self.stats.last_error = f"clear {group:06X}: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_GENERAL_PROGRAMMING_FAILURE) from None
        if getattr(self.dtc, "persist_errors", 0) > before:  # cleared in RAM, not in NVM
            self.stats.last_error = str(getattr(self.dtc, "last_persist_error", ""))
            raise Nrc(NRC_GENERAL_PROGRAMMING_FAILURE)

    def _clear(self, p: bytes) -> bytes:
        if len(p) != 4:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        self._do_clear(int.from_bytes(p[1:4], "big"))
        return b"\x54"

    # -- ReadDTCInformation ------------------------------------------------------------------
    def _read_dtc_information(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        entry = self._dtc_subfunctions.get(sub)
        if entry is None:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        n_params, fn = entry
        if len(p) != 2 + n_params:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        try:
            return fn(p[2:])
        except Nrc:
            raise
        except Exception as exc:  # DTC memory unreadable right now
            self.stats.last_error = f"0x19 {sub:02X}: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT) from None

    @property
    def _avail(self) -> int:
        return int(getattr(self.dtc, "status_availability_mask", 0xFF)) & 0xFF

    def _record(self, dtc_bytes: bytes) -> Any:
        rec = self.dtc.record(int.from_bytes(dtc_bytes, "big"))
        if rec is None:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        return rec

    def _dtc_count_by_mask(self, a: bytes) -> bytes:
        n = self.dtc.count_by_status_mask(a[0] & self._avail)
        # DTCFormatIdentifier 0x01: ISO_14229-1_DTCFormat
        return struct.pack(">BBBBH", 0x59, 0x01, self._avail, 0x01, min(n, 0xFFFF))

    def _dtc_by_mask(self, a: bytes) -> bytes:
        avail = self._avail
        out = bytearray([0x59, 0x02, avail])
        for r in self.dtc.by_status_mask(a[0] & avail):
            out += r.dtc.to_bytes(3, "big") + bytes([r.status & avail])
        return bytes(out)

    def _dtc_supported(self, a: bytes) -> bytes:
        avail = self._avail
        out = bytearray([0x59, 0x0A, avail])
        for r in self.dtc.records():
            out += r.dtc.to_bytes(3, "big") + bytes([r.status & avail])
        return bytes(out)

    def _dtc_snapshot_identification(self, a: bytes) -> bytes:
        out = bytearray([0x59, 0x03])
        for r in self.dtc.records():
            if r.snapshot:
                out += r.dtc.to_bytes(3, "big") + bytes([SNAPSHOT_RECORD])
        return bytes(out)

    def _dtc_snapshot(self, a: bytes) -> bytes:
        rec = self._record(a[:3])
        number = a[3]
        if number not in (SNAPSHOT_RECORD, 0xFF):
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        out = bytearray([0x59, 0x04]) + a[:3] + bytes([rec.status & self._avail])
        snap = rec.snapshot
        if snap:
            out += bytes([SNAPSHOT_RECORD, len(SNAPSHOT_DIDS)])
            for name, did in zip(SNAPSHOT_FIELDS, SNAPSHOT_DIDS, strict=True):
                out += did.to_bytes(2, "big") + DID_BY_NUMBER[did].codec.encode(snap.get(name))
        return bytes(out)

    def _dtc_extended_data(self, a: bytes) -> bytes:
        rec = self._record(a[:3])
        number = a[3]
        if number == 0xFF:
            numbers = sorted(EXTENDED_DATA_RECORDS)
        elif number in EXTENDED_DATA_RECORDS:
            numbers = [number]
        else:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        out = bytearray([0x59, 0x06]) + a[:3] + bytes([rec.status & self._avail])
        for n in numbers:
            _, attr, signed = EXTENDED_DATA_RECORDS[n]
            v = int(getattr(rec, attr, 0) or 0)
            v = max(-128, min(127, v)) if signed else max(0, min(255, v))
            out += bytes([n, v & 0xFF])
        return bytes(out)

    def _dtc_fault_detection_counters(self, a: bytes) -> bytes:
        # ISO 14229-1: DTCs whose FDC is above 0 and below its failed threshold (prefailed).
        out = bytearray([0x59, 0x14])
        for r in self.dtc.records():
            if 0 < r.fdc < 127:
                out += r.dtc.to_bytes(3, "big") + bytes([r.fdc & 0xFF])
        return bytes(out)

    # -- OBD-II (SAE J1979, ISO 15765-4) -----------------------------------------------------
    def _obd_codes(self, status_bit: int) -> list[int]:
        codes: list[int] = []
        for r in self.dtc.records():
            if r.status & status_bit and r.code.startswith("P"):  # emissions-related: P codes
                two = r.dtc >> 8
                if two not in codes:
                    codes.append(two)
        return codes

    def _obd_dtc_list(self, p: bytes, status_bit: int) -> bytes:
        if len(p) != 1:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        try:
            codes = self._obd_codes(status_bit)
        except Exception:
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT) from None
        out = bytearray([p[0] + POSITIVE_OFFSET, min(len(codes), 255)])
        for c in codes[:255]:
            out += c.to_bytes(2, "big")
        return bytes(out)

    def _obd_stored(self, p: bytes) -> bytes:
        return self._obd_dtc_list(p, 0x08)  # confirmedDTC

    def _obd_pending(self, p: bytes) -> bytes:
        return self._obd_dtc_list(p, 0x04)  # pendingDTC

    def _obd_clear(self, p: bytes) -> bytes:
        if len(p) != 1:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        self._do_clear(GROUP_EMISSIONS)
        return b"\x44"

    def _obd_pid(self, pid: int, live: Callable[[], dict[str, Any]]) -> bytes | None:
        if pid == 0x00:
            bits = 0
            for q in OBD_PIDS:
                bits |= 1 << (32 - q)
            return struct.pack(">I", bits)
        if pid == 0x01:
            recs = self.dtc.records()
            n = sum(1 for r in recs if r.status & 0x08 and r.code.startswith("P"))
            mil = any(r.status & 0x80 for r in recs)
            return bytes([(0x80 if mil else 0) | min(n, 0x7F), 0, 0, 0])
        key, conv = {
            0x0B: ("map_kpa", lambda x: (">B", round(x))),
            0x0C: ("speed_rpm", lambda x: (">H", round(x * 4))),
            0x0F: ("mat_degc", lambda x: (">B", round(x + 40))),
        }.get(pid, (None, None))
        if key is None:
            return None
        x = live().get(key)
        if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
            return None  # not available now: left out, like an unsupported PID
        fmt, raw = conv(float(x))
        hi = 0xFF if fmt == ">B" else 0xFFFF
        return struct.pack(fmt, min(max(raw, 0), hi))

    def _obd_current_data(self, p: bytes) -> bytes:
        if not 2 <= len(p) <= 7:  # one to six PIDs
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        cache: dict[str, Any] = {}

        def live() -> dict[str, Any]:
            if "v" not in cache:
                cache["v"] = self._live()
            return cache["v"]

        out = bytearray([0x41])
        for pid in p[1:]:
            data = self._obd_pid(pid, live)
            if data is not None:
                out += bytes([pid]) + data
        if len(out) == 1:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)  # J1979: no PID supported
        return bytes(out)


# -- the server on the bus ------------------------------------------------------------------------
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


def isotp_params(config: UdsConfig) -> dict[str, Any]:
    """ISO-TP parameters for either side: 8-byte classic frames, STmin 0, no block size."""
    params: dict[str, Any] = {
        "stmin": 0,
        "blocksize": 0,
        "tx_data_length": 8,
        "tx_data_min_length": 8 if config.tx_padding is not None else None,
        "can_fd": False,
        "max_frame_size": ISOTP_MAX_PAYLOAD,
    }
    if config.tx_padding is not None:
        params["tx_padding"] = config.tx_padding
    else:
        params.pop("tx_data_min_length")
    return params


class _IdFilteredStack(isotp.NotifierBasedCanStack):
    """NotifierBasedCanStack that queues only the frames of its own receive ID.

    The stock listener queues every frame on the bus for its relay thread, which the ISO-TP
    layer then discards; on the daemon's bus that is 100 sensor frames a second per stack.
    """

    def __init__(self, bus: can.BusABC, notifier: can.Notifier, rxid: int, **kwargs: Any):
        super().__init__(bus, notifier, **kwargs)
        self._rxid = rxid

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._rxid and not msg.is_extended_id:
            super()._on_message_received(msg)

    def wake_reader(self) -> None:
        """Return a blocked ``recv`` at once (with None), so stopping takes no IDLE_POLL_S."""
        self.rx_queue.put(None)

    def stop(self) -> None:
        # The relay thread blocks in BufferedReader.get_message(IDLE_POLL_S): hand it a frame
        # that is not ours so it sees the stop request now (ISO-TP discards the frame).
        self.events.stop_requested.set()
        reader = self.buffered_reader
        if reader is not None:
            reader.on_message_received(
                can.Message(arbitration_id=self._rxid ^ 1, data=b"", is_extended_id=False)
            )
        super().stop()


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
        dtc: Any,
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
        self._physical: _IdFilteredStack | None = None
        self._functional: _IdFilteredStack | None = None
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
        daemon: Any,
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
        self._physical = _IdFilteredStack(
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
        self._functional = _IdFilteredStack(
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
def diagnoser_setting_defaults(diagnoser: Any) -> dict[str, float]:
    """What the writable DIDs read before any write: the running model's own values
    (``diagd.diagnosis.pipeline.Diagnoser``: detector filter_x and combined threshold, classifier
    threshold; the threshold scale is 1). Missing attributes are left out."""
    out: dict[str, float] = {"detection.threshold_scale": 1.0}
    det = getattr(diagnoser, "detector", None)
    for key, obj, attr in (
        ("detection.filter_x", det, "filter_x"),
        ("detection.combined_threshold", det, "combined"),
        ("isolation.threshold", getattr(diagnoser, "classifier", None), "threshold"),
    ):
        v = getattr(obj, attr, None)
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[key] = float(v)
    return out


def session_live_data(
    session: Any, *, model_version: str = "", model_hash: str = ""
) -> Callable[[], dict[str, Any]]:
    """A ``live_data`` provider reading a `diagd.runtime.session.DiagSession` (under its lock)."""

    def live() -> dict[str, Any]:
        with session.lock:
            v = session.last_verdict
            s = session.last_sample
            st = getattr(session.decoder, "stats", None)
            samples = session.stats.samples
            state = session.state
        accepted = int(getattr(st, "accepted", 0) or 0)
        rejected = getattr(st, "rejected", None)
        if rejected is None:
            rejected = sum((getattr(st, "rejected_by_reason", {}) or {}).values())
        d: dict[str, Any] = {
            "frames_accepted": accepted,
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
            for name in ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps"):
                d[name] = getattr(s, name)
        return d

    return live


# -- the tester side (udsoncan), for tests, the bench and scripts ---------------------------------
def client_config(
    secret: bytes | None = None, *, key_len: int = SecurityConfig().key_len, **overrides: Any
) -> dict[str, Any]:
    """A udsoncan client configuration that decodes every diagd DID, the snapshot and the
    extended data, and unlocks SecurityAccess with ``secret`` (keys of ``key_len`` bytes)."""
    cfg: dict[str, Any] = dict(udsoncan.configs.default_client_config)
    cfg["data_identifiers"] = {d.did: d.codec for d in DIDS}
    cfg["extended_data_size"] = EXTENDED_DATA_SIZE
    cfg["security_algo"] = udsoncan_security_algo
    cfg["security_algo_params"] = {"secret": secret or b"", "key_len": key_len}
    cfg.update(overrides)
    return cfg


class FunctionalConnection(BaseConnection):
    """udsoncan connection for functional requests the way a scan tool sends them.

    The request goes out as one ISO-TP single frame on the functional ID (0x7DF); the answer
    comes from the ECU's physical response ID through ``physical_stack``, whose flow control
    frames go to the ECU's physical request ID, as ISO 15765-4 requires.
    """

    def __init__(
        self,
        bus: can.BusABC,
        physical_stack: isotp.TransportLayer,
        *,
        functional_id: int = 0x7DF,
        padding: int | None = 0xAA,
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        self.bus = bus
        self.stack = physical_stack
        self.functional_id = functional_id
        self.padding = padding
        self.opened = False

    def open(self) -> FunctionalConnection:
        if not self.stack.started:
            self.stack.start()
        self.opened = True
        return self

    def close(self) -> None:
        self.opened = False

    def is_open(self) -> bool:
        return self.opened

    def __exit__(self, *exc: object) -> None:
        self.close()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        if not 1 <= len(payload) <= 7:
            raise ValueError("functional requests are ISO-TP single frames: 1..7 bytes")
        data = bytes([len(payload)]) + bytes(payload)
        if self.padding is not None:
            data = data.ljust(8, bytes([self.padding]))
        self.bus.send(
            can.Message(arbitration_id=self.functional_id, data=data, is_extended_id=False)
        )

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        frame = self.stack.recv(block=True, timeout=timeout)
        if frame is None:
            raise udsoncan.exceptions.TimeoutException(
                f"no response on the physical response ID within {timeout} s"
            )
        return bytes(frame)

    def empty_rxqueue(self) -> None:
        self.stack.clear_rx_queue()

    def empty_txqueue(self) -> None:
        pass


class UdsTester:
    """A udsoncan tester on a bus and notifier: ``.client`` (physical) and ``.functional``
    (functional requests, answers on the physical response ID). Context manager."""

    def __init__(
        self,
        bus: can.BusABC,
        notifier: can.Notifier,
        *,
        config: UdsConfig | None = None,
        secret: bytes | None = None,
        request_timeout: float = 2.0,
        **client_overrides: Any,
    ) -> None:
        cfg = config or UdsConfig()
        self.stack = _IdFilteredStack(
            bus,
            notifier,
            cfg.physical_txid,
            address=isotp.Address(
                isotp.AddressingMode.Normal_11bits, txid=cfg.physical_rxid, rxid=cfg.physical_txid
            ),
            params=isotp_params(cfg),
        )
        ccfg = client_config(
            secret,
            key_len=cfg.security.key_len,
            request_timeout=request_timeout,
            **client_overrides,
        )
        self.connection = PythonIsoTpConnection(self.stack)
        self.client = udsoncan.client.Client(self.connection, config=ccfg)
        self.functional_connection = FunctionalConnection(
            bus, self.stack, functional_id=cfg.functional_rxid, padding=cfg.tx_padding
        )
        self.functional = udsoncan.client.Client(self.functional_connection, config=dict(ccfg))

    def open(self) -> UdsTester:
        self.client.open()  # starts the shared ISO-TP stack
        self.functional_connection.opened = True
        return self

    def close(self) -> None:
        self.functional_connection.close()
        self.client.close()

    def __enter__(self) -> UdsTester:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def obd(self, payload: bytes, *, timeout: float = 1.0) -> bytes | None:
        """Send one OBD-II request functionally (udsoncan has no OBD services); the answer or
        None if no ECU answered within ``timeout``."""
        conn = self.functional_connection
        conn.empty_rxqueue()
        conn.send(payload)
        while True:
            frame = conn.wait_frame(timeout=timeout)
            if frame is None or not (
                len(frame) == 3
                and frame[0] == NEGATIVE_RESPONSE
                and frame[2] == NRC_RESPONSE_PENDING
            ):
                return frame


def default_settings_keys() -> tuple[str, ...]:
    """Setting keys the WriteDataByIdentifier DIDs persist (the daemon applies them)."""
    return tuple(SETTING_DIDS)


def _codec_text(c: DidCodec) -> str:
    if isinstance(c, ScaledCodec):
        kind = {"B": "uint8", "H": "uint16", "h": "sint16", "I": "uint32", "Q": "uint64"}[c.fmt[-1]]
        res = "" if c.integer else f" x {c.scale:g}"
        return f"{kind}{res}" + (f" {c.unit}" if c.unit else "")
    if isinstance(c, VectorCodec):
        return f"{len(c.codecs)} x " + _codec_text(c.codecs[0])
    if isinstance(c, TextCodec):
        return f"ASCII[{c.length}]"
    if isinstance(c, HexCodec):
        return f"bytes[{c.length}]"
    if isinstance(c, EnumCodec):
        return "uint8 enum"
    return type(c).__name__


def did_table_markdown() -> str:
    """The DID table as Markdown (the generated part of docs/uds.md)."""
    lines = [
        "| DID | name | bytes | encoding | access | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for d in DIDS:
        access = "read" if not d.writable else f"read, write `{d.source}` ({d.lo:g}..{d.hi:g})"
        lines.append(
            f"| `0x{d.did:04X}` | {d.name} | {len(d.codec)} | {_codec_text(d.codec)} | "
            f"{access} | {d.doc} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m diagd.uds.server: print the generated DID table
    print(did_table_markdown(), end="")


__all__ = [
    "DIDS",
    "DID_BY_NUMBER",
    "EXTENDED_DATA_RECORDS",
    "GROUP_ALL",
    "SNAPSHOT_DIDS",
    "FunctionalConnection",
    "Nrc",
    "Reply",
    "UdsTester",
    "UdsConfig",
    "UdsHandler",
    "UdsServer",
    "client_config",
    "session_live_data",
]
