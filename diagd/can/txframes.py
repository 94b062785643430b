"""Frames diagd itself sends: DIAG_DTC, DIAG_Residuals and DIAG_Status, encoded with cantools.

Values are clipped to the DBC signal ranges first, so an extreme residual or counter never makes
the encoder raise; counters documented as modulo 2^20 wrap.
"""

from __future__ import annotations

from collections.abc import Mapping

import can

from diagd.can.dbc import load_database
from diagd.schema import FAULTS

FAULT_CLASS = {
    "none": 0,
    **{k: i + 1 for i, k in enumerate(FAULTS)},
    "communication": 6,
    "invalid_frames": 7,
}
DAEMON_STATES = {"starting": 0, "running": 1, "no_communication": 2, "stopping": 3}


# diagd's own messages (engine.dbc declares them) and the ``[tx]`` key that moves each
TX_MESSAGES: dict[str, str] = {
    "dtc_id": "DIAG_DTC",
    "residuals_id": "DIAG_Residuals",
    "status_id": "DIAG_Status",
}


def tx_ids(db=None, moved: Mapping[str, int] | None = None) -> dict[str, int]:
    """``[tx]`` key -> frame ID: ``moved`` (the signal map's / command line's) over the DBC's."""
    own = own_messages(db)
    return {k: int((moved or {}).get(k, own[k].frame_id)) for k in TX_MESSAGES}


def own_messages(db) -> dict:
    """The DIAG_* messages: from ``db`` where it declares them, else from diagd's engine.dbc
    (a vehicle's DBC does not know diagd's frames)."""
    names = {m.name for m in db.messages} if db is not None else set()
    if not set(TX_MESSAGES.values()) <= names:
        db = load_database()
    return {k: db.get_message_by_name(n) for k, n in TX_MESSAGES.items()}


class TxEncoder:
    """Encodes diagd's frames; ``ids`` moves them (``[tx]`` of the signal map)."""

    def __init__(self, db=None, ids: Mapping[str, int] | None = None) -> None:
        own = own_messages(db)
        moved = tx_ids(db, ids)
        self._ids = moved
        self._msgs = {moved[k]: own[k] for k in TX_MESSAGES}
        self._ranges = {
            fid: {s.name: (s.minimum, s.maximum) for s in m.signals}
            for fid, m in self._msgs.items()
        }

    def _encode(self, fid: int, values: dict[str, float], timestamp: float) -> can.Message:
        rng = self._ranges[fid]
        clipped = {}
        for name, v in values.items():
            lo, hi = rng[name]
            v = float(v)
            if v != v:  # NaN: send the range's low end rather than garbage
                v = lo if lo is not None else 0.0
            if lo is not None and v < lo:
                v = lo
            if hi is not None and v > hi:
                v = hi
            clipped[name] = v
        msg = self._msgs[fid]
        data = msg.encode(clipped, strict=False)
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=timestamp)

    def dtc(
        self,
        dtc: int,
        status: int,
        fault_class: int | str,
        confidence: float,
        occurrence: int,
        fdc: int,
        timestamp: float = 0.0,
    ) -> can.Message:
        return self._encode(
            self._ids["dtc_id"],
            {
                "DTC": dtc,
                "DTCStatus": status,
                "FaultClass": fault_class
                if isinstance(fault_class, int)
                else FAULT_CLASS.get(fault_class, 0),
                "Confidence": 100.0 * confidence,
                "OccurrenceCounter": occurrence,
                "FaultDetectionCounter": fdc,
            },
            timestamp,
        )

    def residuals(
        self, residuals: tuple[float, float, float], combined: float, timestamp: float = 0.0
    ) -> can.Message:
        rs, rp, rt = residuals
        return self._encode(
            self._ids["residuals_id"],
            {"ResSpeed": rs, "ResPressure": rp, "ResTemperature": rt, "ResCombined": combined},
            timestamp,
        )

    def status(
        self,
        state: str,
        active_dtcs: int,
        accepted: int,
        rejected: int,
        samples: int,
        timestamp: float = 0.0,
    ) -> can.Message:
        return self._encode(
            self._ids["status_id"],
            {
                "DaemonState": DAEMON_STATES[state],
                "ActiveDTCs": min(active_dtcs, 15),
                "FramesAccepted": accepted % (1 << 20),
                "FramesRejected": min(rejected, 0xFFFF),
                "Samples": samples % (1 << 20),
            },
            timestamp,
        )
