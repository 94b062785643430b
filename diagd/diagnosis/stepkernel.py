"""The online ``Diagnoser.step`` in one compiled call: scaling, gaps, model, filters, classifier.

The same control flow as the numpy ``step`` in ``diagd.diagnosis.pipeline`` (the reference):
the time and alive-counter gap before the sample, bridging or restarting the model, holding
the filters after an input step inside a gap, the warm-up, eq. 8 on the residuals and on the
classifier outputs, the isolation. All of a diagnoser's numbers and state sit in two flat
arrays, ``fb`` (floats) and ``ib`` (sizes, offsets, gather tables), so that a call passes
nine arguments (numba's call overhead grows with each one). The functions here are plain
Python; :func:`compile_step` compiles them (``diagd.diagnosis.kernels.step_kernel``).
"""

from __future__ import annotations

import math

import numpy as np

from diagd.diagnosis.model import CLIP_SCALED

# ib[0:N_HEAD]: sizes and offsets (into fb; the gather tables into ib).
H_D, H_K, H_NQ, H_INCR, H_NC, H_DIR = 0, 1, 2, 3, 4, 5
H_M, H_GT, H_SRC, H_CM, H_CGT, H_CB, H_E, H_CO, H_PAR, H_W, H_Q, H_CQ, H_CTL = range(6, 19)
H_GATHER, H_START = 19, 20
H_NB, H_TH = 21, 22  # the envelope's bins per axis (0: none) and its threshold table
N_HEAD = 23
# parameters at fb[ib[H_PAR]:]
P_FX, P_HI, P_LO, P_COMB, P_CX, P_CLO, P_CHI, P_INV = 0, 1, 4, 7, 8, 9, 10, 11
P_UL, P_UI, P_YL, P_YI = 14, 16, 18, 21
P_DT, P_MAXGAP, P_TOL, P_HBASE, P_HPER, P_WARM, P_THR = 24, 25, 26, 27, 28, 29, 30
N_PAR = 31
# state at fb[ib[H_CTL]:] (besides src, e and co)
C_STARTED, C_LAST_T, C_LAST_C, C_LAST_U, C_HOLD, C_SINCE = 0, 1, 2, 3, 5, 6
N_CTL = 7
N_OUT = 15  # (skipped, t, e0, e1, e2, re, detected, warming, fault, conf, co (5)) floats
# diagd.diagnosis.gaps' constants, repeated (not imported): numba freezes a global into the
# cached code, and its cache notices changes to this file only (tests/diagnosis/test_kernels.py
# checks that they agree).
COUNTER_MODULUS = 16
COUNTER_TRUST_SAMPLES = 2 * COUNTER_MODULUS
FAST_STEP = 0.75
RESTART_SILENCE = 4  # = diagd.diagnosis.gaps.RESTART_SILENCE


def _model_step(fb, ib, u0, u1):
    """FreeRunner.step: y(k) into src[2:5] from u(k) and the model's own past."""
    d = ib[H_D]
    k_rbf = ib[H_K]
    nq = ib[H_NQ]
    om, og, os_, ow, oq = ib[H_M], ib[H_GT], ib[H_SRC], ib[H_W], ib[H_Q]
    gat = ib[H_GATHER]
    fb[os_] = u0
    fb[os_ + 1] = u1
    for i in range(d):
        z = fb[os_ + ib[gat + i]]
        fb[ow + i] = z * z
        fb[ow + d + i] = z
    fb[ow + 2 * d] = 1.0
    # q = M w column by column (M stored transposed: the order of a row-by-row dot product)
    for r in range(nq):
        fb[oq + r] = 0.0
    for i in range(2 * d + 1):
        wi = fb[ow + i]
        col = om + i * nq
        for r in range(nq):
            fb[oq + r] += fb[col + r] * wi
    lo = fb[ib[H_PAR] + P_CLO]
    hi = fb[ib[H_PAR] + P_CHI]
    for i in range(k_rbf):
        fb[oq + i] = math.exp(fb[oq + i])
    for c in range(3):
        acc = 0.0
        row = og + c * k_rbf
        for i in range(k_rbf):
            acc += fb[row + i] * fb[oq + i]
        y = acc + fb[oq + k_rbf + c]
        if ib[H_INCR]:
            y += fb[os_ + 2 + c]
        fb[oq + nq + c] = min(max(y, lo), hi)
    for c in range(3):
        fb[os_ + 2 + c] = fb[oq + nq + c]
    for i in range(d):
        fb[os_ + 5 + i] = fb[ow + d + i]


