"""Log replay: the live pipeline, as fast as it can go, on recorded logs.

Each log is read line by line (:mod:`diagd.logs`), every frame goes through the same
:class:`diagd.session.DiagSession` as on a live bus, with the frame timestamps as the clock, so
U0100 (silence), U0401 (invalid frames) and the DTC debouncing happen where they would have live.
Several logs are replayed back to back as one session (one operation cycle).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.events import EventLog
from diagd.logs import BadLine, iter_log_frames
from diagd.session import DiagSession
from diagd.trace import TraceWriter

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
    """Replay logs through ``session``; raises ``diagd.logs.LogLineError`` in strict mode."""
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
