"""Gaussian radial basis function networks: k-means centres, p-nearest-neighbour widths, RLS weights.

phi_i(x) = exp(-|x - c_i|^2 / sigma_i^2). Centres c_i by k-means (k-means++ start, seeded),
widths by the p-nearest-neighbours rule sigma_i = sqrt(mean_{j in pNN(i)} |c_i - c_j|^2)
(Moody-Darken, p = 2 as in the paper), output weights linear in the basis (optionally with
linear terms in x and a bias beside the Gaussians) by recursive least squares with a forgetting
factor (``diagd.diagnosis.rls``), or by the batch weighted least squares RLS converges to.
"""

from __future__ import annotations

import numpy as np

from diagd.diagnosis.rls import RecursiveLeastSquares, weighted_least_squares


def kmeans(
    X: np.ndarray, k: int, seed: int = 0, n_iter: int = 100, tol: float = 1e-10
) -> np.ndarray:
    """Lloyd's k-means with a k-means++ start; returns centres (k, d). Deterministic for a seed."""
    X = np.asarray(X, dtype=float)
    n = len(X)
    if k < 1 or k > n:
        raise ValueError(f"need 1 <= k <= n_samples, got k={k}, n={n}")
    rng = np.random.default_rng(seed)
    centres = np.empty((k, X.shape[1]))
    centres[0] = X[rng.integers(n)]
    d2 = ((X - centres[0]) ** 2).sum(1)
    for i in range(1, k):
        total = d2.sum()
        idx = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres[i] = X[idx]
        d2 = np.minimum(d2, ((X - centres[i]) ** 2).sum(1))
    xx = (X**2).sum(1)[:, None]
    for _ in range(n_iter):
        dist = xx - 2 * X @ centres.T + (centres**2).sum(1)[None, :]
        label = dist.argmin(1)
        new = centres.copy()
        for j in range(k):
            members = X[label == j]
            if len(members):
                new[j] = members.mean(0)
            else:  # empty cluster: re-seed at the worst-served point
                new[j] = X[dist.min(1).argmax()]
        shift = ((new - centres) ** 2).sum()
        centres = new
        if shift <= tol:
            break
    return centres


def pnn_widths(centres: np.ndarray, p: int = 2) -> np.ndarray:
    """sigma_i = RMS distance from centre i to its p nearest other centres (floor: tiny positive)."""
    c = np.asarray(centres, dtype=float)
    k = len(c)
    if k == 1:
        return np.ones(1)
    p = max(1, min(int(p), k - 1))
    d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    nearest = np.sort(d2, axis=1)[:, :p]
    return np.sqrt(np.maximum(nearest.mean(1), 1e-12))


def gaussian_features(X: np.ndarray, centres: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Gaussian activations (N, k) of inputs X (N, d)."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    d2 = ((X[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    return np.exp(-d2 / widths**2)


class RBFNetwork:
    """Gaussian RBF network y = W^T [phi(x); x (if linear); 1 (if bias)].

    Parameters
    ----------
    n_centres : hidden nodes.
    p : neighbours for the width rule.
    width_scale : multiplies every p-NN width (1 = the plain rule).
    linear, bias : add linear terms in x and a constant beside the Gaussians.
    solver : "rls" (sequential, as in the paper) or "batch" (the weighted LS RLS converges to).
    mu, delta, w0 : RLS forgetting factor, P(0) = delta I, w(0) = w0 * ones.
    seed : k-means++ seed.
    max_kmeans_samples : k-means runs on at most this many (evenly spaced) rows; None = all.
    min_width : floor on the widths (tight clusters would otherwise get needle-thin Gaussians).
    """

    def __init__(
        self,
        n_centres: int = 12,
        p: int = 2,
        width_scale: float = 1.0,
        linear: bool = False,
        bias: bool = False,
        solver: str = "rls",
        mu: float = 0.98,
        delta: float = 1e8,
        w0: float = 1e-6,
        seed: int = 0,
        max_kmeans_samples: int | None = 6000,
        min_width: float = 0.0,
    ):
        if solver not in ("rls", "batch"):
            raise ValueError(f"solver must be 'rls' or 'batch', got {solver!r}")
        self.n_centres = n_centres
        self.p = p
        self.width_scale = width_scale
        self.linear = linear
        self.bias = bias
        self.solver = solver
        self.mu = mu
        self.delta = delta
        self.w0 = w0
        self.seed = seed
        self.max_kmeans_samples = max_kmeans_samples
        self.min_width = min_width

    # -- features -------------------------------------------------------------------------------
    def features(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        parts = [gaussian_features(X, self.centres_, self.widths_)]
        if self.linear:
            parts.append(X)
        if self.bias:
            parts.append(np.ones((len(X), 1)))
        return np.hstack(parts) if len(parts) > 1 else parts[0]

    @property
    def n_features_(self) -> int:
        return len(self.centres_) + (self.centres_.shape[1] if self.linear else 0) + int(self.bias)

    # -- fitting --------------------------------------------------------------------------------
    def fit_centres(self, X: np.ndarray) -> RBFNetwork:
        X = np.asarray(X, dtype=float)
        k = min(self.n_centres, len(X))
        if self.max_kmeans_samples and len(X) > self.max_kmeans_samples:
            # k-means on an evenly spaced subsample: same centres to within the data's
            # resolution, a fraction of the time on long training runs.
            step = -(-len(X) // self.max_kmeans_samples)
            X = X[::step]
        self.centres_ = kmeans(X, k, seed=self.seed)
        self.widths_ = np.maximum(
            pnn_widths(self.centres_, self.p) * self.width_scale, self.min_width
        )
        return self

    def fit(self, X: np.ndarray, Y: np.ndarray) -> RBFNetwork:
        """Centres and widths from X, then the output weights from (X, Y)."""
        self.fit_centres(X)
        return self.fit_weights(X, Y)

    def fit_weights(self, X: np.ndarray, Y: np.ndarray) -> RBFNetwork:
        Y = np.asarray(Y, dtype=float)
        self.n_outputs_ = 1 if Y.ndim == 1 else Y.shape[1]
        Phi = self.features(X)
        Y2 = Y.reshape(len(Phi), -1)
        if self.solver == "rls":
            rls = RecursiveLeastSquares(Phi.shape[1], Y2.shape[1], self.mu, self.delta, self.w0)
            rls.learn_many(Phi, Y2)
            self.W_ = rls.W_
        else:
            self.W_ = weighted_least_squares(Phi, Y2, self.mu, self.delta, self.w0)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Outputs (N, n_outputs) for inputs (N, d)."""
        return self.features(X) @ self.W_

    # -- persistence ----------------------------------------------------------------------------
    def get_state(self) -> dict[str, np.ndarray]:
        return {"centres": self.centres_, "widths": self.widths_, "W": self.W_}

    def set_state(self, state: dict[str, np.ndarray]) -> RBFNetwork:
        self.centres_ = np.asarray(state["centres"], dtype=float)
        self.widths_ = np.asarray(state["widths"], dtype=float)
        self.W_ = np.asarray(state["W"], dtype=float)
        self.n_outputs_ = self.W_.shape[1]
        return self
