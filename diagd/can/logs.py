"""Reading CAN logs: candump ``-L`` parsed line by line, other formats through python-can.

python-can's ``CanutilsLogReader`` silently mis-parses odd hex, timestamps without parentheses
and controller-error frames, and a single garbage line aborts its iteration (each case is a
test in ``tests/can/test_logs.py``). Here every ``.log`` line (and standard input, and any open
text stream) is checked on its own; a bad line is reported as a :class:`BadLine`
(path, 1-based line number, text, reason) through ``on_bad``, counted and skipped, or, with
``strict=True``, raises :class:`LogLineError` at the first one.

Accepted candump ``-L`` lines (``candump -L``, ``candump -L -x`` and python-can's writer)::

    (1436509052.250713) vcan0 100#0011223344556677       data frame, 3-digit (standard) ID
    (1436509052.250713) vcan0 100#0011223344556677 R     python-can writer / candump -x: R or T
    (1436509052.250713) vcan0 00000123#00                extended ID (8 digits)
    (1436509052.250713) vcan0 123#R   123#R5             remote frame (optional DLC)
    (1436509052.250713) vcan0 123##1001122               CAN FD: flags digit, then data
    (1436509052.250713) vcan0 20000080#0000000000000000  error frame (error flag in the ID)
    (1436509052.250713) vcan0 123#0011223344556677_C     8 bytes with a raw DLC 9..F

Blank lines and lines starting with ``#`` are skipped silently.

Speed: candump text is read in blocks of whole lines; runs of lines with one layout (same
length, punctuation, channel, decimal point) are parsed with numpy, byte class by byte class,
accepting exactly what the one-line regular expression accepts (proven equal to the line-by-line
parser in the tests); every other line goes through the careful per-line parser, which names
what is wrong.

Two ways out: :func:`iter_log_frames` yields ``can.Message`` objects (any format), and
:func:`read_frames` / :func:`read_samples` build numpy arrays in chunks and decode them with
:meth:`diagd.can.decoder.FrameDecoder.decode_arrays` (the fast path for replay and training).
"""

from __future__ import annotations

import gzip
import io
import os
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from diagd.can.decoder import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    DecoderStats,
    FrameDecoder,
    SampleArrays,
)

CANDUMP_EXTENSIONS: tuple[str, ...] = (".log",)
PYTHON_CAN_EXTENSIONS: tuple[str, ...] = (".asc", ".blf", ".csv", ".trc", ".mf4", ".db")
SUPPORTED_EXTENSIONS: tuple[str, ...] = CANDUMP_EXTENSIONS + PYTHON_CAN_EXTENSIONS
STDIN = "-"

MAX_LINE_CHARS = 512  # longest sane candump line is ~160 chars (CAN FD, 64 bytes)
_SHOWN_CHARS = 120  # BadLine.text is cut to this many characters

_CAN_ERR_FLAG = 0x20000000
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

# The common case (a classic data frame), matched in one go; anything else goes to the
# careful parser, which names the problem. ASCII-only classes: \d and \S would let Unicode in.
_FAST_RE = re.compile(
    r"\(([0-9]+(?:\.[0-9]+)?)\) ([!-~]+) "
    r"(?:([0-7][0-9A-Fa-f]{2})|([01][0-9A-Fa-f]{7}))#((?:[0-9A-Fa-f]{2}){0,8})(?: ([RrTt]))?"
)
_TS_RE = re.compile(r"\(([0-9]+(?:\.[0-9]+)?)\)")
_NUMBER_RE = re.compile(r"[0-9]+(?:\.[0-9]*)?")
_HEX_RE = re.compile(r"[0-9A-Fa-f]*")


# --------------------------------------------------------------------------- errors, records


class LogError(Exception):
    """A log cannot be read."""


class LogFormatError(LogError):
    """The log's format (file extension) is not one diagd reads."""


class LogFileError(LogError):
    """The log file is missing or cannot be opened."""


@dataclass(frozen=True, slots=True)
class BadLine:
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

    def count_bad(self, code: str) -> None:
        self.bad_lines += 1
        self.bad_by_reason[code] = self.bad_by_reason.get(code, 0) + 1


OnBad = Callable[[BadLine], Any]


def _report(bad: BadLine, on_bad: OnBad | None, strict: bool, stats: LogStats) -> None:
    stats.count_bad(bad.code)
    if on_bad is not None:
        on_bad(bad)
    if strict:
        raise LogLineError(bad)


# --------------------------------------------------------------------------- one line


class _Bad(Exception):
    """Internal: why a line is bad (message, short code)."""

    def __init__(self, message: str, code: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True, slots=True)
