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


SHOWN_CHANGES = ("pending", "confirmed", "healed", "aged", "cleared")


def dtc_change_line(rec: dict, t_s: float) -> str | None:
    """One line for a ``dtc_status`` event worth a person's attention (pending, confirmed,
    healed, aged, cleared), stamped ``t_s`` (s since the start); None for the others."""
    if rec.get("event") != "dtc_status":
        return None
    what = [w for w in rec.get("what", []) if w in SHOWN_CHANGES]
    if not what:
        return None
    return (
        f"  t={t_s:7.2f} s  {rec['code']}  {rec.get('kind', ''):<13} {'+'.join(what):<18}"
        f" status 0x{rec['new_status']:02X}"
    )
