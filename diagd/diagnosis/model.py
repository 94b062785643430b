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

from diagd.diagnosis.inputfilters import TAU_MAX_SAMPLES, augment, coefficients
from diagd.diagnosis.rbf import RBFNetwork
from diagd.schema import CHANNELS

INPUTS: tuple[str, ...] = ("throttle", "fuel")
# Predictions are clipped to this band (scaled units) so a free-running model far outside its
# training range saturates instead of overflowing; the residual is then simply large.
CLIP_SCALED = (-1.0, 2.0)
QU_BLOCK = 4096  # rows of the inputs' share of q made at a time for the compiled loop


@dataclass(frozen=True)
class Scaling:
    """Min-max scaling of the five signals: inputs (throttle_deg, fuel_gps), outputs CHANNELS.

    The u tuples hold one value per input (2), the y tuples one per channel (3).
    """

    u_lo: tuple[float, ...]
    u_hi: tuple[float, ...]
    y_lo: tuple[float, ...]
    y_hi: tuple[float, ...]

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
    u_inputs / y_channels: per channel, which of INPUTS and which of CHANNELS (indices) its
    regressor holds; None = all of them. u_filters: low-passed inputs, (index into INPUTS, time
    constant in samples) each, the model's inputs after INPUTS (`diagd.diagnosis.inputfilters`;
    u_inputs indices from len(INPUTS) on read them).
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
    u_inputs: tuple[tuple[int, ...], ...] | None = None
    y_channels: tuple[tuple[int, ...], ...] | None = None
    u_filters: tuple[tuple[int, float], ...] = ()

    @property
    def n_inputs(self) -> int:
        """The model's inputs: INPUTS and the low-passed ones."""
        return len(INPUTS) + len(self.u_filters)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["u_lags"] = [list(v) for v in self.u_lags]
        d["y_lags"] = [list(v) for v in self.y_lags]
        # Left out when every channel reads every input, so files written before it existed
        # (the shipped default among them) rebuild byte for byte.
        for key in ("u_inputs", "y_channels"):
            if d[key] is None:
                del d[key]
            else:
                d[key] = [list(v) for v in d[key]]
        if self.u_filters:
            d["u_filters"] = [[int(j), float(tau)] for j, tau in self.u_filters]
        else:
            del d["u_filters"]  # as u_inputs: files without filters keep their bytes
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        d["u_lags"] = tuple(tuple(int(x) for x in v) for v in d["u_lags"])
        d["y_lags"] = tuple(tuple(int(x) for x in v) for v in d["y_lags"])
        for key in ("u_inputs", "y_channels"):
            if d.get(key) is not None:
                d[key] = tuple(tuple(int(x) for x in v) for v in d[key])
        d["u_filters"] = tuple((int(j), float(tau)) for j, tau in d.get("u_filters") or ())
        return cls(**d)


def regressor_layout(cfg: ModelConfig):
    """Union regressor z(k) = [u_j(k-l), l = 0..Lu] + [y_i(k-l), l = 1..Ly] and each channel's columns.

    The union holds every lag up to the deepest one (unused terms get zero weights) so that
    z(k) is a fixed gather from (u(k), y(k-1), z(k-1)) in the per-sample loop.
    """
    used_u = {lag for lags in cfg.u_lags for lag in lags}
    used_y = {lag for lags in cfg.y_lags for lag in lags}
    if any(lag < 0 for lag in used_u) or any(lag < 1 for lag in used_y) or not used_y:
        raise ValueError("input lags must be >= 0 and output lags >= 1")
    lu = max(used_u) if used_u else 0
    ly = max(used_y)
    n_in = cfg.n_inputs
    if any(not (0 <= j < len(INPUTS) and 0 < tau <= TAU_MAX_SAMPLES) for j, tau in cfg.u_filters):
        raise ValueError(f"u_filters: (input 0..{len(INPUTS) - 1}, tau in samples, 0..1000]")
    terms = [("u", j, lag) for j in range(n_in) for lag in range(0, lu + 1)]
    terms += [("y", i, lag) for i in range(len(CHANNELS)) for lag in range(1, ly + 1)]
    reads: dict[str, tuple[tuple[int, ...], ...]] = {}
    for kind, given, n_sig in (("u", cfg.u_inputs, n_in), ("y", cfg.y_channels, len(CHANNELS))):  # fmt: skip
        every = tuple(range(n_sig))
        reads[kind] = given or (every,) * len(CHANNELS)
        if len(reads[kind]) != len(CHANNELS) or any(j not in every for r in reads[kind] for j in r):
            raise ValueError(
                f"{kind} signal indices: one tuple per channel, each in 0..{n_sig - 1}"
            )
    lags = {"u": cfg.u_lags, "y": cfg.y_lags}
    cols = [
        [
            n
            for n, (kind, j, lag) in enumerate(terms)
            if lag in lags[kind][c] and j in reads[kind][c]
        ]
        for c in range(len(CHANNELS))
    ]
    if cfg.shared and len({tuple(c) for c in cols}) != 1:
        raise ValueError("a shared network needs the same lags for every channel")
    return terms, cols, lu, ly


