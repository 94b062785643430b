"""One diagnosis session: frames in, verdicts, DTC changes, events and DIAG frames out.

The same object serves the live daemon and log replay. Without a ``clock`` (replay) time is the
frames' own (``msg.timestamp``): every frame first ticks the timers at its timestamp, so a
replayed log sets U0100 where the silence is. With a ``clock`` (live, the wall clock) the daemon's
main thread calls ``tick(clock())`` and silence is measured from when the last sample was
*processed*, so a daemon that is momentarily behind its receive queue never mistakes the backlog
for a silent bus. Events are stamped in frame time either way.

A second sender (two ECUs sending the engine's frames, their alive counters interleaved; see
:class:`SenderWatch`) is reported once a period (``second_sender``), and its counter jumps count
toward U0401. The engine-fault DTCs must not mature from the mixed samples, and a period is
long enough for 19 failing samples to confirm one; so the session judges every sample as well
(:class:`SequenceWatch`): a sample that does not continue the alive counter (a repeat, or a jump
that time does not show as lost samples), or that comes sooner after the last than a real-time
schedule allows, starts a stretch of ``SUSPECT_HOLD`` samples without engine test results (their
debouncing frozen: FDCs and status bits stay; counted, and said once a period:
``engine_tests_held``), and a stretch of ``SUSPECT_RESTART`` or more such samples (two senders
make one every sample or two, a glitch or a duplicate one) restarts the model after it: it ran
on samples of two engines. While ``second_sender`` is reported the engine DTCs are frozen too.
Freezing rather than skipping the samples that do not continue "the main" counter sequence:
which one is the main one is a guess (when two counters run equal or one apart the sequences
merge: each frame continues or repeats the other ECU's), a skipped sample is a gap the model
must bridge, and freezing is bookkeeping after the verdict, from the samples' times and counters
only, so the bulk replay (``diagd.runtime.bulk_replay``) computes the same stretches and
restarts for a whole round before running the model.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from diagd.diagnosis.gaps import RESTART_SILENCE
from diagd.dtc.status import STATUS_REPORTED, Status
from diagd.runtime.events import EventLog
from diagd.runtime.ports import (
    DiagFrames,
    DtcChangeView,
    DtcRecordView,
    DtcSink,
    OnlineDiagnoser,
    SampleSource,
)
from diagd.schema import NO_FAULT, SAMPLE_TIME_S, Sample, Verdict

if TYPE_CHECKING:  # frames come and go as can.Message; replay in bulk never makes one
    import can

_STORED = int(Status.TEST_FAILED | STATUS_REPORTED)
SECOND_SENDER_SHARE = 0.3  # counter jumps per sample in a period that mean two senders
SENDER_MIN_SAMPLES = 10  # fewer samples in a period say nothing
COMM_TIMEOUT_S = 0.5  # U0100: no complete sample for longer than this
OFF_SCHEDULE = 0.75  # a sample sooner than this many sample times after the last is off schedule
SUSPECT_HOLD = 10  # samples without engine test results from an irregular sample on
SUSPECT_RESTART = 3  # irregular samples in one stretch that restart the model after it
PERIOD_S = 1.0  # DIAG_Status, DIAG_DTC repeats, bad-frame summaries


class FrameCounts(NamedTuple):
    """The decoder's cumulative counters at one moment (what the 1 s summary reports)."""

    accepted: int
    rejected: int
    by_reason: dict[str, int]
    last: str  # the last rejection, one line


class SenderWatch:
    """The second-sender judgement, once a period: two ECUs sending the engine's frames
    interleave two alive-counter sequences, so most samples jump (the decoder's
    ``counter_jump``); one sender that drops frames jumps rarely. On at a share of
    ``SECOND_SENDER_SHARE`` jumps a sample over a period of at least ``SENDER_MIN_SAMPLES``
    samples, off at a quarter of it."""

    __slots__ = ("mark", "on", "foreign")

    def __init__(self) -> None:
        self.mark: tuple[int, int] = (0, 0)  # (counter jumps, samples) at the last judgement
        self.on = False
        self.foreign = 0  # counter jumps while a second sender was reported (toward U0401)

    def judge(self, jumps: int, samples: int) -> tuple[str | None, int, int]:
        """One period's judgement from the cumulative counts: ("second_sender",
        "second_sender_gone" or None, jumps in the period, samples in the period)."""
        j0, n0 = self.mark
        dj, dn = jumps - j0, samples - n0
        self.mark = (jumps, samples)
        if dj < 0 or dn < SENDER_MIN_SAMPLES:
            return None, dj, dn
        share = dj / dn
        if self.on:
            self.foreign += dj
        if share >= SECOND_SENDER_SHARE and not self.on:
            self.on = True
            self.foreign += dj
            return "second_sender", dj, dn
        if share <= SECOND_SENDER_SHARE / 4 and self.on:
            self.on = False
            return "second_sender_gone", dj, dn
        return None, dj, dn