class _Record:
    timestamp: float
    channel: str
    frame_id: int
    flags: int  # decoder FLAG_* bits
    data: bytes
    dlc: int
    is_rx: bool
    fd_flags: int = 0


def _hex_bytes(text: str, what: str) -> bytes:
    if not _HEX_RE.fullmatch(text):
        bad = next(c for c in text if c not in "0123456789abcdefABCDEF")
        raise _Bad(f"bad character {bad!r} in {what}", "characters")
    if len(text) % 2:
        raise _Bad(f"odd number of hex digits ({len(text)}) in {what}", "odd_hex")
    return bytes.fromhex(text)


def parse_candump_line(line: str) -> can.Message | None:
    """Parse one candump ``-L`` line; None for blank/comment lines; ValueError says why not."""
    try:
        rec = _parse_line(line)
    except _Bad as exc:
        raise ValueError(str(exc)) from None
    return None if rec is None else _message(rec)


def _parse_line(line: str) -> _Record | None:
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    if len(text) > MAX_LINE_CHARS:
        raise _Bad(f"line too long ({len(text)} characters)", "too_long")
    if not text.isascii() or not text.isprintable():
        bad = next(c for c in text if not (c.isascii() and c.isprintable()))
        raise _Bad(f"bad character {bad!r}", "characters")
    parts = text.split()
    if not parts[0].startswith("("):
        if len(parts) >= 3 and _NUMBER_RE.fullmatch(parts[0]) and "#" in parts[2]:
            raise _Bad(
                "timestamp not in parentheses (expected '(seconds.micros) channel id#data')",
                "parentheses",
            )
        raise _Bad("not a candump -L line (expected '(seconds.micros) channel id#data')", "garbage")
    if len(parts) not in (3, 4):
        raise _Bad(
            f"expected 3 or 4 fields '(time) channel id#data [R|T]', got {len(parts)}", "fields"
        )
    ts_s, channel, frame = parts[0], parts[1], parts[2]
    is_rx = True
    if len(parts) == 4:
        if parts[3] not in ("R", "T", "r", "t"):
            raise _Bad(f"unexpected trailing field {parts[3]!r} (only R or T)", "fields")
        is_rx = parts[3] in ("R", "r")
    if not ts_s.endswith(")"):
        raise _Bad("timestamp not in parentheses (missing ')')", "parentheses")
    m = _TS_RE.fullmatch(ts_s)
    if m is None:
        raise _Bad(f"timestamp {ts_s[1:-1]!r} is not a number of seconds", "timestamp")
    timestamp = float(m.group(1))
    if "#" not in frame:
        raise _Bad("frame has no '#' between ID and data", "fields")
    id_s, data_s = frame.split("#", 1)
    if not id_s:
        raise _Bad("empty CAN ID", "id")
    if not _HEX_RE.fullmatch(id_s):
        raise _Bad(f"CAN ID {id_s!r} is not hexadecimal", "id")
    if len(id_s) == 3:
        flags, fid = 0, int(id_s, 16)
        if fid > 0x7FF:
            raise _Bad(f"standard CAN ID 0x{fid:03X} above 0x7FF", "id")
    elif len(id_s) == 8:
        raw_id = int(id_s, 16)
        if raw_id & _CAN_ERR_FLAG:
            flags, fid = FLAG_ERROR, raw_id & 0x1FFFFFFF
        elif raw_id > 0x1FFFFFFF:
            raise _Bad(f"extended CAN ID 0x{raw_id:08X} above 0x1FFFFFFF", "id")
        else:
            flags, fid = FLAG_EXTENDED, raw_id
    else:
        raise _Bad(f"CAN ID {id_s!r} has {len(id_s)} digits (3 standard, 8 extended)", "id")
    fd_flags = 0
    if data_s.startswith("##"):
        raise _Bad("CAN XL frames are not supported", "kind")
    if data_s.startswith("#"):  # CAN FD: one flags digit, then data
        if flags & FLAG_ERROR:
            raise _Bad("CAN FD error frame", "kind")
        if len(data_s) < 2:
            raise _Bad("CAN FD frame without its flags digit", "fd")
        if data_s[1] not in "0123456789abcdefABCDEF":
            raise _Bad(f"CAN FD flags {data_s[1]!r} not a hex digit", "fd")
        fd_flags = int(data_s[1], 16)
        data = _hex_bytes(data_s[2:], "CAN FD data")
        if len(data) not in _FD_LENGTHS:
            raise _Bad(f"CAN FD frame of {len(data)} bytes (not a valid FD length)", "fd")
        return _Record(timestamp, channel, fid, flags | FLAG_FD, data, len(data), is_rx, fd_flags)
    if data_s[:1] in ("R", "r"):
        if flags & FLAG_ERROR:
            raise _Bad("remote error frame", "kind")
        rest = data_s[1:]
        if rest and not (len(rest) == 1 and rest in "012345678"):
            raise _Bad(f"remote frame DLC {rest!r} not 0..8", "dlc")
        dlc = int(rest) if rest else 0
        return _Record(timestamp, channel, fid, flags | FLAG_REMOTE, b"", dlc, is_rx)
    if "_" in data_s:  # len8_dlc: 8 data bytes and the raw DLC 9..F
        data_s, _, raw_dlc = data_s.partition("_")
        if len(raw_dlc) != 1 or raw_dlc not in "9ABCDEFabcdef":
            raise _Bad(f"raw DLC suffix _{raw_dlc} not _9.._F", "dlc")
        data = _hex_bytes(data_s, "data")
        if len(data) != 8:
            raise _Bad(f"raw DLC suffix on a frame of {len(data)} bytes (needs 8)", "dlc")
        return _Record(timestamp, channel, fid, flags, data, 8, is_rx)
    data = _hex_bytes(data_s, "data")
    if len(data) > 8:
        raise _Bad(f"classic CAN frame of {len(data)} bytes (max 8)", "length")
    return _Record(timestamp, channel, fid, flags, data, len(data), is_rx)