# The old name: diagd/diagnosis/modelfile.py (uncommitted work elsewhere) still imports it.
_regressor_layout = regressor_layout


def build_regressors(cfg: ModelConfig, us: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Series-parallel regressors Z (N - L, D) from scaled inputs us (N, 2) and outputs ys (N, 3)."""
    terms, _, lu, ly = regressor_layout(cfg)
    L = max(lu, ly)
    n = len(us)
    Z = np.empty((n - L, len(terms)))
    for m, (kind, j, lag) in enumerate(terms):
        src = us if kind == "u" else ys
        Z[:, m] = src[L - lag : n - lag, j]
    return Z


class StackedRBF:
    """All channels' networks evaluated together on the union regressor, for the per-sample loop.

    With w = [z*z, z, 1], q = M w gives in its first K rows minus the Gaussian distances of every
    node of every network (each on its own columns, expanded so that one matrix-vector product
    serves them all) and in its last three rows the linear part and bias; then
    out = G^T exp(q[:K]) + q[K:]. Few, fixed-size numpy calls: the loop runs 50 to 100k times/s.
    """

    def __init__(self, nets: list[RBFNetwork], cols: list[list[int]], dim: int, shared: bool):
        n_out = len(CHANNELS)
        rows, gs = [], []
        lin = np.zeros((n_out, 2 * dim + 1))
        for c, net in enumerate(nets):
            idx = np.asarray(cols[0] if shared else cols[c], dtype=int)
            k = len(net.centres_)
            inv = 1.0 / net.widths_**2
            m = np.zeros((k, 2 * dim + 1))
            m[:, idx] = -inv[:, None]
            m[:, dim + idx] = 2.0 * net.centres_ * inv[:, None]
            m[:, 2 * dim] = -(net.centres_**2).sum(1) * inv
            rows.append(m)
            g = np.zeros((k, n_out))
            w = net.W_
            out_cols = list(range(n_out)) if shared else [c]
            g[:, out_cols] = w[:k]
            r = k
            if net.linear:
                for mm, d in enumerate(idx):
                    lin[out_cols, dim + d] += w[r + mm]
                r += len(idx)
            if net.bias:
                lin[out_cols, 2 * dim] += w[r]
            gs.append(g)
        self.K = sum(len(r) for r in rows)
        self.M = np.ascontiguousarray(np.vstack(rows + [lin]))
        self.Gt = np.ascontiguousarray(np.vstack(gs).T)
        self.dim = dim

    def many(self, Z: np.ndarray) -> np.ndarray:
        Z = np.atleast_2d(Z)
        W = np.hstack((Z * Z, Z, np.ones((len(Z), 1))))
        Q = W @ self.M.T
        return np.exp(Q[:, : self.K]) @ self.Gt.T + Q[:, self.K :]

    def one(self, z: np.ndarray) -> np.ndarray:
        return self.many(z[None, :])[0]


class EngineModel:
    """Independent RBF engine model (see module docstring). ``fit`` returns self."""

    def __init__(self, config: ModelConfig | None = None):
        self.config = config or ModelConfig()

    # -- training -------------------------------------------------------------------------------
    def fit(
        self,
        u: np.ndarray | list[np.ndarray],
        y: np.ndarray | list[np.ndarray],
        scaling: Scaling | None = None,
    ) -> EngineModel:
        """Fit on physical inputs u (N, 2: throttle_deg, fuel_gps), outputs y (N, 3: CHANNELS).

        u and y may also be lists of such arrays (several runs, no regressor across a seam).
        """
        cfg = self.config
        runs: list[tuple[np.ndarray, np.ndarray]] = (
            list(zip(u, y, strict=True)) if isinstance(u, list) else [(u, np.asarray(y))]
        )
        self.scaling_ = scaling or Scaling.from_data(
            np.vstack([r[0] for r in runs]), np.vstack([r[1] for r in runs])
        )
        terms, cols, lu, ly = regressor_layout(cfg)
        L = max(lu, ly)
        Zs, Ts = [], []
        for ur, yr in runs:
            us, ys = augment(self.scaling_.u(ur), cfg.u_filters), self.scaling_.y(yr)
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
        return self.set_networks(nets)

    def set_networks(self, nets: list[RBFNetwork]) -> EngineModel:
        """Use the fitted networks ``nets`` (from :meth:`fit` or a model file: one shared, else
        one per channel), with ``scaling_`` already set; returns self."""
        self.nets_ = nets
        self._compile()
        return self

    def _compile(self) -> None:
        terms, cols, lu, ly = regressor_layout(self.config)
        self.terms_ = terms
        self.cols_ = cols
        self.u_depth_ = lu + 1  # inputs u(k)..u(k-lu)
        self.y_depth_ = ly  # outputs y(k-1)..y(k-ly)
        self.stack_ = StackedRBF(self.nets_, cols, len(terms), self.config.shared)
        self.incremental_ = self.config.form == "incremental"
        # z(k) = src[gather_] with src = [u(k) (n_u: INPUTS, then the low-passed ones), y(k-1)
        # (3), z(k-1) (D)].
        n_u, n_y = self.config.n_inputs, len(CHANNELS)
        self.n_u_ = n_u
        pos = {t: n for n, t in enumerate(terms)}
        gather = []
        for kind, j, lag in terms:
            if kind == "u":
                gather.append(j if lag == 0 else n_u + n_y + pos[("u", j, lag - 1)])
            else:
                gather.append(n_u + j if lag == 1 else n_u + n_y + pos[("y", j, lag - 1)])
        self.gather_ = np.array(gather, dtype=int)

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
        nets = []
        for n in range(n_nets):
            net = RBFNetwork(
                n_centres=config.n_centres, p=config.p, linear=config.linear, bias=config.bias
            )
            net.set_state({k: arrays[f"model.net{n}.{k}"] for k in ("centres", "widths", "W")})
            nets.append(net)
        return m.set_networks(nets)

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
    """Per-sample state of a free-running model (scaled units): u(k), y(k-1) and z(k-1)."""

    def __init__(self, model: EngineModel):
        self.model = model
        st = model.stack_
        self._M, self._Gt, self._K, self._D = st.M, st.Gt, st.K, st.dim
        self._gather = model.gather_
        self._incr = model.incremental_
        self._w = np.ones(2 * st.dim + 1)
        self._nb, self._nu = len(INPUTS), model.n_u_  # the inputs given, and with the filtered
        self._filters = model.config.u_filters
        self._fa = coefficients(self._filters)
        self._src = np.zeros(self._nu + len(CHANNELS) + st.dim)
        self._lo, self._hi = CLIP_SCALED
        self.reset()

    def reset(self) -> None:
        self.started = False

    def start(self, us: np.ndarray | tuple[float, float], ys: np.ndarray) -> np.ndarray:
        """(Re)start at the current sample from measured outputs ys (3,), scaled; returns ys.

        The histories are filled as if the engine had sat at this sample's inputs and outputs.
        """
        n_u, n_y = self._nu, len(CHANNELS)
        src = self._src
        src[: self._nb] = us
        for i, (j, _) in enumerate(self._filters):  # started at their input
            src[self._nb + i] = us[j]
        src[n_u : n_u + n_y] = ys
        for n, (kind, j, _) in enumerate(self.model.terms_):
            src[n_u + n_y + n] = src[j] if kind == "u" else ys[j]
        self.started = True
        return src[n_u : n_u + n_y].copy()

    def step(self, us: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Prediction y(k) (3,), scaled, from scaled inputs u(k) (2,) and the model's own past."""
        src = self._src
        nb, nu = self._nb, self._nu
        src[:nb] = us
        if self._filters:
            for i, ((j, _), a) in enumerate(zip(self._filters, self._fa, strict=True)):
                src[nb + i] = a * src[nb + i] + (1.0 - a) * us[j]
        z = src[self._gather]
        w = self._w
        d = self._D
        np.multiply(z, z, out=w[:d])
        w[d : 2 * d] = z
        q = self._M @ w
        k = self._K
        out = self._Gt @ np.exp(q[:k]) + q[k:]
        if self._incr:
            out += src[nu : nu + 3]
        np.minimum(np.maximum(out, self._lo, out=out), self._hi, out=out)
        src[nu : nu + 3] = out
        src[nu + 3 :] = z
        return out

    @property
    def state(self) -> np.ndarray:
        """A copy of the per-sample state [u(k), y(k-1), z(k-1)] (scaled), as ``step`` keeps it."""
        return self._src.copy()

    def set_state(self, src: np.ndarray, started: bool = True) -> None:
        """Take over a state read from ``state`` (or a compiled stepper's)."""
        self._src[:] = src
        self.started = started

    def run_scaled(
        self, us: np.ndarray, ys0: np.ndarray | None, compiled=None, state: np.ndarray | None = None
    ) -> np.ndarray:
        """Free-run over scaled inputs us (N, 2) from scaled start outputs ys0 (3,).

        Same recursion as ``start`` + ``step``, faster: the inputs are known in advance, so
        their share of q = M w is computed for all samples in one matrix product and the loop
        only handles the fed-back outputs (equal to stepping up to round-off, ~1e-15). Leaves
        the runner unstarted, with ``end_state`` the state ``step`` would have after the last
        sample (to go on from). ``state``: go on from such a state instead of starting (every
        row of us is then a step; ys0 is unused), as a run over both batches at once would.
        ``compiled``: the kernels of ``diagd.diagnosis.kernels`` to run the loop with (None: the
        numpy reference loop, which training uses).
        """
        us = np.asarray(us, dtype=float)
        n = len(us)
        n_c = len(CHANNELS)
        out = np.empty((n, n_c))
        if n == 0:
            return out
        terms = self.model.terms_
        nu = self._nu
        if state is None:
            k0 = 1
            steps = augment(us, self._filters)
            assert ys0 is not None
            Wu, MuT, My, gy, src = self._prepare(steps, ys0)
            full = out
            full[0] = ys0
        else:
            # the inputs' history from the state's regressor: u_j(-1 - l) for l < the depth
            lu = self.model.u_depth_ - 1
            pos = {t: i for i, t in enumerate(terms)}
            hist = [[state[nu + 3 + pos[("u", j, lu - 1 - r)]] for j in range(nu)]
                    for r in range(lu)]  # fmt: skip
            k0 = lu
            new = augment(us, self._filters, prev=state[self._nb : nu])
            steps = np.vstack((np.array(hist, dtype=float).reshape(lu, nu), new))
            Wu, MuT, My, gy, src = self._prepare(steps, state[nu : nu + 3])
            src[n_c:] = [state[nu + 3 + i] for i, t in enumerate(terms) if t[0] == "y"]
            full = np.empty((len(steps), n_c))
        if compiled is not None:
            # Qu a block at a time: 4,096 rows stay in the cache (all of it: 31 MB for 100,000
            # samples, written once and read once); the loop goes on from src
            MyT = np.ascontiguousarray(My.T)
            for a in range(0, len(steps), QU_BLOCK):
                b = min(a + QU_BLOCK, len(steps))
                compiled.free_run_loop(
                    np.ascontiguousarray(Wu[a:b] @ MuT), MyT, self._Gt, gy, src, self._K,
                    self._incr, self._lo, self._hi, full[a:b], max(k0 - a, 0),
                )  # fmt: skip
        else:
            self._loop(np.ascontiguousarray(Wu @ MuT), My, gy, src, full, k0)
        if state is not None:
            out[:] = full[k0:]
        self.end_state = self._end_state(steps, src)
        self.started = False  # the batch path does not keep the per-sample state
        return out

    def _end_state(self, steps: np.ndarray, src: np.ndarray) -> np.ndarray:
        """The step-path state [u(k), y(k), z(k)] after the last of the batch's steps, from the
        batch loop's final src [y(k), zy(k)] and the inputs (the first held before the start)."""
        terms = self.model.terms_
        n_c = len(CHANNELS)
        nu = self._nu
        st = np.empty(nu + n_c + len(terms))
        st[:nu] = steps[-1]
        st[nu : nu + n_c] = src[:n_c]
        ny = 0
        last = len(steps) - 1
        for i, (kind, j, lag) in enumerate(terms):
            if kind == "u":
                st[nu + n_c + i] = steps[max(last - lag, 0), j]
            else:
                st[nu + n_c + i] = src[n_c + ny]
                ny += 1
        return st

    def _prepare(self, us: np.ndarray, ys0: np.ndarray):
        """The loop's inputs: Wu (N, terms) and MuT, whose product Qu (N, rows of M) is the
        inputs' share of q for every sample (made by the caller, a block at a time); My,
        the columns of M of the fed-back terms; gy, their gather from src; src, the state
        [y(k-1) (3), zy(k-1)] at the start."""
        n = len(us)
        n_c = len(CHANNELS)
        m = self.model
        terms = m.terms_
        d = self._D
        u_idx = [i for i, t in enumerate(terms) if t[0] == "u"]
        y_idx = [i for i, t in enumerate(terms) if t[0] == "y"]
        # Input terms u_j(k - l) for every k, with the start's history (u(0)) before sample 0.
        Zu = np.empty((n, len(u_idx)))
        for c, i in enumerate(u_idx):
            _, j, lag = terms[i]
            col = us[:, j]
            Zu[:, c] = (
                np.concatenate((np.full(min(lag, n), col[0]), col[: n - lag]))[:n] if lag else col
            )
        M = self._M
        cols_u = np.array(u_idx + [d + i for i in u_idx] + [2 * d])
        cols_y = np.array(y_idx + [d + i for i in y_idx])
        Wu = np.hstack((Zu * Zu, Zu, np.ones((n, 1))))
        My = np.ascontiguousarray(M[:, cols_y])
        # y terms of z(k) gathered from [y(k-1) (3), zy(k-1)].
        pos = {t: c for c, t in enumerate(terms[i] for i in y_idx)}
        gy = np.array(
            [
                j if lag == 1 else n_c + pos[("y", j, lag - 1)]
                for _, j, lag in (terms[i] for i in y_idx)
            ],
            dtype=np.int64,
        )
        src = np.empty(n_c + len(y_idx))
        src[:n_c] = ys0
        src[n_c:] = [ys0[j] for _, j, _ in (terms[i] for i in y_idx)]
        return Wu, M[:, cols_u].T, My, gy, src

    def _loop(self, Qu, My, gy, src, out, k0: int = 1) -> None:
        """The numpy reference loop of ``run_scaled``: out[k0:] (rows before it: history)."""
        n_c = len(CHANNELS)
        ny = len(gy)
        wy = np.empty(2 * ny)
        k_rbf = self._K
        Gt = self._Gt
        incr = self._incr
        lo, hi = self._lo, self._hi
        exp, minimum, maximum, multiply = np.exp, np.minimum, np.maximum, np.multiply
        for k in range(k0, len(out)):
            zy = src[gy]
            multiply(zy, zy, out=wy[:ny])
            wy[ny:] = zy
            q = My @ wy
            q += Qu[k]
            y = Gt @ exp(q[:k_rbf]) + q[k_rbf:]
            if incr:
                y += src[:n_c]
            minimum(maximum(y, lo, out=y), hi, out=y)
            out[k] = y
            src[:n_c] = y
            src[n_c:] = zy


def free_run_residuals(model: EngineModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unfiltered scaled residuals (N, 3) of ``model`` run free on physical inputs u (N, 2)
    against outputs y (N, 3), started from y[0]."""
    return model.scaling_.y(y) - model.simulate(u, y[0])
