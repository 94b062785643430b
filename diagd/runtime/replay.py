"""Log replay, frame by frame: the live pipeline on recorded logs, with the logs' own clock.

Every frame goes through the same :class:`diagd.runtime.session.DiagSession` as on a live bus,
with the frame timestamps as the clock, so U0100 (silence), U0401 (invalid frames) and the DTC
debouncing happen where they would have live. :mod:`diagd.runtime.bulk_replay` computes the same
result in bulk; both cut the input into *segments* by the same rule (:func:`starts_segment`):
each log file, and each backward jump of the time stamps within one (two recordings in one
file, ``cat a.log b.log``), is a new operation cycle: the model restarts from measurements, the
DTC memory carries over.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.can.logerrors import BadLine
from diagd.can.logs import iter_log_frames
from diagd.runtime.session import DiagSession
from diagd.runtime.trace import TraceWriter

MAX_BAD_LINES_SHOWN = 20
# Time stamps that go back by more than this start a new cycle; less is a reordered frame.
BACKWARD_JUMP_S = 0.5
MAX_IDS_KEPT = 64  # distinct frame IDs remembered for the "no engine frames" message


def starts_segment(t: float, prev_t: float | None) -> bool:
    """True when a frame at ``t`` (s) after one at ``prev_t`` in the same file starts a new
    recording: its time stamp is more than ``BACKWARD_JUMP_S`` earlier."""
    return prev_t is not None and t < prev_t - BACKWARD_JUMP_S


@dataclass
class FileSummary:
    """What one input file held."""

    path: str
    frames: int = 0
    bad_lines: int = 0
    segments: int = 0
    first_bad: str = ""  # the first bad line, for the "not a CAN log" message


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
    per_file: list[FileSummary] = field(default_factory=list)
    cycles: list[dict[str, Any]] = field(default_factory=list)  # each new cycle after the first
    frame_ids: Counter = field(default_factory=Counter)  # up to MAX_IDS_KEPT distinct IDs
    interrupted: bool = False


class ReplayInterrupted(KeyboardInterrupt):
    """Ctrl-C during a replay; ``summary`` says how far it got (the trace holds every sample
    diagnosed before it)."""

    def __init__(self, summary: ReplaySummary) -> None:
        super().__init__()
        self.summary = summary


def hook_trace(session: DiagSession, trace: TraceWriter | None) -> None:
    """Route the session's verdicts into ``trace`` too (before any hook already there)."""
    if trace is None:
        return
    prev = session.on_verdict

    def _on_verdict(sample, verdict):
        trace.write(sample, verdict)
        if prev is not None:
            prev(sample, verdict)

    session.on_verdict = _on_verdict


def new_cycle(
    session: DiagSession,
    trace: TraceWriter | None,
    summary: ReplaySummary,
    t: float,
    *,
    file: str,
    reason: str,
    on_cycle: Callable[[dict[str, Any]], None] | None,
) -> None:
    """Start the next operation cycle at frame time ``t`` (both replay paths)."""
    info = {"file": file, "reason": reason, "time_s": t, "after_samples": session.stats.samples}
    session.start_cycle(t, reason=reason, file=file)
    if trace is not None:
        trace.set_origin(t)
    summary.cycles.append(info)
    if on_cycle is not None:
        on_cycle(info)


def bad_line_collector(
    summary: ReplaySummary, on_bad: Callable[[BadLine], None] | None
) -> Callable[[BadLine], None]:
    index = {name: k for k, name in enumerate(summary.files)}

    def _bad(b: BadLine) -> None:
        summary.bad_lines += 1
        if len(summary.bad_lines_shown) < MAX_BAD_LINES_SHOWN:
            summary.bad_lines_shown.append(str(b))
        k = index.get(str(b.path))
        if k is not None:
            fs = summary.per_file[k]
            fs.bad_lines += 1
            if not fs.first_bad:
                fs.first_bad = f"line {b.line_no}" if b.line_no else "the first record"
        if on_bad is not None:
            on_bad(b)

    return _bad


def emit_bad_lines(session: DiagSession, summary: ReplaySummary, k: int, t: float | None) -> None:
    """The end-of-file ``bad_lines`` event of file ``k`` (both replay paths)."""
    fs = summary.per_file[k]
    if fs.bad_lines:
        shown = [s for s in summary.bad_lines_shown if s.startswith(f"{fs.path}:")][:5]
        session.events.emit(
            "bad_lines", t if t is not None else 0.0, file=fs.path, count=fs.bad_lines, first=shown
        )


def start_summary(sources: Iterable[str | Path]) -> ReplaySummary:
    summary = ReplaySummary()
    summary.files = [str(s) for s in sources]
    summary.per_file = [FileSummary(name) for name in summary.files]
    return summary


def finish_summary(session: DiagSession, summary: ReplaySummary) -> ReplaySummary:
    summary.samples = session.stats.samples
    summary.decoder = session.decoder.stats.as_dict()
    return summary


def replay(
    sources: Iterable[str | Path],
    session: DiagSession,
    *,
    trace: TraceWriter | None = None,
    strict: bool = False,
    on_bad: Callable[[BadLine], None] | None = None,
    progress: Callable[[int], None] | None = None,
    on_cycle: Callable[[dict[str, Any]], None] | None = None,
) -> ReplaySummary:
    """Replay logs through ``session`` frame by frame.

    :raises diagd.can.logerrors.LogLineError: at the first bad line in strict mode.
    :raises ReplayInterrupted: on Ctrl-C, with the summary so far."""
    summary = start_summary(sources)
    hook_trace(session, trace)
    _bad = bad_line_collector(summary, on_bad)
    t = None
    try:
        for k, name in enumerate(summary.files):
            fs = summary.per_file[k]
            prev_t = None
            for msg in iter_log_frames(name, on_bad=_bad, strict=strict):
                ts = msg.timestamp
                if summary.frames == 0:
                    if trace is not None:
                        trace.set_origin(ts)
                    session.events.set_origin(ts)
                    fs.segments = 1
                elif prev_t is None or starts_segment(ts, prev_t):
                    reason = "next file" if prev_t is None else "time stamps went back"
                    if t is not None:
                        session.tick(t)  # close the cycle where its last frame left it
                    new_cycle(session, trace, summary, ts, file=name, reason=reason,
                              on_cycle=on_cycle)  # fmt: skip
                    fs.segments += 1
                if summary.first_time_s is None:
                    summary.first_time_s = ts
                if len(summary.frame_ids) < MAX_IDS_KEPT or msg.arbitration_id in summary.frame_ids:
                    summary.frame_ids[msg.arbitration_id] += 1
                session.on_frame(msg)
                summary.frames += 1
                fs.frames += 1
                t = prev_t = ts
                if progress is not None and summary.frames % 4096 == 0:
                    progress(summary.frames)
            emit_bad_lines(session, summary, k, t)
    except KeyboardInterrupt:
        summary.interrupted = True
        summary.last_time_s = t
        raise ReplayInterrupted(finish_summary(session, summary)) from None
    if t is not None:
        session.tick(t)
        summary.last_time_s = t
    return finish_summary(session, summary)
