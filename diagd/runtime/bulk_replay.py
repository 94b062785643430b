"""Log replay in bulk: the same result as :func:`diagd.runtime.replay.replay`, computed with numpy.

Each file is parsed and checked with numpy, in rounds of up to ``CHUNK_FRAMES`` frames, and cut
into segments by the streaming path's rule (a new file, or time stamps going back); per round
the free-running model runs over all its samples at once (restarted where the stream went
silent, and going on from the round before: ``Diagnoser.run(resume=True)``), and only the
per-sample bookkeeping (DTC debouncing, events, trace) runs sample by sample. The session's
timers are ticked at exactly the frames where streaming would have acted (each 1 s period,
each silence), with the decoder's counters as they were at that frame. Memory is bounded by
the round, not the log (about 100 bytes a frame of a round).

The session's per-sample watch (``DiagSession.sequence``: samples without engine test results,
the model restarted after a stretch of irregular ones) depends on the samples' times and
counters only: each round runs it over its samples before the model, with the same result.

One difference: a frame dropped as ``unpaired`` is counted at its own position, where streaming
counts it when its would-be partner arrives (at a round's start, when that is in the next
round), so a U0401 window can differ by that one frame.
"""

from __future__ import annotations

import dataclasses
import os
from bisect import bisect_left
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from diagd.can.arrays import FrameArrays, slice_frames
from diagd.can.bulk import iter_frame_arrays
from diagd.can.checks import DROP_REASONS, OUTCOMES
from diagd.can.logerrors import BadLine
from diagd.diagnosis import kernels
from diagd.runtime.replay import (
    BACKWARD_JUMP_S,
    MAX_IDS_KEPT,
    ReplayInterrupted,
    ReplaySummary,
    bad_line_collector,
    emit_bad_lines,
    finish_summary,
    new_cycle,
    start_summary,
)
from diagd.runtime.session import DiagSession, FrameCounts
from diagd.runtime.trace import TraceWriter


def segment_starts(t: np.ndarray) -> list[int]:
    """Indices where a new segment starts within one file's frames (0 first): the same rule as
    :func:`diagd.runtime.replay.starts_segment`, vectorised."""
    if len(t) == 0:
        return []
    back = np.flatnonzero(t[1:] < t[:-1] - BACKWARD_JUMP_S) + 1
    return [0, *back.tolist()]


CHUNK_FRAMES = 1 << 17  # frames a round: about 100 MB at the peak (frames, decoding, results)


def replay_batch(
    sources: Iterable[str | Path],
    session: DiagSession,
    *,
    trace: TraceWriter | None = None,
    strict: bool = False,
    on_bad: Callable[[BadLine], None] | None = None,
    progress: Any = None,
    on_cycle: Callable[[dict[str, Any]], None] | None = None,
    chunk_frames: int = CHUNK_FRAMES,
) -> ReplaySummary:
    """Replay logs through ``session`` in bulk (see the module docstring), ``chunk_frames``
    frames a round.

    :raises diagd.can.logerrors.LogLineError: at the first bad line in strict mode.
    :raises ReplayInterrupted: on Ctrl-C, with the summary so far (the trace holds every
        sample diagnosed before it)."""
    summary = start_summary(sources)
    _load_kernels_for(summary.files)
    _bad = bad_line_collector(summary, on_bad)
    # All files are checked (format, existence) before any is read, as in streaming.
    part_frames = max(1, min(chunk_frames, 65536))
    readers = [
        iter_frame_arrays(name, on_bad=_bad, strict=strict, chunk_frames=part_frames)
        for name in summary.files
    ]
    try:
        for k, parts in enumerate(readers):
            fs = summary.per_file[k]
            seg: _Segment | None = None
            prev_t: float | None = None
            for frames in _rounds(parts, chunk_frames):
                fs.frames += len(frames)
                summary.frames += len(frames)
                _note_ids(summary, frames.frame_id)
                if progress is not None:
                    progress.update(summary.frames, label=f"replaying {fs.path}")
                t = frames.time_s
                starts = segment_starts(t)
                if prev_t is not None and t[0] >= prev_t - BACKWARD_JUMP_S:
                    starts = starts[1:]  # the round goes on with the segment before
                bounds = [0, *starts, len(frames)] if starts[:1] != [0] else [*starts, len(frames)]
                for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                    if a == b:
                        continue
                    if seg is None or a in starts:
                        if seg is not None:
                            seg.finish(None)
                        t0 = float(t[a])
                        if summary.first_time_s is None:
                            summary.first_time_s = t0
                            session.events.set_origin(t0)
                            if trace is not None:
                                trace.set_origin(t0)
                        else:
                            reason = "next file" if seg is None else "time stamps went back"
                            new_cycle(session, trace, summary, t0, file=fs.path, reason=reason,
                                      on_cycle=on_cycle)  # fmt: skip
                        fs.segments += 1
                        seg = _Segment(session, trace, progress)
                    seg.feed(slice_frames(frames, a, b))
                    summary.last_time_s = float(t[b - 1])
                prev_t = float(t[-1])
            if seg is not None:
                seg.finish(partial(emit_bad_lines, session, summary, k))
            else:
                emit_bad_lines(session, summary, k, summary.last_time_s)
    except KeyboardInterrupt:
        summary.interrupted = True
        raise ReplayInterrupted(finish_summary(session, summary)) from None
    return finish_summary(session, summary)


