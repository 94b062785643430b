"""The ISO 14229-1 status byte as `Status`: bit values, ISO names, abbreviations, helpers."""

from __future__ import annotations

import json

import pytest

from diagd.dtc.status import (
    STATUS_AFTER_CLEAR,
    STATUS_AVAILABILITY_MASK,
    Status,
    status_bits,
    status_names,
)
from diagd.views.status_text import status_short

# ISO 14229-1 statusOfDTC, bit 0 first: (value, name, usual abbreviation).
ISO_BITS = (
    (0x01, "testFailed", "TF"),
    (0x02, "testFailedThisOperationCycle", "TFTOC"),
    (0x04, "pendingDTC", "PDTC"),
    (0x08, "confirmedDTC", "CDTC"),
    (0x10, "testNotCompletedSinceLastClear", "TNCSLC"),
    (0x20, "testFailedSinceLastClear", "TFSLC"),
    (0x40, "testNotCompletedThisOperationCycle", "TNCTOC"),
    (0x80, "warningIndicatorRequested", "WIR"),
)


def test_the_eight_iso_bits_in_order():
    assert [(int(b), b.iso_name, b.abbrev) for b in Status] == list(ISO_BITS)
    assert Status.TEST_FAILED == 0x01 and Status.PENDING_DTC == 0x04
    assert Status.CONFIRMED_DTC == 0x08 and Status.WARNING_INDICATOR_REQUESTED == 0x80
    assert Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR == 0x10
    assert Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE == 0x40


def test_derived_masks_keep_their_values():
    assert STATUS_AFTER_CLEAR == 0x50
    assert STATUS_AVAILABILITY_MASK == 0xFF
    assert Status.PENDING_DTC | Status.CONFIRMED_DTC == 0x0C
    # A plain-int status byte combines with the flags and stays the same number.
    assert 0x2F & Status.TEST_FAILED and not 0x2E & Status.TEST_FAILED
    assert int(0x2F & ~Status.TEST_FAILED) == 0x2E
    assert json.dumps({"s": Status.CONFIRMED_DTC | Status.TEST_FAILED}) == '{"s": 9}'


def test_status_names_and_bits_of_a_byte():
    assert status_names(0x00) == ()
    assert status_names(0x09) == ("testFailed", "confirmedDTC")
    assert status_names(0xFF) == tuple(n for _, n, _ in ISO_BITS)
    assert status_bits(0x2C) == (
        Status.PENDING_DTC,
        Status.CONFIRMED_DTC,
        Status.TEST_FAILED_SINCE_LAST_CLEAR,
    )
    assert status_short(0x2E) == "TFTOC PDTC CDTC TFSLC"
    assert status_short(0) == "-"


def test_names_are_for_single_bits_only():
    with pytest.raises(ValueError, match="single status bit"):
        _ = (Status.TEST_FAILED | Status.PENDING_DTC).iso_name
    with pytest.raises(ValueError, match="single status bit"):
        _ = Status(0).abbrev
