"""Reading CAN logs: which reader a log needs, opening it, and frames out as ``can.Message``.

:data:`LOG_READERS` is the one table of formats by file suffix (as python-can's
``MESSAGE_READERS``): ``.log`` is candump ``-L`` text, parsed here line by line
(:mod:`diagd.can.candump`, :mod:`diagd.can.candump_blocks`); the others go through
python-can's readers. Any of them may be gzipped (``.gz``) but ``.db``. Standard input (``-``)
and open text streams are candump text.

Every candump line is checked on its own; a bad line is reported as a
:class:`~diagd.can.logerrors.BadLine` (path, 1-based line number, text, reason) through
``on_bad``, counted and skipped, or, with ``strict=True``, raises
:class:`~diagd.can.logerrors.LogLineError` at the first one.

Two ways out: :func:`iter_log_frames` here yields ``can.Message`` objects (any format), and
:mod:`diagd.can.bulk` builds numpy arrays in chunks and decodes them with
:meth:`diagd.can.decoder.FrameDecoder.decode_arrays` (the fast path for replay and training).
"""

from __future__ import annotations

import io
import os
import sys
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, NamedTuple

from diagd.can.candump import record_message
from diagd.can.candump_blocks import Block, byte_blocks, line_groups, parse_block
from diagd.can.checks import FLAG_EXTENDED
from diagd.can.logerrors import (
    BadLine,
    LogError,
    LogFileError,
    LogFormatError,
    LogStats,
    OnBad,
    report_bad,
)
from diagd.lazylog import LazyLogger

if TYPE_CHECKING:
    import can

logger = LazyLogger(__name__)

STDIN = "-"
# A .gz is read as long as it expands like a CAN log: after its first GZIP_FREE_BYTES out, no
# more than GZIP_MAX_RATIO times the compressed bytes read so far (candump text compresses
# ~5:1, constant frames at a steady rate ~19:1; a zip bomb ~1000:1), and never more than
# GZIP_MAX_BYTES in all. Beyond, LogError, before the memory or the time is spent.
GZIP_FREE_BYTES = 1 << 20
GZIP_MAX_RATIO = 50
GZIP_MAX_BYTES = 64 << 30


class LogReader(NamedTuple):
    """How one log format is read."""

    # python-can's reader class, by name (python-can is imported only to read such a log);
    # None: candump -L text, parsed here
    python_can: str | None
    binary: bool = False  # a gzipped log is opened in binary mode (else text)
    gzip: bool = True  # may be gzipped
    kwargs: Mapping[str, Any] = MappingProxyType({})  # for the reader


LOG_READERS: dict[str, LogReader] = {
    ".log": LogReader(None),
    # absolute times, as the other formats give (ASC defaults to time since its start)
    ".asc": LogReader("ASCReader", kwargs={"relative_timestamp": False}),
    ".blf": LogReader("BLFReader", binary=True),
    ".csv": LogReader("CSVReader"),
    ".trc": LogReader("TRCReader"),
    ".mf4": LogReader("MF4Reader", binary=True),
    ".db": LogReader("SqliteReader", gzip=False),
}
SUPPORTED_EXTENSIONS: tuple[str, ...] = tuple(LOG_READERS)
CANDUMP_EXTENSIONS: tuple[str, ...] = tuple(e for e, r in LOG_READERS.items() if not r.python_can)
PYTHON_CAN_EXTENSIONS: tuple[str, ...] = tuple(e for e, r in LOG_READERS.items() if r.python_can)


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
    if ext not in LOG_READERS or (gz and not LOG_READERS[ext].gzip):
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


def check_source(source) -> None:
    """LogFormatError or LogFileError now, for a path that cannot be read (streams pass)."""
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        log_format(name)
        if name != STDIN:
            _check_file(name)


def sources_of(paths) -> list:
    """``paths`` as a list: one path, ``-`` or stream, or a list of them."""
    if isinstance(paths, (str, os.PathLike)) or hasattr(paths, "read"):
        return [paths]
    return list(paths)


def _source_name(source) -> str:
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        return "<stdin>" if name == STDIN else name
    return str(getattr(source, "name", "<stream>"))


def is_candump(source) -> bool:
    """True for sources read as candump text: ``.log`` files, stdin and open streams."""
    if isinstance(source, (str, os.PathLike)):
        return LOG_READERS[log_format(source)].python_can is None
    return True  # open streams are candump text