class SequenceWatch:
    """Per sample: does it continue the stream? Irregular is a sample whose alive counter is
    not the last one's + 1 where the time since the last does not show the samples the counter
    says are missing (within one: lost samples are regular), or that comes less than
    ``OFF_SCHEDULE`` sample times after the last where the last came on schedule (a stream
    faster than real time is off schedule throughout, and so not irregular). From an irregular
    sample on, ``SUSPECT_HOLD`` samples are suspect (no engine test results); the first sample
    after a stretch with ``SUSPECT_RESTART`` irregular ones restarts the model (module
    docstring). A sample at counter 0 after a 15 and a silence (``RESTART_SILENCE`` samples) is
    irregular too: a restarted ECU or a stalled one (diagd.diagnosis.gaps, rule 6); the next
    sample tells: on schedule, the ECU restarted and the model restarts before it; early, the
    stalled sender is sending what it held (unless the stream ran faster than real time before
    the silence: then early says nothing, and the silence is taken as a restart). :meth:`step`
    is one sample (streaming), :meth:`run` a batch of them with the same result (bulk replay)."""

    __slots__ = (
        "last_t", "last_c", "last_off", "behind_s", "quiet_for", "stretch", "resumed",
        "resumed_fast",
    )  # fmt: skip

    def __init__(self) -> None:
        self.last_t = float("nan")  # time of the last sample (NaN: none, or not finite)
        self.last_c = -1  # its alive counter (-1: none)
        self.last_off = False  # it came off schedule
        self.behind_s = 0.0  # how late the stream runs: sum of (dt - sample time), floored at 0
        self.quiet_for = SUSPECT_HOLD  # samples since the last irregular one (capped)
        self.stretch = 0  # irregular samples in the current suspect stretch
        self.resumed = False  # the last one resumed a silence at counter 0 after 15 (ambiguous)
        self.resumed_fast = False  # ... and the one before the silence came off schedule

    def step(self, t: float, counter: int | None, sample_time_s: float) -> tuple[bool, bool]:
        """(suspect, restart the model before it) for one sample."""
        c = -1 if counter is None else int(counter)
        dt = t - self.last_t
        off = bool(math.isfinite(dt) and dt < OFF_SCHEDULE * sample_time_s)
        jump = resumed = False
        if c >= 0 and self.last_c >= 0:
            n_ctr = (c - self.last_c - 1) % 16
            n_time = round(dt / sample_time_s) - 1 if math.isfinite(dt) and dt > 0.0 else 0
            jump = n_ctr != 0 and not (n_time >= 1 and abs(n_time - n_ctr) <= 1)
            resumed = c == 0 and n_ctr == 0 and n_time >= RESTART_SILENCE
        # after an ambiguous resume, a next sample on schedule says the ECU restarted (a stalled
        # sender would send what it held at once): restart the model before it; in a stream
        # faster than real time (off schedule before the silence) a silence is a restart
        restarted = self.resumed and (not off or self.resumed_fast)
        self.resumed, self.resumed_fast = resumed, resumed and self.last_off
        # early after a gap is catching up (a sender that stalled sends what it held), not
        # a second sender: only an early sample with nothing to catch up on is irregular
        catching_up = self.behind_s > 0.5 * sample_time_s
        irregular = jump or resumed or (off and not self.last_off and not catching_up)
        if math.isfinite(dt):
            self.behind_s = max(0.0, self.behind_s + dt - sample_time_s)
        self.last_t, self.last_c, self.last_off = float(t), c, off
        was = self.quiet_for < SUSPECT_HOLD
        if irregular:
            self.quiet_for = 0
            self.stretch += 1
        else:
            self.quiet_for = min(self.quiet_for + 1, SUSPECT_HOLD)
        suspect = self.quiet_for < SUSPECT_HOLD
        restart = restarted or (was and not suspect and self.stretch >= SUSPECT_RESTART)
        if not suspect:
            self.stretch = 0
        return suspect, restart

    def run(self, t: np.ndarray, counter: np.ndarray | None, sample_time_s: float):
        """:meth:`step` over a batch of samples (times t, alive counters or None): (suspect per
        sample, the indices of the samples before which the model restarts)."""
        n = len(t)
        if n == 0:
            return np.zeros(0, dtype=bool), []
        t = np.asarray(t, dtype=float)
        c = np.full(n, -1, np.int64) if counter is None else np.asarray(counter, np.int64)
        pt = np.concatenate(([self.last_t], t[:-1]))
        pc = np.concatenate(([self.last_c], c[:-1]))
        with np.errstate(invalid="ignore"):
            dt = t - pt
            off = np.isfinite(dt) & (dt < OFF_SCHEDULE * sample_time_s)
        poff = np.concatenate(([self.last_off], off[:-1]))
        n_ctr = (c - pc - 1) % 16
        with np.errstate(invalid="ignore"):
            fine = np.isfinite(dt) & (dt > 0.0)
            n_time = np.where(fine, np.rint(np.where(fine, dt, 0.0) / sample_time_s) - 1.0, 0.0)
        lost = (n_time >= 1) & (np.abs(n_time - n_ctr) <= 1)  # time shows them: regular
        has_c = (c >= 0) & (pc >= 0)
        resumed = has_c & (c == 0) & (n_ctr == 0) & (n_time >= RESTART_SILENCE)
        fast = resumed & poff
        restarted = np.concatenate(([self.resumed], resumed[:-1])) & (
            ~off | np.concatenate(([self.resumed_fast], fast[:-1]))
        )
        # how late the stream runs before each sample (Lindley: W = max(0, W + dt - T))
        x = np.where(np.isfinite(dt), dt - sample_time_s, 0.0)
        csum = np.cumsum(x)
        w_after = csum - np.minimum(np.minimum.accumulate(np.minimum(csum, 0.0)), -self.behind_s)
        w_before = np.concatenate(([self.behind_s], w_after[:-1]))
        catching_up = w_before > 0.5 * sample_time_s
        irr = (has_c & (n_ctr != 0) & ~lost) | resumed | (off & ~poff & ~catching_up)
        k = np.arange(n)
        last_irr = np.maximum.accumulate(np.where(irr, k, -1))
        # samples since the last irregular one: from this batch's, or the carried count
        quiet = np.where(last_irr >= 0, k - last_irr, self.quiet_for + k + 1)
        quiet = np.minimum(quiet, SUSPECT_HOLD)
        suspect = quiet < SUSPECT_HOLD
        was = np.concatenate(([self.quiet_for < SUSPECT_HOLD], suspect[:-1]))
        ends = np.flatnonzero(was & ~suspect)  # the first sample after each stretch
        cum = np.cumsum(irr)
        restarts = []
        start_count = self.stretch  # irregular ones carried into the first stretch
        prev_end_cum = 0
        for e in ends.tolist():
            count = start_count + int(cum[e]) - prev_end_cum
            if count >= SUSPECT_RESTART:
                restarts.append(e)
            start_count, prev_end_cum = 0, int(cum[e])
        restarts = sorted(set(restarts) | set(np.flatnonzero(restarted).tolist()))
        self.last_t, self.last_c, self.last_off = float(t[-1]), int(c[-1]), bool(off[-1])
        self.resumed, self.resumed_fast = bool(resumed[-1]), bool(fast[-1])
        self.behind_s = float(w_after[-1])
        self.quiet_for = int(quiet[-1])
        self.stretch = 0 if not suspect[-1] else start_count + int(cum[-1]) - prev_end_cum
        return suspect, restarts


