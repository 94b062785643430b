"""candump ``-L`` text, one line at a time: the careful parser that names what is wrong.

python-can's ``CanutilsLogReader`` silently mis-parses odd hex, timestamps without parentheses
and controller-error frames, and a single garbage line aborts its iteration (each case is a
test in ``tests/can/test_logs.py``). Here every line is checked on its own: a good line
becomes a :class:`CandumpRecord`, a bad one raises :class:`LineProblem` with a message for
people and a short code (``timestamp``, ``odd_hex``, ``id``, ...).

Accepted candump ``-L`` lines (``candump -L``, ``candump -L -x`` and python-can's writer)::

    (1436509052.250713) vcan0 100#0011223344556677       data frame, 3-digit (standard) ID
    (1436509052.250713) vcan0 100#0011223344556677 R     python-can writer / candump -x: R or T
    (1436509052.250713) vcan0 00000123#00                extended ID (8 digits)
    (1436509052.250713) vcan0 123#R   123#R5             remote frame (optional DLC)
    (1436509052.250713) vcan0 123##1001122               CAN FD: flags digit, then data
    (1436509052.250713) vcan0 20000080#0000000000000000  error frame (error flag in the ID)
    (1436509052.250713) vcan0 123#0011223344556677_C     8 bytes with a raw DLC 9..F

Blank lines and lines starting with ``#`` are skipped silently (:func:`parse_record` gives
None). :data:`FAST_RE` matches the common case, a classic data frame, in one go; the
vectorized block parser (:mod:`diagd.can.candump_blocks`) accepts exactly what it accepts.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, NamedTuple

from diagd.can.checks import FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE

if TYPE_CHECKING:
    import can

MAX_LINE_CHARS = 512  # longest sane candump line is ~160 chars (CAN FD, 64 bytes)
# Readers keep at most this many bytes of a line (the rest up to its newline is skipped unread
# into memory): a longer line is one bad line "too_long", whatever its length.
MAX_LINE_BYTES = 4096
GARBAGE_REASON = "not a candump -L line (expected '(seconds.micros) channel id#data')"

_CAN_ERR_FLAG = 0x20000000
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

# The common case (a classic data frame), matched in one go; anything else goes to the
# careful parser, which names the problem. ASCII-only classes: \d and \S would let Unicode in.
FAST_RE = re.compile(
    r"\(([0-9]+(?:\.[0-9]+)?)\) ([!-~]+) "
    r"(?:([0-7][0-9A-Fa-f]{2})|([01][0-9A-Fa-f]{7}))#((?:[0-9A-Fa-f]{2}){0,8})(?: ([RrTt]))?"
)
_TS_RE = re.compile(r"\(([0-9]+(?:\.[0-9]+)?)\)")
_NUMBER_RE = re.compile(r"[0-9]+(?:\.[0-9]*)?")
_HEX_RE = re.compile(r"[0-9A-Fa-f]*")


class LineProblem(Exception):
    """Why a line is bad: ``str()`` the message, ``.code`` the short kind."""

    def __init__(self, message: str, code: str) -> None:
        super().__init__(message)
        self.code = code


class CandumpRecord(NamedTuple):
    """One good candump line's frame."""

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
        raise LineProblem(f"bad character {bad!r} in {what}", "characters")
    if len(text) % 2:
        raise LineProblem(f"odd number of hex digits ({len(text)}) in {what}", "odd_hex")
    return bytes.fromhex(text)


def parse_candump_line(line: str) -> can.Message | None:
    """Parse one candump ``-L`` line; None for blank/comment lines; ValueError says why not."""
    try:
        rec = parse_record(line)
    except LineProblem as exc:
        raise ValueError(str(exc)) from None
    return None if rec is None else record_message(rec)