class BoundedGzip(io.RawIOBase):
    """The content of a ``.gz`` file, with LogError where it expands as no CAN log does."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.out = 0  # bytes decompressed so far
        import gzip  # only for .gz logs

        self._raw = open(name, "rb")  # noqa: SIM115 (closed with this object)
        self._gz = gzip.GzipFile(fileobj=self._raw, mode="rb")

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        n = self._gz.readinto(b)
        self.out += n
        if self.out > GZIP_FREE_BYTES:
            read = self._raw.tell()  # compressed bytes consumed (to within the reader's buffer)
            if self.out > GZIP_MAX_BYTES or self.out > GZIP_FREE_BYTES + GZIP_MAX_RATIO * read:
                raise LogError(
                    f"cannot read {self.name}: it expands to more than {self.out >> 20} MiB from "
                    f"{read >> 10} KiB (over {GZIP_MAX_RATIO}:1, or over "
                    f"{GZIP_MAX_BYTES >> 30} GiB): not a CAN log (a decompression bomb?)"
                )
        return n

    def close(self) -> None:
        if not self.closed:
            try:
                self._gz.close()
            finally:
                self._raw.close()
        super().close()


def open_gzip(name: str, text: bool = False):
    """A ``.gz`` log opened for reading through :class:`BoundedGzip` (binary or text)."""
    f = io.BufferedReader(BoundedGzip(name), buffer_size=1 << 16)
    return io.TextIOWrapper(f) if text else f


# --------------------------------------------------------------------------- python-can formats


def _python_can_reader(name: str, ext: str):
    _check_file(name)
    fmt = LOG_READERS[ext]
    if fmt.python_can is None:
        raise LogFormatError(f"cannot read {name}: {ext} is candump text, not a python-can format")
    import can

    cls, kwargs = getattr(can, fmt.python_can), dict(fmt.kwargs)
    try:
        if name.lower().endswith(".gz"):
            f = open_gzip(name, text=not fmt.binary)
            return cls(f, **kwargs)
        return cls(name, **kwargs)
    except LogError:
        raise
    except (ImportError, NotImplementedError) as exc:
        raise LogFormatError(
            f"cannot read {name}: {ext} needs an optional package ({exc})"
        ) from exc
    except OSError as exc:
        raise LogFileError(f"cannot open log file {name}: {exc.strerror or exc}") from exc
    except Exception as exc:
        raise LogError(f"cannot read {name} as {ext}: {exc}") from exc


def python_can_messages(
    source, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[can.Message]:
    """The messages of a log in a python-can format; an unreadable record ends it (a BadLine)."""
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
            except LogError:  # the log as a whole (a .gz that expands too far): not a record
                raise
            except Exception as exc:  # python-can readers raise many types on bad records
                logger.debug("%s: unreadable record after %d frames", name, n, exc_info=True)
                report_bad(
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
            logger.debug("%s: closing the python-can reader failed", name, exc_info=True)


# --------------------------------------------------------------------------- candump text


def _candump_blocks(source) -> tuple[Iterator[bytes], str, Callable[[], None]]:
    """Blocks of whole lines (bytes) from a candump source, the decode error mode, a closer."""
    if isinstance(source, (str, os.PathLike)) and os.fspath(source) != STDIN:
        name = os.fspath(source)
        _check_file(name)
        try:
            f = open_gzip(name) if name.lower().endswith(".gz") else open(name, "rb")  # noqa: SIM115
        except OSError as exc:
            raise LogFileError(f"cannot open log file {name}: {exc.strerror or exc}") from exc
        return byte_blocks(f.read), "replace", f.close
    stream = sys.stdin if isinstance(source, (str, os.PathLike)) else source  # "-" or a stream
    buffer = getattr(stream, "buffer", None)
    if buffer is not None and hasattr(buffer, "read"):
        # read1: what the pipe has now, so `candump -L | diagd replay -` is not held back
        return byte_blocks(getattr(buffer, "read1", buffer.read)), "replace", lambda: None
    if isinstance(stream, io.IOBase) and not isinstance(stream, io.TextIOBase):
        raise LogError("candump streams must be opened in text mode")

    def read_text(n: int) -> bytes:
        # text streams: keep every character through the round trip for the bad-line text
        return stream.read(n).encode("utf-8", "surrogatepass")

    return byte_blocks(read_text), "surrogatepass", lambda: None


def candump_parsed(source, source_index: int, stats: LogStats) -> Iterator[Block]:
    """The parsed blocks of a candump source, line counters kept in ``stats``."""
    name = _source_name(source)
    blocks, errors, close = _candump_blocks(source)
    line_no = 1
    try:
        for buf in (part for whole in blocks for part in line_groups(whole)):
            block = parse_block(buf, line_no, errors, name, source_index)
            line_no += block.lines
            stats.lines += block.lines
            stats.skipped += block.skipped
            stats.vectorized += block.vectorized
            yield block
    finally:
        close()


def _block_messages(
    block: Block, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[can.Message]:
    """The block's frames as can.Message objects, bad lines reported in line order."""
    f = block.frames
    import can

    message = can.Message
    bad = block.iter_bad()
    next_bad = next(bad, None)
    blob = f.data.tobytes()  # slicing bytes is much cheaper than slicing numpy rows
    channels = block.channels
    chan = {c: (int(c) if c.isdigit() else c) for c in set(channels)}
    for i, (ts, fid, fl, n, line_no, rec, ch, rx) in enumerate(
        zip(
            f.time_s.tolist(),
            f.frame_id.tolist(),
            f.flags.tolist(),
            f.length.tolist(),
            f.line_no.tolist(),
            block.records,
            channels,
            block.rx,
            strict=True,
        )
    ):
        while next_bad is not None and next_bad.line_no < line_no:
            report_bad(next_bad, on_bad, strict, stats)
            next_bad = next(bad, None)
        stats.frames += 1
        if rec is not None:
            yield record_message(rec)
        else:
            yield message(
                timestamp=ts,
                arbitration_id=fid,
                is_extended_id=fl == FLAG_EXTENDED,
                channel=chan[ch],
                data=blob[8 * i : 8 * i + n],
                is_rx=rx,
            )
    while next_bad is not None:
        report_bad(next_bad, on_bad, strict, stats)
        next_bad = next(bad, None)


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
    check_source(source)
    stats = stats if stats is not None else LogStats()
    return _iter_log_frames(source, on_bad, strict, stats)


def _iter_log_frames(source, on_bad, strict, stats) -> Iterator[can.Message]:
    stats.files += 1
    if not is_candump(source):
        yield from python_can_messages(source, on_bad, strict, stats)
        return
    for block in candump_parsed(source, 0, stats):
        yield from _block_messages(block, on_bad, strict, stats)


__all__ = [
    "LOG_READERS",
    "STDIN",
    "SUPPORTED_EXTENSIONS",
    "LogReader",
    "iter_log_frames",
    "log_format",
]
