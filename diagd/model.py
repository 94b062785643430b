"""The independent (free-running) engine model: RBF networks driven by throttle and commanded fuel.

Inputs are the throttle angle and the commanded fuel flow (measured: they are what the ECU
commands) and the model's **own** previous predictions of engine speed, manifold pressure and
manifold temperature; once started it never sees the measured outputs again, so a fault in the
engine or its sensors cannot leak into the model (the paper's "independent" model).

All signals are scaled to [0, 1] by the training data's min and max (``Scaling``); outputs are
in ``diagd.schema.CHANNELS`` order (speed, pressure, temperature).

Two forms (``ModelConfig.form``):

* ``"absolute"`` (the paper): y(k) = RBF(x(k)).
* ``"incremental"``: y(k) = y(k-1) + RBF(x(k)) + linear(x(k)) + bias; predicting the increment
  with a linear part keeps the free-running model from drifting (identification notes).

x(k) holds inputs u(k - l) for the configured input lags (l = 0 uses the current input, which
suits manifold pressure, whose time constant is about one sample) and the model's own outputs
y(k - l), l >= 1. Training is series-parallel (measured outputs as regressors, one batch or RLS
pass); free-running behaviour is what the validation judges.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from diagd.rbf import RBFNetwork
from diagd.schema import CHANNELS

INPUTS: tuple[str, ...] = ("throttle", "fuel")
# Predictions are clipped to this band (scaled units) so a free-running model far outside its
# training range saturates instead of overflowing; the residual is then simply large.
CLIP_SCALED = (-1.0, 2.0)


@dataclass(frozen=True)
class Scaling:
    """Min-max scaling of the five signals: inputs (throttle_deg, fuel_gps), outputs CHANNELS."""

    u_lo: tuple[float, float]
    u_hi: tuple[float, float]
    y_lo: tuple[float, float, float]
    y_hi: tuple[float, float, float]

    @classmethod
    def from_data(cls, u: np.ndarray, y: np.ndarray) -> Scaling:
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        u_lo, u_hi = u.min(0), u.max(0)
        y_lo, y_hi = y.min(0), y.max(0)
        # A constant signal would divide by zero: give it a unit span.
        u_hi = np.where(u_hi > u_lo, u_hi, u_lo + 1.0)
        y_hi = np.where(y_hi > y_lo, y_hi, y_lo + 1.0)
        return cls(
            tuple(map(float, u_lo)),
            tuple(map(float, u_hi)),
            tuple(map(float, y_lo)),
            tuple(map(float, y_hi)),
        )

    def u(self, u: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.u_lo), np.asarray(self.u_hi)
        return (np.asarray(u, dtype=float) - lo) / (hi - lo)

    def y(self, y: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.y_lo), np.asarray(self.y_hi)
        return (np.asarray(y, dtype=float) - lo) / (hi - lo)

    def y_inverse(self, ys: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.y_lo), np.asarray(self.y_hi)
        return np.asarray(ys, dtype=float) * (hi - lo) + lo

    @property
    def y_span(self) -> np.ndarray:
        return np.asarray(self.y_hi) - np.asarray(self.y_lo)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Scaling:
        return cls(*(tuple(float(v) for v in d[k]) for k in ("u_lo", "u_hi", "y_lo", "y_hi")))


@dataclass(frozen=True)
class ModelConfig:
    """Structure and training settings of the engine model.

    u_lags / y_lags: per channel (CHANNELS order), the lags of the inputs (0 = current sample)
    and of all three own outputs (>= 1) in that channel's regressor. ``shared`` = one network
    with three outputs over a common regressor (the paper), else one network per channel.
    """

    form: str = "incremental"
    shared: bool = False
    n_centres: int = 12
    u_lags: tuple[tuple[int, ...], ...] = ((1,), (1,), (1,))
    y_lags: tuple[tuple[int, ...], ...] = ((1,), (1,), (1,))
    linear: bool = True
    bias: bool = True
    p: int = 2
    width_scale: float = 1.0
    solver: str = "batch"
    mu: float = 1.0
    delta: float = 1e8
    w0: float = 1e-6
    seed: int = 0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["u_lags"] = [list(v) for v in self.u_lags]
        d["y_lags"] = [list(v) for v in self.y_lags]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        d["u_lags"] = tuple(tuple(int(x) for x in v) for v in d["u_lags"])
        d["y_lags"] = tuple(tuple(int(x) for x in v) for v in d["y_lags"])
        return cls(**d)


def _regressor_layout(cfg: ModelConfig):
    """Union regressor z(k) = [u_j(k-l) for j, l] + [y_i(k-l) for i, l] and each channel's columns."""
    u_l = sorted({lag for lags in cfg.u_lags for lag in lags})
    y_l = sorted({lag for lags in cfg.y_lags for lag in lags})
    if any(lag < 0 for lag in u_l) or any(lag < 1 for lag in y_l):
        raise ValueError("input lags must be >= 0 and output lags >= 1")
    terms = [("u", j, lag) for j in range(len(INPUTS)) for lag in u_l]
    terms += [("y", i, lag) for i in range(len(CHANNELS)) for lag in y_l]
    cols = []
    for c in range(len(CHANNELS)):
        cols.append(
            [
                n
                for n, (kind, _, lag) in enumerate(terms)
                if (kind == "u" and lag in cfg.u_lags[c]) or (kind == "y" and lag in cfg.y_lags[c])
            ]
        )
    if cfg.shared and len({tuple(c) for c in cols}) != 1:
        raise ValueError("a shared network needs the same lags for every channel")
    return terms, cols, (max(u_l) if u_l else 0), max(y_l)


