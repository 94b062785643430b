"""Residual detector: residuals, the paper's first-order filter (eq. 8), thresholds, eq. 9.

Residual r = measured - predicted, both scaled to [0, 1] by the model's training ranges
(``diagd.diagnosis.model.Scaling``), in CHANNELS order (speed, pressure, temperature).

Filter (eq. 8): e(k) = X e(k-1) + Y r(k), with Y = 1 - X, e(-1) = 0.
A channel alarms when its filtered residual leaves [-lo, +hi] (two-sided; the paper uses
+0.1/-0.13 for pressure); the combined residual re = sqrt(e_n^2 + e_p^2 + e_t^2) (eq. 9) alarms
above its own threshold. A sample is *detected* when any channel or the combined residual alarms.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from diagd.schema import CHANNELS

# Above this many values eq8_filter hands over to scipy.signal.lfilter (imported then, not at
# module level: importing scipy.signal takes 0.6-2.5 s, which every diagd command would pay).
# The plain-Python loop costs ~0.1-0.3 us a value, so below ~1e6 values it beats the import.
_LFILTER_MIN_VALUES = 1_000_000


@dataclass(frozen=True)
class DetectorConfig:
    """Filter constant and thresholds (scaled units). hi/lo are positive magnitudes, one per
    channel, CHANNELS order. confirm_samples: a sample is detected once the alarm has held for
    this many consecutive samples, itself included (1: at once; :func:`confirmed`)."""

    filter_x: float
    hi: tuple[float, ...]
    lo: tuple[float, ...]
    combined: float
    confirm_samples: int = 1

    def to_dict(self) -> dict:
        d = {
            "filter_x": self.filter_x,
            "hi": list(self.hi),
            "lo": list(self.lo),
            "combined": self.combined,
        }
        if self.confirm_samples != 1:  # files without it (the shipped default) stay as they were
            d["confirm_samples"] = self.confirm_samples
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DetectorConfig:
        hi = tuple(float(v) for v in d["hi"])
        lo = tuple(float(v) for v in d["lo"])
        if len(hi) != len(CHANNELS) or len(lo) != len(CHANNELS):
            raise ValueError("hi and lo need one threshold per channel")
        x = float(d["filter_x"])
        if not 0.0 <= x < 1.0:
            raise ValueError(f"filter_x must be in [0, 1), got {x}")
        k = d.get("confirm_samples", 1)
        if type(k) is not int or not 1 <= k <= MAX_CONFIRM_SAMPLES:
            raise ValueError(
                f"confirm_samples must be an integer 1..{MAX_CONFIRM_SAMPLES}, got {k!r}"
            )
        return cls(x, hi, lo, float(d["combined"]), k)


MAX_CONFIRM_SAMPLES = 50  # 1 s at 20 ms


def confirmed(alarm: np.ndarray, k: int, run_in: int = 0) -> tuple[np.ndarray, int]:
    """Which of a row of samples' alarms are confirmed detections, and the run after them.

    A sample is confirmed when the alarm has held for ``k`` consecutive samples, itself
    included; ``run_in``: consecutive alarms just before the row. As ``Diagnoser.step``
    counts: ``run = min(run + 1, k) if alarm else 0``; confirmed where ``run >= k``. Returns
    (confirmed (N,) bool, the run after the last sample, at most k)."""
    a = np.asarray(alarm, dtype=bool)
    n = len(a)
    if k <= 1 or n == 0:
        return a.copy(), (min(run_in, k) if n == 0 else int(a[-1]))
    pos = np.arange(n)
    last_off = np.maximum.accumulate(np.where(a, -1, pos))
    run = np.where(last_off >= 0, pos - last_off, pos + 1 + run_in)
    return run >= k, int(min(run[-1], k))


# The paper's thresholds (section 5): speed 0.2, pressure +0.1/-0.13, temperature 0.1, eq. 9 0.18.
# Its filter constant X is not given; 0.9 (a 10-sample, 0.2 s time constant) is our reading.
PAPER_DETECTOR = DetectorConfig(
    filter_x=0.9, hi=(0.2, 0.1, 0.1), lo=(0.2, 0.13, 0.1), combined=0.18
)


def eq8_filter(
    x: np.ndarray, filter_x: float, axis: int = 0, e0: np.ndarray | None = None
) -> np.ndarray:
    """Batch eq. 8 along axis, from a zero initial state or e0 (the state before the first
    value, one per column of axis 0; bit-identical to the per-sample loop).

    Both paths evaluate e = Y r + X e in that order in IEEE doubles, as ``ResidualDetector`` and
    ``scipy.signal.lfilter([Y], [1, -X])`` do, so the result does not depend on the path taken.
    """
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        raise ValueError("eq8_filter needs at least one axis")
    fx = float(filter_x)
    if e0 is not None and axis != 0:
        raise ValueError("eq8_filter takes e0 along axis 0 only")
    if a.size >= _LFILTER_MIN_VALUES or "scipy.signal" in sys.modules:
        from scipy.signal import lfilter

        if e0 is None:
            return lfilter([1.0 - fx], [1.0, -fx], a, axis=axis)
        zi = (fx * np.asarray(e0, dtype=float)).reshape((1,) + a.shape[1:])
        return lfilter([1.0 - fx], [1.0, -fx], a, axis=0, zi=zi)[0]
    return _eq8_loop(a, fx, axis, e0)


def _eq8_loop(a: np.ndarray, fx: float, axis: int, e0: np.ndarray | None = None) -> np.ndarray:
    """eq8_filter in plain Python floats, column by column."""
    m = np.moveaxis(a, axis, 0)
    flat = m.reshape(m.shape[0], -1)
    out = np.empty(flat.shape)
    xf, yf = fx, 1.0 - fx
    start = [0.0] * flat.shape[1] if e0 is None else np.asarray(e0, float).reshape(-1).tolist()
    for c in range(flat.shape[1]):
        e = start[c]
        col = flat[:, c].tolist()
        for i, v in enumerate(col):
            e = yf * v + xf * e
            col[i] = e
        out[:, c] = col
    return np.moveaxis(out.reshape(m.shape), 0, axis)


def combined_residual(e: np.ndarray) -> np.ndarray:
    """Eq. 9 over the last axis."""
    e = np.asarray(e, dtype=float)
    return np.sqrt((e * e).sum(-1))


def side_thresholds(cfg: DetectorConfig) -> np.ndarray:
    """The thresholds as 7 positive magnitudes in the sides' order: speed hi, speed lo,
    pressure hi, pressure lo, temperature hi, temperature lo, combined."""
    h, lo = cfg.hi, cfg.lo
    return np.array([h[0], lo[0], h[1], lo[1], h[2], lo[2], cfg.combined], dtype=float)


def alarms(
    cfg: DetectorConfig, e: np.ndarray, re: np.ndarray, scale: np.ndarray | None = None
) -> np.ndarray:
    """Detected flag per sample from filtered residuals e (N, 3) and combined re (N,).

    scale: (N, 7) factors on the thresholds per sample, in the sides' order (speed hi, speed
    lo, pressure hi, ..., combined; ``diagd.diagnosis.envelope``); None: the thresholds as
    they are."""
    hi = np.asarray(cfg.hi)
    lo = np.asarray(cfg.lo)
    if scale is None:
        return ((e > hi) | (e < -lo)).any(-1) | (re > cfg.combined)
    s = np.asarray(scale, dtype=float)
    return ((e > hi * s[:, 0:6:2]) | (e < -(lo * s[:, 1:6:2]))).any(-1) | (
        re > cfg.combined * s[:, 6]
    )


def thresholds_from_validation(
    e: np.ndarray, filter_x: float, quantile: float = 0.9999, margin: float = 1.5
) -> DetectorConfig:
    """Thresholds from fault-free validation filtered residuals e (N, 3): margin x quantile.

    Each side of each channel gets margin times the given quantile of that side's excursions
    (positive part for hi, negative part for lo), the combined residual likewise.
    """
    e = np.asarray(e, dtype=float)
    hi = tuple(float(margin * np.quantile(np.maximum(e[:, c], 0.0), quantile)) for c in range(3))
    lo = tuple(float(margin * np.quantile(np.maximum(-e[:, c], 0.0), quantile)) for c in range(3))
    comb = float(margin * np.quantile(combined_residual(e), quantile))
    return DetectorConfig(filter_x, hi, lo, comb)


class ResidualDetector:
    """Per-sample detector state (floats: three channels are cheaper in plain Python).

    table: (cells, 7) thresholds per operating cell (``ThresholdEnvelope.table``), SIDES
    order; ``update`` and ``held`` take the sample's cell. None: the config's thresholds, one
    cell."""

    def __init__(self, config: DetectorConfig, table: np.ndarray | None = None):
        self.config = config
        self._x = float(config.filter_x)
        self._y = 1.0 - self._x
        if table is None:
            table = side_thresholds(config)[None, :]
        # per cell (hi0, hi1, hi2), (-lo0, -lo1, -lo2), combined
        self._cells = [
            ((r[0], r[2], r[4]), (-r[1], -r[3], -r[5]), r[6])
            for r in np.asarray(table, dtype=float).tolist()
        ]
        self.reset()

    def reset(self) -> None:
        self.e0 = self.e1 = self.e2 = 0.0

    def update(
        self, r0: float, r1: float, r2: float, cell: int = 0
    ) -> tuple[float, float, float, float, bool]:
        """Filter one residual triple; returns (e_speed, e_pressure, e_temperature, re, alarm)
        against the thresholds of operating cell ``cell``."""
        x, y = self._x, self._y
        self.e0 = y * r0 + x * self.e0
        self.e1 = y * r1 + x * self.e1
        self.e2 = y * r2 + x * self.e2
        return self.held(cell)

    def held(self, cell: int = 0) -> tuple[float, float, float, float, bool]:
        """The current state without a new residual, as ``update`` returns it."""
        e0, e1, e2 = self.e0, self.e1, self.e2
        re = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        hi, lo, comb = self._cells[cell]
        alarm = (
            e0 > hi[0]
            or e0 < lo[0]
            or e1 > hi[1]
            or e1 < lo[1]
            or e2 > hi[2]
            or e2 < lo[2]
            or re > comb
        )
        return e0, e1, e2, re, alarm