def _message(rec: _Record) -> can.Message:
    channel: str | int = int(rec.channel) if rec.channel.isdigit() else rec.channel
    return can.Message(
        timestamp=rec.timestamp,
        arbitration_id=rec.frame_id,
        is_extended_id=bool(rec.flags & FLAG_EXTENDED),
        is_remote_frame=bool(rec.flags & FLAG_REMOTE),
        is_error_frame=bool(rec.flags & FLAG_ERROR),
        is_fd=bool(rec.flags & FLAG_FD),
        bitrate_switch=bool(rec.fd_flags & 0x01),
        error_state_indicator=bool(rec.fd_flags & 0x02),
        is_rx=rec.is_rx,
        channel=channel,
        dlc=rec.dlc,
        data=rec.data,
        check=False,
    )


# --------------------------------------------------------------------------- sources


def log_format(path: str | os.PathLike) -> str:
    """The extension that decides how ``path`` is read (``.log``, ``.asc``, ...; ``.gz`` peeled).

    Raises LogFormatError for an extension diagd does not read.
    """
    name = os.fspath(path)
    if name == STDIN:
        return ".log"
    suffixes = [s.lower() for s in Path(name).suffixes]
    ext = suffixes[-1] if suffixes else ""
    if ext == ".gz":
        ext = suffixes[-2] if len(suffixes) >= 2 else ""
        gz = True
    else:
        gz = False
    if ext not in SUPPORTED_EXTENSIONS or (gz and ext == ".db"):
        shown = "".join(suffixes[-2:] if gz else suffixes[-1:]) or "(none)"
        raise LogFormatError(
            f"cannot read {name}: unknown log format {shown}; supported: "
            f"{', '.join(SUPPORTED_EXTENSIONS)} (each but .db also gzipped, .gz), or - for stdin"
        )
    return ext


def _check_file(name: str) -> None:
    if not os.path.exists(name):
        raise LogFileError(f"log file not found: {name}")
    if os.path.isdir(name):
        raise LogFileError(f"log path is a directory, not a file: {name}")


def _source_name(source) -> str:
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        return "<stdin>" if name == STDIN else name
    return str(getattr(source, "name", "<stream>"))


def _python_can_reader(name: str, ext: str):
    _check_file(name)
    readers = {
        ".asc": can.ASCReader,
        ".blf": can.BLFReader,
        ".csv": can.CSVReader,
        ".trc": can.TRCReader,
        ".db": can.SqliteReader,
        ".mf4": can.MF4Reader,
    }
    cls = readers[ext]
    # absolute times, as the other formats give (ASC defaults to time since its start)
    kwargs = {"relative_timestamp": False} if ext == ".asc" else {}
    try:
        if name.lower().endswith(".gz"):
            binary = ext in (".blf", ".mf4")
            f = gzip.open(name, "rb" if binary else "rt")  # noqa: SIM115 (the reader closes it)
            return cls(f, **kwargs)
        return cls(name, **kwargs)
    except (ImportError, NotImplementedError) as exc:
        raise LogFormatError(
            f"cannot read {name}: {ext} needs an optional package ({exc})"
        ) from exc
    except OSError as exc:
        raise LogFileError(f"cannot open log file {name}: {exc.strerror or exc}") from exc
    except Exception as exc:
        raise LogError(f"cannot read {name} as {ext}: {exc}") from exc