def _counter(sample: Sample) -> int | None:
    """The sample's alive counter 0..15 (as the diagnoser reads it), None without one."""
    try:
        c = int(sample.counter)
    except (TypeError, ValueError, AttributeError):
        return None
    return c if 0 <= c <= 15 else None


class SessionStats:
    """A session's counters."""

    __slots__ = ("samples", "tx_errors", "frames_seen", "cycles", "held")

    def __init__(self) -> None:
        self.samples = 0  # samples diagnosed
        self.tx_errors = 0  # DIAG frames the bus refused (dropped, counted)
        self.frames_seen = 0  # frames handed to on_frame
        self.cycles = 1  # operation cycles (a new log file or time going back starts one)
        self.held = 0  # samples whose engine test results were held (irregular stream, 2nd sender)


class DiagSession:
    """Feeds frames through decoder -> diagnoser -> DTC manager; emits events and TX frames.

    ``send`` (optional) transmits a ``can.Message``; ``on_verdict`` (optional) sees every
    (sample, verdict) pair, e.g. the replay's trace writer.
    """

    def __init__(
        self,
        *,
        decoder: SampleSource,
        diagnoser: OnlineDiagnoser,
        dtc: DtcSink,
        events: EventLog | None = None,
        tx: DiagFrames | None = None,
        send: Callable[[can.Message], None] | None = None,
        on_verdict: Callable[[Sample, Verdict], None] | None = None,
        comm_timeout_s: float | None = None,
        period_s: float = PERIOD_S,
        send_residuals: bool = True,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.decoder = decoder
        # a decoder on a sampling grid (MappedDecoder) can complete several samples per frame
        self._feed_all = getattr(decoder, "feed_all", None)
        self.diagnoser = diagnoser
        self.dtc = dtc
        self.events = events or EventLog()
        self.tx = tx
        self.send = send
        self.on_verdict = on_verdict
        # U0100's timeout lives in the DTC table; COMM_TIMEOUT_S only if the table has none.
        if comm_timeout_s is None:
            comm_timeout_s = dtc.comm_timeout_s
            if comm_timeout_s == float("inf"):
                comm_timeout_s = COMM_TIMEOUT_S
        self.comm_timeout_s = comm_timeout_s
        self.period_s = period_s
        self.send_residuals = send_residuals
        self.lock = threading.RLock()
        self.stats = SessionStats()
        self.state = "starting"
        self.clock = clock
        self.last_sample_time: float | None = None  # frame time of the last sample
        self._last_sample_clock: float | None = None  # tick-clock time of the last sample
        self.comm_lost = False
        self._next_period: float | None = None
        self._detected = False
        self._isolated = NO_FAULT
        self._rejected_reported = 0
        self._persist_reported = 0
        self._held_reported = 0
        self.senders = SenderWatch()  # the second-sender watch, one period at a time
        self.sequence = SequenceWatch()  # the per-sample watch (module docstring)
        self.sample_time_s = float(getattr(diagnoser, "sample_time_s", SAMPLE_TIME_S))
        self.last_verdict: Verdict | None = None
        self.last_sample: Sample | None = None

    # -- operation cycles ---------------------------------------------------------------------
    def start_cycle(self, t: float, *, reason: str, **fields: object) -> None:
        """A new operation cycle at frame time ``t`` (s): the next log file, or time stamps that
        went back (two recordings in one file). The model and the decoder restart from the
        next measurements, the timers start afresh, the DTC memory carries over (its
        per-cycle bits roll over, as at an ignition cycle). Emits ``operation_cycle``."""
        with self.lock:
            self.diagnoser.reset()
            self.decoder.reset()
            self.sequence = SequenceWatch()
            self.last_sample_time = None
            self._last_sample_clock = None
            self.comm_lost = False
            self._next_period = None
            self._detected = False
            self._isolated = NO_FAULT
            self.state = "starting"
            self.stats.cycles += 1
            self.events.set_origin(t)
            self.events.emit("operation_cycle", t, reason=reason, cycle=self.stats.cycles, **fields)
            self._apply(self.dtc.start_operation_cycle(t), t)

    # -- frames -----------------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> Verdict | None:
        with self.lock:
            self.stats.frames_seen += 1
            if self.events.origin_s is None:
                self.events.set_origin(msg.timestamp)
            if self.clock is None:
                self.tick(msg.timestamp)
            if self._feed_all is not None:
                verdict = None
                for sample in self._feed_all(msg):
                    verdict = self.on_sample(sample)
                return verdict
            sample = self.decoder.feed(msg)
            if sample is None:
                return None
            return self.on_sample(sample)

    def on_sample(
        self, sample: Sample, verdict: Verdict | None = None, suspect: bool | None = None
    ) -> Verdict:
        """One complete sample; ``verdict`` given (batch replay) means the diagnoser already
        produced it, restarts included, so only the bookkeeping after it runs here, and
        ``suspect`` is the batch's :class:`SequenceWatch` answer for it."""
        t = sample.time_s
        if suspect is None:
            suspect, restart = self.sequence.step(t, _counter(sample), self.sample_time_s)
            if restart and verdict is None:
                self.diagnoser.reset()  # it ran on a second sender's samples
        if self.comm_lost:
            self.comm_lost = False
            if verdict is None:
                self.diagnoser.reset()  # the free-running model restarts from measurements
            self.events.emit("communication_restored", t)
            self._apply(self.dtc.communication_restored(t), t)
        if self.state != "running":
            self.state = "running"
        self.last_sample_time = t
        self._last_sample_clock = self.clock() if self.clock is not None else t
        if verdict is None:
            verdict = self.diagnoser.step(sample)
        self.stats.samples += 1
        self.last_verdict = verdict
        self.last_sample = sample
        signals = {
            "map_kpa": sample.map_kpa,
            "mat_degc": sample.mat_degc,
            "speed_rpm": sample.speed_rpm,
            "throttle_deg": sample.throttle_deg,
            "fuel_gps": sample.fuel_gps,
        }
        self._edges(verdict, t)
        if suspect or self.senders.on:  # engine DTCs frozen: no test result (module docstring)
            self.stats.held += 1
            self._apply(self.dtc.update(dataclasses.replace(verdict, warming_up=True), signals), t)
        else:
            self._apply(self.dtc.update(verdict, signals), t)
        if self.on_verdict is not None:
            self.on_verdict(sample, verdict)
        if self.send_residuals and self.tx is not None and self.send is not None:
            self._send(self.tx.residuals(verdict.residuals, verdict.combined, t))
        return verdict

    @property
    def quiet(self) -> bool:
        """A sample without a detection would change nothing here or in the DTC memory but the
        counters (no open detection or isolation, communication up, DTCs settled)."""
        return (
            self.state == "running"
            and not self.comm_lost
            and not self._detected
            and self._isolated == NO_FAULT
            and self.on_verdict is None
            and self.tx is None
            and self.dtc.quiet
        )

    def count_quiet_sample(self, t: float) -> None:
        """Bookkeeping of a sample known to change nothing (``quiet`` held, not detected)."""
        self.last_sample_time = t
        self._last_sample_clock = t
        self.stats.samples += 1

    def _edges(self, v: Verdict, t: float) -> None:
        if v.detected and not self._detected:
            self.events.emit(
                "detection",
                t,
                sample=v.sample,
                combined=v.combined,
                residuals=list(v.residuals),
            )
        elif not v.detected and self._detected:
            self.events.emit("detection_cleared", t, sample=v.sample)
        self._detected = v.detected
        if v.fault != self._isolated and v.fault != NO_FAULT:
            self.events.emit(
                "isolation", t, sample=v.sample, fault=v.fault, confidence=v.confidence
            )
        self._isolated = v.fault

    # -- time -------------------------------------------------------------------------------
    def tick(self, now: float, counts: FrameCounts | None = None) -> None:
        """Time-driven work: U0100 on silence, the 1 s status/DTC repeat, bad-frame summaries.

        ``counts``: the decoder's counters as of ``now`` (batch replay, where the decoder has
        already seen the whole log); default: the decoder's own counters."""
        with self.lock:
            if (
                not self.comm_lost
                and self._last_sample_clock is not None
                and now - self._last_sample_clock > self.comm_timeout_s
            ):
                # Stamp it when the silence crossed the timeout, not when we noticed: live
                # ticks and replayed frames then put it at the same time.
                last = self.last_sample_time if self.last_sample_time is not None else now
                t_lost = last + self.comm_timeout_s
                self.comm_lost = True
                self.state = "no_communication"
                self.events.emit("communication_lost", t_lost, last_sample_s=self.last_sample_time)
                self._apply(self.dtc.communication_lost(t_lost), t_lost)
            if self._next_period is None:
                self._next_period = now + self.period_s
            elif now >= self._next_period:
                # Catch up without a burst after a long gap: one period's work, then re-arm.
                self._next_period = now + self.period_s
                self._periodic(now, counts or self._decoder_counts())

    def _decoder_counts(self) -> FrameCounts:
        st = self.decoder.stats
        return FrameCounts(
            st.accepted,
            st.rejected,
            dict(st.rejected_by_reason),
            str(self.decoder.last_rejection or ""),
        )

    @property
    def second_sender(self) -> bool:
        """A second sender is reported (engine DTCs frozen; module docstring)."""
        return self.senders.on

    def _watch_senders(self, now: float, counts: FrameCounts) -> None:
        """The period's second-sender judgement (:class:`SenderWatch`): reported within a
        second, its samples counted toward U0401."""
        jumps = counts.by_reason.get("counter_jump", 0)
        event, dj, dn = self.senders.judge(jumps, self.stats.samples)
        if event == "second_sender":
            self.events.emit(
                "second_sender",
                now,
                what="the engine's frames come from more than one sender (interleaved alive "
                "counters)",
                counter_jumps=dj,
                samples=dn,
            )
        elif event == "second_sender_gone":
            self.events.emit("second_sender_gone", now, counter_jumps=dj, samples=dn)

    def _periodic(self, now: float, counts: FrameCounts) -> None:
        self._watch_senders(now, counts)
        accepted, rejected = counts.accepted, counts.rejected + self.senders.foreign
        self._apply(self.dtc.frame_stats(now, accepted, rejected), now)
        if rejected > self._rejected_reported:
            self.events.emit(
                "bad_frames",
                now,
                new=rejected - self._rejected_reported,
                total=rejected,
                by_reason=counts.by_reason,
                last=counts.last,
            )
            self._rejected_reported = rejected
        if self.stats.held > self._held_reported:  # said, never silent
            self.events.emit(
                "engine_tests_held",
                now,
                new=self.stats.held - self._held_reported,
                total=self.stats.held,
                why="samples that do not continue the stream (alive counter, schedule)"
                + (" from more than one sender" if self.senders.on else ""),
            )
            self._held_reported = self.stats.held
        if self.tx is not None and self.send is not None:
            records = self.dtc.records()
            active = sum(1 for r in records if r.status & Status.TEST_FAILED)
            self._send(
                self.tx.status(self.state, active, accepted, rejected, self.stats.samples, now)
            )
            # Every stored DTC, healed ones included, once a period: a monitor or tester that
            # starts listening later sees the whole memory within a second.
            for r in records:
                if r.status & _STORED:
                    self._send(self._dtc_frame(r, now))

    # -- DTCs -------------------------------------------------------------------------------
    def _apply(self, changes: Sequence[DtcChangeView] | None, t: float) -> None:
        if changes and self.dtc.persist_errors != self._persist_reported:
            # A change the store could not take: said once per failing stretch, loudly; the
            # DTC memory keeps it and retries with the next change and at stop.
            self._persist_reported = self.dtc.persist_errors
            self.events.emit(
                "store_write_failed",
                t,
                failures=self.dtc.persist_errors,
                error=self.dtc.last_persist_error,
            )
        for ch in changes or ():
            rec = ch.to_dict()
            rec.pop("event")
            rec.pop("time_s")
            self.events.emit("dtc_status", t, **rec)
            if self.tx is not None and self.send is not None:
                self._send(
                    self.tx.dtc(
                        ch.dtc,
                        ch.new_status,
                        ch.fault_class,
                        ch.confidence,
                        ch.occurrence,
                        ch.fdc,
                        t,
                    )
                )

    def _dtc_frame(self, rec: DtcRecordView, t: float) -> can.Message:
        assert self.tx is not None  # only called where tx and send are set
        return self.tx.dtc(
            rec.dtc, rec.status, rec.fault_class, rec.confidence, rec.occurrence, rec.fdc, t
        )

    def _send(self, msg: can.Message) -> None:
        if self.send is None:
            return
        try:
            self.send(msg)
        except Exception:  # a failed TX must not stop diagnosis; counted
            self.stats.tx_errors += 1
