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
transaction. The table is `diagd.dtc.table`, the status bits `diagd.dtc.status`, the FDC
`diagd.dtc.debounce`, freeze frames `diagd.dtc.snapshot`, one DTC's memory `diagd.dtc.records`.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from diagd.dtc.debounce import FAILED, PASSED, PREFAILED, PREPASSED
from diagd.dtc.records import DtcChange, DtcEntry, DtcRecord
from diagd.dtc.snapshot import Signals, finite_or_none, freeze_frame
from diagd.dtc.status import STATUS_AVAILABILITY_MASK, Status
from diagd.dtc.table import (
    DEFAULT_TABLE,
    GROUP_ALL,
    GROUP_EMISSIONS,
    DtcDef,
    FaultMonitor,
    FrameRateMonitor,
    TimeoutMonitor,
    encode_dtc,
    validate_table,
)
from diagd.dtc.tails import TAIL_S, FaultTails
from diagd.schema import NO_FAULT, SAMPLE_TIME_S, Verdict

if TYPE_CHECKING:  # the store (sqlite3) is imported only where one is opened
    from diagd.dtc.store import DtcStore

# DtcChange and DtcRecord are what DtcManager returns.
__all__ = ["TAIL_S", "DtcChange", "DtcManager", "DtcRecord"]

# The manager tests and sets bits of plain ints, the stored and reported form: IntFlag arithmetic
# costs about a microsecond per operation, which made `update` 7x slower. So these are int copies
# of the `Status` bits, named by their ISO abbreviations (`Status.abbrev`).
_TF = int(Status.TEST_FAILED)
_TFTOC = int(Status.TEST_FAILED_THIS_OPERATION_CYCLE)
_PDTC = int(Status.PENDING_DTC)
_CDTC = int(Status.CONFIRMED_DTC)
_TNCSLC = int(Status.TEST_NOT_COMPLETED_SINCE_LAST_CLEAR)
_TFSLC = int(Status.TEST_FAILED_SINCE_LAST_CLEAR)
_TNCTOC = int(Status.TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE)
_WIR = int(Status.WARNING_INDICATOR_REQUESTED)
_NOT_COMPLETED = _TNCSLC | _TNCTOC  # both cleared by the first qualified result
_BUSY = _TF | _NOT_COMPLETED  # a fault DTC with one of these set is not quiet
_AVAILABLE = int(STATUS_AVAILABILITY_MASK)  # all eight bits


def _indicator(status: int) -> int:
    """warningIndicatorRequested policy: on while confirmed and currently failing."""
    return status | _WIR if status & _CDTC and status & _TF else status & ~_WIR