def _is_candump(source) -> bool:
    if isinstance(source, (str, os.PathLike)):
        return log_format(source) == ".log"
    return True  # open streams are candump text


def _python_can_messages(
    source, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[can.Message]:
    name = os.fspath(source)
    reader = _python_can_reader(name, log_format(name))
    n = 0
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:  # python-can readers raise many types on bad records
                _report(
                    BadLine(
                        name, None, "", f"unreadable record after {n} frames: {exc}"[:200], "record"
                    ),
                    on_bad,
                    strict,
                    stats,
                )
                break  # a python-can reader cannot resume after an error
            n += 1
            stats.lines += 1
            stats.frames += 1
            yield msg
    finally:
        try:
            reader.stop()
        except Exception:
            pass


# --------------------------------------------------------------------------- can.Message view


def iter_log_frames(
    source,
    *,
    on_bad: OnBad | None = None,
    strict: bool = False,
    stats: LogStats | None = None,
) -> Iterator[can.Message]:
    """``can.Message`` objects from a log (path, ``-`` for stdin, or an open text stream).

    ``.log`` files, stdin and streams are candump ``-L`` text, checked line by line; other
    extensions go through python-can's readers. Bad lines go to ``on_bad`` (or raise
    LogLineError with ``strict=True``, after the frames before it) and are counted in ``stats``
    if given. An unknown extension (LogFormatError) or a missing file (LogFileError) raises
    here, at the call, not at the first ``next()``.
    """
    _check_source(source)
    stats = stats if stats is not None else LogStats()
    return _iter_log_frames(source, on_bad, strict, stats)


def _check_source(source) -> None:
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        log_format(name)
        if name != STDIN:
            _check_file(name)


def _iter_log_frames(source, on_bad, strict, stats) -> Iterator[can.Message]:
    stats.files += 1
    if not _is_candump(source):
        yield from _python_can_messages(source, on_bad, strict, stats)
        return
    for block in _candump_parsed(source, 0, stats):
        yield from _block_messages(block, on_bad, strict, stats)


def _shown(line: str) -> str:
    text = line.rstrip("\r\n")
    return text if len(text) <= _SHOWN_CHARS else text[:_SHOWN_CHARS] + "..."


# --------------------------------------------------------------------------- arrays


@dataclass(slots=True)
class FrameArrays:
    """Frames as equal-length numpy arrays (one element per frame, in log order).

    ``frame_id`` int64; ``data`` uint8 (n, 8), zero-padded or cut to 8 bytes; ``length``
    int64, the true data length; ``flags`` int64 of decoder FLAG_* bits; ``time_s`` float64, s;
    ``line_no`` int64, 1-based line (record for binary formats) in its file; ``source`` int64,
    index of the file in the list given.
    """

    frame_id: np.ndarray
    data: np.ndarray
    length: np.ndarray
    flags: np.ndarray
    time_s: np.ndarray
    line_no: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.frame_id.shape[0])

    @classmethod
    def concatenate(cls, parts: list[FrameArrays]) -> FrameArrays:
        if not parts:
            return _frame_arrays([], [], [], [], [], [], 0)
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__)
        )


def _frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index) -> FrameArrays:
    n = len(ids)
    data = np.frombuffer(bytes.fromhex("".join(hexes)), dtype=np.uint8).reshape(n, 8)
    return FrameArrays(
        frame_id=np.array(ids, dtype=np.int64),
        data=data,
        length=np.array(lengths, dtype=np.int64),
        flags=np.array(flags, dtype=np.int64),
        time_s=np.array(ts, dtype=np.float64),
        line_no=np.array(line_nos, dtype=np.int64),
        source=np.full(n, source_index, dtype=np.int64),
    )


_ZERO16 = "0" * 16

# Byte classes and hex values for the vectorized parser.
_IS_DIGIT = np.zeros(256, dtype=bool)
_IS_DIGIT[np.frombuffer(b"0123456789", np.uint8)] = True
_HEX_VALUE = np.full(256, -1, dtype=np.int16)
for _k, _c in enumerate(b"0123456789abcdef"):
    _HEX_VALUE[_c] = _k
for _k, _c in enumerate(b"ABCDEF", 10):
    _HEX_VALUE[_c] = _k
_IS_RT = np.zeros(256, dtype=bool)
_IS_RT[np.frombuffer(b"RrTt", np.uint8)] = True
_MIN_GROUP = 16  # lines of one length below this go the per-line way
_MAX_TEMPLATES = 4  # layouts tried per line length
_BLOCK_BYTES = 1 << 20