# a sample is two candump lines of 40 bytes or more: files at least this large hold a batch
BYTES_PER_SAMPLE = 80


def _load_kernels_for(files: Iterable[str]) -> None:
    """Load the compiled kernels now when the files hold a batch's worth of samples (the model
    would load them after the first round is parsed): the parse of the first round uses them
    too. Unreadable names, URLs and compressed logs count what ``os.stat`` says, or nothing."""
    total = 0
    for name in files:
        try:
            total += os.stat(name).st_size
        except (OSError, TypeError, ValueError):
            continue
    if total >= kernels.BATCH_MIN_SAMPLES * BYTES_PER_SAMPLE:
        kernels.for_batch(kernels.BATCH_MIN_SAMPLES)


def _rounds(parts: Iterable[FrameArrays], size: int) -> Iterable[FrameArrays]:
    """The reader's parts regrouped into rounds of ``size`` frames (the last fewer)."""
    held: list[FrameArrays] = []
    count = 0
    for part in parts:
        k = 0
        while k < len(part):
            piece = slice_frames(part, k, k + size - count)
            k += len(piece)
            held.append(piece)
            count += len(piece)
            if count >= size:
                yield held[0] if len(held) == 1 else FrameArrays.concatenate(held)
                held, count = [], 0
    if held:
        yield held[0] if len(held) == 1 else FrameArrays.concatenate(held)


def _note_ids(summary: ReplaySummary, ids: np.ndarray) -> None:
    uniq, counts = np.unique(ids, return_counts=True)
    for fid, n in zip(uniq.tolist(), counts.tolist(), strict=True):
        if fid in summary.frame_ids or len(summary.frame_ids) < MAX_IDS_KEPT:
            summary.frame_ids[fid] += n


_PENDING = OUTCOMES.index("pending")
_UNPAIRED = OUTCOMES.index("unpaired")
_SAMPLE = OUTCOMES.index("sample")


