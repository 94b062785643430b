"""Detector: eq. 8 filter, two-sided thresholds, eq. 9, thresholds from validation residuals."""

import numpy as np

from diagd.diagnosis.detect import (
    PAPER_DETECTOR,
    DetectorConfig,
    ResidualDetector,
    alarms,
    combined_residual,
    eq8_filter,
    thresholds_from_validation,
)


def test_eq8_batch_filter_is_bit_identical_to_the_per_sample_detector():
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.1, size=(3000, 3))
    cfg = DetectorConfig(0.85, (0.1, 0.1, 0.1), (0.1, 0.1, 0.1), 0.15)
    e = eq8_filter(r, cfg.filter_x)
    re = combined_residual(e)
    a = alarms(cfg, e, re)
    det = ResidualDetector(cfg)
    for k in range(len(r)):
        e0, e1, e2, rk, ak = det.update(*r[k])
        assert (e0, e1, e2) == tuple(e[k])
        assert rk == re[k]
        assert ak == a[k]


def test_eq8_python_loop_is_bit_identical_to_lfilter():
    from scipy.signal import lfilter

    from diagd.diagnosis.detect import _eq8_loop

    r = np.random.default_rng(2).normal(size=(2000, 5))
    for x in (0.9, 0.85, 0.0):
        for axis, a in ((0, r), (1, r.T), (0, r[:, 0])):
            ref = lfilter([1.0 - x], [1.0, -x], a, axis=axis)
            assert np.array_equal(_eq8_loop(a, x, axis), ref)


def test_importing_the_pipeline_does_not_import_scipy_signal():
    import subprocess
    import sys

    code = "import sys, diagd.diagnosis.pipeline; print('scipy.signal' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_eq8_is_the_papers_first_order_filter():
    e = eq8_filter(np.array([1.0, 1.0, 1.0, 0.0]), 0.75)
    np.testing.assert_allclose(
        e, [0.25, 0.25 * 0.75 + 0.25, (0.4375 * 0.75 + 0.25), 0.578125 * 0.75]
    )


def test_paper_thresholds_are_two_sided_for_pressure():
    cfg = PAPER_DETECTOR
    assert cfg.hi == (0.2, 0.1, 0.1) and cfg.lo == (0.2, 0.13, 0.1) and cfg.combined == 0.18
    e = np.array(
        [
            [0.0, 0.11, 0.0],
            [0.0, -0.11, 0.0],
            [0.0, -0.14, 0.0],
            [0.15, 0.0, 0.0],
            [0.13, 0.09, 0.05],
        ]
    )
    re = combined_residual(e)
    # +0.11 > 0.1 alarms; -0.11 inside -0.13; -0.14 alarms; 0.15 speed: combined 0.15 < 0.18, no;
    # last: every channel inside, combined sqrt(0.13^2 + 0.09^2 + 0.05^2) = 0.166 < 0.18, no.
    assert alarms(cfg, e, re).tolist() == [True, False, True, False, False]
    assert alarms(
        cfg, np.array([[0.15, 0.09, 0.05]]), combined_residual(np.array([[0.15, 0.09, 0.05]]))
    )[0]


def test_thresholds_from_validation_bound_the_validation_residuals():
    rng = np.random.default_rng(1)
    e = eq8_filter(rng.normal(size=(20000, 3)) * [0.01, 0.02, 0.05] + [0.0, 0.005, 0.0], 0.9)
    cfg = thresholds_from_validation(e, 0.9, quantile=0.999, margin=1.2)
    assert cfg.hi[2] > cfg.hi[0] and cfg.lo[2] > cfg.lo[0]
    assert cfg.hi[1] > cfg.lo[1]  # the pressure bias shows as an asymmetric band
    frac = alarms(cfg, e, combined_residual(e)).mean()
    assert frac < 0.004
    again = thresholds_from_validation(e, 0.9, quantile=0.999, margin=2.4)
    np.testing.assert_allclose(np.array(again.hi), 2 * np.array(cfg.hi))


def test_config_round_trip_and_validation():
    cfg = DetectorConfig.from_dict(PAPER_DETECTOR.to_dict())
    assert cfg == PAPER_DETECTOR
    import pytest

    with pytest.raises(ValueError, match="filter_x"):
        DetectorConfig.from_dict({**PAPER_DETECTOR.to_dict(), "filter_x": 1.0})
