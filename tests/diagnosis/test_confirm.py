"""A detection confirmed after k alarms in a row (DetectorConfig.confirm_samples): the counting
rule, the same detections on every path (batch, a batch in chunks, numpy step, compiled step,
through the gapped run's gaps and restarts), the model file, and the calibration for it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from diagd.diagnosis import modelfile
from diagd.diagnosis.calibrate import calibrate_thresholds, held_excursions
from diagd.diagnosis.detect import DetectorConfig, confirmed
from diagd.diagnosis.modelfile import ModelFileError
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import NO_FAULT
from tests.diagnosis.test_envelope import same_on_every_path
from tests.diagnosis.test_gaps import _samples
from tests.diagnosis.test_kernels import _gapped

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


def test_confirmed_counts_as_the_step_does():
    rng = np.random.default_rng(5)
    for _ in range(300):
        n, k, run0 = int(rng.integers(0, 40)), int(rng.integers(1, 7)), int(rng.integers(0, 7))
        alarm = rng.random(n) < rng.choice([0.2, 0.6, 0.9])
        run, want = min(run0, k), []
        for a in alarm:  # Diagnoser._step_confirmed
            run = min(run + 1, k) if a else 0
            want.append(run >= k)
        got, after = confirmed(alarm, k, run0)
        assert got.tolist() == want and after == run, (alarm, k, run0)


def test_held_excursions_are_the_level_held_for_k_samples():
    x = np.array([[0.1], [0.5], [0.4], [0.6], [0.2], [0.9], [0.8], [0.7]]).repeat(7, axis=1)
    h = held_excursions(x, 3)
    assert h[:2].tolist() == [[0.0] * 7] * 2  # not yet 3 samples
    np.testing.assert_allclose(h[2:, 0], [0.1, 0.4, 0.2, 0.2, 0.2, 0.7])
    for level in (0.15, 0.3, 0.45, 0.65):  # above the level for 3 in a row <=> held > level
        assert ((h[:, 0] > level) == confirmed(x[:, 0] > level, 3)[0]).all()
    assert held_excursions(x, 1) is x


@pytest.fixture(scope="module")
def gapped():
    return _gapped(simulate(load_scenario("paper")))


@pytest.mark.parametrize("k", [2, 5])
def test_every_path_confirms_alike(gapped, k):
    parts = modelfile.load_parts()
    plain = Diagnoser(**parts)
    d = Diagnoser(
        **{**parts, "detector": dataclasses.replace(parts["detector"], confirm_samples=k)}
    )
    base = plain.run(gapped)
    d.use_compiled(False)
    ref = d.run(gapped)
    want, _ = confirmed(base.detected, k)
    assert (ref.detected == want).all()  # the rule, on this run without a restart given
    assert (base.detected & ~ref.detected).sum() >= k - 1  # it held back some
    assert (ref.fault[~ref.detected] == NO_FAULT).all()
    assert (ref.fault[ref.detected] == base.fault[ref.detected]).all()
    # the batch split at every sample of one detection's start, the steps
    cuts = _cuts(base.detected, len(gapped["time_s"]))
    same_on_every_path(d, gapped, ref, cuts, ("detected", "fault"))
    samples = _samples(gapped)
    # a restart given clears the run, in batch and step alike
    at = int(np.flatnonzero(ref.detected)[0]) + 1
    d.use_compiled(False)
    cut = d.run(gapped, restarts=[at])
    stepped = []
    d.reset()
    for i, s in enumerate(samples):
        if i == at:
            d.reset()
        stepped.append(d.step(s).detected)
    assert stepped == cut.detected.tolist()
    d.use_compiled(None)


def _cuts(detected, n):
    first = int(np.flatnonzero(detected)[0])
    edges = sorted({0, *range(first - 1, first + 4), n})
    return list(zip(edges[:-1], edges[1:], strict=True))


def test_the_model_file_keeps_the_confirmation_and_refuses_a_bad_one(tmp_path):
    parts = modelfile.load_parts()
    det = dataclasses.replace(parts["detector"], confirm_samples=4)
    p = Diagnoser(**{**parts, "detector": det}).save(tmp_path / "m.npz")
    back = Diagnoser.from_file(p)
    assert back.detector.confirm_samples == 4 and back.detector == det
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    for bad in (0, 51, 2.5, "4"):
        meta["detector"]["confirm_samples"] = bad
        meta["json_sha256"] = modelfile.json_sha256(meta)
        js.write_text(json.dumps(meta))
        with pytest.raises(ModelFileError, match="confirm_samples"):
            Diagnoser.from_file(p)
    # without it the file is as it was, and detects at once
    q = Diagnoser(**parts).save(tmp_path / "n.npz")
    assert "confirm_samples" not in json.loads(q.with_suffix(".json").read_text())["detector"]
    assert Diagnoser.from_file(q).detector.confirm_samples == 1
    with pytest.raises(ValueError, match="confirm_samples"):
        DetectorConfig.from_dict({**det.to_dict(), "confirm_samples": True})


def test_the_calibration_for_a_confirmation_gives_lower_thresholds():
    """Excursions must hold for k samples: the same rate is reached at lower levels."""
    rng = np.random.default_rng(2)
    runs = []
    for _ in range(5):
        r = np.zeros((6000, 3))
        for c in range(3):  # a slow, filtered noise, as the eq. 8 residuals are
            w = rng.normal(size=6000)
            for i in range(1, 6000):
                r[i, c] = 0.9 * r[i - 1, c] + 0.1 * w[i]
        runs.append(0.01 * r)
    one = calibrate_thresholds(runs, 0.9, 0.02, 0.1)
    four = calibrate_thresholds(runs, 0.9, 0.02, 0.1, confirm_samples=4)
    assert four.detector.confirm_samples == 4 and one.detector.confirm_samples == 1
    assert all(a < b for a, b in zip(four.detector.hi, one.detector.hi, strict=True))
    assert four.detector.combined < one.detector.combined
