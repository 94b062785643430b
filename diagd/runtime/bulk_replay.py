"""Log replay in bulk: the same result as :func:`diagd.runtime.replay.replay`, computed with numpy.

Each file is parsed and checked with numpy and cut into segments by the streaming path's rule
(a new file, or time stamps going back); per segment the free-running model runs over all
samples at once (restarted where the stream went silent), and only the per-sample bookkeeping
(DTC debouncing, events, trace) runs sample by sample. The session's timers are ticked at
exactly the frames where streaming would have acted (each 1 s period, each silence), with the
decoder's counters as they were at that frame.

One difference: a frame dropped as ``unpaired`` is counted at its own position, where streaming
counts it when its would-be partner arrives, so a U0401 window can differ by that one frame.
A file is held in memory (about 60 bytes a frame).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from diagd.can.arrays import FrameArrays, slice_frames
from diagd.can.bulk import iter_frame_arrays
from diagd.can.checks import DROP_REASONS, OUTCOMES
from diagd.can.logerrors import BadLine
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


def replay_batch(
    sources: Iterable[str | Path],
    session: DiagSession,
    *,
    trace: TraceWriter | None = None,
    strict: bool = False,
    on_bad: Callable[[BadLine], None] | None = None,
    progress: Any = None,
    on_cycle: Callable[[dict[str, Any]], None] | None = None,
) -> ReplaySummary:
    """Replay logs through ``session`` in bulk (see the module docstring).

    :raises diagd.can.logerrors.LogLineError: at the first bad line in strict mode.
    :raises ReplayInterrupted: on Ctrl-C, with the summary so far (the trace holds every
        sample diagnosed before it)."""
    summary = start_summary(sources)
    _bad = bad_line_collector(summary, on_bad)
    # All files are checked (format, existence) before any is read, as in streaming.
    readers = [iter_frame_arrays(name, on_bad=_bad, strict=strict) for name in summary.files]
    try:
        for k, chunks in enumerate(readers):
            fs = summary.per_file[k]
            parts = []
            for part in chunks:
                parts.append(part)
                fs.frames += len(part)
                if progress is not None:
                    progress.update(summary.frames + fs.frames, label=f"reading {fs.path}")
            frames = FrameArrays.concatenate(parts)
            del parts
            _note_ids(summary, frames.frame_id)
            summary.frames += len(frames)
            starts = segment_starts(frames.time_s)
            fs.segments = len(starts)
            bounds = [*starts, len(frames)]
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                seg = slice_frames(frames, a, b)
                t0 = float(seg.time_s[0])
                if summary.first_time_s is None:
                    summary.first_time_s = t0
                    session.events.set_origin(t0)
                    if trace is not None:
                        trace.set_origin(t0)
                else:
                    reason = "next file" if a == 0 else "time stamps went back"
                    new_cycle(session, trace, summary, t0, file=fs.path, reason=reason,
                              on_cycle=on_cycle)  # fmt: skip
                at_end = None
                if b == len(frames):  # the file's last segment: its bad_lines event
                    at_end = partial(emit_bad_lines, session, summary, k)
                _segment(session, seg, trace, progress, at_end)
                summary.last_time_s = float(seg.time_s[-1])
            if len(frames) == 0:
                emit_bad_lines(session, summary, k, summary.last_time_s)
    except KeyboardInterrupt:
        summary.interrupted = True
        raise ReplayInterrupted(finish_summary(session, summary)) from None
    return finish_summary(session, summary)


def _note_ids(summary: ReplaySummary, ids: np.ndarray) -> None:
    uniq, counts = np.unique(ids, return_counts=True)
    for fid, n in zip(uniq.tolist(), counts.tolist(), strict=True):
        if fid in summary.frame_ids or len(summary.frame_ids) < MAX_IDS_KEPT:
            summary.frame_ids[fid] += n


def _segment(
    session: DiagSession,
    frames: FrameArrays,
    trace: TraceWriter | None,
    progress: Any,
    at_end: Callable[[float], None] | None,
) -> None:
    """One segment (one cycle's frames, time stamps not going back) through the session."""
    n = len(frames)
    t = frames.time_s
    base = session.decoder.stats  # counters before this segment: U0401 uses cumulative ones
    base_last = str(session.decoder.last_rejection or "")
    outcome = np.empty(n, dtype=np.int8)
    samples, _ = session.decoder.decode_arrays(
        frames.frame_id, frames.data, t, lengths=frames.length, flags=frames.flags,
        first_index=0, outcome=outcome,
    )  # fmt: skip
    m = len(samples)
    f = samples.frame_index.astype(np.int64)  # frame that completed each sample
    ts = samples.time_s
    timeout = session.comm_timeout_s
    runmax = np.maximum.accumulate(t)  # a frame later in the log can only see a later max

    # Silences: between sample j and j+1, the first frame (up to and including the one that
    # completes j+1) whose time is more than `timeout` after sample j.
    lost_at: list[int] = []  # frame index where the loss is noticed
    restarts: list[int] = []  # samples after which the model restarts
    if m:
        ends = np.append(f[1:], n - 1)
        late = runmax[ends] - ts > timeout
        for j in np.flatnonzero(late).tolist():
            lo, hi = int(f[j]) + 1, int(ends[j]) + 1
            i = lo + int(np.argmax(t[lo:hi] - ts[j] > timeout))
            lost_at.append(i)
            if j + 1 < m:
                restarts.append(int(j) + 1)
    if progress is not None:
        progress.update(0, label=f"running the engine model over {m:,} samples")
    verdicts = session.diagnoser.run(samples, restarts=restarts)
    if session.stats.samples:  # sample numbers go on over the cycles, as the online diagnoser's
        verdicts = dataclasses.replace(verdicts, sample=verdicts.sample + session.stats.samples)
    if progress is not None:
        progress.total = m
        progress.unit = "samples"
        progress.update(0, label="DTCs, events, trace")

    # 1 s periods: the first tick sets the deadline, each firing re-arms it from its own frame.
    periods: list[int] = []
    deadline = t[0] + session.period_s
    while True:
        i = int(np.searchsorted(runmax, deadline, side="left"))
        if i >= n:
            break
        periods.append(i)
        deadline = t[i] + session.period_s

    drop_codes = [OUTCOMES.index(r) for r in DROP_REASONS]
    is_drop = np.isin(outcome, drop_codes)
    cum_drop = np.concatenate(([0], np.cumsum(is_drop)))
    reason_pos = {r: np.flatnonzero(outcome == OUTCOMES.index(r)) for r in DROP_REASONS}
    jump_frames = f[np.flatnonzero(samples.counter_jump)]
    base_reasons = dict(base.rejected_by_reason)

    def counts_before(i: int) -> FrameCounts:
        by_reason = dict(base_reasons)
        for r, pos in reason_pos.items():
            by_reason[r] = by_reason.get(r, 0) + int(np.searchsorted(pos, i))
        by_reason["counter_jump"] = by_reason.get("counter_jump", 0) + int(
            np.searchsorted(jump_frames, i)
        )
        done = int(np.searchsorted(f, i))  # samples completed by frames before i
        last = ""
        if cum_drop[i]:
            k = int(np.flatnonzero(is_drop[:i])[-1])
            last = f"{OUTCOMES[outcome[k]]}: frame 0x{int(frames.frame_id[k]):03X} at {t[k]:.6f} s"
        elif base.rejected:
            last = base_last
        return FrameCounts(
            base.accepted + 2 * done, base.rejected + int(cum_drop[i]), by_reason, last
        )

    # Merge ticks and samples in frame order; a tick at a frame comes before that frame's sample.
    ticks: list[int] = sorted(set(periods) | set(lost_at))
    session.tick(float(t[0]), counts_before(0))  # first frame: arms the period timer
    ti = 0
    # The trace is written in bulk; the session sees every sample, but a sample without a
    # detection while nothing is open (DTCs settled, no detection/isolation edge pending) only
    # counts (DiagSession.quiet), which is most of a healthy log.
    saved_on_verdict, session.on_verdict = session.on_verdict, None
    detected = verdicts.detected.tolist()
    ts_l = ts.tolist()
    f_l = f.tolist()
    n_ticks = len(ticks)
    next_tick = ticks[0] if n_ticks else n
    last_quiet = -1
    j = 0
    try:
        for j in range(m):
            fj = f_l[j]
            if fj >= next_tick:
                if last_quiet >= 0:  # the DTC memory's latest sample, for a freeze frame now
                    session.dtc.note(verdicts.verdict(last_quiet), samples.sample(last_quiet))
                    last_quiet = -1
                while ti < n_ticks and ticks[ti] <= fj:
                    k = ticks[ti]
                    session.tick(float(t[k]), counts_before(k))
                    ti += 1
                next_tick = ticks[ti] if ti < n_ticks else n
            if not detected[j] and session.quiet:
                session.count_quiet_sample(ts_l[j])
                last_quiet = j
            else:
                last_quiet = -1
                s = samples.sample(j)
                v = verdicts.verdict(j)
                session.on_sample(s, v)
                if saved_on_verdict is not None:
                    saved_on_verdict(s, v)
            if progress is not None and not j & 1023:
                progress.update(j)
        j = m
    except KeyboardInterrupt:
        if trace is not None:  # every sample the DTC memory has seen, and no more
            trace.write_arrays(ts, verdicts, stop=j)
        raise
    finally:
        session.on_verdict = saved_on_verdict
    if last_quiet >= 0:
        session.dtc.note(verdicts.verdict(last_quiet), samples.sample(last_quiet))
    if m:
        session.last_sample = samples.sample(m - 1)
        session.last_verdict = verdicts.verdict(m - 1)
    if trace is not None:
        trace.write_arrays(ts, verdicts)
    while ti < len(ticks):
        k = ticks[ti]
        session.tick(float(t[k]), counts_before(k))
        ti += 1
    if at_end is not None:
        at_end(float(t[-1]))
    session.tick(float(t[-1]), counts_before(n))


__all__ = ["ReplayInterrupted", "replay_batch", "segment_starts"]
