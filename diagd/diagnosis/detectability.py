"""How close the healthy residuals run to their thresholds, and which sensor fault size would be
detected: the self-test behind UDS routine 0xF000, on the last minutes of live samples.

`SampleHistory` keeps the recent samples (thread-safe, fixed memory). `estimate_detectability`
takes them with the running model and detector settings and reports per residual channel
(CHANNELS order):

- ``p99``: the 99th percentile of the filtered residual's excursions on the side of the band
  (``hi`` above zero, ``lo`` below) it comes closer to, relative to that side's threshold;
  ``margin = 1 - p99 / threshold`` (below 0: the healthy residual leaves the band more than 1 %
  of the time, i.e. false alarms).
- ``min_fault``: the smallest multiplicative fault of that channel's sensor among
  ``magnitudes`` (measured value x (1 + m), from the end of the warm-up on) that the detector
  would report in at least half of the samples (``alarms`` of `diagd.diagnosis.detect`:
  any channel outside its band or the combined residual above its threshold); None if none is.
- ``delay_s``: at ``min_fault``, the median over the stretches of the time from the fault's
  start (the end of the warm-up) to the first alarm.

Method: the samples are cut into stretches without a gap (time step within half a sample of
``sample_time_s`` and, where samples carry one, the alive counter + 1), each diagnosed as the
`diagd.diagnosis.pipeline.Diagnoser` does from a (re)start: free-running model from the first
sample, eq. 8 filter from zero, the first ``warmup_samples`` left out. The model never sees the
measured outputs after its start, so a sensor fault only adds ``y x m`` (scaled) to that
channel's residual; the filter being linear, the faulty filtered residual is the healthy one
plus ``m`` times the filtered shift. One model run serves every channel and magnitude.

Numpy only, no CAN: the caller copies the samples and the settings under its own lock.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from diagd.diagnosis.detect import (
    DetectorConfig,
    alarms,
    combined_residual,
    confirmed,
    eq8_filter,
)
from diagd.diagnosis.envelope import ThresholdEnvelope
from diagd.diagnosis.model import EngineModel
from diagd.schema import CHANNELS, INPUT_FIELDS, MEASURED_FIELDS, SAMPLE_TIME_S

MAGNITUDES: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2)
DETECTED_FRACTION = 0.5  # a fault size counts as detected when at least this share alarms
MIN_EVALUATED = 250  # diagnosed samples after the warm-up needed for an estimate (5 s)
_FIELDS = ("time_s", "counter", *INPUT_FIELDS, *MEASURED_FIELDS)


class DetectabilityError(ValueError):
    """Not enough contiguous samples for an estimate (the message says how many there are)."""


class Cancelled(Exception):
    """The caller's ``cancelled()`` turned true during `estimate_detectability`."""


class SampleHistory:
    """The last ``window_s`` seconds of samples (at most ``window_s / sample_time_s`` + 1 of
    them). ``append`` takes anything with the `diagd.schema.Sample` fields; thread-safe."""

    def __init__(self, window_s: float = 300.0, sample_time_s: float = SAMPLE_TIME_S) -> None:
        if not (window_s > 0 and sample_time_s > 0):
            raise ValueError("window_s and sample_time_s must be positive")
        self.window_s = float(window_s)
        self._rows: deque[tuple[float, ...]] = deque(maxlen=int(window_s / sample_time_s) + 1)
        self._lock = threading.Lock()

    def append(self, sample: object) -> None:
        row = tuple(_num(getattr(sample, f, math.nan)) for f in _FIELDS)
        with self._lock:
            self._rows.append(row)

    def __len__(self) -> int:
        return len(self._rows)

    def clear(self) -> None:
        with self._lock:
            self._rows.clear()

    def arrays(self) -> dict[str, np.ndarray]:
        """The samples of the last ``window_s`` (by their time stamps), one array per field."""
        with self._lock:
            rows = list(self._rows)
        a = np.array(rows, dtype=float).reshape(len(rows), len(_FIELDS))
        if len(a):
            t = a[:, 0]
            last = np.nanmax(t) if np.isfinite(t).any() else math.nan
            if math.isfinite(last):
                a = a[~(t < last - self.window_s)]
        return {f: a[:, i] for i, f in enumerate(_FIELDS)}