model_step_c = _model_step  # compile_step puts the compiled callees in these names


def reset_state(fb, ib):
    """Diagnoser.reset: the model restarts from the next sample, the filters from zero."""
    ctl = ib[H_CTL]
    for i in range(3):
        fb[ib[H_E] + i] = 0.0
    for i in range(5):
        fb[ib[H_CO] + i] = 0.0
    fb[ctl + C_STARTED] = 0.0
    fb[ctl + C_LAST_T] = math.nan  # no finite time since the (re)start
    fb[ctl + C_LAST_C] = -1.0  # no counter
    fb[ctl + C_LAST_U] = 0.0
    fb[ctl + C_LAST_U + 1] = 0.0
    fb[ctl + C_HOLD] = 0.0
    fb[ctl + C_SINCE] = 0.0


reset_state_c = reset_state


def _time_gap(dt, sample_time_s, max_gap):
    """gaps._time_gap."""
    if not (dt > 0.0 and math.isfinite(dt)):
        return 0
    q = dt / sample_time_s
    if q > max_gap + 2:
        return max_gap + 1
    return max(int(np.rint(q)) - 1, 0)


time_gap_c = _time_gap


def _missing(fb, ctl, t, counter, sample_time_s, max_gap):
    """Diagnoser._missing (counter -1: none): gaps.missing_before and gaps._reconcile."""
    last = fb[ctl + C_LAST_T]
    if math.isnan(last) or not math.isfinite(t):
        return 0
    dt = t - last
    lc = int(fb[ctl + C_LAST_C])
    if counter < 0 or lc < 0:
        return time_gap_c(dt, sample_time_s, max_gap)
    n_time = time_gap_c(dt, sample_time_s, 1 << 40)
    n_ctr = (counter - lc - 1) % COUNTER_MODULUS
    restart = max_gap + 1
    if n_time > COUNTER_TRUST_SAMPLES:
        return restart
    if n_time >= COUNTER_MODULUS and (n_time - n_ctr) % COUNTER_MODULUS == 0:
        return n_time
    if n_time == 0 and n_ctr == COUNTER_MODULUS - 1:
        return 0  # a repeated sample
    if not (dt > 0.0 and math.isfinite(dt)):
        return 0  # no usable time: taken as consecutive
    if dt / sample_time_s < FAST_STEP:
        return restart if counter == 0 and n_ctr != 0 else n_ctr
    if counter == 0 and n_ctr != 0 and n_time >= RESTART_SILENCE:
        return restart  # the ECU restarted (gaps.py rule 6)
    if abs(n_time - n_ctr) <= 1 and (n_time >= 1 or n_ctr == 0):
        return n_ctr
    if n_time == 0 and counter != 0:
        return 0  # a counter glitch
    if n_ctr == 0:
        return 0  # frames late: the counter's word
    return restart


missing_c = _missing


