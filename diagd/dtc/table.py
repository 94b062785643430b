"""The DTC table: SAE J2012 codes and 3-byte numbers, monitors, DTC groups, docs generator.

`DEFAULT_TABLE` lists diagd's DTCs (`DtcDef`: code, DBC fault class, monitor, debounce,
confirmation and aging cycles); `validate_table` checks a table before `DtcManager` uses it.
`dtc_table_markdown` renders it for docs/dtcs.md: ``python -m diagd.dtc.table`` prints it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from diagd.dtc.debounce import DIRECT, Debounce
from diagd.schema import FAULTS, SAMPLE_TIME_S

# ISO 14229-1 Annex D groupOfDTC values we accept in ClearDiagnosticInformation (besides an exact
# DTC number): all groups, and the emissions-related group (= our P codes).
GROUP_ALL = 0xFFFFFF
GROUP_EMISSIONS = 0xFFFF33

_LETTERS = "PCBU"


def encode_dtc(code: str, ftb: int = 0) -> int:
    """SAE J2012 code and failure type byte -> 3-byte DTC number: ``encode_dtc("P0106") ==
    0x010600``, ``encode_dtc("U0100") == 0xC10000``."""
    if (
        not isinstance(code, str)
        or len(code) != 5
        or code[0].upper() not in _LETTERS
        or code[1] not in "0123"
    ):
        raise ValueError(f"DTC code {code!r}: want a letter P/C/B/U, a digit 0-3, three hex digits")
    try:
        low = int(code[2:], 16)
    except ValueError:
        raise ValueError(f"DTC code {code!r}: last three characters are not hex") from None
    if not 0 <= ftb <= 0xFF:
        raise ValueError(f"failure type byte {ftb!r} outside 0..255")
    high = (_LETTERS.index(code[0].upper()) << 14) | (int(code[1]) << 12) | low
    return (high << 8) | ftb


def decode_dtc(dtc: int) -> tuple[str, int]:
    """3-byte DTC number -> (SAE J2012 code, failure type byte): 0x010600 -> ("P0106", 0)."""
    if not isinstance(dtc, int) or not 0 <= dtc <= 0xFFFFFF:
        raise ValueError(f"DTC number {dtc!r} outside 0..0xFFFFFF")
    high = dtc >> 8
    return f"{_LETTERS[high >> 14]}{(high >> 12) & 3}{high & 0xFFF:03X}", dtc & 0xFF


class FaultMonitor(NamedTuple):
    """A fault DTC tested by each trusted verdict: PREFAILED iff detected and isolated to kind."""

    kind: str  # a diagd.schema.FAULTS member


class TimeoutMonitor(NamedTuple):
    """FAILED when no complete sample arrives for more than ``timeout_s``; PASSED on the next."""

    timeout_s: float = 0.5


class FrameRateMonitor(NamedTuple):
    """Invalid-frame ratio over a sliding window: FAILED above ``fail_ratio``, PASSED at or
    below ``pass_ratio`` (hysteresis between), no result with fewer than ``min_frames``."""

    window_s: float = 1.0
    fail_ratio: float = 0.05
    pass_ratio: float = 0.01
    min_frames: int = 50  # half a second of traffic at 2 frames per 20 ms sample


class DtcDef(NamedTuple):
    """One row of the DTC table."""

    code: str  # SAE J2012, e.g. "P0106"
    kind: str  # DBC DIAG_DTC.FaultClass value name: a FAULTS member, communication, ...
    fault_class: int  # DBC DIAG_DTC.FaultClass value
    description: str  # SAE J2012 meaning
    monitor: FaultMonitor | TimeoutMonitor | FrameRateMonitor
    debounce: Debounce = Debounce()
    confirm_cycles: int = 1  # operation cycles with a FAILED before confirmedDTC
    aging_cycles: int = 40  # fault-free completed cycles before a confirmed DTC is forgotten
    ftb: int = 0  # SAE J2012 failure type byte

    @property
    def dtc(self) -> int:
        return encode_dtc(self.code, self.ftb)


DEFAULT_TABLE: tuple[DtcDef, ...] = (
    DtcDef(
        "P0336",
        "speed_sensor",
        1,
        "Crankshaft Position Sensor A Circuit Range/Performance",
        FaultMonitor("speed_sensor"),
    ),
    DtcDef(
        "P0106",
        "map_sensor",
        2,
        "Manifold Absolute Pressure/Barometric Pressure Circuit Range/Performance",
        FaultMonitor("map_sensor"),
    ),
    DtcDef(
        "P0111",
        "mat_sensor",
        3,
        "Intake Air Temperature Sensor 1 Circuit Range/Performance",
        FaultMonitor("mat_sensor"),
    ),
    DtcDef(
        "P026C",
        "injector",
        4,
        "Fuel Injection Quantity Lower Than Expected",
        FaultMonitor("injector"),
    ),
    DtcDef(
        "P2279",
        "air_leak",
        5,
        "Intake Air System Leak",
        FaultMonitor("air_leak"),
    ),
    DtcDef(
        "U0100",
        "communication",
        6,
        "Lost Communication With ECM/PCM 'A'",
        TimeoutMonitor(timeout_s=0.5),
        debounce=DIRECT,
    ),
    DtcDef(
        "U0401",
        "invalid_frames",
        7,
        "Invalid Data Received From ECM/PCM 'A'",
        FrameRateMonitor(),
        debounce=DIRECT,
    ),
)


def validate_table(table: Sequence[DtcDef]) -> None:
    """Raise ValueError unless codes, DTC numbers and classes are unique, every fault kind has
    exactly one DTC, and at most one timeout and one frame-rate monitor exist."""
    seen: set[int] = set()
    classes: set[int] = set()
    kinds: list[str] = []
    others: list[type] = []
    for d in table:
        if d.dtc in seen:
            raise ValueError(f"DTC table: {d.code} listed twice")
        if d.fault_class in classes:
            raise ValueError(f"DTC table: fault class {d.fault_class} used twice ({d.code})")
        if d.confirm_cycles < 1 or d.aging_cycles < 1:
            raise ValueError(f"DTC table: {d.code}: confirm_cycles and aging_cycles must be >= 1")
        seen.add(d.dtc)
        classes.add(d.fault_class)
        if isinstance(d.monitor, FaultMonitor):
            if d.monitor.kind not in FAULTS:
                raise ValueError(f"DTC table: {d.code}: {d.monitor.kind!r} is not in FAULTS")
            kinds.append(d.monitor.kind)
        else:
            others.append(type(d.monitor))
    if sorted(kinds) != sorted(FAULTS):
        raise ValueError(f"DTC table: fault kinds {kinds} must be each of {FAULTS} exactly once")
    if len(others) != len(set(others)):
        raise ValueError("DTC table: at most one TimeoutMonitor and one FrameRateMonitor")


# -- documentation -----------------------------------------------------------------------------
def _sets_text(d: DtcDef) -> str:
    m, deb = d.monitor, d.debounce
    if isinstance(m, FaultMonitor):
        n = deb.samples_to_fail(0)
        conf = (
            f"confirmed at FDC +{deb.failed_threshold} ({n} consecutive samples, "
            f"{n * SAMPLE_TIME_S:.2f} s)"
        )
        if d.confirm_cycles > 1:
            conf += f" in {d.confirm_cycles} operation cycles"
        return (
            f"a detection isolated to `{m.kind}` (PREFAILED +{deb.inc_step}): pending at the "
            f"first sample, {conf}"
        )
    if isinstance(m, TimeoutMonitor):
        return f"no complete sensor sample for more than {m.timeout_s:g} s: pending and confirmed"
    return (
        f"more than {m.fail_ratio:.0%} of frames rejected over {m.window_s:g} s "
        f"(at least {m.min_frames} frames): pending and confirmed"
    )


def _heals_text(d: DtcDef) -> str:
    m, deb = d.monitor, d.debounce
    if isinstance(m, FaultMonitor):
        n = deb.samples_to_pass(deb.failed_threshold)
        heal = (
            f"every other trusted sample is PREPASSED -{deb.dec_step}; at FDC "
            f"{deb.passed_threshold} ({n} samples from +{deb.failed_threshold}, "
            f"{n * SAMPLE_TIME_S:.2f} s) testFailed clears"
        )
    elif isinstance(m, TimeoutMonitor):
        heal = "the next complete sample clears testFailed"
    else:
        heal = f"at most {m.pass_ratio:.0%} rejected over {m.window_s:g} s clears testFailed"
    return f"{heal}; confirmed ages out after {d.aging_cycles} fault-free operation cycles"


def dtc_table_markdown(table: Sequence[DtcDef] = DEFAULT_TABLE) -> str:
    """The DTC table as Markdown (the generated part of docs/dtcs.md)."""
    lines = [
        "| DTC | 3-byte | FaultClass | meaning | what sets it | what heals it |",
        "|---|---|---|---|---|---|",
    ]
    for d in table:
        lines.append(
            f"| {d.code} | `0x{d.dtc:06X}` | {d.fault_class} `{d.kind}` | {d.description} | "
            f"{_sets_text(d)} | {_heals_text(d)} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m diagd.dtc.table: print the generated table
    print(dtc_table_markdown(), end="")
