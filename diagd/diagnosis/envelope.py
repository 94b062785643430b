"""Thresholds that move with the operating point: a factor per operating cell and side.

A free-running model's error is not the same everywhere: larger where the healthy driving was
sparse (a long hold at full throttle, a deep throttle drop at high speed) and smaller at the
steady states it saw often. One fixed threshold per side is set by the worst places and wastes
sensitivity at the others (``docs/method.md``, "Thresholds that move with the operating point").

The operating point is the cell of (throttle, the model's own predicted speed), both scaled
to the model's training ranges, on a ``bins`` x ``bins`` grid (edges clipped into it). Both
come from the inputs alone: the free-running model does not read the measured outputs, so no
sensor or actuator fault moves the cell. Per cell and side (``SIDES``: speed hi, speed lo,
pressure hi, pressure lo, temperature hi, temperature lo, combined) the factor is the cell's
healthy ``quantile`` of that side's filtered excursions over the whole driving's, shrunk
towards ``prior_ratio`` by ``prior`` effective samples (the filtered residual's samples are
correlated: ``memory`` of them count as one)::

    factor = (n q_cell + prior x prior_ratio x q_all) / (n + prior) / q_all

so that a cell the driving barely visited gets ``prior_ratio`` (wider than the average: the
model is least known there), a well-driven one its own measure. Factors are held within
``FACTOR_RANGE``. The thresholds are then calibrated on the excursions divided by their
factors (``diagd.diagnosis.calibrate``), and a side alarms where its excursion exceeds its
threshold times the sample's factor.

Outside the operating range the healthy driving showed the model extrapolates, and a threshold
from that driving says nothing there: with ``hold_above_s`` > 0 the verdicts are held (not
detected, flagged ``warming_up``, as in a warm-up) while an input (throttle, fuel) was above its
trained range within the last ``hold_above_s`` seconds, the way an ECU's monitor runs only
within its enable conditions (``Diagnoser.step``, ``diagd.diagnosis.ambient.input_guard``).
Above only: an input below its range is as likely a fault (an air leak: less air, less
feed-forward fuel) as driving the healthy data missed.

Numerics only: no I/O. Units: the descriptor in the model's scaled units (0..1 over the
training range), the factors dimensionless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diagd.diagnosis.detect import DetectorConfig, combined_residual, side_thresholds

N_SIDES = 7  # SIDES of diagd.diagnosis.calibrate, in that order
FACTOR_RANGE = (0.5, 4.0)
# Cells per axis. 8 since 2026-12-25 (5 before): finer cells set the rare corners of the map
# apart (a closed throttle at high speed, a long hold at full load near the top of the speed
# range), where the prior widens the thresholds, from the well-driven middle. Measured with
# bench/threshold_designs.py, 10 h of unseen healthy driving per engine, the five engines of the
# family x three k-means draws: false-alarm episodes 121 -> 74, per-sample detection (m >= 0.10)
# up on 12 rows of 15 (down on 2), mean 0.955 -> 0.956 (docs/method.md, "Thresholds alone").
BINS = 8
PRIOR = 100.0  # effective samples
PRIOR_RATIO = 1.5
QUANTILE = 0.99
MEMORY = 10  # samples of the eq. 8 filter (X = 0.9) that count as one
MIN_CELL_SAMPLES = 20  # fewer: the cell's quantile is not estimated (the prior alone)


def side_excursions(e: np.ndarray) -> np.ndarray:
    """(N, 7) excursions (>= 0) of filtered residuals e (N, 3) per side, SIDES order."""
    e = np.asarray(e, dtype=float)
    cols = []
    for c in range(3):
        cols += [np.maximum(e[:, c], 0.0), np.maximum(-e[:, c], 0.0)]
    cols.append(combined_residual(e))
    return np.column_stack(cols)


@dataclass(frozen=True, eq=False)
class ThresholdEnvelope:
    """Factors on the seven sides' thresholds per operating cell (module docstring).

    bins: cells per axis (throttle, predicted speed); factors: (bins * bins, 7), cell
    ``i_throttle * bins + i_speed``, SIDES order; hold_above_s: verdicts held for this long
    after an input above its trained range, s (0: never; module docstring)."""

    bins: int
    factors: np.ndarray
    hold_above_s: float = 0.0

    def __post_init__(self) -> None:
        f = np.asarray(self.factors, dtype=float)
        if not (isinstance(self.bins, int) and 1 <= self.bins <= 20):
            raise ValueError(f"envelope bins must be an integer 1..20, got {self.bins!r}")
        if f.shape != (self.bins * self.bins, N_SIDES):
            raise ValueError(
                f"envelope factors must be ({self.bins * self.bins}, {N_SIDES}), got {f.shape}"
            )
        lo, hi = FACTOR_RANGE
        if not (np.isfinite(f).all() and (f >= lo).all() and (f <= hi).all()):
            raise ValueError(f"envelope factors must be finite and within {lo:g}..{hi:g}")
        h = self.hold_above_s
        if not (isinstance(h, float | int) and not isinstance(h, bool) and 0.0 <= h <= 60.0):
            raise ValueError(f"envelope hold_above_s must be in 0..60 s, got {h!r}")
        object.__setattr__(self, "factors", f)
        object.__setattr__(self, "hold_above_s", float(h))

    def cells(self, throttle: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Cell per sample from scaled throttle and predicted speed (non-finite: cell 0)."""
        b = self.bins
        top = float(b - 1)
        with np.errstate(invalid="ignore", over="ignore"):
            x = np.asarray(throttle, dtype=float) * b
            y = np.asarray(speed, dtype=float) * b
        i = np.clip(np.where(np.isfinite(x), x, 0.0), 0.0, top)
        j = np.clip(np.where(np.isfinite(y), y, 0.0), 0.0, top)
        return i.astype(np.int64) * b + j.astype(np.int64)

    def cell(self, throttle: float, speed: float) -> int:
        """:meth:`cells` for one sample (the same arithmetic, in Python floats)."""
        b = self.bins
        top = float(b - 1)
        x, y = throttle * b, speed * b
        i = min(max(x, 0.0), top) if math.isfinite(x) else 0.0
        j = min(max(y, 0.0), top) if math.isfinite(y) else 0.0
        return int(i) * b + int(j)

    def scale(self, throttle: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """(N, 7) factors per sample."""
        return self.factors[self.cells(throttle, speed)]

    def table(self, detector: DetectorConfig) -> np.ndarray:
        """(cells, 7) thresholds per cell, positive magnitudes, SIDES order."""
        return self.factors * side_thresholds(detector)

    def to_dict(self) -> dict:
        d = {
            "descriptor": "throttle x predicted speed, scaled",
            "bins": self.bins,
            "factors": self.factors.tolist(),
        }
        if self.hold_above_s:  # files without a hold stay as they were
            d["hold_above_s"] = self.hold_above_s
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ThresholdEnvelope:
        bins = d["bins"]
        if type(bins) is not int:
            raise ValueError(f"envelope bins must be an integer, got {bins!r}")
        return cls(bins, np.asarray(d["factors"], dtype=float), d.get("hold_above_s", 0.0))

    def describe(self) -> str:
        """One line: the spread of the factors per channel."""
        f = self.factors
        parts = []
        for name, cols in (("speed", [0, 1]), ("pressure", [2, 3]), ("temperature", [4, 5])):
            v = f[:, cols]
            parts.append(f"{name} {v.min():.2f}-{v.max():.2f}")
        held = (
            f"; verdicts held {self.hold_above_s:g} s after an input above its trained range"
            if self.hold_above_s
            else ""
        )
        return (
            f"thresholds per operating cell ({self.bins}x{self.bins}, throttle x predicted "
            "speed): factors " + ", ".join(parts) + held
        )


def fit_envelope(
    descriptors: list[np.ndarray],
    excursions: list[np.ndarray],
    *,
    bins: int = BINS,
    prior: float = PRIOR,
    prior_ratio: float = PRIOR_RATIO,
    quantile: float = QUANTILE,
    memory: int = MEMORY,
    hold_above_s: float = 0.0,
) -> ThresholdEnvelope:
    """The envelope of healthy runs: per run, descriptors (N, 2) (scaled throttle, predicted
    speed) and side excursions (N, 7) (:func:`side_excursions`), warm-up removed;
    ``hold_above_s``: see :class:`ThresholdEnvelope`."""
    d = np.vstack(descriptors)
    x = np.vstack(excursions)
    if len(d) != len(x) or d.shape[1:] != (2,) or x.shape[1:] != (N_SIDES,):
        raise ValueError("descriptors (N, 2) and excursions (N, 7) must match")
    env = ThresholdEnvelope(bins, np.ones((bins * bins, N_SIDES)))
    cell = env.cells(d[:, 0], d[:, 1])
    q_all = np.quantile(x, quantile, axis=0)
    q_all = np.where(q_all > 0, q_all, 1.0)
    f = np.empty((bins * bins, N_SIDES))
    for c in range(bins * bins):
        rows = x[cell == c]
        n = len(rows) / memory
        q = np.quantile(rows, quantile, axis=0) if len(rows) >= MIN_CELL_SAMPLES else q_all
        f[c] = (n * q + prior * prior_ratio * q_all) / (n + prior) / q_all
    return ThresholdEnvelope(bins, np.clip(f, *FACTOR_RANGE), hold_above_s)
