"""The ISO 14229-1 DTC status byte (statusOfDTC): its eight bits as one `enum.IntFlag`.

`Status` is the only table of the bits: their values, their ISO names (`Status.iso_name`,
``testFailed`` ...) and the usual abbreviations (`Status.abbrev`, ``TF`` ...) derive from it.
Stored rows, UDS responses and CAN frames carry the byte as a plain int; ``int(flag)`` where one
is needed, ``status & Status.CONFIRMED_DTC`` to test a bit of such an int.
"""

from __future__ import annotations

from enum import IntFlag


class Status(IntFlag):
    """ISO 14229-1 DTC status bits, bit 0 first (the member name is the ISO name in capitals)."""

    TEST_FAILED = 0x01
    TEST_FAILED_THIS_OPERATION_CYCLE = 0x02
    PENDING_DTC = 0x04
    CONFIRMED_DTC = 0x08
    TEST_NOT_COMPLETED_SINCE_LAST_CLEAR = 0x10
    TEST_FAILED_SINCE_LAST_CLEAR = 0x20
    TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE = 0x40
    WARNING_INDICATOR_REQUESTED = 0x80

    @property
    def iso_name(self) -> str:
        """ISO 14229-1 name of one bit: ``PENDING_DTC`` -> ``pendingDTC``."""
        first, *rest = _words(self)
        return first.lower() + "".join(w if w == "DTC" else w.capitalize() for w in rest)

    @property
    def abbrev(self) -> str:
        """Usual abbreviation of one bit, its words' initials: ``PENDING_DTC`` -> ``PDTC``,
        ``TEST_FAILED_THIS_OPERATION_CYCLE`` -> ``TFTOC``."""
        return "".join(w if w == "DTC" else w[0] for w in _words(self))


def _words(bit: Status) -> list[str]:
    if bit.name is None or bit not in _BITS:
        raise ValueError(f"{bit!r} is not a single status bit")
    return bit.name.split("_")


_BITS: tuple[Status, ...] = tuple(Status)  # the eight bits, bit 0 first

# A never-tested or cleared DTC: 0x50.
STATUS_AFTER_CLEAR = (
    Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
)
# DTCStatusAvailabilityMask: all eight bits are supported (0xFF).
STATUS_AVAILABILITY_MASK = Status(sum(_BITS))


def status_bits(status: int) -> tuple[Status, ...]:
    """The bits set in a status byte, bit 0 first."""
    return tuple(b for b in _BITS if status & b)


def status_names(status: int) -> tuple[str, ...]:
    """ISO 14229-1 names of the bits set in ``status``: 0x09 -> (testFailed, confirmedDTC)."""
    return tuple(b.iso_name for b in status_bits(status))


# What the commands' summaries list: a DTC that is, or was since the last clear, a fault.
STATUS_REPORTED = Status.PENDING_DTC | Status.CONFIRMED_DTC | Status.TEST_FAILED_SINCE_LAST_CLEAR
