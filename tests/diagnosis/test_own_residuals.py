"""The calibration judges the model that runs, on the driving it learnt from: honest only if that
model's free-running error on its own training runs is not smaller than on driving it never saw."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diagd.diagnosis.calibrate import calibrate_thresholds
from diagd.diagnosis.pipeline import io_arrays
from diagd.diagnosis.train import DEFAULT_MODEL, own_residuals, train_diagnoser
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
    diag, rep = train_diagnoser(ten_minutes, false_alarms_per_hour=0.1)
    runs = [io_arrays(r) for r in ten_minutes]
    cal = calibrate_thresholds(own_residuals(diag.model, runs, 0.9, 150), 0.9, 0.02, 0.1)
    assert diag.detector == cal.detector == rep.calibration.detector
