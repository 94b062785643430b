"""Logs in bulk: frames as numpy arrays in chunks, decoded by the batch path into samples.

:func:`read_frames` / :func:`iter_frame_arrays` give a log's frames as
:class:`~diagd.can.arrays.FrameArrays` (candump text through the vectorized block parser, the
python-can formats message by message); :func:`read_samples` / :func:`iter_sample_arrays`
decode them with :meth:`diagd.can.decoder.FrameDecoder.decode_arrays` (the fast path for
replay and training). Bad lines are reported and counted as in :mod:`diagd.can.logs`, at the
same line numbers, and with ``strict=True`` after the frames before them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from diagd.can.arrays import FrameArrays, SampleArrays, frame_arrays, slice_frames
from diagd.can.checks import FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, DecoderStats
from diagd.can.decoder import FrameDecoder
from diagd.can.logerrors import SHOWN_BAD_LINES, LogStats, OnBad, report_bad
from diagd.can.logs import (
    candump_parsed,
    check_source,
    is_candump,
    iter_log_frames,
    python_can_messages,
    sources_of,
)

if TYPE_CHECKING:  # imported where a vehicle's map is decoded: replay of engine.dbc never needs it
    from diagd.can.mapped import MappedDecoder

_ZERO16 = "0" * 16


def _candump_chunks(
    source, source_index: int, chunk: int, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[FrameArrays]:
    for block in candump_parsed(source, source_index, stats):
        frames = block.frames
        if block.n_bad:
            if strict:  # frames before the bad line first, as line by line
                before = int(np.searchsorted(frames.line_no, block.bad_line_no[0]))
                if before:
                    stats.frames += before
                    yield slice_frames(frames, 0, before)
            for bad in block.iter_bad():  # each BadLine made, reported and let go
                report_bad(bad, on_bad, strict, stats)
        stats.frames += len(frames)
        for k in range(0, len(frames), chunk):
            yield frames if len(frames) <= chunk else slice_frames(frames, k, k + chunk)


def _message_chunks(
    source, source_index: int, chunk: int, on_bad: OnBad | None, strict: bool, stats: LogStats
) -> Iterator[FrameArrays]:
    ts, ids, flags, lengths, hexes, line_nos = [], [], [], [], [], []
    inner = LogStats()
    for n, msg in enumerate(python_can_messages(source, on_bad, strict, inner), 1):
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
            yield frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index)
            ts, ids, flags, lengths, hexes, line_nos = [], [], [], [], [], []
    stats.lines += inner.lines
    stats.bad_lines += inner.bad_lines
    for k, v in inner.bad_by_reason.items():
        stats.bad_by_reason[k] = stats.bad_by_reason.get(k, 0) + v
    stats.shown.extend(inner.shown[: max(SHOWN_BAD_LINES - len(stats.shown), 0)])
    if ids:
        stats.frames += len(ids)
        yield frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index)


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
    sources = sources_of(paths)
    for s in sources:
        check_source(s)
    stats = stats if stats is not None else LogStats()
    return _iter_frame_arrays(sources, on_bad, strict, stats, chunk_frames)


def _iter_frame_arrays(sources, on_bad, strict, stats, chunk_frames) -> Iterator[FrameArrays]:
    for k, s in enumerate(sources):
        stats.files += 1
        if is_candump(s):
            yield from _candump_chunks(s, k, chunk_frames, on_bad, strict, stats)
        else:
            yield from _message_chunks(s, k, chunk_frames, on_bad, strict, stats)


def read_frames(paths, **kwargs) -> tuple[FrameArrays, LogStats]:
    """All frames of one or more logs as one :class:`FrameArrays`, and the reading counters."""
    stats = LogStats()
    parts = list(iter_frame_arrays(paths, stats=stats, **kwargs))
    return FrameArrays.concatenate(parts), stats


class ReadStats:
    """What :func:`read_samples` counted: the log side and the frame-check side."""

    __slots__ = ("log", "decoder")

    def __init__(self, log: LogStats, decoder: DecoderStats) -> None:
        self.log = log
        self.decoder = decoder

    @property
    def bad_lines(self) -> int:
        return self.log.bad_lines

    @property
    def samples(self) -> int:
        return self.decoder.samples


def iter_sample_arrays(
    paths,
    *,
    decoder: FrameDecoder | MappedDecoder,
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
    decoder: FrameDecoder | MappedDecoder | None = None,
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
    from diagd.can.mapped import MappedDecoder

    dec = decoder if decoder is not None else FrameDecoder(db, limits=limits)
    log_stats = LogStats()
    if isinstance(dec, MappedDecoder):  # frame by frame: CAN FD payloads (> 8 bytes) kept whole
        got = []
        for src in sources_of(paths):
            for msg in iter_log_frames(src, on_bad=on_bad, strict=strict, stats=log_stats):
                got += dec.feed_all(msg)
        return SampleArrays.from_samples(got), ReadStats(log=log_stats, decoder=dec.stats)
    parts = list(
        iter_sample_arrays(paths, decoder=dec, on_bad=on_bad, strict=strict, stats=log_stats)
    )
    return SampleArrays.concatenate(parts), ReadStats(log=log_stats, decoder=dec.stats)


__all__ = [
    "ReadStats",
    "iter_frame_arrays",
    "iter_sample_arrays",
    "read_frames",
    "read_samples",
]
