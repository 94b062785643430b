"""The DTC table: SAE J2012 numbers, DBC fault classes, table validation, and docs/dtcs.md
kept in step with the generated table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from diagd.can.dbc import load_database
from diagd.dtc.table import (
    DEFAULT_TABLE,
    DtcDef,
    FaultMonitor,
    decode_dtc,
    dtc_table_markdown,
    encode_dtc,
    validate_table,
)
from diagd.schema import FAULTS


def test_j2012_encoding_of_the_table():
    assert encode_dtc("P0106") == 0x010600
    assert encode_dtc("U0100") == 0xC10000
    assert encode_dtc("P2279") == 0x227900
    assert encode_dtc("P026C") == 0x026C00
    assert encode_dtc("C1234", 0x1F) == 0x52341F
    for d in DEFAULT_TABLE:
        assert decode_dtc(d.dtc) == (d.code, d.ftb)
    for bad in ("X0106", "P4106", "P01", "P01G6", 106):
        with pytest.raises(ValueError):
            encode_dtc(bad)
    with pytest.raises(ValueError):
        decode_dtc(1 << 24)


def test_fault_classes_match_dbc_value_table_and_cover_faults():
    choices = load_database().get_message_by_name("DIAG_DTC").get_signal_by_name("FaultClass")
    names = {int(k): str(v) for k, v in choices.choices.items()}
    for d in DEFAULT_TABLE:
        assert names[d.fault_class] == d.kind, d.code
    kinds = [d.monitor.kind for d in DEFAULT_TABLE if isinstance(d.monitor, FaultMonitor)]
    assert sorted(kinds) == sorted(FAULTS)
    assert {d.code for d in DEFAULT_TABLE} == {
        "P0336",
        "P0106",
        "P0111",
        "P2279",
        "P026C",
        "U0100",
        "U0401",
    }


def test_validate_table_rejects_bad_tables():
    with pytest.raises(ValueError, match="twice"):
        validate_table(DEFAULT_TABLE + (DEFAULT_TABLE[0],))
    with pytest.raises(ValueError, match="exactly once"):
        validate_table(DEFAULT_TABLE[1:])
    bogus = DtcDef("P0001", "nonsense", 9, "x", FaultMonitor("nonsense"))
    with pytest.raises(ValueError, match="not in FAULTS"):
        validate_table(DEFAULT_TABLE + (bogus,))


# -- documentation -----------------------------------------------------------------------------
def test_docs_table_matches_code():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "dtcs.md").read_text()
    m = re.search(r"<!-- BEGIN generated.*?-->\n(.*?)<!-- END generated -->", doc, re.S)
    assert m, "docs/dtcs.md lacks the generated-table markers"
    assert m.group(1) == dtc_table_markdown(), (
        "docs/dtcs.md is stale: paste the output of `python -m diagd.dtc.table` between the markers"
    )