def _diag_step(fb, ib, t, counter, thr, fuel, spd, mapk, mat):
    """One Diagnoser.step from the sample's fields (physical units; counter -1: none).
    Returns N_OUT floats: (skipped, t, e0, e1, e2, re, detected, warming, fault index or -1,
    confidence, classifier outputs (5))."""
    par = ib[H_PAR]
    ctl = ib[H_CTL]
    os_ = ib[H_SRC]
    oe = ib[H_E]
    oc = ib[H_CO]
    u0 = (thr - fb[par + P_UL]) * fb[par + P_UI]
    u1 = (fuel - fb[par + P_UL + 1]) * fb[par + P_UI + 1]
    y0 = (spd - fb[par + P_YL]) * fb[par + P_YI]
    y1 = (mapk - fb[par + P_YL + 1]) * fb[par + P_YI + 1]
    y2 = (mat - fb[par + P_YL + 2]) * fb[par + P_YI + 2]
    nc = ib[H_NC]
    skipped = not (
        math.isfinite(u0) and math.isfinite(u1)
        and math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2)
    )  # fmt: skip
    alarm = False
    warming = True
    th = 0
    if not skipped:
        max_gap = int(fb[par + P_MAXGAP])
        missing = 0
        h0 = h1 = 0.0
        if fb[ctl + C_STARTED] != 0.0:
            missing = missing_c(fb, ctl, t, counter, fb[par + P_DT], max_gap)
            if missing > max_gap:
                reset_state_c(fb, ib)  # too long to bridge: restart from this sample
                missing = 0
            elif missing > 0:
                h0 = fb[ctl + C_LAST_U]
                h1 = fb[ctl + C_LAST_U + 1]
                if max(abs(u0 - h0), abs(u1 - h1)) > fb[par + P_TOL]:
                    hold = min(fb[par + P_HBASE] + fb[par + P_HPER] * missing, max_gap)
                    fb[ctl + C_HOLD] = max(fb[ctl + C_HOLD], hold)
        if math.isfinite(t):
            last = fb[ctl + C_LAST_T]
            fb[ctl + C_LAST_T] = t if math.isnan(last) else max(last, t)
        fb[ctl + C_LAST_C] = counter
        fb[ctl + C_LAST_U] = u0
        fb[ctl + C_LAST_U + 1] = u1
        if fb[ctl + C_STARTED] != 0.0:
            for j in range(1, missing + 1):
                if 2 * j <= missing + 1:
                    model_step_c(fb, ib, h0, h1)
                else:
                    model_step_c(fb, ib, u0, u1)
            model_step_c(fb, ib, u0, u1)
            p0, p1, p2 = fb[os_ + 2], fb[os_ + 3], fb[os_ + 4]
        else:
            fb[os_], fb[os_ + 1] = u0, u1
            fb[os_ + 2], fb[os_ + 3], fb[os_ + 4] = y0, y1, y2
            st = ib[H_START]
            for i in range(ib[H_D]):
                fb[os_ + 5 + i] = fb[os_ + ib[st + i]]
            fb[ctl + C_STARTED] = 1.0
            p0, p1, p2 = y0, y1, y2
        nb = ib[H_NB]
        if nb > 0:  # the thresholds' operating cell (ThresholdEnvelope.cell)
            top = nb - 1.0
            xa = u0 * nb
            za = p0 * nb
            ci = min(max(xa, 0.0), top) if math.isfinite(xa) else 0.0
            cj = min(max(za, 0.0), top) if math.isfinite(za) else 0.0
            th = ib[H_TH] + 7 * (int(ci) * nb + int(cj))
        feed = fb[ctl + C_HOLD] == 0.0
        if feed:
            x = fb[par + P_FX]
            yf = 1.0 - x
            fb[oe] = yf * (y0 - p0) + x * fb[oe]
            fb[oe + 1] = yf * (y1 - p1) + x * fb[oe + 1]
            fb[oe + 2] = yf * (y2 - p2) + x * fb[oe + 2]
        else:  # just after an input step inside a gap: the filters hold
            fb[ctl + C_HOLD] -= 1.0
        warming = fb[ctl + C_SINCE] < fb[par + P_WARM]
        fb[ctl + C_SINCE] += 1.0
        if nc > 0 and feed:
            classify_c(fb, ib)
    e0, e1, e2 = fb[oe], fb[oe + 1], fb[oe + 2]
    re = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if not skipped and ib[H_NB] > 0:
        alarm = (
            e0 > fb[th] or e0 < -fb[th + 1]
            or e1 > fb[th + 2] or e1 < -fb[th + 3]
            or e2 > fb[th + 4] or e2 < -fb[th + 5]
            or re > fb[th + 6]
        )  # fmt: skip
    elif not skipped:
        alarm = (
            e0 > fb[par + P_HI] or e0 < fb[par + P_LO]
            or e1 > fb[par + P_HI + 1] or e1 < fb[par + P_LO + 1]
            or e2 > fb[par + P_HI + 2] or e2 < fb[par + P_LO + 2]
            or re > fb[par + P_COMB]
        )  # fmt: skip
    detected = alarm and not warming
    best = 0
    conf = fb[oc]
    for f in range(1, 5):
        if fb[oc + f] > conf:
            conf = fb[oc + f]
            best = f
    if not (detected and nc > 0 and conf >= fb[par + P_THR]):
        best = -1
        conf = 0.0
    return (
        1.0 if skipped else 0.0, t, e0, e1, e2, re, 1.0 if detected else 0.0,
        1.0 if warming else 0.0, float(best), conf,
        fb[oc], fb[oc + 1], fb[oc + 2], fb[oc + 3], fb[oc + 4],
    )  # fmt: skip


