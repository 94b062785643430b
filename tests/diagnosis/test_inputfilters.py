"""Low-passed inputs (ModelConfig.u_filters, diagd.diagnosis.inputfilters): the block closed
form is the recursion; a model reading them gives the same predictions stepped, in one batch,
in chunks and compiled; a Diagnoser on it the same verdicts on every path through gaps and
restarts (its step on numpy); the model file keeps them and refuses bad ones; the structure
search offers them to speed."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from diagd.diagnosis import inputfilters, kernels, modelfile
from diagd.diagnosis.model import EngineModel
from diagd.diagnosis.modelfile import ModelFileError
from diagd.diagnosis.pipeline import Diagnoser
from diagd.diagnosis.selection import _moves, with_fuel_filters
from diagd.diagnosis.train import AMBIENT_MODEL, DEFAULT_MODEL, describe_config
from tests.diagnosis.test_envelope import _steps, same_on_every_path
from tests.diagnosis.test_gaps import _samples
from tests.diagnosis.test_kernels import _gapped

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario

FILTERED = dataclasses.replace(
    DEFAULT_MODEL, u_filters=((1, 15.0), (0, 3.0)), u_inputs=((0, 1, 2), (0, 1, 3), (0, 1))
)


def _recursion(x, tau, prev=None):
    a = np.exp(-1.0 / tau)
    f = x[0] if prev is None else prev
    out = []
    for v in x:
        f = a * f + (1 - a) * v
        out.append(f)
    return np.array(out)


@pytest.mark.parametrize("tau", [0.3, 1.0, 3.0, 15.0, 300.0])
def test_the_closed_form_is_the_recursion_over_long_runs_and_from_a_value_before(tau):
    rng = np.random.default_rng(int(tau * 10))
    us = np.column_stack([rng.uniform(-0.2, 1.2, 5000), np.cumsum(rng.normal(0, 0.02, 5000))])
    got = inputfilters.augment(us, [(1, tau), (0, tau)])
    assert got.shape == (5000, 4)
    np.testing.assert_array_equal(got[:, :2], us)
    np.testing.assert_allclose(got[:, 2], _recursion(us[:, 1], tau), rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 3], _recursion(us[:, 0], tau), rtol=0, atol=1e-12)
    later = inputfilters.augment(us[2000:], [(1, tau)], prev=[got[1999, 2]])
    np.testing.assert_allclose(later[:, 2], got[2000:, 2], rtol=0, atol=1e-12)
    assert inputfilters.augment(us, []) is not None and inputfilters.augment(
        us[:0], [(1, tau)]
    ).shape == (0, 3)


def _io(r):
    return (
        np.column_stack([r.throttle_deg, r.fuel_gps]),
        np.column_stack([r.speed_rpm, r.map_kpa, r.mat_degc]),
    )


@pytest.fixture(scope="module")
def filtered_model():
    h = load_scenario("healthy")
    runs = [_io(simulate(dataclasses.replace(h, seed=s, samples=1500))) for s in (100, 101)]
    return EngineModel(FILTERED).fit([u for u, _ in runs], [y for _, y in runs])


def test_a_model_reading_low_passed_inputs_predicts_alike_on_every_path(filtered_model):
    m = filtered_model
    u, y = _io(simulate(dataclasses.replace(load_scenario("healthy"), seed=300, samples=1200)))
    us, ys = m.scaling_.u(u), m.scaling_.y(y)
    runner = m.runner()
    batch = runner.run_scaled(us, ys[0])
    st = m.runner()
    stepped = [st.start(us[0], ys[0])] + [st.step(us[k]).copy() for k in range(1, len(us))]
    np.testing.assert_allclose(np.array(stepped), batch, rtol=0, atol=1e-12)
    np.testing.assert_allclose(runner.end_state, st.state, rtol=0, atol=1e-12)
    first = m.runner()
    a = first.run_scaled(us[:517], ys[0])
    b = m.runner().run_scaled(us[517:], None, state=first.end_state)
    np.testing.assert_allclose(np.vstack([a, b]), batch, rtol=0, atol=1e-12)
    k = kernels.load()
    if k is not None:
        fast = m.runner().run_scaled(us, ys[0], compiled=k)
        np.testing.assert_allclose(fast, batch, rtol=0, atol=1e-12)
    # not vacuous: without the filters the same data gives another model
    plain = EngineModel(DEFAULT_MODEL).fit([u], [y])
    assert np.abs(plain.runner().run_scaled(us, ys[0]) - batch).max() > 1e-4


def test_a_diagnoser_on_it_gives_the_same_verdicts_on_every_path(filtered_model):
    d = Diagnoser(**{**modelfile.load_parts(), "model": filtered_model})
    part = _gapped(simulate(load_scenario("paper")))
    d.use_compiled(False)
    ref = d.run(part)
    assert d.use_compiled(True) is False  # the compiled step does not carry the filters
    d.use_compiled(None)
    n = len(ref)
    cuts = [(0, 701), (701, 702), (702, 2900), (2900, n)]
    same_on_every_path(d, part, ref, cuts, ("detected", "warming_up", "fault"))
    d.reset()  # the filtered residuals too, to round-off (the closed form starts anew a chunk)
    chunks = [d.run({k: v[a:b] for k, v in part.items()}, resume=True) for a, b in cuts]
    np.testing.assert_allclose(
        np.concatenate([c.residuals for c in chunks]), ref.residuals, rtol=0, atol=1e-12
    )
    d.reset()
    stepped = np.array([v.residuals for v in _steps(d, _samples(part))])
    np.testing.assert_allclose(stepped, ref.residuals, rtol=0, atol=1e-12)
    assert ref.detected.sum() > 0 and ref.warming_up.sum() > 150  # the gaps and restarts act
    if kernels.load() is not None:  # the batch compiled: the same residuals
        d.use_compiled(None)
        np.testing.assert_allclose(d.run(part).residuals, ref.residuals, rtol=0, atol=1e-12)


def test_the_model_file_keeps_the_filters_and_refuses_bad_ones(filtered_model, tmp_path):
    d = Diagnoser(**{**modelfile.load_parts(), "model": filtered_model})
    p = d.save(tmp_path / "f.npz")
    back = Diagnoser.from_file(p)
    assert back.model.config.u_filters == FILTERED.u_filters
    assert back.model.config.u_inputs == FILTERED.u_inputs
    js = p.with_suffix(".json")
    good = json.loads(js.read_text())
    assert good["model"]["u_filters"] == [[1, 15.0], [0, 3.0]]
    for bad, what in (
        ([[2, 15.0]], "u_filters"),
        ([[1, 0.0]], "u_filters"),
        ([[1, 5000.0]], "u_filters"),
        ([[1]], "u_filters"),
        ("fuel", "u_filters"),
    ):
        meta = json.loads(json.dumps(good))
        meta["model"]["u_filters"] = bad
        meta["json_sha256"] = modelfile.json_sha256(meta)
        js.write_text(json.dumps(meta))
        with pytest.raises(ModelFileError, match=what):
            Diagnoser.from_file(p)
    # without filters the section is as it was (the shipped default rebuilds byte for byte)
    assert "u_filters" not in DEFAULT_MODEL.to_dict()


def test_the_search_offers_speed_the_low_passed_fuel_in_seconds():
    fuel = [arg for kind, arg in _moves(DEFAULT_MODEL, 0.02) if kind == "fuel"]
    assert fuel == [(15.0,), (10.0, 30.0), (30.0,)]
    assert [arg for kind, arg in _moves(DEFAULT_MODEL, 0.01) if kind == "fuel"][0] == (30.0,)
    assert _moves(DEFAULT_MODEL)[:40].count(("fuel", (15.0,))) == 1  # inside the default budget
    cfg = with_fuel_filters(AMBIENT_MODEL, (15.0,))
    assert cfg.u_filters == ((1, 15.0),) and cfg.u_inputs == ((1, 2), (0, 1), (0, 1))
    again = with_fuel_filters(cfg, (10.0, 30.0))  # replaces, does not pile up
    assert again.u_filters == ((1, 10.0), (1, 30.0)) and again.u_inputs[0] == (1, 2, 3)
    assert "low-passed, tau 15 samples" in describe_config(cfg)
