"""The diagnostic server's DTC services: ClearDiagnosticInformation (0x14), ReadDTCInformation
(0x19: sub-functions 0x01, 0x02, 0x03, 0x04, 0x06, 0x0A, 0x14) and the OBD-II DTC modes 03
(stored), 07 (pending) and 04 (clear), answered from the `DtcMemory`.

`DtcServices` is a part of `diagd.uds.handler.UdsHandler` (a base class): each method takes the
request payload and returns the positive response or raises `Nrc`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import ClassVar

from diagd.dtc.snapshot import SNAPSHOT_FIELDS
from diagd.dtc.status import Status
from diagd.dtc.table import GROUP_EMISSIONS
from diagd.uds.codecs import DID_BY_NUMBER, EXTENDED_DATA_RECORDS, SNAPSHOT_DIDS, SNAPSHOT_RECORD
from diagd.uds.config import HandlerStats
from diagd.uds.constants import (
    NRC_CONDITIONS_NOT_CORRECT,
    NRC_GENERAL_PROGRAMMING_FAILURE,
    NRC_INCORRECT_MESSAGE_LENGTH,
    NRC_REQUEST_OUT_OF_RANGE,
    NRC_SUBFUNCTION_NOT_SUPPORTED,
    POSITIVE_OFFSET,
    Nrc,
)
from diagd.uds.ports import DtcMemory, DtcRecordView


class DtcServices:
    """0x14, 0x19 and OBD-II 03/04/07 over ``self.dtc``; failures are noted in ``self.stats``."""

    dtc: DtcMemory
    stats: HandlerStats

    # -- ClearDiagnosticInformation ----------------------------------------------------------
    def _do_clear(self, group: int) -> None:
        before = self.dtc.persist_errors
        try:
            self.dtc.clear(group)
        except ValueError:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE) from None
        except Exception as exc:
            self.stats.last_error = f"clear {group:06X}: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_GENERAL_PROGRAMMING_FAILURE) from None
        if self.dtc.persist_errors > before:  # cleared in RAM, not in NVM
            self.stats.last_error = str(self.dtc.last_persist_error)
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
        entry = self.DTC_SUBFUNCTIONS.get(sub)
        if entry is None:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        n_params, fn = entry
        if len(p) != 2 + n_params:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        try:
            return fn(self, p[2:])
        except Nrc:
            raise
        except Exception as exc:  # DTC memory unreadable right now
            self.stats.last_error = f"0x19 {sub:02X}: {type(exc).__name__}: {exc}"
            raise Nrc(NRC_CONDITIONS_NOT_CORRECT) from None

    @property
    def _avail(self) -> int:
        return int(self.dtc.status_availability_mask) & 0xFF

    def _record(self, dtc_bytes: bytes) -> DtcRecordView:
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
            v = int(getattr(rec, attr) or 0)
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
        return self._obd_dtc_list(p, Status.CONFIRMED_DTC)

    def _obd_pending(self, p: bytes) -> bytes:
        return self._obd_dtc_list(p, Status.PENDING_DTC)

    def _obd_clear(self, p: bytes) -> bytes:
        if len(p) != 1:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        self._do_clear(GROUP_EMISSIONS)
        return b"\x44"

    # ReadDTCInformation sub-function -> (parameter bytes after it, service).
    DTC_SUBFUNCTIONS: ClassVar[dict[int, tuple[int, Callable[[DtcServices, bytes], bytes]]]] = {
        0x01: (1, _dtc_count_by_mask),
        0x02: (1, _dtc_by_mask),
        0x03: (0, _dtc_snapshot_identification),
        0x04: (4, _dtc_snapshot),
        0x06: (4, _dtc_extended_data),
        0x0A: (0, _dtc_supported),
        0x14: (0, _dtc_fault_detection_counters),
    }