class _Segment:
    """One segment (one cycle's frames, time stamps not going back), fed round by round.

    A round's frames are handled up to the ECM_AirPath still waiting for its partner at its
    end, if any: whether that frame is dropped as ``unpaired`` (counted at its own position)
    is known only in the next round, so the frames from it on (none completes a sample) wait
    for the next round."""

    TAIL_MAX = CHUNK_FRAMES  # a longer wait is handled anyway (then counted one round late)

    def __init__(self, session: DiagSession, trace: TraceWriter | None, progress: Any) -> None:
        self.session = session
        self.trace = trace
        self.progress = progress
        self.started = False
        self.deadline = 0.0  # the next 1 s period
        self.runmax = -np.inf  # the latest time stamp of the frames handled
        self.prev_ts: float | None = None  # the last sample's time, while its silence is open
        self.lost = False  # the silence after the last sample was noticed
        self.state = None  # the diagnoser's online state after the last round
        self.counts: FrameCounts | None = None  # the counters before the first frame not handled
        self.tail: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (t, outcome, id)
        self.end: tuple[float, FrameCounts] | None = None  # the last frame's time and counts

    def feed(self, frames: FrameArrays) -> None:
        """One round of the segment's frames."""
        session = self.session
        n_new = len(frames)
        stats = session.decoder.stats  # counters before this round (a snapshot)
        if self.counts is None:  # the segment's start: the decoder's own
            last = str(session.decoder.last_rejection or "") if stats.rejected else ""
            self.counts = FrameCounts(
                stats.accepted, stats.rejected, dict(stats.rejected_by_reason), last
            )
        outcome = np.empty(n_new, dtype=np.int8)
        samples, after_ = session.decoder.decode_arrays(
            frames.frame_id, frames.data, frames.time_s, lengths=frames.length,
            flags=frames.flags, first_index=0, outcome=outcome,
        )  # fmt: skip
        # DecoderStats (ports.DecoderCounters does not name ``pending``, a held ECM_AirPath)
        after: Any = after_
        t, fid = frames.time_s, frames.frame_id
        f = samples.frame_index.astype(np.int64)
        if self.tail is not None:  # the frames held back from the round before
            tt, to, tf = self.tail
            own = int(np.count_nonzero(outcome == _UNPAIRED))
            rose = after.rejected_by_reason.get("unpaired", 0) - stats.rejected_by_reason.get(
                "unpaired", 0
            )
            held = np.flatnonzero(to == _PENDING)
            if len(held) and (rose > own or not after.pending or (outcome == _PENDING).any()):
                to = to.copy()
                to[held[-1]] = _UNPAIRED if rose > own else _SAMPLE  # its fate, now known
            t, outcome, fid = np.concatenate((tt, t)), np.concatenate((to, outcome)), np.concatenate((tf, fid))  # fmt: skip
            f = f + len(tt)
            self.tail = None
        n = len(t)
        cut = n
        if after.pending:
            waiting = np.flatnonzero(outcome == _PENDING)
            if len(waiting) and n - int(waiting[-1]) <= self.TAIL_MAX:
                cut = int(waiting[-1])
        self._handle(t[:cut], outcome[:cut], fid[:cut], samples, f)
        if cut < n:
            self.tail = (t[cut:], outcome[cut:], fid[cut:])

    def finish(self, at_end: Callable[[float], None] | None) -> None:
        """The segment's end: the frames still held back, the file's bad_lines event
        (``at_end``), the last tick."""
        if self.tail is not None:
            tt, to, tf = self.tail
            self.tail = None
            empty = self.session.decoder.decode_arrays(
                np.zeros(0, np.int64), np.zeros((0, 8), np.uint8), np.zeros(0)
            )[0]
            self._handle(tt, to, tf, empty, np.zeros(0, np.int64))
        if self.end is None:
            return
        t, counts = self.end
        if at_end is not None:
            at_end(t)
        self.session.tick(t, counts)

    def _handle(self, t, outcome, fid, samples, f) -> None:
        """Frames (times t, decoder outcomes, IDs) and the samples they completed (at frames
        f) through the session: silences, periods, the model, DTCs, events, trace."""
        n = len(t)
        if n == 0:
            return
        session, trace, progress = self.session, self.trace, self.progress
        m = len(samples)
        ts = samples.time_s
        timeout = session.comm_timeout_s
        runmax = np.maximum.accumulate(np.maximum(t, self.runmax))
        self.runmax = float(runmax[-1])

        # Silences: between a sample and the next, the first frame (up to and including the
        # one that completes the next) more than `timeout` after the sample.
        lost_at: list[int] = []  # frame index where the loss is noticed
        restarts: list[int] = []  # samples before which the model restarts
        if self.prev_ts is not None:  # the silence after the last sample handled before
            if not self.lost:
                hi = int(f[0]) + 1 if m else n
                late = np.flatnonzero(t[:hi] - self.prev_ts > timeout)
                if len(late):
                    lost_at.append(int(late[0]))
                    self.lost = True
            if self.lost and m:
                restarts.append(0)
        if m:  # per sample j, its frames after it up to the next sample's (vectorised: rare)
            lo_a = f + 1
            hi_a = np.append(f[1:] + 1, n)
            gap = (lo_a < hi_a) & (runmax[np.maximum(hi_a, 1) - 1] - ts > timeout)
            for j in np.flatnonzero(gap).tolist():
                lo, hi = int(lo_a[j]), int(hi_a[j])
                lost_at.append(lo + int(np.argmax(t[lo:hi] - ts[j] > timeout)))
                if j + 1 < m:
                    restarts.append(j + 1)
        if m:
            self.prev_ts = float(ts[-1])
            self.lost = bool(lost_at) and lost_at[-1] > int(f[-1])

        # 1 s periods: the first tick sets the deadline, each firing re-arms it from its own frame.
        periods: list[int] = []
        if not self.started:
            self.deadline = float(t[0]) + session.period_s
        while True:
            i = int(np.searchsorted(runmax, self.deadline, side="left"))
            if i >= n:
                break
            periods.append(i)
            self.deadline = float(t[i]) + session.period_s
        # The session's per-sample watch (times and counters only): suspect samples, and the
        # model restarted after a stretch of irregular ones, as streaming has them.
        suspect, seq_restarts = session.sequence.run(ts, samples.counter, session.sample_time_s)
        restarts += seq_restarts

        if progress is not None:
            progress.update(0, label=f"running the engine model over {m:,} samples")
        # a Diagnoser: ports.OnlineDiagnoser does not name run(resume=) and the online state
        diag: Any = session.diagnoser
        if self.state is None:
            diag.reset()  # the segment's start: run() starts the model afresh
        else:
            diag.set_online_state(self.state)
        verdicts = diag.run(samples, restarts=sorted(set(restarts)), resume=True)
        self.state = diag.online_state()
        if session.stats.samples:  # sample numbers go on over the cycles, as the online diagnoser's
            verdicts = dataclasses.replace(verdicts, sample=verdicts.sample + session.stats.samples)

        ticks: list[int] = sorted(set(periods) | set(lost_at))
        assert self.counts is not None
        counts_before = _counter(
            self.counts, outcome, f, samples.counter_jump, fid, t, at=[0, *ticks, n]
        )
        if not self.started:
            session.tick(float(t[0]), counts_before(0))  # first frame: arms the period timer
            self.started = True
        _samples_and_ticks(
            session, trace, progress, samples, verdicts, f, ticks, t, counts_before, suspect
        )
        self.counts = counts_before(n)
        self.end = (float(t[-1]), self.counts)