def _classify(fb, ib):
    """The classifier's outputs for the filtered residuals, filtered by eq. 8 into co."""
    par = ib[H_PAR]
    oe, oc = ib[H_E], ib[H_CO]
    nc = ib[H_NC]
    e0, e1, e2 = fb[oe], fb[oe + 1], fb[oe + 2]
    if ib[H_DIR]:
        s0 = e0 * fb[par + P_INV]
        s1 = e1 * fb[par + P_INV + 1]
        s2 = e2 * fb[par + P_INV + 2]
        nrm = max(math.sqrt(s0 * s0 + s1 * s1 + s2 * s2), 1e-12)
        x0, x1, x2 = s0 / nrm, s1 / nrm, s2 / nrm
    else:
        x0, x1, x2 = e0, e1, e2
    cm, cq = ib[H_CM], ib[H_CQ]
    for r in range(nc):
        row = cm + 7 * r
        acc = fb[row] * (x0 * x0) + fb[row + 1] * (x1 * x1) + fb[row + 2] * (x2 * x2)
        acc += fb[row + 3] * x0 + fb[row + 4] * x1 + fb[row + 5] * x2 + fb[row + 6]
        fb[cq + r] = math.exp(acc)
    cx = fb[par + P_CX]
    cg, cb = ib[H_CGT], ib[H_CB]
    for f in range(5):
        acc = 0.0
        row = cg + f * nc
        for r in range(nc):
            acc += fb[row + r] * fb[cq + r]
        fb[oc + f] = (1.0 - cx) * (acc + fb[cb + f]) + cx * fb[oc + f]


classify_c = _classify


SIGNATURE = (
    "UniTuple(float64, 15)(float64[::1], int64[::1], float64, int64, "
    + ", ".join(["float64"] * 5)
    + ")"
)


def compile_step(jit):
    """The compiled step function, ``jit(fn, signature=None)`` compiling each function (the
    callees first: numba compiles a call to a compiled function in)."""
    global model_step_c, classify_c, reset_state_c, time_gap_c, missing_c
    model_step_c = jit(_model_step)
    classify_c = jit(_classify)
    reset_state_c = jit(reset_state)
    time_gap_c = jit(_time_gap)
    missing_c = jit(_missing)
    return jit(_diag_step, SIGNATURE)


def pack(diag) -> tuple[np.ndarray, np.ndarray]:
    """(fb, ib) for a ``Diagnoser``: its model's stacked networks, detector, classifier, gap
    settings, and reset state."""
    model = diag.model
    st = model.stack_
    d, k_rbf = st.dim, st.K
    nq = st.M.shape[0]
    terms = model.terms_
    gather = np.asarray(model.gather_, dtype=np.int64)
    start = np.array([j if kind == "u" else 2 + j for kind, j, _ in terms], dtype=np.int64)
    parts: list[np.ndarray] = []
    offs: dict[int, int] = {}
    pos = 0

    def put(key: int, a) -> None:
        nonlocal pos
        a = np.ascontiguousarray(a, dtype=float).ravel()
        offs[key] = pos
        parts.append(a)
        pos += len(a)

    put(H_M, st.M.T)  # transposed: _model_step sums q = M w column by column
    put(H_GT, st.Gt)
    put(H_SRC, np.zeros(5 + d))
    clf = diag.classifier
    nc, direction = 0, 0
    inv = [1.0, 1.0, 1.0]
    if clf is not None:
        cm, cgt, cb = clf.compiled_arrays
        nc = len(cm)
        direction = int(clf.inputs == "direction")
        if direction:  # multiply by the reciprocal, as the numpy path does
            inv = [1.0 / v for v in (clf.input_scale or (1.0, 1.0, 1.0))]
        put(H_CM, cm)
        put(H_CGT, cgt)
        put(H_CB, cb)
    else:
        for key in (H_CM, H_CGT, H_CB):
            put(key, np.zeros(0))
    put(H_E, np.zeros(3))
    put(H_CO, np.zeros(5))
    par = np.zeros(N_PAR)
    par[P_CLO], par[P_CHI] = CLIP_SCALED
    par[P_CX] = float(diag.class_filter_x)
    par[P_INV : P_INV + 3] = inv
    sc = model.scaling_
    par[P_UL : P_UL + 2] = sc.u_lo
    par[P_UI : P_UI + 2] = [1.0 / (h - lo) for h, lo in zip(sc.u_hi, sc.u_lo, strict=True)]
    par[P_YL : P_YL + 3] = sc.y_lo
    par[P_YI : P_YI + 3] = [1.0 / (h - lo) for h, lo in zip(sc.y_hi, sc.y_lo, strict=True)]
    par[P_DT] = diag.sample_time_s
    par[P_MAXGAP] = diag.max_gap_samples
    par[P_TOL] = diag.gap_step_tol
    par[P_HBASE], par[P_HPER] = diag.gap_hold_base, diag.gap_hold_per
    par[P_WARM] = diag.warmup_samples
    par[P_THR] = clf.threshold if clf is not None else math.inf
    put(H_PAR, par)
    put(H_W, np.zeros(2 * d + 1))
    put(H_Q, np.zeros(nq + 3))
    put(H_CQ, np.zeros(max(nc, 1)))
    put(H_CTL, np.zeros(N_CTL))
    env = diag.envelope
    nb = 0 if env is None else env.bins
    put(H_TH, np.zeros(max(nb, 1) ** 2 * 7))
    fb = np.concatenate(parts)
    ib = np.zeros(N_HEAD + 2 * d, dtype=np.int64)
    ib[H_D], ib[H_K], ib[H_NQ], ib[H_INCR] = d, k_rbf, nq, int(model.incremental_)
    ib[H_NC], ib[H_DIR] = nc, direction
    ib[H_NB] = nb
    for key, at in offs.items():
        ib[key] = at
    ib[H_GATHER], ib[H_START] = N_HEAD, N_HEAD + d
    ib[N_HEAD : N_HEAD + d] = gather
    ib[N_HEAD + d :] = start
    set_detector(fb, ib, diag.detector, env)
    reset_state(fb, ib)
    return fb, ib


