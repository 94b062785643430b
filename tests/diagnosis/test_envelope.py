"""Thresholds per operating cell (diagd.diagnosis.envelope): the fit, the cell arithmetic, the
same detections on every path (batch and step, numpy and compiled, through gaps and a threshold
written mid-run), the model file, and the calibration that divides by the factors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from diagd.diagnosis import kernels, modelfile
from diagd.diagnosis.calibrate import calibrate_thresholds
from diagd.diagnosis.envelope import (
    FACTOR_RANGE,
    PRIOR_RATIO,
    ThresholdEnvelope,
    fit_envelope,
    side_excursions,
)
from diagd.diagnosis.modelfile import ModelFileError
from diagd.diagnosis.pipeline import Diagnoser
from tests.diagnosis.test_gaps import _samples
from tests.diagnosis.test_kernels import _gapped

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


def test_a_cell_with_larger_excursions_gets_a_larger_factor_and_an_empty_one_the_prior():
    rng = np.random.default_rng(1)
    n = 40_000
    d = np.column_stack([rng.uniform(0, 0.6, n), rng.uniform(0, 1, n)])  # throttle < 0.6 only
    x = np.abs(rng.normal(size=(n, 7)))
    loud = (d[:, 0] < 0.2) & (d[:, 1] < 0.2)  # cell 0
    x[loud] *= 3.0
    env = fit_envelope([d], [x], bins=5)  # the cells below are of a 5 x 5 grid
    f = env.factors
    assert f[0].min() > 1.5  # the loud cell (its 3x also raises the whole driving's quantile)
    quiet = [c for c in range(5, 15)]  # throttle 0.2..0.6: visited, ordinary
    assert f[quiet].max() < 1.2
    empty = [c for c in range(20, 25)]  # throttle above 0.8: never driven
    np.testing.assert_allclose(f[empty], PRIOR_RATIO)
    assert f.min() >= FACTOR_RANGE[0] and f.max() <= FACTOR_RANGE[1]


def test_scalar_and_vector_cells_agree_at_edges_and_outside():
    env = ThresholdEnvelope(5, np.ones((25, 7)))
    vals = [-3.0, -0.1, 0.0, 0.19999, 0.2, 0.5, 0.79, 0.8, 0.99, 1.0, 1.7, math.nan, math.inf]
    u = np.array([a for a in vals for _ in vals])
    s = np.array([b for _ in vals for b in vals])
    vec = env.cells(u, s)
    assert vec.tolist() == [env.cell(a, b) for a, b in zip(u, s, strict=True)]
    assert vec.min() >= 0 and vec.max() <= 24
    assert env.cell(0.5, 0.9) == 2 * 5 + 4


@pytest.mark.parametrize(
    "bad",
    [
        {"bins": 5, "factors": np.ones((24, 7))},
        {"bins": 5, "factors": np.full((25, 7), 9.0)},
        {"bins": 0, "factors": np.ones((0, 7))},
        {"bins": 5, "factors": np.full((25, 7), np.nan)},
    ],
)
def test_a_bad_envelope_is_refused(bad):
    with pytest.raises(ValueError, match="envelope"):
        ThresholdEnvelope(bad["bins"], bad["factors"])


def _synthetic(seed=3):
    rng = np.random.default_rng(seed)
    return ThresholdEnvelope(5, rng.uniform(0.5, 2.0, (25, 7)))


@pytest.fixture(scope="module")
def gapped():
    return _gapped(simulate(load_scenario("paper")))


@pytest.fixture(scope="module")
def diag():
    return Diagnoser(**{**modelfile.load_parts(), "envelope": _synthetic()})


def _steps(d, samples, switch_at=None, detector=None):
    d.reset()
    out = []
    for k, s in enumerate(samples):
        if k == switch_at:
            d.set_detector(detector)
        out.append(d.step(s))
    return out


def test_every_path_gives_the_same_detections_with_an_envelope(diag, gapped):
    plain = Diagnoser.from_file()
    base = plain.run(gapped).detected
    diag.use_compiled(False)
    ref = diag.run(gapped)
    assert (ref.detected != base).sum() > 50  # the envelope acts
    samples = _samples(gapped)
    step = _steps(diag, samples)
    assert [v.detected for v in step] == ref.detected.tolist()
    if kernels.load() is not None:
        assert diag.use_compiled(True) or kernels.step_kernel() is None
        np.testing.assert_array_equal(diag.run(gapped).detected, ref.detected)
        if diag.use_compiled(True):
            fast = _steps(diag, samples)
            assert [v.detected for v in fast] == ref.detected.tolist()
    diag.use_compiled(None)
    diag.reset()


def test_a_one_cell_envelope_scales_every_path_alike(gapped):
    """bins = 1: one factor per side everywhere (the compiled step must not take it for none)."""
    env = ThresholdEnvelope(1, np.array([[0.6, 0.7, 0.8, 0.9, 1.1, 1.2, 0.5]]))
    d = Diagnoser(**{**modelfile.load_parts(), "envelope": env})
    part = gapped
    d.use_compiled(False)
    ref = d.run(part).detected
    assert (ref != Diagnoser.from_file().run(part).detected).any()
    samples = _samples(part)
    assert [v.detected for v in _steps(d, samples)] == ref.tolist()
    if d.use_compiled(True):
        assert [v.detected for v in _steps(d, samples)] == ref.tolist()


def test_a_threshold_written_mid_run_keeps_the_envelope(diag, gapped):
    samples = _samples({f: v[:1500] for f, v in gapped.items()})
    strict = dataclasses.replace(diag.detector, combined=diag.detector.combined / 4)
    out = {}
    for on in (False, True):
        if on and not diag.use_compiled(True):
            pytest.skip("no compiled step here")
        if not on:
            diag.use_compiled(False)
        out[on] = [v.detected for v in _steps(diag, samples, 700, strict)]
        diag.set_detector(Diagnoser.from_file().detector)
    diag.use_compiled(None)
    diag.reset()
    assert out[False] == out[True]
    # the batch path with the strict thresholds from the start agrees after the switch settles
    d2 = Diagnoser(**{**modelfile.load_parts(), "envelope": diag.envelope, "detector": strict})
    d2.use_compiled(False)
    batch = d2.run({f: v[:1500] for f, v in gapped.items()}).detected
    assert out[False][700:] == batch[700:].tolist()


def test_the_model_file_keeps_the_envelope_and_refuses_a_damaged_one(diag, tmp_path):
    p = diag.save(tmp_path / "m.npz")
    back = Diagnoser.from_file(p)
    np.testing.assert_array_equal(back.envelope.factors, diag.envelope.factors)
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["envelope"]["factors"][3][2] = 40.0
    meta["json_sha256"] = modelfile.json_sha256(meta)
    js.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="envelope"):
        Diagnoser.from_file(p)
    # a file without an envelope (the shipped default) loads without one
    assert Diagnoser.from_file().envelope is None


def test_the_monitor_says_its_thresholds_are_the_nominal_ones(diag, tmp_path):
    from diagd.cli.monitor import load_thresholds

    th, err, _ = load_thresholds(diag.save(tmp_path / "m.npz"), None)
    assert err is None and "nominal: per operating cell" in th.source
    assert th.hi == tuple(diag.detector.hi)
    th, err, _ = load_thresholds(None, None)
    assert "nominal" not in th.source


def test_the_calibration_divides_the_excursions_by_the_factors():
    rng = np.random.default_rng(5)
    e = [np.cumsum(rng.normal(size=(30_000, 3)), 0) * 0.001 % 0.05 - 0.025]
    plain = calibrate_thresholds(e, 0.9, 0.02, 0.1)
    halved = calibrate_thresholds(e, 0.9, 0.02, 0.1, scales=[np.full((30_000, 7), 2.0)])
    for a, b in zip(plain.fits, halved.fits, strict=True):
        assert b.threshold == pytest.approx(a.threshold / 2, rel=1e-9)
    x = side_excursions(e[0])
    assert x.shape == (30_000, 7) and (x >= 0).all()


def _above_range(gapped, diag):
    """The gapped paper run with the fuel above the model's trained range twice (300 and 40
    samples: a long hold at more fuel than the healthy driving had, and a short one)."""
    part = {k: v.copy() for k, v in gapped.items()}
    hi = diag.model.scaling_.u_hi[1]
    part["fuel_gps"][1000:1300] = hi * 1.05
    part["fuel_gps"][4000:4040] = hi * 1.01
    return part


def test_the_verdicts_are_held_after_an_input_above_its_range_in_every_path(gapped):
    """hold_above_s: while an input was above its trained range within the last 2 s, no
    detection and warming_up set (the model extrapolates there); batch, a batch in chunks,
    the numpy step and the compiled step agree, through the run's gaps and restarts."""
    parts = modelfile.load_parts()
    held_env = dataclasses.replace(_synthetic(), hold_above_s=2.0)
    d = Diagnoser(**{**parts, "envelope": held_env})
    plain = Diagnoser(**{**parts, "envelope": _synthetic()})
    assert d.range_hold_samples == 100 and plain.range_hold_samples == 0
    part = _above_range(gapped, d)
    d.use_compiled(False)
    ref = d.run(part)
    base = plain.run(part)
    newly = ref.warming_up & ~base.warming_up
    assert 300 + 99 <= newly.sum() <= 300 + 40 + 2 * 99  # each stretch and the 2 s after it
    assert not (ref.detected & newly).any()
    assert base.detected[newly].any()  # it detected there before: the hold is what stops it
    assert (ref.detected == base.detected)[~newly].all()  # and nothing else changed
    n = len(part["time_s"])
    # split inside each stretch above the range and inside a hold after one
    cuts = ((0, 1100), (1100, 1250), (1250, 4020), (4020, n))
    same_on_every_path(d, part, ref, cuts, ("warming_up", "detected"))