def _num(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


@dataclass(frozen=True)
class ChannelDetectability:
    channel: str  # CHANNELS member
    p99: float  # filtered residual excursion, scaled units, on ``side``
    threshold: float  # that side's threshold
    side: str  # "hi" (above zero) or "lo" (below)
    min_fault: float | None  # smallest detected multiplicative sensor fault, None: none
    delay_s: float | None = None  # median time to the first alarm at min_fault, s

    @property
    def margin(self) -> float:
        """1 - p99 / threshold: the share of the threshold the healthy residual leaves free."""
        return 1.0 - self.p99 / self.threshold if self.threshold > 0 else -math.inf


@dataclass(frozen=True)
class DetectabilityReport:
    samples: int  # diagnosed samples after the warm-ups
    stretches: int  # gap-free stretches used
    magnitudes: tuple[float, ...]
    channels: tuple[ChannelDetectability, ...]


def contiguous_stretches(
    t: np.ndarray, counter: np.ndarray | None, ok: np.ndarray, sample_time_s: float
) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of rows with ``ok`` true and no gap between neighbours."""
    n = len(t)
    if n == 0:
        return []
    step = np.zeros(n, dtype=bool)  # row i follows row i-1 without a gap
    if n > 1:
        with np.errstate(invalid="ignore"):
            dt = np.diff(t)
            step[1:] = np.abs(dt - sample_time_s) <= 0.5 * sample_time_s
        if counter is not None:
            c = counter
            with np.errstate(invalid="ignore"):
                has = np.isfinite(c[1:]) & np.isfinite(c[:-1])
                nxt = np.mod(c[1:] - c[:-1], 16) == 1
            step[1:] &= ~has | nxt
        step[1:] &= ok[1:] & ok[:-1]
    out, start = [], None
    for i in range(n):
        if not ok[i]:
            if start is not None:
                out.append((start, i))
            start = None
        elif start is None or not step[i]:
            if start is not None:
                out.append((start, i))
            start = i
    if start is not None:
        out.append((start, n))
    return out


def estimate_detectability(
    model: EngineModel,
    detector: DetectorConfig,
    arrays: Mapping[str, Sequence[float] | np.ndarray],
    *,
    warmup_samples: int,
    sample_time_s: float = SAMPLE_TIME_S,
    magnitudes: Sequence[float] = MAGNITUDES,
    min_evaluated: int = MIN_EVALUATED,
    cancelled: Callable[[], bool] | None = None,
    envelope: ThresholdEnvelope | None = None,
) -> DetectabilityReport:
    """The estimate of the module docstring over ``arrays`` (time_s, the inputs, the measured
    outputs, optionally counter). `DetectabilityError` with too few samples, `Cancelled` when
    ``cancelled()`` turns true. ``envelope``: the model's thresholds per operating cell, as
    the diagnoser applies them (the thresholds reported are the nominal ones)."""
    mags = tuple(sorted(float(m) for m in magnitudes))
    t = np.asarray(arrays["time_s"], dtype=float)
    u = np.column_stack([np.asarray(arrays[f], dtype=float) for f in INPUT_FIELDS])
    y = np.column_stack([np.asarray(arrays[f], dtype=float) for f in MEASURED_FIELDS])
    cnt = arrays.get("counter")
    counter = None if cnt is None else np.asarray(cnt, dtype=float)
    sc = model.scaling_
    us, ys = sc.u(u), sc.y(y)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(us).all(1) & np.isfinite(ys).all(1) & np.isfinite(t)
    span = sc.y_span
    healthy, shift = (
        [],
        [],
    )  # per stretch: filtered residuals, filtered unit shift (rows after warm-up)
    scales: list[np.ndarray] = []  # and the envelope's factors
    for a, b in contiguous_stretches(t, counter, ok, sample_time_s):
        if b - a <= warmup_samples:
            continue
        if cancelled is not None and cancelled():
            raise Cancelled
        pred = model.runner().run_scaled(us[a:b], ys[a])
        e = eq8_filter(ys[a:b] - pred, detector.filter_x)
        unit = y[a:b] / span  # scaled shift of a fault m = 1, from the end of the warm-up
        unit[:warmup_samples] = 0.0
        s = eq8_filter(unit, detector.filter_x)
        healthy.append(e[warmup_samples:])
        shift.append(s[warmup_samples:])
        if envelope is not None:
            scales.append(envelope.scale(us[a:b, 0], pred[:, 0])[warmup_samples:])
    n = sum(len(e) for e in healthy)
    if n < min_evaluated:
        raise DetectabilityError(
            f"{n} diagnosed samples without a gap after the warm-up, {min_evaluated} needed"
        )
    e = np.concatenate(healthy)
    s = np.concatenate(shift)
    scale = np.concatenate(scales) if scales else None
    bounds = np.cumsum([len(x) for x in healthy])[:-1]  # where each stretch starts in e
    hi, lo = np.asarray(detector.hi, dtype=float), np.asarray(detector.lo, dtype=float)
    p_hi = np.quantile(np.maximum(e, 0.0), 0.99, axis=0)
    p_lo = np.quantile(np.maximum(-e, 0.0), 0.99, axis=0)
    out = []
    for c, name in enumerate(CHANNELS):
        if cancelled is not None and cancelled():
            raise Cancelled
        use_hi = p_hi[c] / hi[c] >= p_lo[c] / lo[c]
        found, delay = None, None
        for m in mags:
            ef = e.copy()
            ef[:, c] += m * s[:, c]
            al = alarms(detector, ef, combined_residual(ef), scale)
            if detector.confirm_samples > 1:  # as the diagnoser confirms, stretch by stretch
                al = np.concatenate(
                    [confirmed(p, detector.confirm_samples)[0] for p in np.split(al, bounds)]
                )
            if al.mean() >= DETECTED_FRACTION:
                found = m
                firsts = [int(np.argmax(part)) for part in np.split(al, bounds) if part.any()]
                delay = float(np.median(firsts)) * sample_time_s if firsts else None
                break
        out.append(
            ChannelDetectability(
                channel=name,
                p99=float(p_hi[c] if use_hi else p_lo[c]),
                threshold=float(hi[c] if use_hi else lo[c]),
                side="hi" if use_hi else "lo",
                min_fault=found,
                delay_s=delay,
            )
        )
    return DetectabilityReport(n, len(healthy), mags, tuple(out))