def set_detector(fb: np.ndarray, ib: np.ndarray, detector, envelope=None) -> None:
    """Write a DetectorConfig's filter constant and thresholds into a packed state (and the
    thresholds per operating cell of ``envelope``, a ``ThresholdEnvelope``, when given)."""
    if envelope is not None:
        table = envelope.table(detector).ravel()
        at = int(ib[H_TH])
        fb[at : at + len(table)] = table
    p = int(ib[H_PAR])
    fb[p + P_FX] = float(detector.filter_x)
    fb[p + P_HI : p + P_HI + 3] = [float(v) for v in detector.hi]
    fb[p + P_LO : p + P_LO + 3] = [-float(v) for v in detector.lo]
    fb[p + P_COMB] = float(detector.combined)


class CompiledStep:
    """One diagnoser's packed state and its compiled step function."""

    def __init__(self, fn, diag):
        self.fn = fn
        self.fb, self.ib = pack(diag)
        ib = self.ib
        self._e, self._co, self._src = int(ib[H_E]), int(ib[H_CO]), int(ib[H_SRC])
        self._ctl = int(ib[H_CTL])
        self._n_src = 5 + int(ib[H_D])

    def reset(self) -> None:
        reset_state(self.fb, self.ib)

    def set_detector(self, detector, envelope=None) -> None:
        set_detector(self.fb, self.ib, detector, envelope)

    def get(self) -> dict:
        """The state, in the numpy path's terms (``Diagnoser`` attributes)."""
        fb, c = self.fb, self._ctl
        last_t = float(fb[c + C_LAST_T])
        last_c = int(fb[c + C_LAST_C])
        started = bool(fb[c + C_STARTED])
        return {
            "src": fb[self._src : self._src + self._n_src].copy(),
            "started": started,
            "e": tuple(fb[self._e : self._e + 3].tolist()),
            "co": fb[self._co : self._co + 5].copy(),
            "last_t": None if math.isnan(last_t) else last_t,
            "last_c": None if last_c < 0 else last_c,
            "last_us": tuple(fb[c + C_LAST_U : c + C_LAST_U + 2].tolist()) if started else None,
            "hold_left": int(fb[c + C_HOLD]),
            "since_start": int(fb[c + C_SINCE]),
        }

    def put(self, s: dict) -> None:
        """Take over a state given as ``get`` returns it."""
        fb, c = self.fb, self._ctl
        fb[self._src : self._src + self._n_src] = s["src"]
        fb[self._e : self._e + 3] = s["e"]
        fb[self._co : self._co + 5] = s["co"]
        fb[c + C_STARTED] = float(bool(s["started"]))
        fb[c + C_LAST_T] = math.nan if s["last_t"] is None else s["last_t"]
        fb[c + C_LAST_C] = -1.0 if s["last_c"] is None else s["last_c"]
        fb[c + C_LAST_U : c + C_LAST_U + 2] = s["last_us"] or (0.0, 0.0)
        fb[c + C_HOLD] = s["hold_left"]
        fb[c + C_SINCE] = s["since_start"]

    @property
    def e(self) -> tuple[float, float, float]:
        e0, e1, e2 = self.fb[self._e : self._e + 3].tolist()
        return e0, e1, e2

    @property
    def co(self) -> np.ndarray:
        return self.fb[self._co : self._co + 5].copy()
