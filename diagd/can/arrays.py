"""Frames and samples as equal-length numpy arrays: what the batch path reads and returns.

:class:`FrameArrays` holds frames as read from a log (one element per frame), the input of
:meth:`diagd.can.decoder.FrameDecoder.decode_arrays`; :class:`SampleArrays` holds the checked
samples it returns (one element per sample).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from diagd.schema import AmbientSample, Sample

SAMPLE_DTYPES: dict[str, Any] = {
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
AMBIENT_FIELDS = ("ambient_kpa", "ambient_degc")  # optional float64 columns (NaN: not read)


def _or_nan(values: np.ndarray | None, n: int) -> np.ndarray:
    return np.full(n, np.nan) if values is None else values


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
      read_samples: counted over all frames of all logs, from 0);
    - ``ambient_kpa`` float64 kPa or None: the ambient pressure, when the signal map reads it;
    - ``ambient_degc`` float64 degC or None: the ambient temperature, when the map reads it.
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
    ambient_kpa: np.ndarray | None = None  # float64 kPa, when the signal map reads it
    ambient_degc: np.ndarray | None = None  # float64 degC, when the signal map reads it

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def sample(self, i: int) -> Sample:
        """Sample ``i`` as a :class:`diagd.schema.Sample` (an ``AmbientSample`` when the
        arrays carry the ambient)."""
        values = (
            float(self.time_s[i]),
            int(self.counter[i]),
            float(self.map_kpa[i]),
            float(self.mat_degc[i]),
            float(self.speed_rpm[i]),
            float(self.throttle_deg[i]),
            float(self.fuel_gps[i]),
        )
        if self.ambient_kpa is None and self.ambient_degc is None:
            return Sample(*values)
        return AmbientSample(
            *values,
            math.nan if self.ambient_kpa is None else float(self.ambient_kpa[i]),
            math.nan if self.ambient_degc is None else float(self.ambient_degc[i]),
        )

    def to_samples(self) -> list[Sample]:
        return [self.sample(i) for i in range(len(self))]

    def __iter__(self):
        return iter(self.to_samples())

    @classmethod
    def empty(cls) -> SampleArrays:
        return cls(**{name: np.empty(0, dtype=dt) for name, dt in SAMPLE_DTYPES.items()})

    @classmethod
    def concatenate(cls, parts: Sequence[SampleArrays]) -> SampleArrays:
        if not parts:
            return cls.empty()
        out = {
            name: np.concatenate([getattr(p, name) for p in parts]).astype(dt, copy=False)
            for name, dt in SAMPLE_DTYPES.items()
        }
        for name in AMBIENT_FIELDS:  # NaN where a part has none
            if any(getattr(p, name) is not None for p in parts):
                out[name] = np.concatenate(
                    [_or_nan(getattr(p, name), len(p)) for p in parts]
                ).astype(np.float64, copy=False)
        return cls(**out)

    @classmethod
    def from_samples(cls, samples: Sequence[Sample]) -> SampleArrays:
        """Arrays of ``Sample`` records (``counter_jump`` False, ``frame_index`` -1)."""
        n = len(samples)
        out = {}
        for name, dt in SAMPLE_DTYPES.items():
            if name == "counter_jump":
                out[name] = np.zeros(n, dtype=dt)
            elif name == "frame_index":
                out[name] = np.full(n, -1, dtype=dt)
            else:
                out[name] = np.array([getattr(s, name) for s in samples], dtype=dt)
        if samples and all(isinstance(s, AmbientSample) for s in samples):
            for name in AMBIENT_FIELDS:
                out[name] = np.array([getattr(s, name) for s in samples], dtype=np.float64)
        return cls(**out)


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
            return frame_arrays([], [], [], [], [], [], 0)
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__)
        )


def frame_arrays(ts, ids, flags, lengths, hexes, line_nos, source_index) -> FrameArrays:
    """FrameArrays from per-frame lists (``hexes``: 16 hex digits of 8 zero-padded bytes each)."""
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


def slice_frames(frames: FrameArrays, a: int, b: int) -> FrameArrays:
    """Frames ``a:b`` of ``frames`` (views, not copies)."""
    return FrameArrays(*(getattr(frames, f)[a:b] for f in FrameArrays.__dataclass_fields__))


__all__ = ["SAMPLE_DTYPES", "FrameArrays", "SampleArrays", "frame_arrays", "slice_frames"]
