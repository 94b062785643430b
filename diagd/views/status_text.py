"""ISO 14229-1 status bytes as text for people: bit abbreviations and a legend."""

from __future__ import annotations

# ISO 14229-1 status bit abbreviations, bit 0 first.
STATUS_ABBREV = ("TF", "TFTOC", "PDTC", "CDTC", "TNCSLC", "TFSLC", "TNCTOC", "WIR")


def status_short(status: int) -> str:
    """``0x2E`` -> ``TFTOC PDTC CDTC TFSLC``."""
    return " ".join(a for i, a in enumerate(STATUS_ABBREV) if status >> i & 1) or "-"


STATUS_LEGEND = (
    "TF testFailed, TFTOC ..ThisOperationCycle, PDTC pending, CDTC confirmed, "
    "TNCSLC testNotCompletedSinceLastClear, TFSLC testFailedSinceLastClear, "
    "TNCTOC ..NotCompletedThisOperationCycle, WIR warningIndicatorRequested"
)
