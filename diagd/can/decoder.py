"""The streaming frame decoder: CAN frames in, one by one, checked physical samples out.

Each frame is checked before anything downstream sees it. Checks, in order:

1. kind: error frames are refused whatever their ID (``kind``);
2. ID: frames with IDs not consumed here (diagd's own ``DIAG_*``, UDS, other ECUs, extended
   IDs) are counted as ``ignored``, not as rejected;
3. kind: remote and CAN FD frames with a consumed ID are refused (``kind``);
4. length exactly the DBC length (``length``);
5. AUTOSAR E2E profile 2 CRC over bytes 1..7 and the DBC's data ID (``crc``);
6. physical plausibility of every signal: the DBC min/max intersected with configurable
   plausibility limits (``range``), since cantools never range-checks on decode.

A frame that passes is paired: ``ECM_AirPath`` then ``ECM_Actuation`` with the same alive
counter, at most ``max_pair_gap_s`` apart, make one :class:`diagd.schema.Sample`. A frame
without its partner is dropped as ``unpaired``. A frame equal to the last valid one of its
message (same counter and values; an ``ECM_AirPath`` less than ``DUPLICATE_WINDOW_S`` after it,
an ``ECM_Actuation`` with no ``ECM_AirPath`` between) is the same sample sent again: dropped as
``duplicate``, so the model steps once per sample. Alive counter continuity is checked on the
``ECM_AirPath`` frames (+1 mod 16 per sample); a jump is counted (``counter_jump``) and
reported in :attr:`FrameDecoder.last_counter_jump`, and the sample is still used when its two
frames pair: whether the jump means lost samples, a glitch or an ECU restart is decided with
the time, by the diagnoser (``diagd.diagnosis.gaps``).

Decoding uses a ``struct`` layout compiled from the DBC signals (:mod:`diagd.can.layout`,
checked against ``db.decode_message`` in the tests) and a table CRC-8 (:mod:`diagd.can.e2e`,
checked against ``cantools.autosar.end_to_end.compute_profile2_crc``). The reasons, flags,
limits and counters are in :mod:`diagd.can.checks`. :meth:`FrameDecoder.decode_arrays` is the
numpy batch path for replay (:mod:`diagd.can.batch_decode`); it gives the same samples and
counters as :meth:`FrameDecoder.feed` frame by frame, and carries the same pairing state, so
batches can be chained.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import fields

import numpy as np

from diagd.can import batch_decode
from diagd.can.arrays import SAMPLE_DTYPES, SampleArrays
from diagd.can.checks import (
    COUNTER_JUMP,
    DEFAULT_MAX_PAIR_GAP_S,
    DUPLICATE_WINDOW_S,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    DecoderState,
    DecoderStats,
    FrameIssue,
    PendingAirPath,
    counter_jump_detail,
    duplicate_detail,
    fmt_value,
    merge_limits,
    unpaired_actuation_detail,
    unpaired_airpath_detail,
)
from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, load_database
from diagd.can.e2e import CRC8_TABLE16, profile2_crc
from diagd.can.layout import FrameLayout, compile_layouts
from diagd.lazylog import LazyLogger
from diagd.schema import Sample, slots_constructor

logger = LazyLogger(__name__)

_WORDS_1_TO_7 = struct.Struct(">x3HB")  # bytes 1-2, 3-4, 5-6 big-endian words, then byte 7


def _sample_maker():
    """A fast Sample constructor (``diagd.schema.slots_constructor``), if Sample's fields are
    still those the decoder fills in this order; else the constructor."""
    if [f.name for f in fields(Sample)] != list(SAMPLE_DTYPES)[:7]:
        return Sample
    return slots_constructor(Sample)


_make_sample = _sample_maker()

# --------------------------------------------------------------------------- decoder


class FrameDecoder:
    """Checks CAN frames and pairs ECM_AirPath + ECM_Actuation into :class:`Sample` records.

    Parameters
    ----------
    db:
        cantools database (default: :func:`diagd.can.dbc.load_database`).
    limits:
        plausibility limits, field name -> ``(low, high)`` in physical units, merged over
        :data:`DEFAULT_LIMITS`; ``None`` for a field leaves only the DBC min/max.
    max_pair_gap_s:
        largest time between a sample's two frames, s.

    Never raises on an input frame: anything unexpected is counted as ``decode``.

    The batch path (:mod:`diagd.can.batch_decode`) works on the public parts: the frame
    layouts (``layouts`` by ID, ``airpath``, ``actuation``), the counters and pairing state
    (``state``, a :class:`DecoderState`) and the ``record_*`` / ``explain_rejection`` methods,
    which set ``last_rejection`` / ``last_counter_jump`` as :meth:`feed` would, without
    counting.
    """

    bulk_replay = True  # the bulk replay path gives the same result (tested)

    def __init__(
        self,
        db=None,
        *,
        limits: Mapping[str, tuple[float, float] | None] | None = None,
        max_pair_gap_s: float = DEFAULT_MAX_PAIR_GAP_S,
    ) -> None:
        self.db = db if db is not None else load_database()
        self.limits = merge_limits(limits)
        self.max_pair_gap_s = float(max_pair_gap_s)
        self.layouts: dict[int, FrameLayout] = compile_layouts(self.db, self.limits)
        self.airpath: FrameLayout = self.layouts[AIRPATH_ID]
        self.actuation: FrameLayout = self.layouts[ACTUATION_ID]
        self.state = DecoderState()
        self.last_rejection: FrameIssue | None = None
        self.last_counter_jump: FrameIssue | None = None

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the pairing and counter-continuity state (counters are kept).

        A pending ECM_AirPath is dropped and counted as ``unpaired``.
        """
        st = self.state
        if st.pending is not None:
            self._unpaired_airpath(st.pending)
        st.pending = None
        st.last_counter = None
        st.last_airpath = st.last_actuation = None
        st.stats.pending = 0

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        return self.state.stats.snapshot()

    def consumes(self, frame_id: int, is_extended: bool = False) -> bool:
        """True for the (standard) IDs this decoder checks; others are ignored."""
        return not is_extended and frame_id in self.layouts

    def why_no_samples(self) -> str | None:
        """None: without samples the caller names the IDs seen against ECM_AirPath/ECM_Actuation
        (the grid decoder of a vehicle map names its missing message or signal instead)."""
        return None

    def frame_filters(self) -> list[dict]:
        """python-can ``can_filters`` passing exactly the frames this decoder checks."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.layouts]

    # ------------------------------------------------------------------ one frame

    def feed(self, msg) -> Sample | None:
        """Check one ``can.Message``; return a Sample when it completes one, else None."""
        stats = self.state.stats
        stats.frames += 1
        try:
            layout = self.layouts.get(msg.arbitration_id)
            if layout is None:
                if not msg.is_error_frame:
                    stats.ignored += 1  # the common case on a busy bus, kept short
                    return None
            elif not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd):
                data = msg.data
                if msg.dlc == 8 == len(data) == layout.length:
                    # hot path: a well-formed frame of ours; any failure is re-checked by
                    # _feed, which records why
                    w1, w2, w3, b7 = _WORDS_1_TO_7.unpack(data)
                    t16 = CRC8_TABLE16
                    crc = t16[(t16[(t16[0xFF00 ^ w1] << 8) ^ w2] << 8) ^ w3]
                    if t16[((crc ^ b7) << 8) | layout.data_id] ^ 0xFF == data[0]:
                        values = layout.values(data)
                        if values is not None:
                            return self._pair(layout, data[1] & 0x0F, values, float(msg.timestamp))
            return self._feed(
                msg.arbitration_id,
                msg.data,
                msg.timestamp,
                msg.dlc,
                msg.is_extended_id,
                msg.is_remote_frame,
                msg.is_error_frame,
                msg.is_fd,
            )
        except Exception as exc:  # untrusted input must never stop the daemon
            self._reject_decode(msg, exc)
            return None

    def feed_frame(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        timestamp: float,
        *,
        is_extended: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
        is_fd: bool = False,
        dlc: int | None = None,
    ) -> Sample | None:
        """Like :meth:`feed`, from the frame's fields (no ``can.Message`` needed)."""
        self.state.stats.frames += 1
        try:
            return self._feed(
                arbitration_id,
                data,
                timestamp,
                len(data) if dlc is None else dlc,
                is_extended,
                is_remote,
                is_error,
                is_fd,
            )
        except Exception as exc:
            self._reject_decode(None, exc, arbitration_id, timestamp)
            return None

    def _reject_decode(self, msg, exc, frame_id=None, t=None) -> None:
        try:
            if msg is not None:
                frame_id, t = msg.arbitration_id, msg.timestamp
            frame_id = int(frame_id)
            t = float(t)
        except Exception:
            frame_id, t = -1, math.nan
        self.state.reasons["decode"] += 1
        self.last_rejection = FrameIssue("decode", frame_id, t, f"cannot decode: {exc!r}"[:200])
        logger.debug("%s", self.last_rejection)

    def _feed(self, fid, data, t, dlc, is_ext, is_remote, is_error, is_fd) -> Sample | None:
        stats = self.state.stats
        layout = None if is_ext else self.layouts.get(fid)
        if is_error:
            self._reject("kind", fid, t, "error frame")
            return None
        if layout is None:
            stats.ignored += 1
            return None
        if is_remote or is_fd:
            kind = "remote" if is_remote else "CAN FD"
            self._reject("kind", fid, t, f"{kind} {layout.name} frame")
            return None
        n = len(data)
        if n != layout.length or dlc != n:
            self._reject(
                "length",
                fid,
                t,
                f"{layout.name} has {n} data bytes (dlc {dlc}), the DBC says {layout.length}",
            )
            return None
        crc = profile2_crc(data, layout.data_id)
        if crc != data[0]:
            self._reject(
                "crc",
                fid,
                t,
                f"{layout.name} E2E CRC 0x{data[0]:02X}, expected 0x{crc:02X} "
                f"(data ID 0x{layout.data_id:02X})",
            )
            return None
        values: list[float] = []
        for (scale, offset, low, high), raw in zip(layout.conv, layout.unpack(data), strict=False):
            v = raw * scale + offset
            if not low <= v <= high:
                s = layout.signals[len(values)]
                self._reject(
                    "range",
                    fid,
                    t,
                    f"{layout.name}.{s.name} = {fmt_value(v)} {s.unit} outside "
                    f"{fmt_value(s.low)}..{fmt_value(s.high)}",
                )
                return None
            values.append(v)
        return self._pair(layout, data[1] & 0x0F, tuple(values), float(t))

    def _pair(
        self, layout: FrameLayout, counter: int, values: tuple[float, ...], t: float
    ) -> Sample | None:
        """Pairing and counter continuity of a frame that passed every check."""
        st = self.state
        stats = st.stats
        if layout is self.airpath:
            la, st.last_airpath = st.last_airpath, (t, counter, values)
            if (
                la is not None
                and la[1] == counter
                and abs(t - la[0]) < DUPLICATE_WINDOW_S
                and la[2] == values
            ):
                self._reject(
                    "duplicate", layout.frame_id, t, duplicate_detail(layout.name, counter)
                )
                return None
            st.last_actuation = None
            if st.pending is not None:
                self._unpaired_airpath(st.pending)
            last = st.last_counter
            jumped = False
            if last is not None and counter != (last + 1) & 0x0F:
                jumped = True
                self._counter_jump(layout.frame_id, t, last, counter)
            st.last_counter = counter
            st.pending = (t, counter, values, stats.frames - 1, jumped)
            stats.pending = 1
            return None
        # ECM_Actuation
        pend = st.pending
        last_act, st.last_actuation = st.last_actuation, (counter, values)
        if pend is not None:
            st.pending = None
            stats.pending = 0
            if pend[1] == counter and abs(t - pend[0]) <= self.max_pair_gap_s:
                stats.accepted += 2
                stats.samples += 1
                m, a, sp = pend[2]
                return _make_sample(t, counter, m, a, sp, values[0], values[1])
            self._unpaired_airpath(pend)
        elif last_act == (counter, values):  # the last valid frame was this one: a repeat
            self._reject("duplicate", layout.frame_id, t, duplicate_detail(layout.name, counter))
            return None
        self._reject(
            "unpaired",
            layout.frame_id,
            t,
            unpaired_actuation_detail(counter, self.max_pair_gap_s),
        )
        return None

    # Counting (feed's own) and recording; the batch path counts for a whole batch itself and
    # only records, with the public methods below.

    def _reject(self, reason: str, fid: int, t, detail: str) -> None:
        self.state.reasons[reason] += 1
        self.record_rejection(reason, fid, t, detail)

    def _unpaired_airpath(self, pend: PendingAirPath) -> None:
        self.state.reasons["unpaired"] += 1
        self.record_unpaired_airpath(pend[0], pend[1])

    def _counter_jump(self, fid: int, t: float, last: int, counter: int) -> None:
        self.state.reasons[COUNTER_JUMP] += 1
        self.record_counter_jump(fid, t, last, counter)

    # ------------------------------------------------------------------ recording

    def record_rejection(self, reason: str, frame_id: int, t, detail: str) -> None:
        """Set ``last_rejection`` (t: anything float() takes, else NaN); counts nothing."""
        try:
            t = float(t)
        except Exception:
            t = math.nan
        self.last_rejection = FrameIssue(reason, int(frame_id), t, detail)

    def record_unpaired_airpath(self, t: float, counter: int) -> None:
        """Set ``last_rejection`` for an ECM_AirPath at t (s) left without its partner."""
        self.last_rejection = FrameIssue(
            "unpaired", AIRPATH_ID, t, unpaired_airpath_detail(counter)
        )

    def record_counter_jump(self, frame_id: int, t: float, last: int, counter: int) -> None:
        """Set ``last_counter_jump`` for an alive counter ``last`` -> ``counter``; counts nothing."""
        self.last_counter_jump = FrameIssue(
            COUNTER_JUMP, frame_id, t, counter_jump_detail(last, counter)
        )

    # ------------------------------------------------------------------ batch

    def decode_arrays(
        self,
        ids,
        data,
        timestamps,
        *,
        lengths=None,
        flags=None,
        first_index: int | None = None,
        outcome: np.ndarray | None = None,
    ) -> tuple[SampleArrays, DecoderStats]:
        """Check and pair a batch of frames with numpy; same result as :meth:`feed` one by one.

        Parameters
        ----------
        ids: int array (n,), arbitration IDs.
        data: uint8 array (n, 8): payloads, zero-padded or cut to 8 bytes.
        timestamps: float array (n,), s.
        lengths: int array (n,): true data lengths (default: all 8).
        flags: int array (n,) of FLAG_REMOTE | FLAG_ERROR | FLAG_FD | FLAG_EXTENDED (default 0).
        first_index: frame index of the batch's first frame (default: frames fed so far), used
            for ``SampleArrays.frame_index``.
        outcome: optional int8 array (n,) filled with what became of each frame, an index into
            :data:`OUTCOMES` (``sample``, ``ignored``, ``pending``, then the DROP_REASONS), so a
            caller can place the counters in time (e.g. cumulative rejections per second). A
            frame ``pending`` at the end of a batch is resolved in the next one.

        Updates the decoder's counters and pairing state like :meth:`feed` (a trailing
        ECM_AirPath stays pending for the next batch) and returns the batch's samples and a
        snapshot of the counters. The steps are in :mod:`diagd.can.batch_decode`.
        """
        return batch_decode.decode_arrays(
            self,
            ids,
            data,
            timestamps,
            lengths=lengths,
            flags=flags,
            first_index=first_index,
            outcome=outcome,
        )

    def explain_rejection(self, frame_id, row, t, length: int, flags: int) -> None:
        """Set ``last_rejection`` for a frame the batch checks refused, with feed()'s text.

        ``row``: its 8 data bytes (zero-padded), ``length`` its true length, ``flags`` its
        FLAG_* bits. Counters and pairing state are left as they were.
        """
        st = self.state
        saved = (st.pending, st.last_counter, self.last_counter_jump)
        before = dict(st.reasons)
        self._feed(
            int(frame_id),
            bytes(row[:length]) if length <= 8 else bytes(row) + bytes(length - 8),
            float(t),
            length,
            bool(flags & FLAG_EXTENDED),
            bool(flags & FLAG_REMOTE),
            bool(flags & FLAG_ERROR),
            bool(flags & FLAG_FD),
        )
        st.reasons.clear()
        st.reasons.update(before)
        st.pending, st.last_counter, self.last_counter_jump = saved


__all__ = ["FrameDecoder"]
