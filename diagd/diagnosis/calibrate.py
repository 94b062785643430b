"""Thresholds for a false-alarm rate the user asks for, from healthy filtered residuals.

A false alarm is one detection *episode* on fault-free driving, however many samples it lasts.
Per side of each channel (and the combined residual), the filtered residual's excursions above a
high level ``u`` (the highest of ``BASE_QUANTILES`` that leaves enough) are grouped into episodes (exceedances closer than ``gap`` samples are one); the
episode peaks' excess over ``u`` is fitted with a generalised Pareto distribution
(peaks over threshold; probability-weighted moments, ``scipy.stats.genpareto`` for its
quantiles); the threshold is the level whose expected
episode rate is the requested rate's share for that side. The interval is a bootstrap over the
episodes (5th..95th percentile of the threshold).

Too little data for a tail fit (fewer than ``MIN_PEAKS`` episodes above ``u`` on some side) is
a :class:`CalibrationError` that says how much more driving the fit needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from diagd.diagnosis.detect import DetectorConfig
from diagd.diagnosis.envelope import side_excursions
from diagd.diagnosis.metrics import EPISODE_GAP  # exceedances closer than this: one episode
from diagd.errors import DiagdError

MIN_PEAKS = 20  # episodes above the base level a GPD fit needs
# base level u: the highest of these quantiles of the side's excursions that leaves MIN_PEAKS
# episodes above it (filtered residuals move slowly: their excursions come in long episodes)
BASE_QUANTILES = (0.98, 0.95, 0.9)
N_BOOT = 500
# The GPD shape is held within these (bounded_tail): an exponential tail. A floor of -0.2 (about
# one standard error of xi from 25-60 peaks below 0) gave 3.5-6 episodes/h of unseen driving on
# three engines of five; 0 gave 0.5-1.5/h but, with one threshold everywhere, too little
# detection. With the thresholds per operating cell (diagd.diagnosis.envelope) the floor of 0
# keeps more detection than -0.2 did without them (docs/method.md, "False-alarm calibration").
MAX_SHAPE = 0.0
MIN_SHAPE = 0.0
SIDES = ("speed hi", "speed lo", "pressure hi", "pressure lo", "temperature hi",
         "temperature lo", "combined")  # fmt: skip


class CalibrationError(DiagdError):
    """The healthy data is too short for the tail fit; the message says how much more."""


@dataclass(frozen=True)
class SideFit:
    """One side's calibration: threshold (scaled units) with its bootstrap interval."""

    side: str
    threshold: float
    low: float
    high: float
    base: float  # u
    peaks: int  # episodes above u
    shape: float  # GPD shape xi
    scale: float  # GPD scale sigma
    largest: float  # the largest healthy excursion seen


def episode_peaks(x: np.ndarray, level: float, gap: int = EPISODE_GAP) -> np.ndarray:
    """Peak of each episode of ``x > level`` (exceedances less than ``gap`` apart merged)."""
    idx = np.flatnonzero(x > level)
    if len(idx) == 0:
        return np.zeros(0)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(idx) >= gap) + 1))
    return np.maximum.reduceat(x[idx], starts)


def _level_for_rate(xi: float, sigma: float, u: float, p_exceed: float) -> float:
    """Level t with P(peak > t | peak > u) = p_exceed under GPD(xi, sigma) on the excess."""
    p = min(max(p_exceed, 1e-300), 1.0)
    return float(u + stats.genpareto.isf(p, xi, loc=0.0, scale=sigma))


def fit_side(
    x: np.ndarray, hours: float, rate_per_hour: float, name: str, rng: np.random.Generator
) -> SideFit:
    """Threshold for one side: excursions ``x`` (>= 0) over ``hours`` of healthy driving."""
    for q in BASE_QUANTILES:
        u = float(np.quantile(x, q))
        peaks = episode_peaks(x, u)
        if len(peaks) >= MIN_PEAKS:
            break
    if len(peaks) < MIN_PEAKS:
        have = max(len(peaks), 1)
        more_h = hours * (MIN_PEAKS / have - 1.0)
        raise CalibrationError(
            f"too little healthy driving for the {name} threshold: {len(peaks)} episodes above "
            f"its base level in {hours * 60:.1f} min, a tail fit needs {MIN_PEAKS}; record about "
            f"{max(more_h * 60, 1):.0f} more minutes of healthy driving (or --force)"
        )
    peak_rate = len(peaks) / hours  # episodes above u per hour
    p = rate_per_hour / peak_rate
    excess = peaks - u
    xi, sigma = bounded_tail(excess)
    t = _level_for_rate(xi, sigma, u, p) if p < 1.0 else u
    boot = []
    for _ in range(N_BOOT):
        bxi, bsig = bounded_tail(rng.choice(excess, size=len(excess), replace=True))
        boot.append(_level_for_rate(bxi, bsig, u, p) if p < 1.0 else u)
    lo, hi = np.percentile(boot, [5, 95])
    return SideFit(
        name, float(t), float(lo), float(hi), u, len(peaks), xi, sigma, float(peaks.max())
    )


