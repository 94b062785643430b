"""RLS with forgetting factor against the batch (weighted) least squares it must converge to."""

import numpy as np
import pytest

from diagd.diagnosis.rls import RecursiveLeastSquares, weighted_least_squares


def _data(n=400, m=6, outputs=2, seed=0):
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, m))
    W = rng.normal(size=(m, outputs))
    Y = Phi @ W + 0.01 * rng.normal(size=(n, outputs))
    return Phi, Y, W


@pytest.mark.parametrize("mu", [1.0, 0.98])
def test_rls_equals_weighted_batch_least_squares(mu):
    Phi, Y, _ = _data()
    rls = RecursiveLeastSquares(Phi.shape[1], Y.shape[1], mu=mu, delta=1e8, w0=1e-6)
    rls.learn_many(Phi, Y)
    W_batch = weighted_least_squares(Phi, Y, mu=mu, delta=1e8, w0=1e-6)
    np.testing.assert_allclose(rls.W_, W_batch, atol=1e-8, rtol=0)


def test_rls_mu_one_is_plain_least_squares():
    Phi, Y, _ = _data()
    rls = RecursiveLeastSquares(Phi.shape[1], Y.shape[1], mu=1.0, delta=1e8).learn_many(Phi, Y)
    W_ls, *_ = np.linalg.lstsq(Phi, Y, rcond=None)
    np.testing.assert_allclose(rls.W_, W_ls, atol=1e-8, rtol=0)


def test_rls_keeps_P_symmetric_positive_definite():
    Phi, Y, _ = _data(n=2000, seed=3)
    rls = RecursiveLeastSquares(Phi.shape[1], Y.shape[1], mu=0.98, delta=1e8)
    for phi, y in zip(Phi, Y, strict=True):
        rls.learn_one(phi, y)
        assert np.array_equal(rls.P_, rls.P_.T)
    assert np.linalg.eigvalsh(rls.P_).min() > 0


def test_paper_initialisation_and_predict_one():
    rls = RecursiveLeastSquares(4, 3, mu=0.98, delta=1e8)
    np.testing.assert_array_equal(rls.W_, np.full((4, 3), 1e-6))
    np.testing.assert_array_equal(rls.P_, 1e8 * np.eye(4))
    np.testing.assert_allclose(rls.predict_one(np.ones(4)), np.full(3, 4e-6))


def test_forgetting_tracks_a_change_plain_ls_does_not():
    rng = np.random.default_rng(1)
    Phi = rng.normal(size=(600, 3))
    Y = np.where(
        np.arange(600)[:, None] < 300, Phi @ [[1.0], [2.0], [3.0]], Phi @ [[-1.0], [0.0], [1.0]]
    )
    fast = RecursiveLeastSquares(3, 1, mu=0.9).learn_many(Phi, Y)
    slow = RecursiveLeastSquares(3, 1, mu=1.0).learn_many(Phi, Y)
    np.testing.assert_allclose(fast.W_[:, 0], [-1.0, 0.0, 1.0], atol=1e-6)
    assert np.abs(slow.W_[:, 0] - [-1.0, 0.0, 1.0]).max() > 0.5


@pytest.mark.parametrize("mu", [0.0, 1.5, -1])
def test_bad_forgetting_factor_rejected(mu):
    with pytest.raises(ValueError, match="forgetting factor"):
        RecursiveLeastSquares(3, 1, mu=mu)