def same_on_every_path(d, part, ref, cuts, fields) -> None:
    """The batch of ``part`` in chunks (``cuts``: (start, end) pairs), the numpy step and the
    compiled step give ``ref``'s ``fields`` (VerdictArrays of the batch at once)."""
    d.reset()
    chunks = [d.run({k: v[a:b] for k, v in part.items()}, resume=True) for a, b in cuts]
    for f in fields:
        assert np.array_equal(np.concatenate([getattr(c, f) for c in chunks]), getattr(ref, f))
    samples = _samples(part)
    for compiled in (False, True):
        if compiled and not d.use_compiled(True):
            continue
        step = _steps(d, samples)
        for f in fields:
            assert [getattr(v, f) for v in step] == getattr(ref, f).tolist(), (f, compiled)
    d.use_compiled(None)
    d.reset()


def test_the_hold_above_the_range_is_kept_in_the_model_file(tmp_path):
    parts = modelfile.load_parts()
    held = Diagnoser(**{**parts, "envelope": dataclasses.replace(_synthetic(), hold_above_s=2.0)})
    p = held.save(tmp_path / "m.npz")
    back = Diagnoser.from_file(p)
    assert back.envelope.hold_above_s == 2.0 and back.range_hold_samples == 100
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["envelope"]["hold_above_s"] = 600.0
    meta["json_sha256"] = modelfile.json_sha256(meta)
    js.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="hold_above_s"):
        Diagnoser.from_file(p)
    q = Diagnoser(**{**parts, "envelope": _synthetic()}).save(tmp_path / "n.npz")
    meta = json.loads(q.with_suffix(".json").read_text())
    assert "hold_above_s" not in meta["envelope"]  # without a hold the file is as it was
    assert Diagnoser.from_file(q).range_hold_samples == 0
    with pytest.raises(ValueError, match="hold_above_s"):
        ThresholdEnvelope(5, np.ones((25, 7)), hold_above_s=-1.0)


def test_train_help_names_the_cells_train_fits():
    """`diagd train --help` says how many cells the thresholds move over; the parser does not
    import the numerics (start-up), so the number is written there: it must be BINS."""
    import argparse

    from diagd.cli import train as train_cli
    from diagd.diagnosis.envelope import BINS

    sub = argparse.ArgumentParser().add_subparsers()
    train_cli.register(sub)
    text = " ".join(sub.choices["train"].format_help().split())
    assert f"({BINS} x {BINS} cells of throttle" in text
