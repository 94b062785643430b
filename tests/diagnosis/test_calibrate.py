"""Thresholds for a false-alarm rate: the GPD tail fit, episodes, and refusing short data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from diagd.diagnosis.calibrate import (
    CalibrationError,
    calibrate_thresholds,
    episode_peaks,
    gpd_pwm,
)
from diagd.diagnosis.detect import combined_residual, eq8_filter


def _residuals(minutes: float, seed: int) -> np.ndarray:
    """Filtered AR(1) noise that looks like a free-running model's error: (N, 3), 20 ms."""
    n = int(minutes * 3000)
    rng = np.random.default_rng(seed)
    e = np.zeros((n, 3))
    w = rng.standard_normal((n, 3)) * np.array([0.002, 0.003, 0.004])
    for k in range(1, n):
        e[k] = 0.995 * e[k - 1] + w[k]
    return eq8_filter(e, 0.9)


def test_pwm_recovers_a_known_tail():
    x = stats.genpareto.rvs(-0.2, scale=1.0, size=4000, random_state=1)
    xi, sigma = gpd_pwm(x)
    assert xi == pytest.approx(-0.2, abs=0.06) and sigma == pytest.approx(1.0, rel=0.08)


def test_episodes_merge_close_exceedances():
    x = np.zeros(200)
    x[[10, 12, 20, 100, 101, 180]] = [1.0, 3.0, 2.0, 5.0, 4.0, 1.5]
    assert episode_peaks(x, 0.5, gap=25).tolist() == [3.0, 5.0, 1.5]


def test_thresholds_hold_the_asked_rate_on_unseen_data():
    rate = 2.0  # per hour, all seven sides together
    cal = calibrate_thresholds([_residuals(60, seed=1)], 0.9, 0.02, rate)
    for f in cal.fits:
        assert f.low <= f.threshold <= f.high and f.peaks >= 20
    fresh = _residuals(240, seed=2)  # 4 hours never seen
    det = cal.detector
    episodes = 0
    for c in range(3):
        episodes += len(episode_peaks(fresh[:, c], det.hi[c]))
        episodes += len(episode_peaks(-fresh[:, c], det.lo[c]))
    episodes += len(episode_peaks(combined_residual(fresh), det.combined))
    assert episodes / 4.0 <= 3 * rate  # within the tail fit's uncertainty


def test_too_little_driving_says_how_much_more():
    with pytest.raises(CalibrationError, match=r"record about \d+ more minutes"):
        calibrate_thresholds([_residuals(1.0, seed=3)], 0.9, 0.02, 0.1)
