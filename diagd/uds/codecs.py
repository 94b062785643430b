"""The diagnostic server's data: DID codecs, the DID table, snapshot and extended-data layouts.

The table is the single source the server encodes with, `diagd.uds.tester.client_config` hands
to udsoncan clients for decoding and `diagd.uds.docs` renders into docs/uds.md. The writable
(setting) DIDs take their ranges from ``diagd.diagnosis.calibration.RANGES``, the table the
running diagnoser applies settings with.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from udsoncan import DidCodec

from diagd.diagnosis.calibration import RANGES
from diagd.dtc.snapshot import SNAPSHOT_FIELDS
from diagd.schema import FAULTS, NO_FAULT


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

    def encode(self, value: Any) -> bytes:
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

    def encode(self, values: Any) -> bytes:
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

    def encode(self, value: Any) -> bytes:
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

    def encode(self, value: Any) -> bytes:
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

    def encode(self, value: Any) -> bytes:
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


def _setting(did: int, name: str, codec: DidCodec, key: str, doc: str) -> DidDef:
    """A writable DID for calibration setting ``key``: range from the calibration table,
    written into ``doc`` where it says ``{range}``."""
    lo, hi = RANGES[key]
    return DidDef(did, name, codec, key, "setting", doc.format(range=f"{lo:g}..{hi:g}"), lo, hi)


DIDS: tuple[DidDef, ...] = (
    DidDef(
        0xF186,
        "active_session",
        ScaledCodec("B"),
        "session",
        "server",
        "ISO 14229-1 ActiveDiagnosticSessionDataIdentifier: 0x01 default, 0x02 programming, "
        "0x03 extended",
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
        0xFD14,
        "dtc_setting",
        ScaledCodec("B"),
        "dtc_setting_on",
        "server",
        "1: DTC status updates on, 0: off by ControlDTCSetting (0x85 02)",
    ),
    DidDef(
        0xFD15,
        "diag_transmission",
        ScaledCodec("B"),
        "diag_tx_on",
        "server",
        "1: diagd sends its DIAG frames, 0: off by CommunicationControl (0x28 01)",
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
    _setting(
        0xFD80,
        "threshold_scale",
        ScaledCodec("H", 0.001),
        "detection.threshold_scale",
        "factor on the per-channel detection thresholds, {range}, 0.001",
    ),
    _setting(
        0xFD81,
        "combined_threshold",
        ScaledCodec("H", 1e-4),
        "detection.combined_threshold",
        "combined-residual detection threshold (paper 0.18), {range}, 1e-4",
    ),
    _setting(
        0xFD82,
        "filter_x",
        ScaledCodec("H", 1e-4),
        "detection.filter_x",
        "residual filter constant X of E_AF = X E_AF-1 + (1-X) E_BF (paper eq. 8), {range}",
    ),
    _setting(
        0xFD83,
        "isolation_threshold",
        ScaledCodec("H", 0.001),
        "isolation.threshold",
        "classifier output needed to isolate a fault (paper 0.5), {range}",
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


def default_settings_keys() -> tuple[str, ...]:
    """Setting keys the WriteDataByIdentifier DIDs persist (the daemon applies them)."""
    return tuple(SETTING_DIDS)
