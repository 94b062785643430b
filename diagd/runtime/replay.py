"""Log replay: the live pipeline, as fast as it can go, on recorded logs.

Each log is read line by line (:mod:`diagd.can.logs`), every frame goes through the same
:class:`diagd.runtime.session.DiagSession` as on a live bus, with the frame timestamps as the clock, so
U0100 (silence), U0401 (invalid frames) and the DTC debouncing happen where they would have live.
Several logs are replayed back to back as one session (one operation cycle).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.can.logerrors import BadLine
from diagd.can.logs import iter_log_frames
from diagd.runtime.events import EventLog
from diagd.runtime.session import DiagSession
from diagd.runtime.trace import TraceWriter

MAX_BAD_LINES_SHOWN = 20


@dataclass
class ReplaySummary:
    files: list[str] = field(default_factory=list)
    frames: int = 0
    samples: int = 0
    bad_lines: int = 0
    bad_lines_shown: list[str] = field(default_factory=list)
    first_time_s: float | None = None
    last_time_s: float | None = None
    decoder: dict[str, Any] = field(default_factory=dict)


def replay(
    sources: Iterable[str | Path],
    session: DiagSession,
    *,
    trace: TraceWriter | None = None,
    strict: bool = False,
    on_bad: Callable[[BadLine], None] | None = None,
    progress: Callable[[int], None] | None = None,
) -> ReplaySummary:
    """Replay logs through ``session``; raises ``diagd.can.logerrors.LogLineError`` in strict mode."""
    summary = ReplaySummary()
    events: EventLog = session.events
    if trace is not None:
        prev = session.on_verdict

        def _on_verdict(sample, verdict):
            trace.write(sample, verdict)
            if prev is not None:
                prev(sample, verdict)

        session.on_verdict = _on_verdict

    def _bad(b: BadLine) -> None:
        summary.bad_lines += 1
        if len(summary.bad_lines_shown) < MAX_BAD_LINES_SHOWN:
            summary.bad_lines_shown.append(str(b))
        if on_bad is not None:
            on_bad(b)

    t = None
    for src in sources:
        name = str(src)
        summary.files.append(name)
        bad_before = summary.bad_lines
        for msg in iter_log_frames(name, on_bad=_bad, strict=strict):
            session.on_frame(msg)
            summary.frames += 1
            t = msg.timestamp
            if summary.first_time_s is None:
                summary.first_time_s = t
            if progress is not None and summary.frames % 4096 == 0:
                progress(summary.frames)
        if summary.bad_lines > bad_before:
            events.emit(
                "bad_lines",
                t if t is not None else 0.0,
                file=name,
                count=summary.bad_lines - bad_before,
                first=summary.bad_lines_shown[bad_before : bad_before + 5],
            )
    if t is not None:
        session.tick(t)
        summary.last_time_s = t
    summary.samples = session.stats.samples
    summary.decoder = session.decoder.stats.as_dict()
    return summary


def replay_batch(
    sources: Iterable[str | Path],
    session: DiagSession,
    *,
    trace: TraceWriter | None = None,
    strict: bool = False,
    on_bad: Callable[[BadLine], None] | None = None,
    progress: Any = None,
) -> ReplaySummary:
    """Same result as :func:`replay`, computed in bulk: the whole log is parsed and checked with
    numpy, the free-running model runs over all samples at once (restarted where the stream
    went silent), and only the per-sample bookkeeping (DTC debouncing, events, trace) runs
    sample by sample.

    The session's timers are ticked at exactly the frames where streaming would have acted
    (each 1 s period, each silence), with the decoder's counters as they were at that frame.
    One difference: a frame dropped as ``unpaired`` is counted at its own position, where
    streaming counts it when its would-be partner arrives, so a U0401 window can differ by that
    one frame. The whole log is held in memory (about 60 bytes a frame).
    """
    import numpy as np

    from diagd.can.bulk import read_frames
    from diagd.can.checks import DROP_REASONS, OUTCOMES
    from diagd.runtime.session import FrameCounts

    summary = ReplaySummary()
    events: EventLog = session.events
    names = [str(s) for s in sources]
    summary.files = names
    bad_by_file: dict[int, list[BadLine]] = {}

    def _bad(b: BadLine) -> None:
        summary.bad_lines += 1
        if len(summary.bad_lines_shown) < MAX_BAD_LINES_SHOWN:
            summary.bad_lines_shown.append(str(b))
        bad_by_file.setdefault(names.index(str(b.path)) if str(b.path) in names else 0, []).append(
            b
        )
        if on_bad is not None:
            on_bad(b)

    if progress is not None:
        progress.update(0, label="reading and checking frames")
    frames, _log_stats = read_frames(names, on_bad=_bad, strict=strict)
    n = len(frames)
    summary.frames = n

    def _bad_line_events() -> None:  # streaming reports them at the end of each file
        for k, bads in sorted(bad_by_file.items()):
            events.emit(
                "bad_lines",
                float(frames.time_s[-1]) if n else 0.0,
                file=names[k],
                count=len(bads),
                first=[str(b) for b in bads[:5]],
            )

    if n == 0:
        _bad_line_events()
        summary.decoder = session.decoder.stats.as_dict()
        return summary
    t = frames.time_s
    outcome = np.empty(n, dtype=np.int8)
    samples, _ = session.decoder.decode_arrays(
        frames.frame_id, frames.data, t, lengths=frames.length, flags=frames.flags,
        first_index=0, outcome=outcome,
    )  # fmt: skip
    m = len(samples)
    f = samples.frame_index.astype(np.int64)  # frame that completed each sample
    ts = samples.time_s
    timeout = session.comm_timeout_s

    # Silences: between sample j and j+1, the first frame (up to and including the one that
    # completes j+1) whose time is more than `timeout` after sample j.
    lost_at: list[int] = []  # frame index where the loss is noticed
    restarts: list[int] = []  # samples after which the model restarts
    if m:
        ends = np.append(f[1:], n - 1)
        runmax = np.maximum.accumulate(t)  # a frame later in the log can only see a later max
        late = runmax[ends] - ts > timeout
        for j in np.flatnonzero(late):
            lo, hi = f[j] + 1, ends[j] + 1
            i = lo + int(np.argmax(t[lo:hi] - ts[j] > timeout))
            lost_at.append(i)
            if j + 1 < m:
                restarts.append(j + 1)
    if progress is not None:
        progress.update(0, label=f"running the engine model over {m:,} samples")
    verdicts = session.diagnoser.run(samples, restarts=restarts)
    if progress is not None:
        progress.total = m
        progress.unit = "samples"
        progress.update(0, label="DTCs, events, trace")

    # 1 s periods: the first tick sets the deadline, each firing re-arms it from its own frame.
    periods: list[int] = []
    deadline = t[0] + session.period_s
    i = 0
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
    jumps = np.flatnonzero(samples.counter_jump)
    jump_frames = f[jumps]

    def counts_before(i: int) -> FrameCounts:
        by_reason = {r: int(np.searchsorted(pos, i)) for r, pos in reason_pos.items()}
        by_reason["counter_jump"] = int(np.searchsorted(jump_frames, i))
        done = int(np.searchsorted(f, i))  # samples completed by frames before i
        last = ""
        if cum_drop[i]:
            k = int(np.flatnonzero(is_drop[:i])[-1])
            last = f"{OUTCOMES[outcome[k]]}: frame 0x{int(frames.frame_id[k]):03X} at {t[k]:.6f} s"
        return FrameCounts(2 * done, int(cum_drop[i]), by_reason, last)

    # Merge ticks and samples in frame order; a tick at a frame comes before that frame's sample.
    ticks = sorted(set(periods) | set(lost_at))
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
    _bad_line_events()
    session.tick(float(t[-1]), counts_before(n))
    summary.first_time_s = float(t[0])
    summary.last_time_s = float(t[-1])
    summary.samples = session.stats.samples
    summary.decoder = session.decoder.stats.as_dict()
    return summary