def _parse_fixed(rows: np.ndarray, template: re.Match) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Parse same-length lines laid out exactly like ``template`` (a ``_FAST_RE`` match).

    ``rows`` is a (k, L) uint8 array of the lines. Returns which rows follow the template
    byte for byte (same punctuation, channel and timestamp decimal point; digits where it has
    digits, hex where it has hex) and their fields. The rest go the per-line way, so this is
    only ever a faster route to what ``_FAST_RE`` would accept.
    """
    line = template.string.encode("ascii")
    L = len(line)
    t0, t1 = template.span(1)
    std = template.group(3) is not None
    i0, i1 = template.span(3 if std else 4)
    d0, d1 = template.span(5)
    rt = template.start(6) if template.group(6) is not None else -1
    variable = np.zeros(L, dtype=bool)
    ts_cols = np.array([c for c in range(t0, t1) if line[c] != 0x2E], dtype=np.int64)
    variable[ts_cols] = True
    variable[i0:i1] = True
    variable[d0:d1] = True
    if rt >= 0:
        variable[rt] = True
    fixed = np.flatnonzero(~variable)
    ok = (rows[:, fixed] == np.frombuffer(line, np.uint8)[fixed]).all(axis=1)
    digits = rows[:, ts_cols] - np.uint8(0x30)  # bytes below '0' wrap above 9
    ok &= digits.max(axis=1) <= 9
    # timestamp: all digits as one integer, then / 10**decimals; both exact below 2**53, so the
    # quotient is the correctly rounded value, the same double as float(text)
    weights = 10 ** np.arange(len(ts_cols) - 1, -1, -1, dtype=np.int64)
    scaled = digits.astype(np.int64) @ weights
    ok &= scaled < 2**53
    id_hex = np.take(_HEX_VALUE, rows[:, i0:i1])
    ok &= id_hex.min(axis=1) >= 0
    ok &= (rows[:, i0] <= 0x37) if std else (rows[:, i0] <= 0x31)  # '7' / '1', as _FAST_RE
    nbytes = (d1 - d0) // 2
    if nbytes:
        data_hex = np.take(_HEX_VALUE, rows[:, d0:d1])
        ok &= data_hex.min(axis=1) >= 0
    if rt >= 0:
        ok &= _IS_RT[rows[:, rt]]
    k = int(np.count_nonzero(ok))
    decimals = (t1 - 1 - line.index(b".", t0, t1)) if b"." in line[t0:t1] else 0
    ts = scaled[ok].astype(np.float64) / 10.0**decimals
    ids = id_hex[ok] @ (16 ** np.arange(i1 - i0 - 1, -1, -1, dtype=np.int64))
    data = np.zeros((k, 8), dtype=np.uint8)
    if nbytes:
        dv = data_hex[ok].reshape(k, nbytes, 2)
        data[:, :nbytes] = dv[:, :, 0] * 16 + dv[:, :, 1]
    return ok, {
        "rx": (rows[ok, rt] | 0x20) == 0x72 if rt >= 0 else np.ones(k, dtype=bool),  # r/R
        "ts": ts,
        "ids": ids,
        "flags": np.full(k, 0 if std else FLAG_EXTENDED, dtype=np.int64),
        "lengths": np.full(k, nbytes, dtype=np.int64),
        "data": data,
    }


def _ts_digits_ok(template: re.Match) -> bool:
    # digits must fit an int64 (and the value 2**53, checked per row)
    return len(template.group(1).replace(".", "")) <= 18


@dataclass(slots=True)
class _Block:
    """What one block of lines holds, in line order."""

    frames: FrameArrays
    bad: list[BadLine]  # in line order
    # for the can.Message view: per frame, the careful parser's record (None where the
    # vectorized route parsed it), and for those the channel and the R/T suffix
    records: list[_Record | None]
    channels: list[str]
    rx: list[bool]
    lines: int = 0
    skipped: int = 0
    vectorized: int = 0


def _parse_block(buf: bytes, line_no0: int, errors: str, name: str, source_index: int) -> _Block:
    """All frames and bad lines of a block of whole lines (``line_no0``: its first line)."""
    a = np.frombuffer(buf, dtype=np.uint8)
    ends = np.flatnonzero(a == 0x0A)
    if a.shape[0] and a[-1] != 0x0A:
        ends = np.append(ends, a.shape[0])
    n = ends.shape[0]
    starts = np.empty(n, dtype=np.int64)
    if n:
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
    cr = np.zeros(n, dtype=bool)
    nonempty = ends > starts
    cr[nonempty] = a[ends[nonempty] - 1] == 0x0D
    stops = ends - cr
    lens = stops - starts
    done = np.zeros(n, dtype=bool)
    ts = np.zeros(n, dtype=np.float64)
    ids = np.zeros(n, dtype=np.int64)
    flags = np.zeros(n, dtype=np.int64)
    lengths = np.zeros(n, dtype=np.int64)
    data = np.zeros((n, 8), dtype=np.uint8)
    channel_of: dict[int, str] = {}  # row -> channel, vectorized rows
    rx = np.ones(n, dtype=bool)
    vectorized = 0
    fast = _FAST_RE.fullmatch
    values, counts = np.unique(lens, return_counts=True)
    for L in values[(counts >= _MIN_GROUP) & (values >= 10)].tolist():
        rows_idx = np.flatnonzero(lens == L)
        # row gather through a sliding window: one L-byte copy per line, no index matrix
        rows = np.lib.stride_tricks.sliding_window_view(a, L)[starts[rows_idx]]
        for _ in range(_MAX_TEMPLATES):
            if rows_idx.shape[0] < _MIN_GROUP:
                break
            template = None
            for j in range(min(8, rows_idx.shape[0])):
                m = fast(rows[j].tobytes().decode("ascii", "replace"))
                if m is not None and _ts_digits_ok(m):
                    template = m
                    break
            if template is None:
                break
            ok, f = _parse_fixed(rows, template)
            hit = rows_idx[ok]
            vectorized += hit.shape[0]
            done[hit] = True
            channel_of.update(dict.fromkeys(hit.tolist(), template.group(2)))
            if template.group(6) is not None:
                rx[hit] = f["rx"]
            ts[hit] = f["ts"]
            ids[hit] = f["ids"]
            flags[hit] = f["flags"]
            lengths[hit] = f["lengths"]
            data[hit] = f["data"]
            if ok.all():
                break
            rest = ~ok
            rest[: j + 1] = False  # rows up to the template: failed _FAST_RE, or the template
            # row itself, parsed or left to the per-line parser (so each round makes progress)
            rows_idx, rows = rows_idx[rest], rows[rest]
    keep = done.copy()
    skipped = 0
    bad: list[BadLine] = []
    recs: dict[int, _Record] = {}
    for i in np.flatnonzero(~done).tolist():
        line = buf[starts[i] : stops[i]].decode("utf-8", errors)
        try:
            rec = _parse_line(line)
        except _Bad as exc:
            bad.append(BadLine(name, line_no0 + i, _shown(line), str(exc), exc.code))
            continue
        if rec is None:
            skipped += 1
            continue
        keep[i] = True
        recs[i] = rec
        ts[i] = rec.timestamp
        ids[i] = rec.frame_id
        flags[i] = rec.flags
        lengths[i] = len(rec.data)
        d = rec.data[:8]
        data[i, : len(d)] = np.frombuffer(d, dtype=np.uint8)
    idx = np.flatnonzero(keep)
    rows = idx.tolist()
    frames = FrameArrays(
        frame_id=ids[idx],
        data=data[idx],
        length=lengths[idx],
        flags=flags[idx],
        time_s=ts[idx],
        line_no=idx + line_no0,
        source=np.full(idx.shape[0], source_index, dtype=np.int64),
    )
    block = _Block(
        frames=frames,
        bad=bad,
        records=[recs.get(i) for i in rows],
        channels=[channel_of.get(i, "") for i in rows],
        rx=rx[idx].tolist(),
    )
    block.lines, block.skipped, block.vectorized = n, skipped, vectorized
    return block


def _candump_blocks(source) -> tuple[Iterator[bytes], str, Callable[[], None]]:
    """Blocks of whole lines (bytes) from a candump source, the decode error mode, a closer."""
    if isinstance(source, (str, os.PathLike)) and os.fspath(source) != STDIN:
        name = os.fspath(source)
        _check_file(name)
        try:
            f = gzip.open(name, "rb") if name.lower().endswith(".gz") else open(name, "rb")  # noqa: SIM115
        except OSError as exc:
            raise LogFileError(f"cannot open log file {name}: {exc.strerror or exc}") from exc
        return _byte_blocks(f.read), "replace", f.close
    stream = sys.stdin if isinstance(source, (str, os.PathLike)) else source  # "-" or a stream
    buffer = getattr(stream, "buffer", None)
    if buffer is not None and hasattr(buffer, "read"):
        # read1: what the pipe has now, so `candump -L | diagd replay -` is not held back
        return _byte_blocks(getattr(buffer, "read1", buffer.read)), "replace", lambda: None
    if isinstance(stream, io.IOBase) and not isinstance(stream, io.TextIOBase):
        raise LogError("candump streams must be opened in text mode")

    def read_text(n: int) -> bytes:
        # text streams: keep every character through the round trip for the bad-line text
        return stream.read(n).encode("utf-8", "surrogatepass")

    return _byte_blocks(read_text), "surrogatepass", lambda: None


def _byte_blocks(read: Callable[[int], bytes]) -> Iterator[bytes]:
    rest = b""
    while True:
        chunk = read(_BLOCK_BYTES)
        if not chunk:
            if rest:
                yield rest
            return
        chunk = rest + chunk
        cut = chunk.rfind(b"\n") + 1
        if cut == 0:
            rest = chunk
            continue
        rest = chunk[cut:]
        yield chunk[:cut]


def _candump_parsed(source, source_index: int, stats: LogStats) -> Iterator[_Block]:
    name = _source_name(source)
    blocks, errors, close = _candump_blocks(source)
    line_no = 1
    try:
        for buf in blocks:
            block = _parse_block(buf, line_no, errors, name, source_index)
            line_no += block.lines
            stats.lines += block.lines
            stats.skipped += block.skipped
            stats.vectorized += block.vectorized
            yield block
    finally:
        close()


def _candump_chunks(
    source, source_index: int, chunk: int, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[FrameArrays]:
    for block in _candump_parsed(source, source_index, stats):
        frames = block.frames
        if block.bad:
            if strict:  # frames before the bad line first, as line by line
                first = block.bad[0].line_no
                before = int(np.searchsorted(frames.line_no, first))
                if before:
                    stats.frames += before
                    yield _slice(frames, 0, before)
            for bad in block.bad:
                _report(bad, on_bad, strict, stats)
        stats.frames += len(frames)
        for k in range(0, len(frames), chunk):
            yield frames if len(frames) <= chunk else _slice(frames, k, k + chunk)


def _block_messages(
    block: _Block, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[can.Message]:
    """The block's frames as can.Message objects, bad lines reported in line order."""
    f = block.frames
    message = can.Message
    bad = block.bad
    next_bad = bad[0].line_no if bad else None
    k_bad = 0
    blob = f.data.tobytes()  # slicing bytes is much cheaper than slicing numpy rows
    chan = {c: (int(c) if c.isdigit() else c) for c in set(block.channels)}
    for i, (ts, fid, fl, n, line_no, rec, ch, rx) in enumerate(
        zip(
            f.time_s.tolist(),
            f.frame_id.tolist(),
            f.flags.tolist(),
            f.length.tolist(),
            f.line_no.tolist(),
            block.records,
            block.channels,
            block.rx,
            strict=True,
        )
    ):
        while next_bad is not None and next_bad < line_no:
            _report(bad[k_bad], on_bad, strict, stats)
            k_bad += 1
            next_bad = bad[k_bad].line_no if k_bad < len(bad) else None
        stats.frames += 1
        if rec is not None:
            yield _message(rec)
        else:
            yield message(
                timestamp=ts,
                arbitration_id=fid,
                is_extended_id=fl == FLAG_EXTENDED,
                channel=chan[ch],
                data=blob[8 * i : 8 * i + n],
                is_rx=rx,
            )
    for b in bad[k_bad:]:
        _report(b, on_bad, strict, stats)


