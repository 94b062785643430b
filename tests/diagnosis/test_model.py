"""The independent engine model on virtual_ecu data: free-running accuracy and its fast loop."""

import dataclasses

import numpy as np
import pytest

from diagd.diagnosis.model import EngineModel, ModelConfig, Scaling
from diagd.diagnosis.pipeline import io_arrays
from diagd.diagnosis.train import DEFAULT_MODEL, PAPER_MODEL

simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


@pytest.fixture(scope="module")
def runs():
    h = load_scenario("healthy")
    train = [io_arrays(simulate(dataclasses.replace(h, seed=s, samples=4000))) for s in (900, 901)]
    val = io_arrays(simulate(dataclasses.replace(h, seed=950, samples=3000)))
    return train, val


def _free_run_mae(model, val):
    _, u, y = val
    pred = model.simulate(u, y[0])
    return np.abs(model.scaling_.y(y) - pred)[50:].mean(0)


def test_incremental_form_beats_the_plain_form_free_running(runs):
    train, val = runs
    u, y = [r[1] for r in train], [r[2] for r in train]
    plain = EngineModel(dataclasses.replace(PAPER_MODEL, solver="batch", mu=1.0)).fit(u, y)
    incr = EngineModel(DEFAULT_MODEL).fit(u, y)
    mae_plain, mae_incr = _free_run_mae(plain, val), _free_run_mae(incr, val)
    assert (mae_incr * 5 < mae_plain).all(), (mae_incr, mae_plain)
    assert (mae_incr < [0.02, 0.02, 0.06]).all(), mae_incr


def test_compiled_loop_equals_the_networks(runs):
    train, _ = runs
    _, u, y = train[0]
    cfg = dataclasses.replace(DEFAULT_MODEL, n_centres=8)
    m = EngineModel(cfg).fit(u, y)
    from diagd.diagnosis.model import build_regressors

    Z = build_regressors(cfg, m.scaling_.u(u), m.scaling_.y(y))
    out = m.stack_.many(Z)
    for c, net in enumerate(m.nets_):
        np.testing.assert_allclose(out[:, c], net.predict(Z[:, m.cols_[c]])[:, 0], atol=1e-10)
    # the per-sample loop: start from measured, then its z(k) must be the series-parallel
    # regressor built from its own outputs
    runner = m.runner()
    us, ys = m.scaling_.u(u[:200]), m.scaling_.y(y[:200])
    pred = runner.run_scaled(us, ys[0])
    L = 3
    Zown = build_regressors(cfg, us, pred)
    step_out = m.stack_.many(Zown) + pred[L - 1 : -1]
    np.testing.assert_allclose(pred[L:], np.clip(step_out, -1, 2), atol=1e-10)


def test_paper_form_shared_network_and_state_round_trip(runs):
    train, val = runs
    _, u, y = train[0]
    m = EngineModel(PAPER_MODEL).fit(u[:1000], y[:1000])
    assert len(m.nets_) == 1 and m.nets_[0].W_.shape == (12, 3)
    m2 = EngineModel.from_state(m.config, Scaling.from_dict(m.scaling_.to_dict()), m.get_state())
    _, uv, yv = val
    np.testing.assert_array_equal(m.simulate(uv[:300], yv[0]), m2.simulate(uv[:300], yv[0]))


def test_scaling_maps_training_range_to_unit_interval(runs):
    train, _ = runs
    _, u, y = train[0]
    sc = Scaling.from_data(u, y)
    ys = sc.y(y)
    np.testing.assert_allclose(ys.min(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(ys.max(0), 1.0, atol=1e-12)
    np.testing.assert_allclose(sc.y_inverse(ys), y)


def test_lag_validation():
    with pytest.raises(ValueError, match="lags"):
        EngineModel(ModelConfig(y_lags=((0,), (1,), (1,)))).fit(
            np.zeros((10, 2)), np.zeros((10, 3))
        )
