"""RBF building blocks: k-means++ centres, p-nearest-neighbour widths, Gaussian network fit."""

import numpy as np

from diagd.diagnosis.rbf import RBFNetwork, gaussian_features, kmeans, pnn_widths


def test_kmeans_finds_separated_clusters_and_is_seeded():
    rng = np.random.default_rng(0)
    true = np.array([[0.0, 0.0], [5.0, 5.0], [0.0, 5.0]])
    X = np.vstack([c + 0.1 * rng.normal(size=(200, 2)) for c in true])
    c1 = kmeans(X, 3, seed=4)
    c2 = kmeans(X, 3, seed=4)
    np.testing.assert_array_equal(c1, c2)
    for c in true:
        assert np.min(np.linalg.norm(c1 - c, axis=1)) < 0.05


def test_pnn_width_is_rms_distance_to_p_nearest_centres():
    c = np.array([[0.0], [1.0], [3.0], [7.0]])
    w = pnn_widths(c, p=2)
    # centre 0: nearest 1 (d=1) and 3 (d=3) -> sqrt((1 + 9) / 2)
    np.testing.assert_allclose(w, np.sqrt([(1 + 9) / 2, (1 + 4) / 2, (4 + 9) / 2, (16 + 36) / 2]))


def test_gaussian_features_are_one_at_the_centre():
    c = np.array([[0.0, 0.0], [1.0, 1.0]])
    phi = gaussian_features(np.array([[0.0, 0.0]]), c, np.array([1.0, 1.0]))
    np.testing.assert_allclose(phi, [[1.0, np.exp(-2.0)]])


def test_network_fits_a_sine_to_the_noise_level():
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 1, size=(1500, 1))
    y = np.sin(2 * np.pi * x[:, 0]) + 0.01 * rng.normal(size=1500)
    xt = np.linspace(0.05, 0.95, 200)[:, None]
    net = RBFNetwork(n_centres=15, solver="batch", mu=1.0, delta=1e8, bias=True).fit(x, y)
    rmse = np.sqrt(np.mean((net.predict(xt)[:, 0] - np.sin(2 * np.pi * xt[:, 0])) ** 2))
    assert rmse < 0.01 + 0.01


def test_rls_and_batch_solvers_agree_with_forgetting_factor_one():
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 1, size=(800, 2))
    y = np.column_stack([np.cos(3 * x[:, 0]) * x[:, 1], x[:, 0] ** 2])
    kw = dict(n_centres=8, mu=1.0, delta=1e4, linear=True, bias=True, seed=1)
    a = RBFNetwork(solver="rls", **kw).fit(x, y)
    b = RBFNetwork(solver="batch", **kw).fit(x, y)
    np.testing.assert_array_equal(a.centres_, b.centres_)
    np.testing.assert_allclose(a.W_, b.W_, atol=1e-8, rtol=0)
    np.testing.assert_allclose(a.predict(x), b.predict(x), atol=1e-8)