class DtcManager:
    """DTC memory of the daemon, updated online (one `update` per verdict) and thread-safe.

    ``store``: a `DtcStore` to load from and save every change to (None: memory only). The
    manager does not close the store. ``table``: the DTC definitions (`DEFAULT_TABLE`).
    ``tail_s``: a fault's tail (`diagd.dtc.tails`; engine time: verdict sample numbers x
    ``sample_time_s``, the diagnoser's sample period): a detection isolated as fault B within
    this many seconds of fault A's last is a result for A's DTC while the engine settles (0:
    every verdict as it is isolated). Counted in ``tail_results``.

    Store write failures never stop diagnosis: they are counted in ``persist_errors`` (last
    message in ``last_persist_error``) and the unsaved records are retried on the next change
    or `flush`. Rows the store could not read are listed in ``load_problems``.
    """

    def __init__(
        self,
        store: DtcStore | None = None,
        table: Sequence[DtcDef] = DEFAULT_TABLE,
        tail_s: float = TAIL_S,
        sample_time_s: float = SAMPLE_TIME_S,
    ):
        validate_table(table)
        self._tails = FaultTails(tail_s)
        if not (
            isinstance(sample_time_s, int | float)
            and math.isfinite(sample_time_s)
            and sample_time_s > 0
        ):
            raise ValueError(f"sample_time_s must be a number > 0 (seconds), got {sample_time_s!r}")
        self.sample_time_s = float(sample_time_s)
        self.store = store
        self.table = tuple(table)
        self._lock = threading.RLock()
        self._entries: dict[int, DtcEntry] = {d.dtc: DtcEntry(d) for d in self.table}
        self._faults: list[tuple[str, DtcEntry]] = [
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
        self._last_signals: Signals = None
        # (verdict, signals) of the latest sample, made on demand (note_lazy): None when
        # _last_verdict and _last_signals are the latest
        self._last_lazy: Callable[[], tuple[Verdict, Signals]] | None = None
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
        self.status_updates = True  # False: ControlDTCSetting off (set_status_updates)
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
    def update(self, verdict: Verdict, signals: Signals = None) -> list[DtcChange]:
        """One sample's verdict: a test result for each fault DTC (none while warming up), and
        a passed U0100 (a complete sample arrived). ``signals``: the sample's physical values,
        a mapping or a `diagd.schema.Sample`, for the freeze frame."""
        with self._lock:
            self._last_verdict, self._last_signals = verdict, signals
            self._last_lazy = None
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
                # the engine's time, counted in samples: a replay faster than real time
                # stamps verdicts closer together than the engine ran
                fault = self._tails.counts_for(
                    fault, verdict.sample * self.sample_time_s, verdict.detected
                )
                conf = finite_or_none(verdict.confidence) or 0.0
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

    @property
    def tail_s(self) -> float:
        return self._tails.tail_s

    @property
    def tail_results(self) -> int:
        """Detections counted for another fault's DTC than the one they were isolated as."""
        return self._tails.results

    def note(self, verdict: Verdict, signals: Signals = None) -> None:
        """Record the latest sample (for freeze frames) without a test result: what `update`
        does for a quiet sample; batch replay calls it before time-driven work."""
        with self._lock:
            self._last_verdict, self._last_signals = verdict, signals
            self._last_lazy = None
            self._last_sample_time = verdict.time_s

    def note_lazy(self, time_s: float, latest: Callable[[], tuple[Verdict, Signals]]) -> None:
        """`note` of a sample at ``time_s`` (s, the verdict's clock) whose verdict and signals
        ``latest()`` makes only if a freeze frame needs them: batch replay notes the latest
        sample before each tick, and most ticks change no DTC."""
        with self._lock:
            self._last_lazy = latest
            self._last_sample_time = time_s

    @property
    def quiet(self) -> bool:
        """True when a verdict without a detection would change nothing (see update)."""
        return self._quiet

    def _compute_quiet(self) -> bool:
        if self._dirty or self._state_dirty:
            return False
        entries = [e for _, e in self._faults]
        if self._timeout is not None:
            entries.append(self._timeout)
        for e in entries:
            if e.fdc > e.defn.debounce.passed_threshold or e.status & _BUSY:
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

    def _direct(self, e: DtcEntry | None, result: str, time_s: float) -> list[DtcChange]:
        if e is None:
            return []
        with self._lock:
            was_quiet = self._quiet
            c = self._report(e, result, time_s, 0.0)
            self._persist()
            # as `update` ends: a U0401 result once a second must not take the next sample
            # off the quiet path (batch replay sent every tick's next sample through it).
            # U0401's own state is not part of quiet: then only an unsaved change matters.
            if e is self._frames:
                self._quiet = was_quiet and not (self._dirty or self._state_dirty)
            else:
                self._quiet = self._compute_quiet()
            return [c] if c is not None else []

    def _report(self, e: DtcEntry, result: str, time_s: float, conf: float) -> DtcChange | None:
        """Apply one test result to one DTC (lock held). Returns a change if the status did."""
        if not self.status_updates:
            return None  # ControlDTCSetting off: the result changes nothing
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
            if not s & _TF:
                s |= _TF
                what.append("failed")
                e.occurrence = min(e.occurrence + 1, 255)
                if e.snapshot is None:
                    if self._last_lazy is not None:
                        self._last_verdict, self._last_signals = self._last_lazy()
                        self._last_lazy = None
                    e.snapshot = freeze_frame(time_s, self._last_verdict, self._last_signals)
            s |= _TFTOC | _TFSLC
            s &= ~_NOT_COMPLETED
            if not s & _PDTC:
                s |= _PDTC
                what.append("pending")
            if e.aging:
                e.aging = 0
                counters_changed = True
            if fdc >= deb.failed_threshold:
                if first_fail_this_cycle:
                    e.failed_cycles += 1
                    counters_changed = True
                if not s & _CDTC and e.failed_cycles >= e.defn.confirm_cycles:
                    s |= _CDTC
                    what.append("confirmed")
        elif fdc <= deb.passed_threshold:
            s &= ~_NOT_COMPLETED
            if s & _TF:
                s &= ~_TF
                what.append("healed")
        s = _indicator(s)
        if old & _TNCTOC and not s & (_TNCTOC | _TF):
            what.append("tested")  # tested and passed, the first time this cycle
        if s & _WIR and not old & _WIR:
            what.append("warning_on")
        elif old & _WIR and not s & _WIR:
            what.append("warning_off")
        e.status = s
        if s != old or counters_changed:
            self._dirty.add(e.defn.dtc)
        if s == old:
            return None
        return e.change(old, time_s, what)

    # -- operation cycles and clearing -----------------------------------------------------------
    def start_operation_cycle(self, time_s: float | None = None) -> list[DtcChange]:
        """End the open cycle (if any, see `end_operation_cycle`) and begin a new one:
        testFailedThisOperationCycle 0, testNotCompletedThisOperationCycle 1, FDC 0.
        Call once when the daemon starts (one daemon run or one drive = one cycle)."""
        with self._lock:
            self._quiet = False
            self._tails.restart()
            what: dict[int, list[str]] = {dtc: [] for dtc in self._entries}
            old = {dtc: e.status for dtc, e in self._entries.items()}
            if self.cycle_open:
                self._close_cycle(what)
            for dtc, e in self._entries.items():
                s = e.status & ~_TFTOC
                s |= _TNCTOC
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
            completed = not s & _TNCTOC
            if not completed or s & _TFTOC:
                continue
            if s & _PDTC:
                s &= ~_PDTC
                what[dtc].append("pending_cleared")
                if not s & _CDTC:
                    e.failed_cycles = 0  # the run of failing cycles toward confirmation broke
            if s & _CDTC:
                e.aging += 1
                if e.aging >= e.defn.aging_cycles:
                    s &= ~_CDTC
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
            self._tails.forget({k for k, e in self._faults if e in targets})
            for e in targets:
                if e.is_fresh():
                    continue
                old = e.status
                e.reset()
                self._dirty.add(e.defn.dtc)
                changes.append(e.change(old, time_s, ["cleared"]))
            self._persist()
            return changes

    def set_status_updates(self, enabled: bool) -> None:
        """UDS ControlDTCSetting (0x85): while off, test results change no DTC (status, FDC,
        counters, freeze frame); clearing and operation cycles still work."""
        with self._lock:
            self.status_updates = bool(enabled)

    # -- queries (for UDS and the daemon) --------------------------------------------------------
    @property
    def status_availability_mask(self) -> int:
        return _AVAILABLE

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
        m = mask & _AVAILABLE
        with self._lock:
            return [e.record() for e in self._entries.values() if e.status & m]

    def count_by_status_mask(self, mask: int) -> int:
        """Number of DTCs matching ``mask`` (UDS 0x19 0x01)."""
        m = mask & _AVAILABLE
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