def _counter(base: FrameCounts, outcome, f, counter_jump, frame_id, t, at=()):
    """counts_before(i): the decoder's counters before frame i of a round, as streaming has them.
    The searches for the positions ``at`` (the round's ticks) are made at once, one numpy call
    an array: one call a tick was most of a healthy log's per-tick cost."""
    drop_codes = [OUTCOMES.index(r) for r in DROP_REASONS]
    drop_pos = np.flatnonzero(np.isin(outcome, drop_codes))
    reason_pos = {r: np.flatnonzero(outcome == OUTCOMES.index(r)) for r in DROP_REASONS}
    jump_frames = f[np.flatnonzero(counter_jump)]

    searched = [*reason_pos.values(), jump_frames, f, drop_pos]
    pos = np.asarray(at, dtype=np.int64)
    found = [np.searchsorted(arr, pos).tolist() for arr in searched]
    memo = {i: [col[j] for col in found] for j, i in enumerate(pos.tolist())}

    def counts_before(i: int) -> FrameCounts:  # searches, no pass over the round
        got = memo.get(i)
        if got is None:
            got = [int(np.searchsorted(arr, i)) for arr in searched]
        *by_pos, jumps, done, drops = got  # done: samples completed by frames before i
        by_reason = dict(base.by_reason)
        for r, k in zip(reason_pos, by_pos, strict=True):
            by_reason[r] = by_reason.get(r, 0) + k
        by_reason["counter_jump"] = by_reason.get("counter_jump", 0) + jumps
        last = base.last
        if drops:
            k = int(drop_pos[drops - 1])
            last = f"{OUTCOMES[outcome[k]]}: frame 0x{int(frame_id[k]):03X} at {t[k]:.6f} s"
        return FrameCounts(base.accepted + 2 * done, base.rejected + drops, by_reason, last)

    return counts_before


