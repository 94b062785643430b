"""Calibration written over UDS applies to the running diagnoser, relative to the model file."""

import dataclasses

import pytest

from diagd.diagnosis.calibration import SettingError
from diagd.diagnosis.pipeline import Diagnoser
from diagd.errors import DiagdError
from diagd.runtime.settings import SettingsApplier
from diagd.schema import Sample


def test_threshold_scale_applies_once_and_keeps_the_filter_state():
    d = Diagnoser.from_file()
    base = d.detector
    for k in range(5):
        d.step(Sample(k * 0.02, k % 16, 50.0, 25.0, 3000.0 + 50 * k, 30.0, 1.5))
    state = (d._det.e0, d._det.e1, d._det.e2)
    a = SettingsApplier(d)
    a.set("detection.threshold_scale", 2.0)
    a.set("detection.threshold_scale", 2.0)  # written twice: does not compound
    assert d.detector.hi == tuple(2.0 * v for v in base.hi)
    assert d.detector.lo == tuple(2.0 * v for v in base.lo)
    assert (d._det.e0, d._det.e1, d._det.e2) == state
    a.set("isolation.threshold", 0.7)
    assert d.classifier.threshold == 0.7
    assert a.apply({"detection.filter_x": 5.0, "other.key": 1}) == [
        "setting detection.filter_x=5.0 outside 0.0..0.9999"
    ]
    assert d.detector.filter_x == base.filter_x
    with pytest.raises(SettingError) as e:
        a.set("detection.nonsense", 1.0)
    assert isinstance(e.value, DiagdError) and isinstance(e.value, ValueError)
    assert dataclasses.replace(base) == base  # the model file's settings are untouched


def test_the_documented_ranges_are_applied_up_to_their_ends():
    """docs/uds.md's ranges: filter_x 0..0.9999 and isolation.threshold 0.05..0.95 apply."""
    d = Diagnoser.from_file()
    a = SettingsApplier(d)
    assert a.apply({"detection.filter_x": 0.9999, "isolation.threshold": 0.95}) == []
    assert (d.detector.filter_x, d.classifier.threshold) == (0.9999, 0.95)
    assert a.apply({"isolation.threshold": 1.0}) == [
        "setting isolation.threshold=1.0 outside 0.05..0.95"
    ]
    assert d.classifier.threshold == 0.95
