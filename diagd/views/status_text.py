"""ISO 14229-1 status bytes as text for people: bit abbreviations and a legend."""

from __future__ import annotations

from diagd.dtc.status import status_bits


def status_short(status: int) -> str:
    """``0x2E`` -> ``TFTOC PDTC CDTC TFSLC`` (`Status.abbrev` of each bit set, bit 0 first)."""
    return " ".join(b.abbrev for b in status_bits(status)) or "-"


STATUS_LEGEND = (
    "TF testFailed, TFTOC ..ThisOperationCycle, PDTC pending, CDTC confirmed, "
    "TNCSLC testNotCompletedSinceLastClear, TFSLC testFailedSinceLastClear, "
    "TNCTOC ..NotCompletedThisOperationCycle, WIR warningIndicatorRequested"
)
