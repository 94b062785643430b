"""RBF fault classifier: filtered residuals in, one output per fault (FAULTS order) out.

Trained on the paper's target matrix (Figure 10): the row of a sample is the one-hot vector of
its true fault, all zeros where there is none. Its outputs are filtered by eq. 8 and a fault is
isolated when its filtered output reaches the isolation threshold (0.5 in the paper).

Inputs can be normalised per channel (``input_scale``, e.g. the detector thresholds) so the
Gaussians see channels of comparable size; the paper feeds the scaled residuals as they are.
With ``inputs="direction"`` the classifier sees only the direction of the normalised residual
vector, s / |s|, s = e / input_scale: a sensor or component fault moves the residuals along its
own direction whatever its size, so this generalises across magnitudes; it is then trained on
the faulty samples whose |s| >= ``min_norm`` (those the detector would flag), since the
direction of a residual that is mostly noise says nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from diagd.diagnosis.rbf import RBFNetwork
from diagd.schema import FAULTS, NO_FAULT


def target_matrix(labels) -> np.ndarray:
    """Paper Figure 10 targets (N, 5) from per-sample fault names ("none" or a FAULTS member)."""
    labels = np.asarray(labels, dtype=object)
    unknown = set(labels.tolist()) - set(FAULTS) - {NO_FAULT}
    if unknown:
        raise ValueError(f"unknown fault labels: {sorted(unknown)}")
    return np.stack([(labels == f).astype(float) for f in FAULTS], axis=1)


class FaultClassifier:
    """Gaussian RBF classifier (k-means centres, p-NN widths, RLS weights) on three residuals."""

    def __init__(
        self,
        n_centres: int = 50,
        p: int = 2,
        width_scale: float = 1.0,
        mu: float = 1.0,
        delta: float = 1e5,
        w0: float = 1e-6,
        solver: str = "rls",
        bias: bool = False,
        input_scale: tuple[float, ...] | None = None,  # one per residual channel
        threshold: float = 0.5,
        inputs: str = "residuals",
        min_norm: float = 1.0,
        min_width: float = 0.0,
        seed: int = 0,
    ):
        if inputs not in ("residuals", "direction"):
            raise ValueError(f"inputs must be 'residuals' or 'direction', got {inputs!r}")
        self.n_centres = n_centres
        self.p = p
        self.width_scale = width_scale
        self.mu = mu
        self.delta = delta
        self.w0 = w0
        self.solver = solver
        self.bias = bias
        self.input_scale = input_scale
        self.threshold = threshold
        self.inputs = inputs
        self.min_norm = min_norm
        self.min_width = min_width
        self.seed = seed

    def _normalised(self, e: np.ndarray) -> np.ndarray:
        e = np.atleast_2d(np.asarray(e, dtype=float))
        if self.input_scale is not None:
            # multiply by the reciprocal, as the per-sample path does, for identical rounding
            e = e * (1.0 / np.asarray(self.input_scale))
        return e

    def _inputs(self, e: np.ndarray) -> np.ndarray:
        s = self._normalised(e)
        if self.inputs == "direction":
            s = s / np.maximum(np.sqrt((s * s).sum(1)), 1e-12)[:, None]
        return s

    def fit(self, e: np.ndarray, labels) -> FaultClassifier:
        """e: filtered residuals (N, 3); labels: per-sample fault names (N,)."""
        labels = np.asarray(labels, dtype=object)
        if self.inputs == "direction":
            s = self._normalised(e)
            keep = (labels != NO_FAULT) & (np.sqrt((s * s).sum(1)) >= self.min_norm)
            if not keep.any():
                raise ValueError("no faulty sample with a residual above min_norm to train on")
            e, labels = np.asarray(e)[keep], labels[keep]
        T = target_matrix(labels)
        net = RBFNetwork(
            n_centres=self.n_centres,
            p=self.p,
            width_scale=self.width_scale,
            linear=False,
            bias=self.bias,
            solver=self.solver,
            mu=self.mu,
            delta=self.delta,
            w0=self.w0,
            seed=self.seed,
            min_width=self.min_width,
        ).fit(self._inputs(e), T)
        return self.set_network(net)

    def set_network(self, net: RBFNetwork) -> FaultClassifier:
        """Use the fitted network ``net`` (from :meth:`fit` or a model file); returns self.

        ValueError unless it has one output per fault (FAULTS order).
        """
        if net.W_.shape[1] != len(FAULTS):
            raise ValueError(f"classifier has {net.W_.shape[1]} outputs, expected {len(FAULTS)}")
        self.net_ = net
        self._compile()
        return self

    def _compile(self) -> None:
        net = self.net_
        inv = 1.0 / net.widths_**2
        c = net.centres_
        # Residual inputs: fold the per-channel normalisation into M. Direction inputs are
        # normalised before M (predict_raw / the Diagnoser's step).
        plain = self.input_scale is None or self.inputs == "direction"
        sc = np.ones(c.shape[1]) if plain else np.asarray(self.input_scale)
        # Minus the Gaussian distance, expanded and with the input normalisation folded in:
        # -d2 = M [e*e, e, 1].
        m = np.empty((len(c), 2 * c.shape[1] + 1))
        m[:, : c.shape[1]] = -inv[:, None] / sc**2
        m[:, c.shape[1] : 2 * c.shape[1]] = 2.0 * c * inv[:, None] / sc
        m[:, -1] = -(c**2).sum(1) * inv
        self._M = np.ascontiguousarray(m)
        k = len(c)
        self._Gt = np.ascontiguousarray(net.W_[:k].T)
        self._b = net.W_[k].copy() if net.bias else np.zeros(len(FAULTS))

    @property
    def compiled_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The compiled prediction matrices (M, Gt, b) (read them, e.g. to check they are
        finite; do not write them)."""
        return self._M, self._Gt, self._b

    def predict_raw(self, e: np.ndarray) -> np.ndarray:
        """Unfiltered outputs (N, 5) for filtered residuals e (N, 3)."""
        e = np.atleast_2d(np.asarray(e, dtype=float))
        if self.inputs == "direction":
            e = self._inputs(e)
        w = np.hstack((e * e, e, np.ones((len(e), 1))))
        # the same operations in place: a fresh (N, 50) array for exp's result costs more than
        # the exponentials (a block of 8,192 rows: 8.2 ms, in place 3.4 ms; the memory is
        # handed back to the system and faulted in again each time)
        a = w @ self._M.T
        np.exp(a, out=a)
        out = a @ self._Gt.T
        out += self._b
        return out

    def predict_one_raw(self, e: np.ndarray) -> np.ndarray:
        """Unfiltered outputs (5,) for one filtered residual triple e (3,)."""
        return self.predict_raw(np.asarray(e, dtype=float)[None, :])[0]

    def sample_predictor(self) -> Callable[[float, float, float], np.ndarray]:
        """The per-sample path: a function ``(e0, e1, e2) -> unfiltered outputs (5,)``.

        For the Diagnoser's step (50 Hz): floats in, the inputs normalised with scalar math,
        two small matrix-vector products. It agrees with :meth:`predict_one_raw` up to rounding
        (the products are grouped differently). The function owns a work buffer, so make one
        per user (thread); it reflects the network as it is now (call again after a refit).
        """
        M, Gt, b = self._M, self._Gt, self._b
        w = np.ones(7)  # [x*x, x, 1]
        exp = np.exp

        if self.inputs != "direction":  # the normalisation is folded into M (_compile)

            def raw(e0: float, e1: float, e2: float) -> np.ndarray:
                w[0], w[1], w[2], w[3], w[4], w[5] = e0 * e0, e1 * e1, e2 * e2, e0, e1, e2
                return Gt @ exp(M @ w) + b

            return raw

        # multiply by the reciprocal, as _normalised does
        i0, i1, i2 = (1.0 / v for v in (self.input_scale or (1.0, 1.0, 1.0)))
        sqrt = math.sqrt

        def raw_direction(e0: float, e1: float, e2: float) -> np.ndarray:
            s0, s1, s2 = e0 * i0, e1 * i1, e2 * i2
            nrm = max(sqrt(s0 * s0 + s1 * s1 + s2 * s2), 1e-12)
            x0, x1, x2 = s0 / nrm, s1 / nrm, s2 / nrm
            w[0], w[1], w[2], w[3], w[4], w[5] = x0 * x0, x1 * x1, x2 * x2, x0, x1, x2
            return Gt @ exp(M @ w) + b

        return raw_direction

    def get_state(self) -> dict[str, np.ndarray]:
        return {f"classifier.{k}": v for k, v in self.net_.get_state().items()}

    def settings(self) -> dict:
        return {
            "n_centres": self.n_centres,
            "p": self.p,
            "width_scale": self.width_scale,
            "mu": self.mu,
            "delta": self.delta,
            "w0": self.w0,
            "solver": self.solver,
            "bias": self.bias,
            "input_scale": None if self.input_scale is None else list(self.input_scale),
            "threshold": self.threshold,
            "inputs": self.inputs,
            "min_norm": self.min_norm,
            "min_width": self.min_width,
            "seed": self.seed,
        }

    @classmethod
    def from_state(cls, settings: dict, arrays: dict) -> FaultClassifier:
        s = dict(settings)
        if s.get("input_scale") is not None:
            s["input_scale"] = tuple(float(v) for v in s["input_scale"])
        clf = cls(**s)
        net = RBFNetwork(n_centres=clf.n_centres, bias=clf.bias).set_state(
            {k: arrays[f"classifier.{k}"] for k in ("centres", "widths", "W")}
        )
        return clf.set_network(net)


def isolate(outputs: np.ndarray, detected: np.ndarray, threshold: float):
    """Fault name (object array) and confidence per sample from filtered outputs (N, 5).

    A detected sample is isolated to the fault with the largest filtered output if that output
    reaches the threshold, else it is detected but unisolated ("none", confidence 0).
    """
    outputs = np.atleast_2d(outputs)
    detected = np.broadcast_to(np.asarray(detected, dtype=bool), (len(outputs),))
    fault = np.empty(len(outputs), dtype=object)
    fault.fill(NO_FAULT)  # np.full casts a str through a unicode array first: 25x slower
    confidence = np.zeros(len(outputs))
    rows = np.flatnonzero(detected)  # the others are "none" (most of a healthy log)
    best = outputs[rows].argmax(1)
    conf = outputs[rows, best]
    ok = conf >= threshold
    fault[rows[ok]] = np.array(FAULTS, dtype=object)[best[ok]]
    confidence[rows[ok]] = conf[ok]
    return fault, confidence
