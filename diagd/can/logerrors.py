"""What goes wrong reading a log, and how it is told: the LogError classes and bad lines.

A log that cannot be read at all raises a :class:`LogError` (a :class:`diagd.errors.DiagdError`,
so the command line prints it as one line). A single unusable line or record is a
:class:`BadLine`: counted in :class:`LogStats`, given to the caller's ``on_bad``, and skipped,
or with ``strict=True`` raised as :class:`LogLineError` (:func:`report_bad`, the one place
that decides).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from diagd.errors import DiagdError

SHOWN_CHARS = 120  # BadLine.text is cut to this many characters
SHOWN_BAD_LINES = 5  # LogStats keeps this many BadLines for display; the rest are only counted


class LogError(DiagdError):
    """A log cannot be read."""


class LogFormatError(LogError):
    """The log's format (file extension) is not one diagd reads."""


class LogFileError(LogError):
    """The log file is missing or cannot be opened."""


class BadLine(NamedTuple):
    """One line (or record) of a log that could not be used."""

    path: str
    line_no: int | None  # 1-based; None where the format has no lines (binary logs)
    text: str  # the line, cut to 120 characters
    reason: str  # what is wrong, for people
    code: str = "bad"  # short machine-readable kind: timestamp, odd_hex, length, id, ...

    def __str__(self) -> str:
        where = f"{self.path}:{self.line_no}" if self.line_no is not None else self.path
        return f"{where}: {self.reason}: {self.text!r}" if self.text else f"{where}: {self.reason}"


class LogLineError(LogError):
    """Raised with ``strict=True`` at the first bad line (after ``on_bad`` saw it); ``.bad`` is
    the :class:`BadLine`, ``.path`` and ``.line_no`` say where."""

    def __init__(self, bad: BadLine) -> None:
        super().__init__(str(bad))
        self.bad = bad
        self.path = bad.path
        self.line_no = bad.line_no


@dataclass(slots=True)
class LogStats:
    """Counters of the log reading side (frames are counted before any frame check)."""

    files: int = 0
    lines: int = 0  # lines read (text formats) or records read (binary formats)
    frames: int = 0  # frames produced
    skipped: int = 0  # blank lines and comments
    bad_lines: int = 0
    vectorized: int = 0  # lines parsed by the vectorized route (the others line by line)
    bad_by_reason: dict[str, int] = field(default_factory=dict)
    shown: list[BadLine] = field(default_factory=list)  # the first SHOWN_BAD_LINES bad lines

    def count_bad(self, code: str, bad: BadLine | None = None) -> None:
        self.bad_lines += 1
        self.bad_by_reason[code] = self.bad_by_reason.get(code, 0) + 1
        if bad is not None and len(self.shown) < SHOWN_BAD_LINES:
            self.shown.append(bad)


OnBad = Callable[[BadLine], Any]


def report_bad(bad: BadLine, on_bad: OnBad | None, strict: bool, stats: LogStats) -> None:
    """Count ``bad`` (kept only among the first few), hand it to ``on_bad``, and raise
    LogLineError if ``strict``. Nothing here keeps more than SHOWN_BAD_LINES of them."""
    stats.count_bad(bad.code, bad)
    if on_bad is not None:
        on_bad(bad)
    if strict:
        raise LogLineError(bad)


def shown_text(line: str) -> str:
    """A line as BadLine.text shows it: no line ending, cut to SHOWN_CHARS characters."""
    text = line.rstrip("\r\n")
    return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS] + "..."


__all__ = [
    "BadLine",
    "LogError",
    "LogFileError",
    "LogFormatError",
    "LogLineError",
    "LogStats",
    "OnBad",
    "SHOWN_BAD_LINES",
    "report_bad",
]
