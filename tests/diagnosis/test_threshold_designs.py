"""bench/threshold_designs.py scores other thresholds with its own detector; its rows mean what
diagd would do only if that detector is diagd's. Checked against ``Diagnoser.run`` with an
envelope, a range hold and a confirmation, on a fault run and with the thresholds changed."""

import dataclasses

import numpy as np
import pytest

from diagd.diagnosis import modelfile
from diagd.diagnosis.detect import side_thresholds
from diagd.diagnosis.envelope import ThresholdEnvelope
from diagd.diagnosis.pipeline import Diagnoser

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


def test_the_bench_detector_is_diagds(bench):
    b = bench("threshold_designs")
    parts = modelfile.load_parts()
    rng = np.random.default_rng(5)
    env = ThresholdEnvelope(8, rng.uniform(0.5, 2.0, (64, 7)), hold_above_s=2.0)
    det = dataclasses.replace(parts["detector"], confirm_samples=3)
    r = simulate(load_scenario("paper"))
    fuel_hi = parts["model"].scaling_.u_hi[1]
    r.fuel_gps[2000:2100] = fuel_hi * 1.05  # above the trained range: the hold
    for factor in (1.0, 0.7):  # as given, and lower: other detections to agree on
        d = Diagnoser(**{**parts, "detector": det, "envelope": env})
        th = side_thresholds(det) * factor
        d.set_detector(dataclasses.replace(det, hi=tuple(th[[0, 2, 4]]),
                                           lo=tuple(th[[1, 3, 5]]), combined=th[6]))  # fmt: skip
        (row,) = b.Runs(d, [r]).rows
        assert row["warm"][2000:2150].all() and row["detected"].any()
        mine = b.detect(row, th, env, 3)
        np.testing.assert_array_equal(mine, row["detected"])
        assert not np.array_equal(mine, b.detect(row, th, env, 1))  # the confirmation matters