def parse_record(line: str) -> CandumpRecord | None:
    """The frame of one line; None for blank/comment lines; LineProblem says what is wrong."""
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    if len(text) > MAX_LINE_CHARS:
        n = len(text) if len(text) <= MAX_LINE_BYTES else f"more than {MAX_LINE_BYTES}"
        raise LineProblem(f"line too long ({n} characters, at most {MAX_LINE_CHARS})", "too_long")
    if not text.isascii() or not text.isprintable():
        bad = next(c for c in text if not (c.isascii() and c.isprintable()))
        raise LineProblem(f"bad character {bad!r}", "characters")
    parts = text.split()
    if not parts[0].startswith("("):
        if len(parts) >= 3 and _NUMBER_RE.fullmatch(parts[0]) and "#" in parts[2]:
            raise LineProblem(
                "timestamp not in parentheses (expected '(seconds.micros) channel id#data')",
                "parentheses",
            )
        raise LineProblem(GARBAGE_REASON, "garbage")
    if len(parts) not in (3, 4):
        raise LineProblem(
            f"expected 3 or 4 fields '(time) channel id#data [R|T]', got {len(parts)}", "fields"
        )
    ts_s, channel, frame = parts[0], parts[1], parts[2]
    is_rx = True
    if len(parts) == 4:
        if parts[3] not in ("R", "T", "r", "t"):
            raise LineProblem(f"unexpected trailing field {parts[3]!r} (only R or T)", "fields")
        is_rx = parts[3] in ("R", "r")
    if not ts_s.endswith(")"):
        raise LineProblem("timestamp not in parentheses (missing ')')", "parentheses")
    m = _TS_RE.fullmatch(ts_s)
    if m is None:
        raise LineProblem(f"timestamp {ts_s[1:-1]!r} is not a number of seconds", "timestamp")
    timestamp = float(m.group(1))
    if "#" not in frame:
        raise LineProblem("frame has no '#' between ID and data", "fields")
    id_s, data_s = frame.split("#", 1)
    if not id_s:
        raise LineProblem("empty CAN ID", "id")
    if not _HEX_RE.fullmatch(id_s):
        raise LineProblem(f"CAN ID {id_s!r} is not hexadecimal", "id")
    if len(id_s) == 3:
        flags, fid = 0, int(id_s, 16)
        if fid > 0x7FF:
            raise LineProblem(f"standard CAN ID 0x{fid:03X} above 0x7FF", "id")
    elif len(id_s) == 8:
        raw_id = int(id_s, 16)
        if raw_id & _CAN_ERR_FLAG:
            flags, fid = FLAG_ERROR, raw_id & 0x1FFFFFFF
        elif raw_id > 0x1FFFFFFF:
            raise LineProblem(f"extended CAN ID 0x{raw_id:08X} above 0x1FFFFFFF", "id")
        else:
            flags, fid = FLAG_EXTENDED, raw_id
    else:
        raise LineProblem(f"CAN ID {id_s!r} has {len(id_s)} digits (3 standard, 8 extended)", "id")
    fd_flags = 0
    if data_s.startswith("##"):
        raise LineProblem("CAN XL frames are not supported", "kind")
    if data_s.startswith("#"):  # CAN FD: one flags digit, then data
        if flags & FLAG_ERROR:
            raise LineProblem("CAN FD error frame", "kind")
        if len(data_s) < 2:
            raise LineProblem("CAN FD frame without its flags digit", "fd")
        if data_s[1] not in "0123456789abcdefABCDEF":
            raise LineProblem(f"CAN FD flags {data_s[1]!r} not a hex digit", "fd")
        fd_flags = int(data_s[1], 16)
        data = _hex_bytes(data_s[2:], "CAN FD data")
        if len(data) not in _FD_LENGTHS:
            raise LineProblem(f"CAN FD frame of {len(data)} bytes (not a valid FD length)", "fd")
        return CandumpRecord(
            timestamp, channel, fid, flags | FLAG_FD, data, len(data), is_rx, fd_flags
        )
    if data_s[:1] in ("R", "r"):
        if flags & FLAG_ERROR:
            raise LineProblem("remote error frame", "kind")
        rest = data_s[1:]
        if rest and not (len(rest) == 1 and rest in "012345678"):
            raise LineProblem(f"remote frame DLC {rest!r} not 0..8", "dlc")
        dlc = int(rest) if rest else 0
        return CandumpRecord(timestamp, channel, fid, flags | FLAG_REMOTE, b"", dlc, is_rx)
    if "_" in data_s:  # len8_dlc: 8 data bytes and the raw DLC 9..F
        data_s, _, raw_dlc = data_s.partition("_")
        if len(raw_dlc) != 1 or raw_dlc not in "9ABCDEFabcdef":
            raise LineProblem(f"raw DLC suffix _{raw_dlc} not _9.._F", "dlc")
        data = _hex_bytes(data_s, "data")
        if len(data) != 8:
            raise LineProblem(f"raw DLC suffix on a frame of {len(data)} bytes (needs 8)", "dlc")
        return CandumpRecord(timestamp, channel, fid, flags, data, 8, is_rx)
    data = _hex_bytes(data_s, "data")
    if len(data) > 8:
        raise LineProblem(f"classic CAN frame of {len(data)} bytes (max 8)", "length")
    return CandumpRecord(timestamp, channel, fid, flags, data, len(data), is_rx)


def record_message(rec: CandumpRecord) -> can.Message:
    """The record as a ``can.Message`` (channel an int when it is all digits)."""
    import can  # here: the bulk path (numpy arrays) never builds a can.Message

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


__all__ = [
    "FAST_RE",
    "GARBAGE_REASON",
    "MAX_LINE_BYTES",
    "MAX_LINE_CHARS",
    "CandumpRecord",
    "LineProblem",
    "parse_candump_line",
    "parse_record",
    "record_message",
]
