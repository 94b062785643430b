"""The calibration judges the model that runs, on the driving it learnt from: honest only if that
model's free-running error on its own training runs is not smaller than on driving it never saw."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diagd.diagnosis.calibrate import calibrate_thresholds
from diagd.diagnosis.envelope import fit_envelope, side_excursions
from diagd.diagnosis.pipeline import io_arrays
from diagd.diagnosis.train import (
    DEFAULT_MODEL,
    DefaultSettings,
    own_residuals,
    own_residuals_with_descriptors,
    train_diagnoser,
)
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate


def _runs(seeds):
    h = load_scenario("healthy")
    return [simulate(dataclasses.replace(h, seed=s)) for s in seeds]


@pytest.fixture(scope="module")
def ten_minutes():
    return _runs(range(100, 105))


def test_own_residuals_are_not_optimistic(ten_minutes):
    from diagd.diagnosis.model import EngineModel

    train = [io_arrays(r) for r in ten_minutes]
    fresh = [io_arrays(r) for r in _runs(range(3000, 3005))]
    m = EngineModel(DEFAULT_MODEL).fit([r[1] for r in train], [r[2] for r in train])
    own = np.quantile(np.abs(np.vstack(own_residuals(m, train, 0.9, 150))), 0.99, axis=0)
    new = np.quantile(np.abs(np.vstack(own_residuals(m, fresh, 0.9, 150))), 0.99, axis=0)
    # measured 1.02 / 1.07 / 0.93 (speed, pressure, temperature): a model that had learnt its
    # training runs' noise would show well under 1 here
    assert np.all(own / new > 0.8), own / new


def test_calibrated_thresholds_are_those_of_the_running_model(ten_minutes):
    """With the envelope (the default): fitted on the running model's own residuals at its own
    operating points, the thresholds calibrated on the excursions over its factors; without
    it, the plain calibration of those residuals."""
    diag, rep = train_diagnoser(ten_minutes, false_alarms_per_hour=0.1)
    runs = [io_arrays(r) for r in ten_minutes]
    filt, desc = own_residuals_with_descriptors(diag.model, runs, 0.9, 150)
    k = DefaultSettings().confirm_samples
    env = fit_envelope(desc, [side_excursions(f) for f in filt], hold_above_s=2.0)
    np.testing.assert_array_equal(diag.envelope.factors, env.factors)
    assert diag.envelope.hold_above_s == env.hold_above_s == 2.0
    scales = [env.scale(d[:, 0], d[:, 1]) for d in desc]
    cal = calibrate_thresholds(filt, 0.9, 0.02, 0.1, scales=scales, confirm_samples=k)
    assert k > 1 and diag.detector.confirm_samples == k  # confirmed after k alarms in a row
    assert diag.detector == cal.detector == rep.calibration.detector
    assert any("operating cell" in n for n in rep.notes)

    plain, rep = train_diagnoser(
        ten_minutes, false_alarms_per_hour=0.1, settings=DefaultSettings(threshold_envelope=False)
    )
    cal = calibrate_thresholds(
        own_residuals(plain.model, runs, 0.9, 150), 0.9, 0.02, 0.1, confirm_samples=k
    )
    assert plain.envelope is None
    assert plain.detector == cal.detector == rep.calibration.detector
