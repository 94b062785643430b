"""DTCs the way an ECU keeps them: one table, ISO 14229-1 status bytes, AUTOSAR DEM debouncing.

Per sample, the diagnosis core's `Verdict` is one test result for each fault DTC: PREFAILED when
the sample is a detection isolated to that DTC's fault kind, PREPASSED otherwise, nothing while
the model warms up. A fault detection counter (FDC, sint8 -128..127) debounces them:

- PREFAILED adds ``inc_step`` (with jump-up: first to ``jump_up_value`` if below it), and
  PREPASSED subtracts ``dec_step`` (optional jump-down); +127 is FAILED, -128 is PASSED.
- The first failing sample sets testFailed, testFailedThisOperationCycle, pendingDTC and
  testFailedSinceLastClear, clears both testNotCompleted bits, counts one occurrence and takes
  the freeze frame (once, kept until a clear).
- FAILED (the counter at +127) confirms the DTC once it has happened in ``confirm_cycles``
  operation cycles (default 1: within the same cycle). PASSED (-128) clears testFailed: healed.
- warningIndicatorRequested is on while the DTC is confirmed and testFailed.
- `DtcManager.start_operation_cycle` closes the running cycle (a completed, fault-free one
  clears pendingDTC and ages a confirmed DTC; after ``aging_cycles`` of those, confirmed is
  cleared) and opens a new one (testFailedThisOperationCycle 0, testNotCompletedThisOperation-
  Cycle 1, FDC back to 0).

U0100 and U0401 use time-based monitors that report FAILED/PASSED directly: lost communication
(the daemon's watchdog, or `DtcManager.communication_check`) and the invalid-frame ratio over a
sliding window. Every status change returns a `DtcChange` and is saved to the `DtcStore` in one
transaction. docs/dtcs.md holds the table this module generates (`dtc_table_markdown`).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from diagd.dtc.store import DtcStore, StoredDtc
from diagd.schema import FAULTS, NO_FAULT, SAMPLE_TIME_S, Verdict

# ISO 14229-1 DTC status bits.
TEST_FAILED = 0x01
TEST_FAILED_THIS_OPERATION_CYCLE = 0x02
PENDING_DTC = 0x04
CONFIRMED_DTC = 0x08
TEST_NOT_COMPLETED_SINCE_LAST_CLEAR = 0x10
TEST_FAILED_SINCE_LAST_CLEAR = 0x20
TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE = 0x40
WARNING_INDICATOR_REQUESTED = 0x80
STATUS_BIT_NAMES: tuple[str, ...] = (
    "testFailed",
    "testFailedThisOperationCycle",
    "pendingDTC",
    "confirmedDTC",
    "testNotCompletedSinceLastClear",
    "testFailedSinceLastClear",
    "testNotCompletedThisOperationCycle",
    "warningIndicatorRequested",
)
STATUS_AFTER_CLEAR = TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
STATUS_AVAILABILITY_MASK = 0xFF  # all eight bits are supported

# ISO 14229-1 Annex D groupOfDTC values we accept in ClearDiagnosticInformation (besides an exact
# DTC number): all groups, and the emissions-related group (= our P codes).
GROUP_ALL = 0xFFFFFF
GROUP_EMISSIONS = 0xFFFF33

# Test results (AUTOSAR Dem_EventStatusType names).
PREPASSED = "PREPASSED"
PREFAILED = "PREFAILED"
PASSED = "PASSED"
FAILED = "FAILED"

FDC_MIN = -128
FDC_MAX = 127

# Freeze-frame fields, in this order (the UDS snapshot DIDs follow it). None where unknown.
SIGNAL_FIELDS: tuple[str, ...] = ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
SNAPSHOT_FIELDS: tuple[str, ...] = (
    "time_s",
    "sample",
    *SIGNAL_FIELDS,
    "res_speed",
    "res_pressure",
    "res_temperature",
    "res_combined",
    "confidence",
)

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


def status_names(status: int) -> tuple[str, ...]:
    """Names of the ISO 14229-1 bits set in ``status``."""
    return tuple(n for i, n in enumerate(STATUS_BIT_NAMES) if status >> i & 1)


@dataclass(frozen=True, slots=True)
class Debounce:
    """AUTOSAR DEM counter-based debounce on the sint8 fault detection counter."""

    inc_step: int = 7  # added per PREFAILED sample: 19 samples (0.38 s at 20 ms) from 0 to +127
    dec_step: int = 7  # subtracted per PREPASSED sample: isolated glitches cancel out
    failed_threshold: int = FDC_MAX
    passed_threshold: int = FDC_MIN
    jump_up: bool = True  # a PREFAILED below jump_up_value starts from it (quick re-detection)
    jump_up_value: int = 0
    jump_down: bool = False  # no jump-down: a flickering verdict can still confirm
    jump_down_value: int = 0

    def __post_init__(self) -> None:
        if not (FDC_MIN <= self.passed_threshold < 0 < self.failed_threshold <= FDC_MAX):
            raise ValueError("thresholds must satisfy -128 <= passed < 0 < failed <= 127")
        if self.inc_step < 1 or self.dec_step < 1:
            raise ValueError("debounce steps must be >= 1")

    def prefailed(self, fdc: int) -> int:
        if self.jump_up and fdc < self.jump_up_value:
            fdc = self.jump_up_value
        return min(fdc + self.inc_step, self.failed_threshold)

    def prepassed(self, fdc: int) -> int:
        if self.jump_down and fdc > self.jump_down_value:
            fdc = self.jump_down_value
        return max(fdc - self.dec_step, self.passed_threshold)

    def samples_to_fail(self, fdc: int = 0) -> int:
        """Consecutive PREFAILED samples from ``fdc`` until FAILED."""
        n = 0
        while fdc < self.failed_threshold:
            fdc, n = self.prefailed(fdc), n + 1
        return n

    def samples_to_pass(self, fdc: int = FDC_MAX) -> int:
        """Consecutive PREPASSED samples from ``fdc`` until PASSED."""
        n = 0
        while fdc > self.passed_threshold:
            fdc, n = self.prepassed(fdc), n + 1
        return n


DIRECT = Debounce(inc_step=255, dec_step=255, jump_up=False)  # monitors that qualify themselves


@dataclass(frozen=True, slots=True)
class FaultMonitor:
    """A fault DTC tested by each trusted verdict: PREFAILED iff detected and isolated to kind."""

    kind: str  # a diagd.schema.FAULTS member


@dataclass(frozen=True, slots=True)
class TimeoutMonitor:
    """FAILED when no complete sample arrives for more than ``timeout_s``; PASSED on the next."""

    timeout_s: float = 0.5


@dataclass(frozen=True, slots=True)
class FrameRateMonitor:
    """Invalid-frame ratio over a sliding window: FAILED above ``fail_ratio``, PASSED at or
    below ``pass_ratio`` (hysteresis between), no result with fewer than ``min_frames``."""

    window_s: float = 1.0
    fail_ratio: float = 0.05
    pass_ratio: float = 0.01
    min_frames: int = 50  # half a second of traffic at 2 frames per 20 ms sample


@dataclass(frozen=True, slots=True)
class DtcDef:
    """One row of the DTC table."""

    code: str  # SAE J2012, e.g. "P0106"
    kind: str  # DBC DIAG_DTC.FaultClass value name: a FAULTS member, communication, ...
    fault_class: int  # DBC DIAG_DTC.FaultClass value
    description: str  # SAE J2012 meaning
    monitor: FaultMonitor | TimeoutMonitor | FrameRateMonitor
    debounce: Debounce = field(default_factory=Debounce)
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


@dataclass(frozen=True, slots=True)
class DtcChange:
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


@dataclass(frozen=True, slots=True)
class DtcRecord:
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
        return bool(self.status & TEST_FAILED)

    @property
    def pending(self) -> bool:
        return bool(self.status & PENDING_DTC)

    @property
    def confirmed(self) -> bool:
        return bool(self.status & CONFIRMED_DTC)


class _Entry:
    """Mutable memory of one DTC (inside the manager's lock only)."""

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
        self.status = STATUS_AFTER_CLEAR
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


def _number(v: Any) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _indicator(status: int) -> int:
    """warningIndicatorRequested policy: on while confirmed and currently failing."""
    on = status & CONFIRMED_DTC and status & TEST_FAILED
    return status | WARNING_INDICATOR_REQUESTED if on else status & ~WARNING_INDICATOR_REQUESTED


class DtcManager:
    """DTC memory of the daemon, updated online (one `update` per verdict) and thread-safe.

    ``store``: a `DtcStore` to load from and save every change to (None: memory only). The
    manager does not close the store. ``table``: the DTC definitions (`DEFAULT_TABLE`).

    Store write failures never stop diagnosis: they are counted in ``persist_errors`` (last
    message in ``last_persist_error``) and the unsaved records are retried on the next change
    or `flush`. Rows the store could not read are listed in ``load_problems``.
    """

    def __init__(self, store: DtcStore | None = None, table: Sequence[DtcDef] = DEFAULT_TABLE):
        validate_table(table)
        self.store = store
        self.table = tuple(table)
        self._lock = threading.RLock()
        self._entries: dict[int, _Entry] = {d.dtc: _Entry(d) for d in self.table}
        self._faults: list[tuple[str, _Entry]] = [
            (d.monitor.kind, self._entries[d.dtc])
            for d in self.table
            if isinstance(d.monitor, FaultMonitor)
        ]
        self._timeout = next(
            (self._entries[d.dtc] for d in self.table if isinstance(d.monitor, TimeoutMonitor)),
            None,
        )
        self._frames = next(
            (self._entries[d.dtc] for d in self.table if isinstance(d.monitor, FrameRateMonitor)),
            None,
        )
        self._window: deque[tuple[float, int, int]] = deque()
        self._frames_last: tuple[int, int] | None = None
        self._frames_time: float | None = None
        self._last_verdict: Verdict | None = None
        self._last_signals: Mapping[str, Any] | Any = None
        self._last_sample_time: float | None = None
        self._settings: dict[str, Any] = {}
        self._dirty: set[int] = set()
        self._state_dirty = False
        # True when a sample without a detection would change nothing (every fault DTC and
        # U0100 already PASSED, tested, nothing unsaved): update() then only notes the sample.
        # Replay of long healthy logs spends most of its samples here.
        self._quiet = False
        self.operation_cycle = 0
        self.cycle_open = False
        self.persist_errors = 0
        self.last_persist_error: str | None = None
        self.unknown_faults = 0  # verdicts naming a fault kind not in the table
        self.load_problems: list[str] = []
        if store is not None:
            stored = store.load_dtcs()
            for dtc, s in stored.items():
                if dtc in self._entries:
                    self._entries[dtc].load(s)
            state = store.load_state()
            cyc, open_ = state.get("operation_cycle", 0), state.get("cycle_open", False)
            if isinstance(cyc, int) and cyc >= 0:
                self.operation_cycle = cyc
            else:
                store.note_problem(f"state operation_cycle={cyc!r} ignored")
            self.cycle_open = bool(open_)
            self.load_problems = list(store.load_problems)

    # -- test results ----------------------------------------------------------------------------
    def update(self, verdict: Verdict, signals: Mapping[str, Any] | Any = None) -> list[DtcChange]:
        """One sample's verdict: a test result for each fault DTC (none while warming up), and
        a passed U0100 (a complete sample arrived). ``signals``: the sample's physical values,
        a mapping or a `diagd.schema.Sample`, for the freeze frame."""
        with self._lock:
            self._last_verdict, self._last_signals = verdict, signals
            t = verdict.time_s
            self._last_sample_time = t
            if self._quiet and (
                verdict.warming_up or not verdict.detected or verdict.fault == NO_FAULT
            ):
                return []
            changes: list[DtcChange] = []
            if not verdict.warming_up:
                fault = verdict.fault if verdict.detected else NO_FAULT
                if fault != NO_FAULT and not any(fault == k for k, _ in self._faults):
                    self.unknown_faults += 1
                conf = _number(verdict.confidence) or 0.0
                for kind, e in self._faults:
                    c = self._report(e, PREFAILED if fault == kind else PREPASSED, t, conf)
                    if c is not None:
                        changes.append(c)
            if self._timeout is not None:
                c = self._report(self._timeout, PASSED, t, 0.0)
                if c is not None:
                    changes.append(c)
            self._persist()
            self._quiet = self._compute_quiet()
            return changes

    def note(self, verdict: Verdict, signals: Mapping[str, Any] | Any = None) -> None:
        """Record the latest sample (for freeze frames) without a test result: what `update`
        does for a quiet sample; batch replay calls it before time-driven work."""
        with self._lock:
            self._last_verdict, self._last_signals = verdict, signals
            self._last_sample_time = verdict.time_s

    @property
    def quiet(self) -> bool:
        """True when a verdict without a detection would change nothing (see update)."""
        return self._quiet

    def _compute_quiet(self) -> bool:
        if self._dirty or self._state_dirty:
            return False
        busy = (
            TEST_FAILED
            | TEST_NOT_COMPLETED_SINCE_LAST_CLEAR
            | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
        )
        entries = [e for _, e in self._faults]
        if self._timeout is not None:
            entries.append(self._timeout)
        for e in entries:
            if e.fdc > e.defn.debounce.passed_threshold or e.status & busy:
                return False
            if _indicator(e.status) != e.status:
                return False
        return True

    def communication_lost(self, time_s: float) -> list[DtcChange]:
        """U0100 FAILED: sensor frames stopped for longer than the table's timeout."""
        return self._direct(self._timeout, FAILED, time_s)

    def communication_restored(self, time_s: float) -> list[DtcChange]:
        """U0100 PASSED: frames are back (also implied by every `update`)."""
        return self._direct(self._timeout, PASSED, time_s)

    def communication_check(self, now_s: float) -> list[DtcChange]:
        """Watchdog: U0100 FAILED if the last `update` is more than ``timeout_s`` before
        ``now_s`` (same clock as ``Verdict.time_s``). Call it periodically; cheap."""
        with self._lock:
            if self._timeout is None or self._last_sample_time is None:
                return []
            if now_s - self._last_sample_time <= self.comm_timeout_s:
                return []
            return self._direct(self._timeout, FAILED, now_s)

    @property
    def comm_timeout_s(self) -> float:
        """U0100 timeout from the table, s (inf without a TimeoutMonitor DTC)."""
        if self._timeout is None:
            return math.inf
        return self._timeout.defn.monitor.timeout_s  # type: ignore[union-attr]

    def frame_stats(self, time_s: float, accepted: int, rejected: int) -> list[DtcChange]:
        """U0401 test from the decoder's CUMULATIVE frame counters (accepted and rejected since
        the daemon started). The ratio rejected / (accepted + rejected) over the last
        ``window_s`` decides; a counter that goes backwards (restart) starts a new baseline.
        Call it at least once per window (each call's increment counts until its time_s leaves
        the window, so calls a window apart judge about one to two windows of traffic)."""
        with self._lock:
            e = self._frames
            if e is None:
                return []
            mon: FrameRateMonitor = e.defn.monitor  # type: ignore[assignment]
            try:
                acc, rej, t = int(accepted), int(rejected), float(time_s)
            except (TypeError, ValueError, OverflowError):
                return []
            if not math.isfinite(t) or acc < 0 or rej < 0:
                return []
            if self._frames_time is not None and t < self._frames_time:
                self._window.clear()  # clock went backwards (a new log): start over
            self._frames_time = t
            last = self._frames_last
            if last is None or acc < last[0] or rej < last[1]:
                da, dr = acc, rej
            else:
                da, dr = acc - last[0], rej - last[1]
            self._frames_last = (acc, rej)
            self._window.append((t, da, dr))
            while self._window and self._window[0][0] <= t - mon.window_s:
                self._window.popleft()
            n_acc = sum(w[1] for w in self._window)
            n_rej = sum(w[2] for w in self._window)
            total = n_acc + n_rej
            if total < mon.min_frames:
                return []
            ratio = n_rej / total
            if ratio > mon.fail_ratio:
                return self._direct(e, FAILED, t)
            if ratio <= mon.pass_ratio:
                return self._direct(e, PASSED, t)
            return []

    def _direct(self, e: _Entry | None, result: str, time_s: float) -> list[DtcChange]:
        if e is None:
            return []
        with self._lock:
            c = self._report(e, result, time_s, 0.0)
            self._persist()
            return [c] if c is not None else []

    def _report(self, e: _Entry, result: str, time_s: float, conf: float) -> DtcChange | None:
        """Apply one test result to one DTC (lock held). Returns a change if the status did."""
        self._quiet = False
        deb = e.defn.debounce
        failing = result in (PREFAILED, FAILED)
        if result == PREFAILED:
            fdc = deb.prefailed(e.fdc)
        elif result == PREPASSED:
            fdc = deb.prepassed(e.fdc)
        elif result == FAILED:
            fdc = deb.failed_threshold
        else:
            fdc = deb.passed_threshold
        first_fail_this_cycle = e.max_fdc_cycle < deb.failed_threshold
        e.fdc = fdc
        if fdc > e.max_fdc_cycle:
            e.max_fdc_cycle = fdc
        if fdc > e.max_fdc_since_clear:
            e.max_fdc_since_clear = fdc
        old = s = e.status
        what: list[str] = []
        counters_changed = False
        if failing:
            e.confidence = conf
            if not s & TEST_FAILED:
                s |= TEST_FAILED
                what.append("failed")
                e.occurrence = min(e.occurrence + 1, 255)
                if e.snapshot is None:
                    e.snapshot = self._snapshot(time_s)
            s |= TEST_FAILED_THIS_OPERATION_CYCLE | TEST_FAILED_SINCE_LAST_CLEAR
            s &= ~(TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE)
            if not s & PENDING_DTC:
                s |= PENDING_DTC
                what.append("pending")
            if e.aging:
                e.aging = 0
                counters_changed = True
            if fdc >= deb.failed_threshold:
                if first_fail_this_cycle:
                    e.failed_cycles += 1
                    counters_changed = True
                if not s & CONFIRMED_DTC and e.failed_cycles >= e.defn.confirm_cycles:
                    s |= CONFIRMED_DTC
                    what.append("confirmed")
        elif fdc <= deb.passed_threshold:
            s &= ~(TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE)
            if s & TEST_FAILED:
                s &= ~TEST_FAILED
                what.append("healed")
        s = _indicator(s)
        if old & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE and not s & (
            TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE | TEST_FAILED
        ):
            what.append("tested")  # tested and passed, the first time this cycle
        if s & WARNING_INDICATOR_REQUESTED and not old & WARNING_INDICATOR_REQUESTED:
            what.append("warning_on")
        elif old & WARNING_INDICATOR_REQUESTED and not s & WARNING_INDICATOR_REQUESTED:
            what.append("warning_off")
        e.status = s
        if s != old or counters_changed:
            self._dirty.add(e.defn.dtc)
        if s == old:
            return None
        return e.change(old, time_s, what)

    def _snapshot(self, time_s: float) -> dict[str, Any]:
        """Freeze frame from the latest verdict and signals (SNAPSHOT_FIELDS; None if unknown)."""
        snap: dict[str, Any] = dict.fromkeys(SNAPSHOT_FIELDS)
        snap["time_s"] = _number(time_s)
        v, sig = self._last_verdict, self._last_signals
        if v is not None:
            snap["sample"] = v.sample if isinstance(v.sample, int) else None
            res = tuple(v.residuals) if isinstance(v.residuals, Sequence) else ()
            for name, x in zip(("res_speed", "res_pressure", "res_temperature"), res, strict=False):
                snap[name] = _number(x)
            snap["res_combined"] = _number(v.combined)
            snap["confidence"] = _number(v.confidence)
        if sig is not None:
            for name in SIGNAL_FIELDS:
                x = sig.get(name) if isinstance(sig, Mapping) else getattr(sig, name, None)
                snap[name] = _number(x)
        return snap

    # -- operation cycles and clearing -----------------------------------------------------------
    def start_operation_cycle(self, time_s: float | None = None) -> list[DtcChange]:
        """End the open cycle (if any, see `end_operation_cycle`) and begin a new one:
        testFailedThisOperationCycle 0, testNotCompletedThisOperationCycle 1, FDC 0.
        Call once when the daemon starts (one daemon run or one drive = one cycle)."""
        with self._lock:
            self._quiet = False
            what: dict[int, list[str]] = {dtc: [] for dtc in self._entries}
            old = {dtc: e.status for dtc, e in self._entries.items()}
            if self.cycle_open:
                self._close_cycle(what)
            for dtc, e in self._entries.items():
                s = e.status & ~TEST_FAILED_THIS_OPERATION_CYCLE
                s |= TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
                s = _indicator(s)
                if s != e.status:
                    what[dtc].append("cycle")
                e.status = s
                if e.fdc != 0 or e.max_fdc_cycle != 0:
                    e.fdc = e.max_fdc_cycle = 0
                self._dirty.add(dtc)
            self.operation_cycle += 1
            self.cycle_open = True
            self._state_dirty = True
            self._persist()
            return self._cycle_changes(old, what, time_s)

    def end_operation_cycle(self, time_s: float | None = None) -> list[DtcChange]:
        """Close the open cycle: where the test completed without failure this cycle,
        pendingDTC is cleared and a confirmed DTC ages by one (confirmed cleared at
        ``aging_cycles``); a failure this cycle had already reset aging. No-op if none is open."""
        with self._lock:
            self._quiet = False
            if not self.cycle_open:
                return []
            what: dict[int, list[str]] = {dtc: [] for dtc in self._entries}
            old = {dtc: e.status for dtc, e in self._entries.items()}
            self._close_cycle(what)
            self.cycle_open = False
            self._state_dirty = True
            self._persist()
            return self._cycle_changes(old, what, time_s)

    def _close_cycle(self, what: dict[int, list[str]]) -> None:
        for dtc, e in self._entries.items():
            s = e.status
            completed = not s & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
            if not completed or s & TEST_FAILED_THIS_OPERATION_CYCLE:
                continue
            if s & PENDING_DTC:
                s &= ~PENDING_DTC
                what[dtc].append("pending_cleared")
                if not s & CONFIRMED_DTC:
                    e.failed_cycles = 0  # the run of failing cycles toward confirmation broke
            if s & CONFIRMED_DTC:
                e.aging += 1
                if e.aging >= e.defn.aging_cycles:
                    s &= ~CONFIRMED_DTC
                    e.aging = 0
                    e.failed_cycles = 0
                    what[dtc].append("aged")
            e.status = _indicator(s)
            self._dirty.add(dtc)

    def _cycle_changes(
        self, old: dict[int, int], what: dict[int, list[str]], time_s: float | None
    ) -> list[DtcChange]:
        return [
            e.change(old[dtc], time_s, what[dtc])
            for dtc, e in self._entries.items()
            if e.status != old[dtc]
        ]

    def clear(self, group: int | str = GROUP_ALL, time_s: float | None = None) -> list[DtcChange]:
        """ISO 14229-1 ClearDiagnosticInformation: ``GROUP_ALL`` (0xFFFFFF), ``GROUP_EMISSIONS``
        (0xFFFF33: the P codes), or one exact DTC number (or code string like "P0106").
        Cleared DTCs get status 0x50 and zero counters, FDC and freeze frame. Raises ValueError
        for any other group (UDS answers NRC 0x31 requestOutOfRange)."""
        with self._lock:
            self._quiet = False
            if isinstance(group, str):
                group = encode_dtc(group)
            if not isinstance(group, int) or isinstance(group, bool):
                raise ValueError(f"DTC group {group!r} is not a 3-byte number")
            if group == GROUP_ALL:
                targets = list(self._entries.values())
            elif group == GROUP_EMISSIONS:
                targets = [e for e in self._entries.values() if e.defn.code[0] == "P"]
            elif group in self._entries:
                targets = [self._entries[group]]
            else:
                raise ValueError(f"DTC group {group & 0xFFFFFFFF:#08x} is not supported")
            changes = []
            for e in targets:
                if e.is_fresh():
                    continue
                old = e.status
                e.reset()
                self._dirty.add(e.defn.dtc)
                changes.append(e.change(old, time_s, ["cleared"]))
            self._persist()
            return changes

    # -- queries (for UDS and the daemon) --------------------------------------------------------
    @property
    def status_availability_mask(self) -> int:
        return STATUS_AVAILABILITY_MASK

    def records(self) -> list[DtcRecord]:
        """All DTCs in table order."""
        with self._lock:
            return [e.record() for e in self._entries.values()]

    def record(self, dtc: int | str) -> DtcRecord | None:
        """One DTC by number (or code string), None if not supported."""
        with self._lock:
            if isinstance(dtc, str):
                try:
                    dtc = encode_dtc(dtc)
                except ValueError:
                    return None
            e = self._entries.get(dtc) if isinstance(dtc, int) else None
            return e.record() if e is not None else None

    def by_status_mask(self, mask: int) -> list[DtcRecord]:
        """DTCs with ``status & mask & availability`` non-zero (UDS 0x19 0x02)."""
        m = mask & STATUS_AVAILABILITY_MASK
        with self._lock:
            return [e.record() for e in self._entries.values() if e.status & m]

    def count_by_status_mask(self, mask: int) -> int:
        """Number of DTCs matching ``mask`` (UDS 0x19 0x01)."""
        m = mask & STATUS_AVAILABILITY_MASK
        with self._lock:
            return sum(1 for e in self._entries.values() if e.status & m)

    def supported(self) -> tuple[int, ...]:
        """DTC numbers of the table, in table order (UDS 0x19 0x0A, with `records` for status)."""
        return tuple(d.dtc for d in self.table)

    def definition(self, dtc: int | str) -> DtcDef | None:
        """The table row of a DTC number or code string, None if not in the table."""
        for d in self.table:
            if d.dtc == dtc or d.code == dtc:
                return d
        return None

    # -- settings and persistence ----------------------------------------------------------------
    def get_setting(self, key: str, default: Any = None) -> Any:
        """A persisted setting (e.g. detection thresholds written over UDS), or ``default``."""
        with self._lock:
            if self.store is None:
                return self._settings.get(key, default)
            return self.store.get_setting(key, default)

    def set_setting(self, key: str, value: Any) -> None:
        """Persist a setting (in memory without a store). Store errors propagate (UDS NRC)."""
        with self._lock:
            if self.store is None:
                self._settings[key] = value
            else:
                self.store.set_setting(key, value)

    def flush(self) -> bool:
        """Retry saving records that a failed write left unsaved. True if all are saved."""
        with self._lock:
            self._persist()
            return not self._dirty and not self._state_dirty

    def _persist(self) -> None:
        if self.store is None:
            self._dirty.clear()
            self._state_dirty = False
            return
        if not self._dirty and not self._state_dirty:
            return
        rows = [self._entries[d].stored() for d in sorted(self._dirty)]
        state = {"operation_cycle": self.operation_cycle, "cycle_open": self.cycle_open}
        try:
            self.store.save(rows, state)
        except Exception as exc:  # sqlite3.Error, OSError, a closed store: keep diagnosing
            self.persist_errors += 1
            self.last_persist_error = f"DTC store {self.store.path}: save failed: {exc}"
            return
        self._dirty.clear()
        self._state_dirty = False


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


if __name__ == "__main__":  # python -m diagd.dtc.manager: print the generated table
    print(dtc_table_markdown(), end="")