def build_regressors(cfg: ModelConfig, us: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Series-parallel regressors Z (N - L, D) from scaled inputs us (N, 2) and outputs ys (N, 3)."""
    terms, _, lu, ly = _regressor_layout(cfg)
    L = max(lu, ly)
    n = len(us)
    Z = np.empty((n - L, len(terms)))
    for m, (kind, j, lag) in enumerate(terms):
        src = us if kind == "u" else ys
        Z[:, m] = src[L - lag : n - lag, j]
    return Z


class StackedRBF:
    """All channels' networks evaluated together on the union regressor, for the per-sample loop.

    d2_i = sum_d a_id z_d^2 + b_id z_d + c_i (the Gaussian distance on each network's own
    columns, expanded so that one matrix-vector product serves every node of every network);
    out = exp(-d2) @ G + [z, 1] @ L.
    """

    def __init__(self, nets: list[RBFNetwork], cols: list[list[int]], dim: int, shared: bool):
        blocks_a, blocks_b, consts, gs, lin = [], [], [], [], np.zeros((dim + 1, len(CHANNELS)))
        n_out = len(CHANNELS)
        for c, net in enumerate(nets):
            idx = cols[0] if shared else cols[c]
            k = len(net.centres_)
            inv = 1.0 / net.widths_**2
            a = np.zeros((k, dim))
            b = np.zeros((k, dim))
            a[:, idx] = inv[:, None]
            b[:, idx] = -2.0 * net.centres_ * inv[:, None]
            blocks_a.append(a)
            blocks_b.append(b)
            consts.append((net.centres_**2).sum(1) * inv)
            g = np.zeros((k, n_out))
            w = net.W_
            out_cols = list(range(n_out)) if shared else [c]
            g[:, out_cols] = w[:k]
            row = k
            if net.linear:
                for m, d in enumerate(idx):
                    lin[d, out_cols] += w[row + m]
                row += len(idx)
            if net.bias:
                lin[dim, out_cols] += w[row]
            gs.append(g)
        self.AB = np.hstack([np.vstack(blocks_a), np.vstack(blocks_b)])
        self.c0 = np.concatenate(consts)
        self.G = np.vstack(gs)
        self.L = lin
        self.dim = dim

    def one(self, z: np.ndarray) -> np.ndarray:
        d2 = self.AB @ np.concatenate((z * z, z)) + self.c0
        return np.exp(-np.maximum(d2, 0.0)) @ self.G + z @ self.L[:-1] + self.L[-1]

    def many(self, Z: np.ndarray) -> np.ndarray:
        d2 = np.hstack((Z * Z, Z)) @ self.AB.T + self.c0
        return np.exp(-np.maximum(d2, 0.0)) @ self.G + Z @ self.L[:-1] + self.L[-1]


class EngineModel:
    """Independent RBF engine model (see module docstring). ``fit`` returns self."""

    def __init__(self, config: ModelConfig | None = None):
        self.config = config or ModelConfig()

    # -- training -------------------------------------------------------------------------------
    def fit(self, u: np.ndarray, y: np.ndarray, scaling: Scaling | None = None) -> EngineModel:
        """Fit on physical inputs u (N, 2: throttle_deg, fuel_gps), outputs y (N, 3: CHANNELS).

        u and y may also be lists of such arrays (several runs, no regressor across a seam).
        """
        cfg = self.config
        runs = list(zip(u, y, strict=True)) if isinstance(u, list) else [(u, y)]
        self.scaling_ = scaling or Scaling.from_data(
            np.vstack([r[0] for r in runs]), np.vstack([r[1] for r in runs])
        )
        terms, cols, lu, ly = _regressor_layout(cfg)
        L = max(lu, ly)
        Zs, Ts = [], []
        for ur, yr in runs:
            us, ys = self.scaling_.u(ur), self.scaling_.y(yr)
            Zs.append(build_regressors(cfg, us, ys))
            t = ys[L:] - ys[L - 1 : -1] if cfg.form == "incremental" else ys[L:]
            Ts.append(t)
        Z, T = np.vstack(Zs), np.vstack(Ts)
        nets = []
        groups = [list(range(len(CHANNELS)))] if cfg.shared else [[c] for c in range(len(CHANNELS))]
        for g in groups:
            idx = cols[g[0]]
            net = RBFNetwork(
                n_centres=cfg.n_centres,
                p=cfg.p,
                width_scale=cfg.width_scale,
                linear=cfg.linear,
                bias=cfg.bias,
                solver=cfg.solver,
                mu=cfg.mu,
                delta=cfg.delta,
                w0=cfg.w0,
                seed=cfg.seed + g[0],
            )
            net.fit(Z[:, idx], T[:, g])
            nets.append(net)
        self.nets_ = nets
        self._compile()
        return self

    def _compile(self) -> None:
        terms, cols, lu, ly = _regressor_layout(self.config)
        self.terms_ = terms
        self.cols_ = cols
        self.u_depth_ = lu + 1  # inputs u(k)..u(k-lu)
        self.y_depth_ = ly  # outputs y(k-1)..y(k-ly)
        self.stack_ = StackedRBF(self.nets_, cols, len(terms), self.config.shared)
        self.incremental_ = self.config.form == "incremental"
        # Positions in the history buffers, for building z(k) with one fancy-index.
        u_pos = [j * self.u_depth_ + lag for kind, j, lag in terms if kind == "u"]
        y_pos = [j * self.y_depth_ + (lag - 1) for kind, j, lag in terms if kind == "y"]
        self._u_pos = np.array(u_pos, dtype=int)
        self._y_pos = np.array(y_pos, dtype=int)

    # -- persistence ----------------------------------------------------------------------------
    def get_state(self) -> dict[str, np.ndarray]:
        out = {}
        for n, net in enumerate(self.nets_):
            for key, val in net.get_state().items():
                out[f"model.net{n}.{key}"] = val
        return out

    @classmethod
    def from_state(cls, config: ModelConfig, scaling: Scaling, arrays: dict) -> EngineModel:
        m = cls(config)
        m.scaling_ = scaling
        n_nets = 1 if config.shared else len(CHANNELS)
        m.nets_ = []
        for n in range(n_nets):
            net = RBFNetwork(
                n_centres=config.n_centres, p=config.p, linear=config.linear, bias=config.bias
            )
            net.set_state({k: arrays[f"model.net{n}.{k}"] for k in ("centres", "widths", "W")})
            m.nets_.append(net)
        m._compile()
        return m

    # -- free-running simulation ----------------------------------------------------------------
    def runner(self) -> FreeRunner:
        return FreeRunner(self)

    def simulate(self, u: np.ndarray, y_start: np.ndarray) -> np.ndarray:
        """Free-running predictions (N, 3), scaled, started from the measured y_start (3,) (physical).

        Sample 0's prediction is y_start itself; from sample 1 on the model feeds back its own
        outputs only.
        """
        r = FreeRunner(self)
        us = self.scaling_.u(u)
        return r.run_scaled(us, self.scaling_.y(np.asarray(y_start, dtype=float)))


class FreeRunner:
    """Per-sample state of a free-running model: input and own-output histories (scaled)."""

    def __init__(self, model: EngineModel):
        self.model = model
        self.stack = model.stack_
        self.reset()

    def reset(self) -> None:
        self.started = False
        self._u_hist = None
        self._y_hist = None

    def start(self, us: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """(Re)start at the current sample from measured outputs ys (3,), scaled; returns ys."""
        m = self.model
        us = np.asarray(us, dtype=float)
        ys = np.asarray(ys, dtype=float)
        # Histories hold, per signal, [x(k), x(k-1), ...]: filled with the start value.
        self._u_hist = np.repeat(us, m.u_depth_)
        self._y_hist = np.repeat(ys, m.y_depth_)
        self._y = ys.copy()
        self.started = True
        return self._y

    def step(self, us: np.ndarray) -> np.ndarray:
        """Prediction y(k) (3,), scaled, from scaled inputs u(k) and the model's own past."""
        m = self.model
        ud = m.u_depth_
        uh = self._u_hist
        if ud > 1:
            uh[1:] = uh[:-1].copy()
        uh[0::ud] = us
        z = np.concatenate((uh[m._u_pos], self._y_hist[m._y_pos]))
        out = self.stack.one(z)
        y = self._y + out if m.incremental_ else out
        np.clip(y, CLIP_SCALED[0], CLIP_SCALED[1], out=y)
        yd = m.y_depth_
        yh = self._y_hist
        if yd > 1:
            yh[1:] = yh[:-1].copy()
        yh[0::yd] = y
        self._y = y
        return y

    def run_scaled(self, us: np.ndarray, ys0: np.ndarray) -> np.ndarray:
        """Free-run over scaled inputs us (N, 2) from scaled start outputs ys0 (3,)."""
        n = len(us)
        out = np.empty((n, len(CHANNELS)))
        if n == 0:
            return out
        out[0] = self.start(us[0], ys0)
        for k in range(1, n):
            out[k] = self.step(us[k])
        return out