def _slice(frames: FrameArrays, a: int, b: int) -> FrameArrays:
    return FrameArrays(*(getattr(frames, f)[a:b] for f in FrameArrays.__dataclass_fields__))


def _message_chunks(
    source, source_index: int, chunk: int, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[FrameArrays]:
    ts, ids, flags, lengths, hexes, line_nos = [], [], [], [], [], []
    inner = LogStats()
    for n, msg in enumerate(_python_can_messages(source, on_bad, strict, inner), 1):
        f = 0
        if msg.is_extended_id:
            f |= FLAG_EXTENDED
        if msg.is_remote_frame:
            f |= FLAG_REMOTE
        if msg.is_error_frame:
            f |= FLAG_ERROR
        if msg.is_fd:
            f |= FLAG_FD
        d = bytes(msg.data or b"")
        ts.append(float(msg.timestamp))
        ids.append(int(msg.arbitration_id))
        flags.append(f)
        lengths.append(len(d))
        hexes.append((d[:8].hex() + _ZERO16)[:16])
        line_nos.append(n)
        if len(ids) >= chunk:
            stats.frames += len(ids)
            yield _frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index)
            ts, ids, flags, lengths, hexes, line_nos = [], [], [], [], [], []
    stats.lines += inner.lines
    stats.bad_lines += inner.bad_lines
    for k, v in inner.bad_by_reason.items():
        stats.bad_by_reason[k] = stats.bad_by_reason.get(k, 0) + v
    if ids:
        stats.frames += len(ids)
        yield _frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index)


