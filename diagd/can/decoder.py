"""Frame validation and pairing: CAN frames in, checked physical samples out.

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
without its partner is dropped as ``unpaired``. Alive counter continuity is checked on the
``ECM_AirPath`` frames (+1 mod 16 per sample); a jump is counted (``counter_jump``) and
reported in :attr:`FrameDecoder.last_counter_jump`, and the sample is still used when its two
frames pair.

Decoding uses a ``struct`` layout compiled from the DBC signals (checked against
``db.decode_message`` in the tests) and a table CRC-8 (checked against
``cantools.autosar.end_to_end.compute_profile2_crc``). :meth:`FrameDecoder.decode_arrays` is the
numpy batch path for replay; it gives the same samples and counters as :meth:`FrameDecoder.feed`
frame by frame, and carries the same pairing state, so batches can be chained.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, DbcError, e2e_profiles, load_database
from diagd.can.e2e import (
    CRC8_TABLE,
    CRC8_TABLE16,
    crc8_autosar,
    profile2_crc,
    profile2_crc_array,
)
from diagd.schema import SIGNAL_OF_FIELD, Sample

# Reasons a frame is dropped; ``rejected`` is their sum. ``counter_jump`` is an event (the frame
# may still be used), counted in the same dict for the daemon's bad-frame summaries.
DROP_REASONS: tuple[str, ...] = ("kind", "length", "crc", "range", "decode", "unpaired")
COUNTER_JUMP = "counter_jump"
REASONS: tuple[str, ...] = (*DROP_REASONS, COUNTER_JUMP)
# What became of a frame (decode_arrays ``outcome``): part of a sample, ignored, a pending
# ECM_AirPath at the end of the batch, or dropped for a DROP_REASONS reason.
OUTCOMES: tuple[str, ...] = ("sample", "ignored", "pending", *DROP_REASONS)

# Plausibility limits (field -> (low, high), physical units in the names), intersected with the
# DBC min/max. Wider than any operating point of the engine, tighter than the raw encoding.
DEFAULT_LIMITS: dict[str, tuple[float, float]] = {
    "speed_rpm": (300.0, 9000.0),
    "map_kpa": (10.0, 200.0),
    "mat_degc": (-40.0, 150.0),
    "throttle_deg": (0.0, 90.0),
    "fuel_gps": (0.0, 6.5),
}

# Frame flags for the batch path (``flags`` array of decode_arrays).
FLAG_REMOTE = 1
FLAG_ERROR = 2
FLAG_FD = 4
FLAG_EXTENDED = 8

DEFAULT_MAX_PAIR_GAP_S = 0.1  # < 16 samples * 20 ms, so a counter wrap cannot alias a pair

_SAMPLE_FIELDS_OF_FRAME: dict[str, tuple[str, ...]] = {
    "ECM_AirPath": ("map_kpa", "mat_degc", "speed_rpm"),
    "ECM_Actuation": ("throttle_deg", "fuel_gps"),
}


# CRC-8 (AUTOSAR) lives in diagd.can.e2e, shared with the virtual ECU; re-exported here.
_CRC8_TABLE16 = CRC8_TABLE16
_WORDS_1_TO_7 = struct.Struct(">x3HB")  # bytes 1-2, 3-4, 5-6 big-endian words, then byte 7


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class FrameIssue:
    """Why a frame was rejected (or where the alive counter jumped), for logs and events."""

    reason: str  # a REASONS member
    frame_id: int
    time_s: float  # timestamp of the frame concerned, s
    detail: str

    def __str__(self) -> str:
        return f"{self.reason}: frame 0x{self.frame_id:03X} at {self.time_s:.6f} s: {self.detail}"


@dataclass(slots=True)
class DecoderStats:
    """Frame counters since the decoder was made.

    ``frames == accepted + ignored + rejected + pending``: ``accepted`` counts frames that went
    into a sample (2 per sample), ``rejected`` frames dropped for a DROP_REASONS reason
    (including ``unpaired``: valid frames without a partner), ``pending`` a valid ECM_AirPath
    waiting for its ECM_Actuation (0 or 1). ``rejected_by_reason`` also holds
    ``counter_jump``, the number of alive-counter jumps (events, not dropped frames).
    """

    frames: int = 0
    accepted: int = 0
    ignored: int = 0
    samples: int = 0
    pending: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))

    @property
    def rejected(self) -> int:
        return sum(self.rejected_by_reason[r] for r in DROP_REASONS)

    @property
    def counter_jumps(self) -> int:
        return self.rejected_by_reason[COUNTER_JUMP]

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "accepted": self.accepted,
            "ignored": self.ignored,
            "rejected": self.rejected,
            "samples": self.samples,
            "pending": self.pending,
            "rejected_by_reason": dict(self.rejected_by_reason),
        }


_ARRAY_DTYPES: dict[str, Any] = {
    "time_s": np.float64,
    "counter": np.uint8,
    "map_kpa": np.float64,
    "mat_degc": np.float64,
    "speed_rpm": np.float64,
    "throttle_deg": np.float64,
    "fuel_gps": np.float64,
    "counter_jump": np.bool_,
    "frame_index": np.int64,
}


@dataclass(slots=True)
class SampleArrays:
    """Decoded samples as equal-length 1-D numpy arrays (one element per sample, in order).

    - ``time_s`` float64, s: timestamp of the sample's last frame (its ECM_Actuation);
    - ``counter`` uint8: E2E alive counter 0..15;
    - ``map_kpa``, ``mat_degc``, ``speed_rpm``, ``throttle_deg``, ``fuel_gps`` float64, in the
      units their names say (the same values cantools decodes);
    - ``counter_jump`` bool: the sample's ECM_AirPath broke alive-counter continuity (samples
      were lost just before it);
    - ``frame_index`` int64: index of the sample's last frame in the frame sequence fed (for
      read_samples: counted over all frames of all logs, from 0).
    """

    time_s: np.ndarray
    counter: np.ndarray
    map_kpa: np.ndarray
    mat_degc: np.ndarray
    speed_rpm: np.ndarray
    throttle_deg: np.ndarray
    fuel_gps: np.ndarray
    counter_jump: np.ndarray
    frame_index: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def sample(self, i: int) -> Sample:
        """Sample ``i`` as a :class:`diagd.schema.Sample`."""
        return Sample(
            time_s=float(self.time_s[i]),
            counter=int(self.counter[i]),
            map_kpa=float(self.map_kpa[i]),
            mat_degc=float(self.mat_degc[i]),
            speed_rpm=float(self.speed_rpm[i]),
            throttle_deg=float(self.throttle_deg[i]),
            fuel_gps=float(self.fuel_gps[i]),
        )

    def to_samples(self) -> list[Sample]:
        return [self.sample(i) for i in range(len(self))]

    def __iter__(self):
        return iter(self.to_samples())

    @classmethod
    def empty(cls) -> SampleArrays:
        return cls(**{name: np.empty(0, dtype=dt) for name, dt in _ARRAY_DTYPES.items()})

    @classmethod
    def concatenate(cls, parts: Sequence[SampleArrays]) -> SampleArrays:
        if not parts:
            return cls.empty()
        return cls(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts]).astype(
                    _ARRAY_DTYPES[f.name], copy=False
                )
                for f in fields(cls)
            }
        )

    @classmethod
    def from_samples(cls, samples: Sequence[Sample]) -> SampleArrays:
        """Arrays of ``Sample`` records (``counter_jump`` False, ``frame_index`` -1)."""
        n = len(samples)
        out = {}
        for name, dt in _ARRAY_DTYPES.items():
            if name == "counter_jump":
                out[name] = np.zeros(n, dtype=dt)
            elif name == "frame_index":
                out[name] = np.full(n, -1, dtype=dt)
            else:
                out[name] = np.array([getattr(s, name) for s in samples], dtype=dt)
        return cls(**out)


def _sample_maker():
    """A fast Sample constructor: the slot descriptors, skipping frozen ``__setattr__``.

    The frozen dataclass ``__init__`` costs about twice as much, and a replay makes one Sample
    per 20 ms of log. Falls back to the constructor if Sample ever stops using slots.
    """
    names = [f.name for f in fields(Sample)]
    if names != list(_ARRAY_DTYPES)[:7] or not all(
        type(Sample.__dict__.get(n)).__name__ == "member_descriptor" for n in names
    ):
        return Sample
    s0, s1, s2, s3, s4, s5, s6 = (Sample.__dict__[n].__set__ for n in names)
    new = object.__new__

    def make(time_s, counter, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps):
        o = new(Sample)
        s0(o, time_s)
        s1(o, counter)
        s2(o, map_kpa)
        s3(o, mat_degc)
        s4(o, speed_rpm)
        s5(o, throttle_deg)
        s6(o, fuel_gps)
        return o

    return make


_make_sample = _sample_maker()

# --------------------------------------------------------------------------- DBC layout


@dataclass(frozen=True)
class _Signal:
    field: str  # Sample field name
    name: str  # DBC signal name
    unit: str
    scale: float
    offset: float
    low: float  # effective plausible range (DBC min/max ∩ plausibility limits)
    high: float
    byte_offset: int
    np_format: str  # numpy dtype string, little-endian


@dataclass(frozen=True)
class _FrameLayout:
    frame_id: int
    name: str
    length: int
    data_id: int
    signals: tuple[_Signal, ...]
    unpack: Any  # struct.Struct.unpack of the signals' raw values, in signals order
    np_dtype: np.dtype
    conv: tuple[tuple[float, float, float, float], ...]  # (scale, offset, low, high) per signal
    values: Any  # data -> physical values tuple, or None when one is implausible (hot path)


def _compile_layout(
    db, name: str, data_id: int, limits: Mapping[str, tuple[float, float] | None]
) -> _FrameLayout:
    """Struct/numpy layout of a message's physical signals; DbcError if it can't be compiled.

    The fast decoders handle byte-aligned little-endian integer signals of 8/16/32 bits, which
    is what engine.dbc uses; anything else would need cantools' general decoder.
    """
    msg = db.get_message_by_name(name)
    sigs: list[_Signal] = []
    for fname in _SAMPLE_FIELDS_OF_FRAME[name]:
        sname = SIGNAL_OF_FIELD[fname]
        try:
            s = msg.get_signal_by_name(sname)
        except KeyError:
            raise DbcError(f"message {name} has no signal {sname}") from None
        if (
            s.byte_order != "little_endian"
            or s.start % 8
            or s.length not in (8, 16, 32)
            or s.is_float
            or s.start + s.length > 8 * msg.length
            or s.is_multiplexer
            or s.multiplexer_ids
        ):
            raise DbcError(
                f"signal {name}.{sname} is not a byte-aligned little-endian integer of 8/16/32 "
                "bits; the fast decoder cannot handle it"
            )
        lo = -math.inf if s.minimum is None else float(s.minimum)
        hi = math.inf if s.maximum is None else float(s.maximum)
        lim = limits.get(fname)
        if lim is not None:
            lo, hi = max(lo, float(lim[0])), min(hi, float(lim[1]))
        kind = "i" if s.is_signed else "u"
        sigs.append(
            _Signal(
                field=fname,
                name=sname,
                unit=s.unit or "",
                scale=s.scale,
                offset=s.offset,
                low=lo,
                high=hi,
                byte_offset=s.start // 8,
                np_format=f"<{kind}{s.length // 8}",
            )
        )
    fmt = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h"}
    fmt.update({(32, False): "I", (32, True): "i"})
    # struct format with explicit pad bytes between signals, signals in byte order
    order = sorted(range(len(sigs)), key=lambda k: sigs[k].byte_offset)
    parts, pos = ["<"], 0
    for k in order:
        s = sigs[k]
        size = int(s.np_format[2:])
        if s.byte_offset < pos:
            raise DbcError(f"signals of {name} overlap")
        if s.byte_offset > pos:
            parts.append(f"{s.byte_offset - pos}x")
        parts.append(fmt[(size * 8, s.np_format[1] == "i")])
        pos = s.byte_offset + size
    if pos < msg.length:
        parts.append(f"{msg.length - pos}x")
    st = struct.Struct("".join(parts))
    if order != sorted(order):
        raise DbcError(f"signals of {name} are not in byte order in the DBC")
    dtype = np.dtype(
        {
            "names": [s.field for s in sigs],
            "formats": [s.np_format for s in sigs],
            "offsets": [s.byte_offset for s in sigs],
            "itemsize": msg.length,
        }
    )
    return _FrameLayout(
        frame_id=msg.frame_id,
        name=name,
        length=msg.length,
        data_id=data_id,
        signals=tuple(sigs),
        unpack=st.unpack,
        np_dtype=dtype,
        conv=tuple((s.scale, s.offset, s.low, s.high) for s in sigs),
        values=_values_function(st.unpack, tuple((s.scale, s.offset, s.low, s.high) for s in sigs)),
    )


def _values_function(unpack, conv):
    """data -> scaled values, or None if any is outside its range; unrolled for 2 and 3 signals."""
    if len(conv) == 3:
        (a0, b0, lo0, hi0), (a1, b1, lo1, hi1), (a2, b2, lo2, hi2) = conv

        def values3(data):
            r0, r1, r2 = unpack(data)
            v0, v1, v2 = r0 * a0 + b0, r1 * a1 + b1, r2 * a2 + b2
            if lo0 <= v0 <= hi0 and lo1 <= v1 <= hi1 and lo2 <= v2 <= hi2:
                return v0, v1, v2
            return None

        return values3
    if len(conv) == 2:
        (a0, b0, lo0, hi0), (a1, b1, lo1, hi1) = conv

        def values2(data):
            r0, r1 = unpack(data)
            v0, v1 = r0 * a0 + b0, r1 * a1 + b1
            if lo0 <= v0 <= hi0 and lo1 <= v1 <= hi1:
                return v0, v1
            return None

        return values2

    def values_n(data):
        out = []
        for (a, b, lo, hi), r in zip(conv, unpack(data), strict=True):
            v = r * a + b
            if not lo <= v <= hi:
                return None
            out.append(v)
        return tuple(out)

    return values_n


def _fmt(x: float) -> str:
    return f"{x:g}"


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
    """

    def __init__(
        self,
        db=None,
        *,
        limits: Mapping[str, tuple[float, float] | None] | None = None,
        max_pair_gap_s: float = DEFAULT_MAX_PAIR_GAP_S,
    ) -> None:
        self.db = db if db is not None else load_database()
        merged: dict[str, tuple[float, float] | None] = dict(DEFAULT_LIMITS)
        if limits is not None:
            unknown = set(limits) - set(DEFAULT_LIMITS)
            if unknown:
                raise ValueError(
                    f"unknown plausibility limit field(s) {sorted(unknown)}; "
                    f"known: {sorted(DEFAULT_LIMITS)}"
                )
            merged.update(limits)
        for fname, lim in merged.items():
            if lim is not None and not (len(lim) == 2 and float(lim[0]) <= float(lim[1])):
                raise ValueError(f"plausibility limit of {fname} must be (low, high), got {lim!r}")
        self.limits = merged
        self.max_pair_gap_s = float(max_pair_gap_s)
        profiles = e2e_profiles(self.db)
        layouts = {}
        for fid, name in ((AIRPATH_ID, "ECM_AirPath"), (ACTUATION_ID, "ECM_Actuation")):
            if fid not in profiles:
                raise DbcError(f"message {name} (0x{fid:03X}) has no E2E profile P02 in the DBC")
            if not 0 <= profiles[fid].data_id <= 0xFF:
                raise DbcError(f"E2E_DataID of {name} must be 0..255 for profile 2")
            layouts[fid] = _compile_layout(self.db, name, profiles[fid].data_id, merged)
            if layouts[fid].frame_id != fid:
                raise DbcError(f"message {name} has ID 0x{layouts[fid].frame_id:X}, not 0x{fid:X}")
        self._airpath: _FrameLayout = layouts[AIRPATH_ID]
        self._actuation: _FrameLayout = layouts[ACTUATION_ID]
        self._layouts = layouts
        self._stats = DecoderStats()
        self._reasons = self._stats.rejected_by_reason
        self.last_rejection: FrameIssue | None = None
        self.last_counter_jump: FrameIssue | None = None
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the pairing and counter-continuity state (counters are kept).

        A pending ECM_AirPath is dropped and counted as ``unpaired``.
        """
        if getattr(self, "_pending", None) is not None:
            self._unpaired_airpath(self._pending)
        # pending ECM_AirPath: (time_s, counter, values, frame_index, counter jumped) or None
        self._pending: tuple[float, int, tuple[float, ...], int, bool] | None = None
        self._last_counter: int | None = None
        self._stats.pending = 0

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        s = self._stats
        return DecoderStats(
            frames=s.frames,
            accepted=s.accepted,
            ignored=s.ignored,
            samples=s.samples,
            pending=s.pending,
            rejected_by_reason=dict(s.rejected_by_reason),
        )

    def consumes(self, frame_id: int, is_extended: bool = False) -> bool:
        """True for the (standard) IDs this decoder checks; others are ignored."""
        return not is_extended and frame_id in self._layouts

    # ------------------------------------------------------------------ one frame

    def feed(self, msg) -> Sample | None:
        """Check one ``can.Message``; return a Sample when it completes one, else None."""
        stats = self._stats
        stats.frames += 1
        try:
            layout = self._layouts.get(msg.arbitration_id)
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
                    t16 = _CRC8_TABLE16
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
            return self._reject_decode(msg, exc)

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
        self._stats.frames += 1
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
            return self._reject_decode(None, exc, arbitration_id, timestamp)

    def _reject_decode(self, msg, exc, frame_id=None, t=None) -> None:
        try:
            if msg is not None:
                frame_id, t = msg.arbitration_id, msg.timestamp
            frame_id = int(frame_id)
            t = float(t)
        except Exception:
            frame_id, t = -1, math.nan
        self._reasons["decode"] += 1
        self.last_rejection = FrameIssue("decode", frame_id, t, f"cannot decode: {exc!r}"[:200])
        return None

    def _feed(self, fid, data, t, dlc, is_ext, is_remote, is_error, is_fd) -> Sample | None:
        stats = self._stats
        layout = None if is_ext else self._layouts.get(fid)
        if is_error:
            return self._reject("kind", fid, t, "error frame")
        if layout is None:
            stats.ignored += 1
            return None
        if is_remote or is_fd:
            return self._reject(
                "kind", fid, t, f"{'remote' if is_remote else 'CAN FD'} {layout.name} frame"
            )
        n = len(data)
        if n != layout.length or dlc != n:
            return self._reject(
                "length",
                fid,
                t,
                f"{layout.name} has {n} data bytes (dlc {dlc}), the DBC says {layout.length}",
            )
        crc = profile2_crc(data, layout.data_id)
        if crc != data[0]:
            return self._reject(
                "crc",
                fid,
                t,
                f"{layout.name} E2E CRC 0x{data[0]:02X}, expected 0x{crc:02X} "
                f"(data ID 0x{layout.data_id:02X})",
            )
        values = []
        for (scale, offset, low, high), raw in zip(layout.conv, layout.unpack(data), strict=False):
            v = raw * scale + offset
            if not low <= v <= high:
                s = layout.signals[len(values)]
                return self._reject(
                    "range",
                    fid,
                    t,
                    f"{layout.name}.{s.name} = {_fmt(v)} {s.unit} outside "
                    f"{_fmt(s.low)}..{_fmt(s.high)}",
                )
            values.append(v)
        return self._pair(layout, data[1] & 0x0F, tuple(values), float(t))

    def _pair(self, layout: _FrameLayout, counter: int, values: tuple, t: float) -> Sample | None:
        """Pairing and counter continuity of a frame that passed every check."""
        stats = self._stats
        if layout is self._airpath:
            if self._pending is not None:
                self._unpaired_airpath(self._pending)
            last = self._last_counter
            jumped = last is not None and counter != (last + 1) & 0x0F
            if jumped:
                self._counter_jump(layout.frame_id, t, last, counter)
            self._last_counter = counter
            self._pending = (t, counter, values, stats.frames - 1, jumped)
            stats.pending = 1
            return None
        # ECM_Actuation
        pend = self._pending
        if pend is not None:
            self._pending = None
            stats.pending = 0
            if pend[1] == counter and abs(t - pend[0]) <= self.max_pair_gap_s:
                stats.accepted += 2
                stats.samples += 1
                m, a, sp = pend[2]
                return _make_sample(t, counter, m, a, sp, values[0], values[1])
            self._unpaired_airpath(pend)
        return self._reject(
            "unpaired",
            layout.frame_id,
            t,
            f"ECM_Actuation (counter {counter}) without a preceding ECM_AirPath with the same "
            f"counter within {_fmt(self.max_pair_gap_s)} s",
        )

    def _reject(self, reason: str, fid: int, t, detail: str) -> None:
        self._reasons[reason] += 1
        try:
            t = float(t)
        except Exception:
            t = math.nan
        self.last_rejection = FrameIssue(reason, int(fid), t, detail)
        return None

    def _unpaired_airpath(self, pend) -> None:
        self._reasons["unpaired"] += 1
        self.last_rejection = FrameIssue(
            "unpaired",
            AIRPATH_ID,
            pend[0],
            f"ECM_AirPath (counter {pend[1]}) not followed by its ECM_Actuation",
        )

    def _counter_jump(self, fid: int, t: float, last: int, counter: int) -> None:
        self._reasons[COUNTER_JUMP] += 1
        lost = (counter - last - 1) & 0x0F
        self.last_counter_jump = FrameIssue(
            COUNTER_JUMP,
            fid,
            t,
            f"alive counter {last} -> {counter} ({lost} sample(s) lost or repeated)"
            if lost
            else f"alive counter {last} -> {counter} (repeated)",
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
        snapshot of the counters.
        """
        ids = np.asarray(ids, dtype=np.int64)
        n = ids.shape[0]
        data = np.ascontiguousarray(data, dtype=np.uint8)
        if data.shape != (n, 8):
            if data.size != 8 * n:
                raise ValueError(f"data must be ({n}, 8) bytes, got shape {data.shape}")
            data = data.reshape(n, 8)
        t = np.asarray(timestamps, dtype=np.float64).reshape(n)
        lengths = (
            np.full(n, 8, dtype=np.int64)
            if lengths is None
            else np.asarray(lengths, dtype=np.int64).reshape(n)
        )
        flags = (
            np.zeros(n, dtype=np.int64) if flags is None else np.asarray(flags, np.int64).reshape(n)
        )
        stats = self._stats
        base = stats.frames if first_index is None else int(first_index)
        stats.frames += n
        reasons = self._reasons

        is_error = (flags & FLAG_ERROR) != 0
        std = (flags & FLAG_EXTENDED) == 0
        is_ap = std & (ids == AIRPATH_ID) & ~is_error
        is_act = std & (ids == ACTUATION_ID) & ~is_error
        known = is_ap | is_act
        stats.ignored += int(np.count_nonzero(~known & ~is_error))
        bad_kind = is_error | (known & ((flags & (FLAG_REMOTE | FLAG_FD)) != 0))
        ok = known & ~bad_kind
        bad_len = ok & (lengths != 8)
        ok &= ~bad_len
        # CRC per message (data IDs differ)
        bad_crc = np.zeros(n, dtype=bool)
        bad_range = np.zeros(n, dtype=bool)
        values: dict[str, np.ndarray] = {}
        for layout, sel in ((self._airpath, is_ap), (self._actuation, is_act)):
            rows = np.flatnonzero(ok & sel)
            d = data[rows]
            crc = profile2_crc_array(d, layout.data_id)
            crc_ok = crc == d[:, 0]
            bad_crc[rows[~crc_ok]] = True
            rows, d = rows[crc_ok], d[crc_ok]
            raw = d.view(layout.np_dtype).reshape(-1)
            in_range = np.ones(rows.shape[0], dtype=bool)
            for s in layout.signals:
                v = raw[s.field].astype(np.float64) * s.scale + s.offset
                in_range &= (v >= s.low) & (v <= s.high)
                full = np.zeros(n, dtype=np.float64)
                full[rows] = v
                values[s.field] = full
            bad_range[rows[~in_range]] = True
        ok &= ~bad_crc & ~bad_range
        counts = {
            "kind": int(np.count_nonzero(bad_kind)),
            "length": int(np.count_nonzero(bad_len)),
            "crc": int(np.count_nonzero(bad_crc)),
            "range": int(np.count_nonzero(bad_range)),
        }
        for r, c in counts.items():
            reasons[r] += c
        check_bad = np.flatnonzero(bad_kind | bad_len | bad_crc | bad_range)

        # ---- pairing over the sequence of valid frames (the pending AirPath, if any, first)
        v_idx = np.flatnonzero(ok)
        v_ap = is_ap[v_idx]
        v_ctr = (data[v_idx, 1] & 0x0F).astype(np.int64)
        v_t = t[v_idx]
        pend = self._pending
        off = 0
        if pend is not None:
            off = 1
            v_ap = np.concatenate([[True], v_ap])
            v_ctr = np.concatenate([[pend[1]], v_ctr])
            v_t = np.concatenate([[pend[0]], v_t])
        m = v_ap.shape[0]
        pair = np.zeros(m, dtype=bool)  # pair[k]: element k (AirPath) pairs with k + 1
        if m > 1:
            pair[:-1] = (
                v_ap[:-1]
                & ~v_ap[1:]
                & (v_ctr[:-1] == v_ctr[1:])
                & (np.abs(v_t[1:] - v_t[:-1]) <= self.max_pair_gap_s)
            )
        paired_act = np.zeros(m, dtype=bool)
        paired_act[1:] = pair[:-1]
        trailing_pending = m > 0 and bool(v_ap[-1])
        unpaired_ap = v_ap & ~pair
        if trailing_pending:
            unpaired_ap[-1] = False
        unpaired_act = ~v_ap & ~paired_act
        n_unpaired = int(np.count_nonzero(unpaired_ap) + np.count_nonzero(unpaired_act))
        reasons["unpaired"] += n_unpaired

        # ---- counter continuity over valid AirPaths (the last one seen before, if any)
        ap_pos = np.flatnonzero(v_ap)
        ap_ctr = v_ctr[ap_pos]
        prev = np.empty_like(ap_ctr)
        jump = np.zeros(ap_ctr.shape[0], dtype=bool)
        if ap_ctr.shape[0]:
            prev[1:] = ap_ctr[:-1]
            if off:  # the pending AirPath was already checked when it arrived
                jump[1:] = ap_ctr[1:] != (prev[1:] + 1) & 0x0F
            else:
                if self._last_counter is not None:
                    prev[0] = self._last_counter
                    jump[0] = ap_ctr[0] != (prev[0] + 1) & 0x0F
                jump[1:] = ap_ctr[1:] != (prev[1:] + 1) & 0x0F
        n_jumps = int(np.count_nonzero(jump))  # the pending AirPath's jump was counted before
        reasons[COUNTER_JUMP] += n_jumps
        if n_jumps:
            k = int(np.flatnonzero(jump)[-1])
            pos = int(ap_pos[k]) - off
            self._counter_jump(AIRPATH_ID, float(t[v_idx[pos]]), int(prev[k]), int(ap_ctr[k]))
            reasons[COUNTER_JUMP] -= 1  # _counter_jump counted it again
        if ap_ctr.shape[0] and (ap_ctr.shape[0] > 1 or not off):
            self._last_counter = int(ap_ctr[-1])
        jump_at = np.zeros(m, dtype=bool)
        jump_at[ap_pos] = jump
        if off:
            jump_at[0] = pend[4]

        # ---- samples
        ap_k = np.flatnonzero(pair)  # positions in the valid sequence
        act_rows = v_idx[ap_k + 1 - off]
        ap_rows = v_idx[np.maximum(ap_k - off, 0)]  # row of AirPath when not the pending one
        from_pending = (ap_k == 0) & (off == 1)
        n_s = ap_k.shape[0]
        out = {
            "time_s": t[act_rows].copy(),
            "counter": v_ctr[ap_k + 1].astype(np.uint8),
            "throttle_deg": values["throttle_deg"][act_rows],
            "fuel_gps": values["fuel_gps"][act_rows],
            "counter_jump": jump_at[ap_k],
            "frame_index": act_rows.astype(np.int64) + base,
        }
        for j, f in enumerate(("map_kpa", "mat_degc", "speed_rpm")):
            col = values[f][ap_rows]
            if n_s and from_pending[0]:
                col[0] = pend[2][j]
            out[f] = col
        samples = SampleArrays(**out)
        stats.samples += n_s
        stats.accepted += 2 * n_s
        if outcome is not None:
            code = {name: k for k, name in enumerate(OUTCOMES)}
            oc = np.full(n, code["ignored"], dtype=np.int8)
            for reason, mask in (
                ("kind", bad_kind),
                ("length", bad_len),
                ("crc", bad_crc),
                ("range", bad_range),
            ):
                oc[mask] = code[reason]
            oc[act_rows] = code["sample"]
            oc[ap_rows[~from_pending]] = code["sample"]
            own = np.arange(m) >= off  # valid-sequence positions that are rows of this batch
            oc[v_idx[np.flatnonzero((unpaired_ap | unpaired_act) & own) - off]] = code["unpaired"]
            if trailing_pending and not (off and m == 1):
                oc[v_idx[m - 1 - off]] = code["pending"]
            outcome[...] = oc

        # ---- last rejection, in the order feed() would have recorded them
        counted = dict(reasons)  # the helpers below count; the batch counted already
        best_key, best = (-1, -1), None
        if check_bad.shape[0]:
            j = int(check_bad[-1])
            best_key, best = (j, 0), ("check", j)
        un_ap = np.flatnonzero(unpaired_ap)
        if un_ap.shape[0]:
            k = int(un_ap[-1])  # revealed by the next valid frame
            key = (int(v_idx[k + 1 - off]), 0)
            if key > best_key:
                best_key, best = key, ("ap", k)
        un_act = np.flatnonzero(unpaired_act)
        if un_act.shape[0]:
            k = int(un_act[-1])
            key = (int(v_idx[k - off]), 1)
            if key > best_key:
                best_key, best = key, ("act", k)
        if best is not None:
            kind, k = best
            if kind == "check":
                self._explain_check(ids[k], data[k], t[k], int(lengths[k]), int(flags[k]))
            elif kind == "ap":
                self._unpaired_airpath((float(v_t[k]), int(v_ctr[k]), (), -1, False))
            else:
                self._reject(
                    "unpaired",
                    ACTUATION_ID,
                    float(v_t[k]),
                    f"ECM_Actuation (counter {int(v_ctr[k])}) without a preceding ECM_AirPath "
                    f"with the same counter within {_fmt(self.max_pair_gap_s)} s",
                )
        reasons.update(counted)

        # ---- carry the trailing AirPath over
        if trailing_pending:
            if off and m == 1:
                pass  # still the same pending AirPath
            else:
                r = int(v_idx[m - 1 - off])
                self._pending = (
                    float(t[r]),
                    int(v_ctr[m - 1]),
                    tuple(float(values[f][r]) for f in ("map_kpa", "mat_degc", "speed_rpm")),
                    r + base,
                    bool(jump_at[m - 1]),
                )
            stats.pending = 1
        else:
            self._pending = None
            stats.pending = 0
        return samples, self.stats

    def _explain_check(self, fid, row, t, length, flags) -> None:
        """Record last_rejection for a frame the batch checks refused (same text as feed)."""
        saved = (self._pending, self._last_counter, self.last_counter_jump)
        before = dict(self._reasons)
        self._feed(
            int(fid),
            bytes(row[:length]) if length <= 8 else bytes(row) + bytes(length - 8),
            float(t),
            length,
            bool(flags & FLAG_EXTENDED),
            bool(flags & FLAG_REMOTE),
            bool(flags & FLAG_ERROR),
            bool(flags & FLAG_FD),
        )
        self._reasons.clear()
        self._reasons.update(before)
        self._pending, self._last_counter, self.last_counter_jump = saved


__all__ = [
    "COUNTER_JUMP",
    "CRC8_TABLE",
    "DEFAULT_LIMITS",
    "DEFAULT_MAX_PAIR_GAP_S",
    "DROP_REASONS",
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "OUTCOMES",
    "REASONS",
    "DecoderStats",
    "FrameDecoder",
    "FrameIssue",
    "SampleArrays",
    "crc8_autosar",
    "profile2_crc",
    "profile2_crc_array",
]