def _samples_and_ticks(
    session, trace, progress, samples, verdicts, f, ticks, t, counts_before, suspect
):
    """A round's samples through the session in frame order, ticks merged in (a tick at a
    frame before that frame's sample), then the ticks after its last sample; the trace."""
    m = len(samples)
    n = len(t)
    ts = samples.time_s
    if progress is not None:
        progress.total = m
        progress.unit = "samples"
        progress.update(0, label="DTCs, events, trace")
    ti = 0
    # The trace is written in bulk; the session sees every sample, but a sample without a
    # detection while nothing is open (DTCs settled, no detection/isolation edge pending) only
    # counts (DiagSession.quiet), which is most of a healthy log. Nothing but a sample that
    # goes through on_sample or a tick changes ``quiet`` (or the second-sender watch), so a
    # stretch of undetected samples up to the next tick is counted at once, as one by one.
    saved_on_verdict, session.on_verdict = session.on_verdict, None
    # The searches below run once a sample or a tick: bisect on lists (np.searchsorted costs
    # some microseconds a call, more than the search itself).
    detected_idx = np.flatnonzero(verdicts.detected).tolist()  # where a stretch must stop
    n_detected = len(detected_idx)
    held_before = np.concatenate(([0], np.cumsum(suspect, dtype=np.int64)))
    ts_l = ts.tolist()
    f_l = f.tolist()
    n_ticks = len(ticks)
    next_tick = ticks[0] if n_ticks else n
    stop_tick = bisect_left(f_l, next_tick)  # the first sample at a tick
    last_quiet = -1
    j = 0
    try:
        while j < m:
            fj = f_l[j]
            if fj >= next_tick:
                if last_quiet >= 0:  # the DTC memory's latest sample, for a freeze frame now
                    session.dtc.note_lazy(
                        float(verdicts.time_s[last_quiet]),
                        partial(_latest, samples, verdicts, last_quiet),
                    )
                    last_quiet = -1
                while ti < n_ticks and ticks[ti] <= fj:
                    k = ticks[ti]
                    session.tick(float(t[k]), counts_before(k))
                    ti += 1
                next_tick = ticks[ti] if ti < n_ticks else n
                stop_tick = bisect_left(f_l, next_tick)
            d = bisect_left(detected_idx, j)
            stop = min(stop_tick, detected_idx[d] if d < n_detected else m)
            if stop > j and session.quiet:  # samples j..stop-1: undetected, no tick between
                stats = session.stats
                held = stop - j if session.senders.on else int(held_before[stop] - held_before[j])
                session.count_quiet_sample(ts_l[stop - 1])  # the last one's times
                stats.samples += stop - j - 1
                stats.held += held  # held, as on_sample counts it
                last_quiet = stop - 1
                if progress is not None and (j - 1) >> 10 != (stop - 1) >> 10:
                    progress.update(stop - 1)
                j = stop
                continue
            last_quiet = -1
            s = samples.sample(j)
            v = verdicts.verdict(j)
            session.on_sample(s, v, suspect=bool(suspect[j]))
            if saved_on_verdict is not None:
                saved_on_verdict(s, v)
            if progress is not None and not j & 1023:
                progress.update(j)
            j += 1
    except KeyboardInterrupt:
        if trace is not None:  # every sample the DTC memory has seen, and no more
            trace.write_arrays(ts, verdicts, stop=j)
        raise
    finally:
        session.on_verdict = saved_on_verdict
    if last_quiet >= 0:
        session.dtc.note_lazy(
            float(verdicts.time_s[last_quiet]), partial(_latest, samples, verdicts, last_quiet)
        )
    if m:
        session.last_sample = samples.sample(m - 1)
        session.last_verdict = verdicts.verdict(m - 1)
    if trace is not None:
        trace.write_arrays(ts, verdicts)
    while ti < len(ticks):
        k = ticks[ti]
        session.tick(float(t[k]), counts_before(k))
        ti += 1


def _latest(samples, verdicts, k: int):
    """Sample k's verdict and sample, for DtcManager.note_lazy (a freeze frame)."""
    return verdicts.verdict(k), samples.sample(k)


__all__ = ["CHUNK_FRAMES", "ReplayInterrupted", "replay_batch", "segment_starts"]