def gpd_pwm(excess: np.ndarray) -> tuple[float, float]:
    """GPD shape xi (scipy's ``c``) and scale sigma by probability-weighted moments (Hosking and
    Wallis 1987): closed form, steadier than maximum likelihood on 30-100 peaks, and fast
    enough to bootstrap."""
    x = np.sort(np.asarray(excess, dtype=float))
    n = len(x)
    a0 = float(x.mean())
    a1 = float(np.mean((1.0 - (np.arange(1, n + 1) - 0.35) / n) * x))
    d = a0 - 2.0 * a1
    if not d > 0 or not a0 > 0:
        return 0.0, max(a0, 1e-12)  # degenerate sample: exponential tail
    k = a0 / d - 2.0  # Hosking's k = -xi
    return float(-k), float(2.0 * a0 * a1 / d)


def bounded_tail(excess: np.ndarray) -> tuple[float, float]:
    """:func:`gpd_pwm` with the shape held within MIN_SHAPE..MAX_SHAPE (the scale refitted by
    the first moment, sigma = mean (1 - xi)).

    A heavy tail estimated from a few dozen peaks is the sample's noise: the filtered residual
    of a model over a bounded operating range has a light or bounded tail. A bounded one is
    noise too, and a dangerous one: it puts the threshold near the largest peak seen, and
    driving the 10 minutes did not show goes past it (measured: xi = -0.74 from 26 peaks of 10
    minutes, threshold 0.0142, then 0.0167 reached in a 20-minute healthy run). Measured with
    ``bench/false_alarms.py`` (2 h of unseen healthy driving per engine, thresholds for 0.1
    episodes/h), one threshold everywhere: with a floor of -0.2, 3.5-6.0 episodes/h on three
    engines of five, most on the sides held at the floor (set_a temperature lo 2.5/h,
    slow_mat_2l0 speed lo 4.0/h); a floor of 0 gave 0.5-1.5/h but up to 0.07 less detection.
    The floor is 0 since the thresholds move with the operating point (MIN_SHAPE above).
    """
    xi, sigma = gpd_pwm(excess)
    if xi > MAX_SHAPE or xi < MIN_SHAPE:
        xi = MAX_SHAPE if xi > MAX_SHAPE else MIN_SHAPE
        sigma = float(np.mean(excess)) * (1.0 - xi)
    return xi, sigma


@dataclass(frozen=True)
class Calibration:
    detector: DetectorConfig
    fits: tuple[SideFit, ...]
    hours: float
    rate_per_hour: float

    def to_dict(self) -> dict:
        return {
            "false_alarms_per_hour": self.rate_per_hour,
            "healthy_hours": self.hours,
            "sides": [vars(f) for f in self.fits],
        }


def calibrate_thresholds(
    filtered: list[np.ndarray],
    filter_x: float,
    sample_time_s: float,
    false_alarms_per_hour: float = 0.1,
    *,
    seed: int = 0,
    scales: list[np.ndarray] | None = None,
    confirm_samples: int = 1,
) -> Calibration:
    """Thresholds for ``false_alarms_per_hour`` episodes in total over the seven sides, from
    healthy filtered residuals (a list of (N, 3) runs, warm-up already removed; `diagd train`
    gives the running model's own, see diagd.diagnosis.train.own_residuals).

    scales: per run, (N, 7) factors of a ``ThresholdEnvelope`` at its samples: the thresholds
    are then for the excursions divided by them (a side alarms above threshold x factor).
    confirm_samples: the detector confirms a detection after this many alarms in a row
    (``DetectorConfig.confirm_samples``): the thresholds are then for each side's excursion
    held that long, its running minimum over as many samples (:func:`held_excursions`).

    :raises CalibrationError: too few episodes above the base level for a tail fit."""
    if not false_alarms_per_hour > 0:
        raise ValueError("false_alarms_per_hour must be > 0")
    hours = sum(len(f) for f in filtered) * sample_time_s / 3600.0
    share = false_alarms_per_hour / len(SIDES)  # a union bound: the sides' rates add up
    rng = np.random.default_rng(seed)
    runs = [side_excursions(f) for f in filtered]
    if scales is not None:
        runs = [x / s for x, s in zip(runs, scales, strict=True)]
    x = np.vstack([held_excursions(r, confirm_samples) for r in runs])
    fits = tuple(fit_side(x[:, i], hours, share, name, rng) for i, name in enumerate(SIDES))
    th = [f.threshold for f in fits]
    det = DetectorConfig(
        filter_x=filter_x,
        hi=(th[0], th[2], th[4]),
        lo=(th[1], th[3], th[5]),
        combined=th[6],
        confirm_samples=confirm_samples,
    )
    return Calibration(det, fits, hours, false_alarms_per_hour)


def held_excursions(x: np.ndarray, k: int) -> np.ndarray:
    """Per side, the level each sample's excursion and the k - 1 before it all exceed (the
    running minimum over k samples of one run's (N, 7) excursions; the first k - 1 rows 0).

    A side alarms for k samples in a row exactly where this exceeds its threshold, so a tail
    fit on it gives the episode rate of a detector that confirms after k alarms (the
    detector's confirmation counts alarms on any side in a row; counted per side here, as
    every other part of the calibration)."""
    if k <= 1 or len(x) == 0:
        return x
    out = np.zeros_like(x)
    if len(x) >= k:
        out[k - 1 :] = np.lib.stride_tricks.sliding_window_view(x, k, axis=0).min(axis=-1)
    return out


def expected_episodes_per_hour(fit: SideFit, hours: float, threshold: float) -> float:
    """The fitted tail's episode rate at ``threshold`` (for reports and tests)."""
    if threshold <= fit.base:
        return math.inf
    p = stats.genpareto.sf(threshold - fit.base, fit.shape, loc=0.0, scale=fit.scale)
    return float(fit.peaks / hours * p)