def _as_list(paths) -> list:
    if isinstance(paths, (str, os.PathLike)) or hasattr(paths, "read"):
        return [paths]
    return list(paths)


def iter_frame_arrays(
    paths,
    *,
    on_bad: OnBad | None = None,
    strict: bool = False,
    stats: LogStats | None = None,
    chunk_frames: int = 65536,
) -> Iterator[FrameArrays]:
    """Frames of one or more logs as :class:`FrameArrays` chunks of at most ``chunk_frames``.

    ``paths``: a path, ``-``, an open text stream, or a list of them. All files are checked
    (format and existence) before any is read.
    """
    sources = _as_list(paths)
    for s in sources:
        _check_source(s)
    stats = stats if stats is not None else LogStats()
    return _iter_frame_arrays(sources, on_bad, strict, stats, chunk_frames)


def _iter_frame_arrays(sources, on_bad, strict, stats, chunk_frames) -> Iterator[FrameArrays]:
    for k, s in enumerate(sources):
        stats.files += 1
        if _is_candump(s):
            yield from _candump_chunks(s, k, chunk_frames, on_bad, strict, stats)
        else:
            yield from _message_chunks(s, k, chunk_frames, on_bad, strict, stats)


def read_frames(paths, **kwargs) -> tuple[FrameArrays, LogStats]:
    """All frames of one or more logs as one :class:`FrameArrays`, and the reading counters."""
    stats = LogStats()
    parts = list(iter_frame_arrays(paths, stats=stats, **kwargs))
    return FrameArrays.concatenate(parts), stats


