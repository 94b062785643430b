"""The diagnostic server's data services: ReadDataByIdentifier (0x22), WriteDataByIdentifier
(0x2E, the calibration settings) and OBD-II mode 01 (current data), answered from the live-data
provider, the settings store and the DID table.

`DataServices` is a part of `diagd.uds.handler.UdsHandler` (a base class): each method takes the
request payload and returns the positive response or raises `Nrc`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from typing import Any

from diagd.diagnosis.calibration import SettingError, check
from diagd.dtc.status import Status
from diagd.uds.access import SERVICE_BY_SID
from diagd.uds.codecs import DID_BY_NUMBER, DidDef
from diagd.uds.config import HandlerStats, UdsConfig
from diagd.uds.constants import (
    NRC_CONDITIONS_NOT_CORRECT,
    NRC_GENERAL_PROGRAMMING_FAILURE,
    NRC_INCORRECT_MESSAGE_LENGTH,
    NRC_REQUEST_OUT_OF_RANGE,
    NRC_SECURITY_ACCESS_DENIED,
    NRC_SUBFUNCTION_NOT_SUPPORTED,
    SID_WRITE_DATA_BY_IDENTIFIER,
    Nrc,
)
from diagd.uds.ports import DtcMemory, SettingsStore
from diagd.uds.security import SecurityAccess

# OBD-II mode 0x01 PIDs we answer (besides 0x00, the support bitmap).
OBD_PIDS = (0x01, 0x0B, 0x0C, 0x0F)


class DataServices:
    """0x22, 0x2E and OBD-II 01 over ``self.live_data``, ``self.settings`` and ``self.dtc``
    (PID 0x01); writes need the extended ``self.session`` and an unlocked ``self.security``."""

    dtc: DtcMemory
    live_data: Callable[[], Mapping[str, Any]] | None
    settings: SettingsStore
    on_setting: Callable[[str, float], None] | None
    config: UdsConfig
    session: int
    security: SecurityAccess
    stats: HandlerStats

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
            if d.source in ("dtc_setting_on", "diag_tx_on"):  # the handler's switches
                return int(bool(getattr(self, d.source)))
            return getattr(self.config, d.source)
        if d.kind == "setting":
            try:
                value = self.settings.get_setting(d.source, None)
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
        # Sessions: diagd.uds.access (checked by the handler, NRC 0x7F).
        if len(p) < 4:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        did = (p[1] << 8) | p[2]
        d = DID_BY_NUMBER.get(did)
        if d is None or not d.writable:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        data = p[3:]
        if len(data) != len(d.codec):
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if SERVICE_BY_SID[SID_WRITE_DATA_BY_IDENTIFIER].unlock and not self.security.is_unlocked():
            raise Nrc(NRC_SECURITY_ACCESS_DENIED)
        if self.config.refuse_writes_while_detected and self._live().get("detected"):
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT)
        raw = d.codec.decode(data)
        if raw is None:  # "not available"
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)
        # To the codec's resolution without binary noise (950 x 0.001 is 0.9500000000000001),
        # then the calibration range: a value accepted here is one the diagnoser applies.
        try:
            value = check(d.source, round(float(raw), 6))
        except SettingError:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE) from None
        try:
            self.settings.set_setting(d.source, value)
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

    # -- OBD-II mode 01 (SAE J1979) -----------------------------------------------------------
    def _obd_pid(self, pid: int, live: Callable[[], dict[str, Any]]) -> bytes | None:
        if pid == 0x00:
            bits = 0
            for q in OBD_PIDS:
                bits |= 1 << (32 - q)
            return struct.pack(">I", bits)
        if pid == 0x01:
            recs = self.dtc.records()
            n = sum(1 for r in recs if r.status & Status.CONFIRMED_DTC and r.code.startswith("P"))
            mil = any(r.status & Status.WARNING_INDICATOR_REQUESTED for r in recs)
            return bytes([(0x80 if mil else 0) | min(n, 0x7F), 0, 0, 0])
        key, conv = {
            0x0B: ("map_kpa", lambda x: (">B", round(x))),
            0x0C: ("speed_rpm", lambda x: (">H", round(x * 4))),
            0x0F: ("mat_degc", lambda x: (">B", round(x + 40))),
        }.get(pid, (None, None))
        if key is None or conv is None:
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
