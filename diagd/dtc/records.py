"""One DTC's memory: the mutable `DtcEntry` the manager keeps, and its read-only views.

`DtcRecord` is what UDS 0x19 reports and `DtcChange` one status change (an events-file record
and a DIAG_DTC frame); `DtcEntry` converts to both and to and from a stored row (`StoredDtc`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

from diagd.dtc.status import STATUS_AFTER_CLEAR, Status, status_names
from diagd.dtc.table import DtcDef


class StoredDtc(NamedTuple):
    """One DTC's persistent state, as a row of the ``dtc`` table (`diagd.dtc.store` keeps it).

    Defined here, not beside the store, so that diagnosing without a store (replay) does not
    import sqlite3."""

    dtc: int  # 3-byte DTC number (SAE J2012 code << 8 | failure type byte)
    status: int  # ISO 14229-1 status byte 0..255
    fdc: int  # fault detection counter, -128..127
    occurrence: int  # times testFailed went 0 -> 1 since the last clear, 0..255
    aging: int  # fault-free completed operation cycles since confirmed, >= 0
    failed_cycles: int  # operation cycles with a qualified failure (toward confirmation)
    max_fdc_cycle: int  # max FDC this operation cycle, -128..127
    max_fdc_since_clear: int  # max FDC since the last clear, -128..127
    confidence: float  # classifier confidence at the last failing sample, 0..1
    snapshot: Mapping[str, Any] | None = None  # freeze frame, None before one


class DtcChange(NamedTuple):
    """A status change of one DTC (what the daemon turns into an event and a DIAG_DTC frame).

    ``what`` lists, in order: failed (testFailed 0->1), pending, confirmed, healed
    (testFailed 1->0), tested (first qualified pass this cycle), warning_on, warning_off,
    pending_cleared, aged (confirmed cleared by aging), cycle (operation-cycle bits), cleared
    (ClearDiagnosticInformation).
    """

    code: str
    dtc: int
    kind: str
    fault_class: int
    old_status: int
    new_status: int
    time_s: float | None
    what: tuple[str, ...]
    fdc: int
    occurrence: int
    confidence: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the events file."""
        return {
            "event": "dtc",
            "code": self.code,
            "dtc": f"{self.dtc:06X}",
            "kind": self.kind,
            "fault_class": self.fault_class,
            "old_status": self.old_status,
            "new_status": self.new_status,
            "status_bits": list(status_names(self.new_status)),
            "time_s": self.time_s,
            "what": list(self.what),
            "fdc": self.fdc,
            "occurrence": self.occurrence,
            "confidence": self.confidence,
        }


class DtcRecord(NamedTuple):
    """A read-only view of one DTC's memory (what UDS 0x19 reports)."""

    code: str
    dtc: int
    kind: str
    fault_class: int
    description: str
    status: int
    fdc: int  # fault detection counter now
    occurrence: int  # testFailed 0->1 transitions since the last clear (saturates at 255)
    aging: int  # fault-free completed cycles counted toward aging
    failed_cycles: int  # cycles with a FAILED, toward confirmation
    max_fdc_cycle: int  # max FDC this operation cycle
    max_fdc_since_clear: int
    confidence: float  # confidence of the last failing sample
    snapshot: dict[str, Any] | None  # freeze frame at the first detection (SNAPSHOT_FIELDS)

    @property
    def test_failed(self) -> bool:
        return bool(self.status & Status.TEST_FAILED)

    @property
    def pending(self) -> bool:
        return bool(self.status & Status.PENDING_DTC)

    @property
    def confirmed(self) -> bool:
        return bool(self.status & Status.CONFIRMED_DTC)


class DtcEntry:
    """Mutable memory of one DTC (used inside the manager's lock only)."""

    __slots__ = (
        "defn",
        "status",
        "fdc",
        "occurrence",
        "aging",
        "failed_cycles",
        "max_fdc_cycle",
        "max_fdc_since_clear",
        "confidence",
        "snapshot",
    )

    def __init__(self, defn: DtcDef) -> None:
        self.defn = defn
        self.reset()

    def reset(self) -> None:
        self.status = int(STATUS_AFTER_CLEAR)
        self.fdc = 0
        self.occurrence = 0
        self.aging = 0
        self.failed_cycles = 0
        self.max_fdc_cycle = 0
        self.max_fdc_since_clear = 0
        self.confidence = 0.0
        self.snapshot: dict[str, Any] | None = None

    def is_fresh(self) -> bool:
        return (
            self.status == STATUS_AFTER_CLEAR
            and self.fdc == 0
            and self.occurrence == 0
            and self.aging == 0
            and self.failed_cycles == 0
            and self.max_fdc_since_clear == 0
            and self.snapshot is None
        )

    def load(self, s: StoredDtc) -> None:
        self.status, self.fdc, self.occurrence = s.status, s.fdc, s.occurrence
        self.aging, self.failed_cycles = s.aging, s.failed_cycles
        self.max_fdc_cycle, self.max_fdc_since_clear = s.max_fdc_cycle, s.max_fdc_since_clear
        self.confidence = s.confidence
        self.snapshot = dict(s.snapshot) if s.snapshot is not None else None

    def stored(self) -> StoredDtc:
        return StoredDtc(
            dtc=self.defn.dtc,
            status=self.status,
            fdc=self.fdc,
            occurrence=self.occurrence,
            aging=self.aging,
            failed_cycles=self.failed_cycles,
            max_fdc_cycle=self.max_fdc_cycle,
            max_fdc_since_clear=self.max_fdc_since_clear,
            confidence=self.confidence,
            snapshot=self.snapshot,
        )

    def record(self) -> DtcRecord:
        d = self.defn
        return DtcRecord(
            code=d.code,
            dtc=d.dtc,
            kind=d.kind,
            fault_class=d.fault_class,
            description=d.description,
            status=self.status,
            fdc=self.fdc,
            occurrence=self.occurrence,
            aging=self.aging,
            failed_cycles=self.failed_cycles,
            max_fdc_cycle=self.max_fdc_cycle,
            max_fdc_since_clear=self.max_fdc_since_clear,
            confidence=self.confidence,
            snapshot=dict(self.snapshot) if self.snapshot is not None else None,
        )

    def change(self, old: int, time_s: float | None, what: list[str]) -> DtcChange:
        d = self.defn
        return DtcChange(
            code=d.code,
            dtc=d.dtc,
            kind=d.kind,
            fault_class=d.fault_class,
            old_status=old,
            new_status=self.status,
            time_s=time_s,
            what=tuple(what),
            fdc=self.fdc,
            occurrence=self.occurrence,
            confidence=self.confidence,
        )