@dataclass(slots=True)
class ReadStats:
    """What :func:`read_samples` counted: the log side and the frame-check side."""

    log: LogStats
    decoder: DecoderStats

    @property
    def bad_lines(self) -> int:
        return self.log.bad_lines

    @property
    def samples(self) -> int:
        return self.decoder.samples


def iter_sample_arrays(
    paths,
    *,
    decoder: FrameDecoder,
    on_bad: OnBad | None = None,
    strict: bool = False,
    stats: LogStats | None = None,
    chunk_frames: int = 65536,
) -> Iterator[SampleArrays]:
    """Samples of one or more logs, chunk by chunk, through ``decoder`` (its state carries on).

    ``SampleArrays.frame_index`` counts frames over all the logs from the decoder's current
    frame count. Logs are taken as one continuous recording: pairing and counter continuity run
    across file boundaries (a counter jump there is counted, nothing else happens).
    """
    for frames in iter_frame_arrays(
        paths, on_bad=on_bad, strict=strict, stats=stats, chunk_frames=chunk_frames
    ):
        samples, _ = decoder.decode_arrays(
            frames.frame_id,
            frames.data,
            frames.time_s,
            lengths=frames.length,
            flags=frames.flags,
        )
        yield samples


def read_samples(
    paths,
    db=None,
    *,
    strict: bool = False,
    on_bad: OnBad | None = None,
    decoder: FrameDecoder | None = None,
    limits=None,
) -> tuple[SampleArrays, ReadStats]:
    """Decode one or more logs into sample arrays.

    Parameters
    ----------
    paths: a log path, ``-`` (stdin), an open candump text stream, or a list of them.
    db: cantools database for a new decoder (default: the shipped DBC).
    strict: raise LogLineError at the first bad line instead of skipping it.
    on_bad: called with each :class:`BadLine`.
    decoder: a :class:`FrameDecoder` to use (and update) instead of a new one.
    limits: plausibility limits for a new decoder (see FrameDecoder).

    Returns
    -------
    (samples, stats): ``samples`` is a :class:`diagd.can.decoder.SampleArrays` (``len()`` samples;
    float64 ``time_s`` [s], ``map_kpa``, ``mat_degc``, ``speed_rpm``, ``throttle_deg``,
    ``fuel_gps``; uint8 ``counter``; bool ``counter_jump``; int64 ``frame_index``), ``stats`` a
    :class:`ReadStats` (``stats.log``: lines, frames, bad lines; ``stats.decoder``: accepted,
    ignored, rejected by reason, samples). Frames that fail a check never become samples.
    """
    dec = decoder if decoder is not None else FrameDecoder(db, limits=limits)
    log_stats = LogStats()
    parts = list(
        iter_sample_arrays(paths, decoder=dec, on_bad=on_bad, strict=strict, stats=log_stats)
    )
    return SampleArrays.concatenate(parts), ReadStats(log=log_stats, decoder=dec.stats)


__all__ = [
    "SUPPORTED_EXTENSIONS",
    "BadLine",
    "FrameArrays",
    "LogError",
    "LogFileError",
    "LogFormatError",
    "LogLineError",
    "LogStats",
    "ReadStats",
    "iter_frame_arrays",
    "iter_log_frames",
    "iter_sample_arrays",
    "log_format",
    "parse_candump_line",
    "read_frames",
    "read_samples",
]
