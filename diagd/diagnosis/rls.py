"""Recursive least squares with a forgetting factor, for the linear output weights of RBF nets.

River style: ``learn_one(phi, y)`` updates with one regressor vector, ``predict_one(phi)`` gives
the current output. Multi-output: the weight matrix is ``(n_features, n_outputs)`` and one
gain serves all outputs (they share the regressor, as in the paper's RBF networks).

The paper's initialisation is ``w(0) = 1e-6 * ones`` and ``P(0) = delta * I``; the forgetting
factor ``mu`` (the paper's symbol) weights a sample ``j`` steps old by ``mu**j``.
"""

from __future__ import annotations

import numpy as np


class RecursiveLeastSquares:
    """Exponentially weighted RLS: minimises sum_k mu^(N-k) |y_k - phi_k^T W|^2 (+ prior).

    Parameters
    ----------
    n_features, n_outputs : sizes of the regressor and of the target.
    mu : forgetting factor in (0, 1]; 1 means plain least squares.
    delta : P(0) = delta * I; large delta = weak prior on w(0).
    w0 : initial weight value (every entry), 1e-6 as in the paper.
    """

    def __init__(
        self,
        n_features: int,
        n_outputs: int = 1,
        mu: float = 1.0,
        delta: float = 1e8,
        w0: float = 1e-6,
    ):
        if not 0.0 < mu <= 1.0:
            raise ValueError(f"forgetting factor mu must be in (0, 1], got {mu}")
        if delta <= 0:
            raise ValueError(f"delta must be positive, got {delta}")
        self.n_features = int(n_features)
        self.n_outputs = int(n_outputs)
        self.mu = float(mu)
        self.delta = float(delta)
        self.w0 = float(w0)
        self.reset()

    def reset(self) -> None:
        self.W_ = np.full((self.n_features, self.n_outputs), self.w0)
        self.P_ = np.eye(self.n_features) * self.delta
        self.n_seen_ = 0

    def predict_one(self, phi: np.ndarray) -> np.ndarray:
        """Output (n_outputs,) for one regressor vector phi (n_features,)."""
        return np.asarray(phi, dtype=float) @ self.W_

    def learn_one(self, phi: np.ndarray, y) -> RecursiveLeastSquares:
        """One RLS update with regressor phi (n_features,) and target y (n_outputs,)."""
        phi = np.asarray(phi, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(-1)
        Pphi = self.P_ @ phi
        denom = self.mu + phi @ Pphi
        k = Pphi / denom
        err = y - phi @ self.W_
        self.W_ += np.outer(k, err)
        # P <- (P - k phi^T P)/mu, written symmetric and re-symmetrised against round-off drift.
        P = (self.P_ - np.outer(k, Pphi)) / self.mu
        self.P_ = 0.5 * (P + P.T)
        self.n_seen_ += 1
        return self

    def learn_many(self, Phi: np.ndarray, Y: np.ndarray) -> RecursiveLeastSquares:
        """Sequential updates over the rows of Phi (N, n_features) and Y (N, n_outputs)."""
        Phi = np.asarray(Phi, dtype=float)
        Y = np.asarray(Y, dtype=float).reshape(len(Phi), -1)
        for phi, y in zip(Phi, Y, strict=True):
            self.learn_one(phi, y)
        return self


def weighted_least_squares(
    Phi: np.ndarray,
    Y: np.ndarray,
    mu: float = 1.0,
    delta: float = 1e8,
    w0: float = 1e-6,
) -> np.ndarray:
    """Batch solution RLS converges to: the exponentially weighted LS with the RLS prior.

    Minimises sum_k mu^(N-1-k) |y_k - phi_k W|^2 + mu^N (W - w0)^T (I/delta) (W - w0), which RLS
    started from W = w0, P = delta I reaches exactly (up to round-off) after N samples.
    """
    Phi = np.asarray(Phi, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(len(Phi), -1)
    n, m = Phi.shape
    wts = mu ** np.arange(n - 1, -1, -1, dtype=float)
    prior = mu**n / delta
    A = (Phi * wts[:, None]).T @ Phi + prior * np.eye(m)
    B = (Phi * wts[:, None]).T @ Y + prior * np.full((m, Y.shape[1]), w0)
    return np.linalg.solve(A, B)
