"""``Diagnoser.run``: the verdicts of a whole batch of samples at once, as ``step`` gives them.

The batch is cut where the model restarts (the ``restarts`` given, gaps too long to bridge);
over each start the free-running model runs over all samples in one go (the samples missing
in short gaps bridged as ``step`` bridges them), the residual and classifier filters likewise,
and only the holds after an input step inside a gap are worked out row by row in numpy.

With ``resume`` the batch goes on from the diagnoser's online state (its model, filters,
warm-up, the gap and hold bookkeeping) and leaves it as ``step`` would have after the batch's
last sample: a log replayed in chunks gives the same verdicts as replayed at once (the model
and the residual filters bit for bit: the same operations on the same numbers; the classifier's
outputs to about 1e-15, as BLAS sums a matrix product in an order that depends on its size).
"""

from __future__ import annotations

import numpy as np

from diagd.diagnosis import kernels
from diagd.diagnosis.ambient import (
    AmbientCompensation,
    ambients,
    guarded_rows,
    input_guard,
    refer_outputs,
)
from diagd.diagnosis.classify import isolate
from diagd.diagnosis.detect import alarms, combined_residual, confirmed, eq8_filter
from diagd.diagnosis.gaps import _counter_array, batch_gaps, missing_before
from diagd.schema import FAULTS


class OnlineState:
    """What ``step`` carries from one sample to the next (``Diagnoser.online_state``)."""

    __slots__ = (
        "started", "src", "e", "co", "last_t", "last_c", "last_us", "hold_left", "since_start",
        "guard_left", "confirm_run",
    )  # fmt: skip

    def __init__(
        self,
        *,
        started: bool = False,
        src: np.ndarray | None = None,
        e: tuple[float, float, float] = (0.0, 0.0, 0.0),
        co: np.ndarray | None = None,
        last_t: float | None = None,
        last_c: int | None = None,
        last_us: tuple[float, float] | None = None,
        hold_left: int = 0,
        since_start: int = 0,
        guard_left: int = 0,
        confirm_run: int = 0,
    ) -> None:
        self.started = started
        self.src = src  # the model's [u(k), y(k), z(k)] (scaled), when started
        self.e = e  # residual filters
        self.co = co  # classifier output filters (5,), None = zeros
        self.last_t = last_t  # latest finite time since the (re)start
        self.last_c = last_c  # alive counter of the last diagnosed sample
        self.last_us = last_us  # its scaled inputs
        self.hold_left = hold_left
        self.since_start = since_start
        self.guard_left = guard_left  # samples still held after an input outside its trained range
        self.confirm_run = confirm_run  # alarms in a row so far (DetectorConfig.confirm_samples)

    @property
    def co_array(self) -> np.ndarray:
        return np.zeros(len(FAULTS)) if self.co is None else np.asarray(self.co, dtype=float)


def _field(arrays, name: str) -> np.ndarray:
    v = arrays[name] if isinstance(arrays, dict) else getattr(arrays, name)
    return np.asarray(v, dtype=float)


def io_arrays(
    arrays,
    ambient: AmbientCompensation | None = None,
    ambient_kpa: float | None = None,
    ambient_degc: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time_s (N,), u (N, 2): throttle_deg, fuel_gps, y (N, 3): speed_rpm, map_kpa, mat_degc).

    With ``ambient``, map_kpa and mat_degc are referred to its training ambient by the run's
    own ambient, else by ``ambient_kpa`` / ``ambient_degc`` (``diagd.diagnosis.ambient``)."""
    t = _field(arrays, "time_s")
    u = np.column_stack([_field(arrays, "throttle_deg"), _field(arrays, "fuel_gps")])
    y = np.column_stack([_field(arrays, n) for n in ("speed_rpm", "map_kpa", "mat_degc")])
    if ambient is not None:
        refer_outputs(ambient, y, *ambients(arrays, len(t), ambient_kpa, ambient_degc))
    return t, u, y


def run_batch(d, arrays, restarts=None, resume: bool = False):
    """``Diagnoser.run`` of ``d`` (see there); returns (VerdictArrays fields as a dict, the
    online state after the last sample)."""
    t, u, y = io_arrays(arrays)
    n = len(t)
    amb = amb_t = None
    if d.ambient is not None:
        amb, amb_t = ambients(arrays, n, d.ambient_kpa, d.ambient_degc)
        refer_outputs(d.ambient, y, amb, amb_t)
    cnt = _counter_array(arrays, len(t))
    sc = d.model.scaling_
    us, ys = sc.u(u), sc.y(y)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(us).all(1) & np.isfinite(ys).all(1)
    cuts_at = {int(r) for r in (restarts or ()) if 0 <= int(r) < n}
    st = d.online_state() if resume else OnlineState()
    if 0 in cuts_at:
        st = OnlineState()
    st_in = st
    bounds = sorted({0, *(r for r in cuts_at if r > 0), n})
    pred = np.full((n, 3), np.nan)
    e = np.zeros((n, 3))
    warm = np.ones(n, dtype=bool)
    co = np.zeros((n, len(FAULTS)))
    nmax = d.max_gap_samples
    if d.compiled_setting is None:
        kern = kernels.for_batch(n)
    else:
        kern = kernels.load() if d.compiled_setting else None
    eq8 = eq8_filter if kern is None else kern.eq8
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if a > 0:
            st = OnlineState()  # a restart given
        idx = a + np.flatnonzero(valid[a:b])
        bad = a + np.flatnonzero(~valid[a:b])
        e[bad], co[bad] = st.e, st.co_array  # skipped rows show the filters' held values
        if len(idx) == 0:
            continue
        miss = _missing(d, st, t[idx], None if cnt is None else cnt[idx])
        cuts = [0, *np.flatnonzero(miss > nmax).tolist(), len(idx)]
        for p, q in zip(cuts[:-1], cuts[1:], strict=True):
            if p == q:
                continue
            rows = idx[p:q]
            m = miss[p:q].copy()
            cont = p == 0 and st.started and m[0] <= nmax
            if not cont:
                st = OnlineState()
                m[0] = 0  # a (re)start
            st = _one_start(d, st, cont, rows, m, t, us, ys, cnt, pred, e, co, warm, kern, eq8)
        # skipped rows after a diagnosed one hold its values
        later = bad[bad > idx[0]]
        if len(later):
            last = idx[np.searchsorted(idx, later) - 1]
            e[later] = e[last]
            co[later] = co[last]
    hold = d.range_hold_samples
    if hold:
        # an input outside its trained range holds the verdicts (``Diagnoser.step``); a
        # restart given (the daemon's reset) clears the hold, one for a gap does not
        out = guarded_rows(us, d.hold_above, d.ambient, amb, amb_t) & valid
        left = st_in.guard_left
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            rows = a + np.flatnonzero(valid[a:b])
            held, left = input_guard(out[rows], hold, left if a == 0 else 0)
            warm[rows[held]] = True
        st.guard_left = left
    re = combined_residual(e)
    env = d.envelope
    scale = None if env is None else env.scale(us[:, 0], pred[:, 0])
    detected = alarms(d.detector, e, re, scale) & ~warm
    k = d.detector.confirm_samples
    if k > 1:  # confirmed after k alarms in a row (Diagnoser.step); a restart given clears it
        run = st_in.confirm_run
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            detected[a:b], run = confirmed(detected[a:b], k, run if a == 0 else 0)
        st.confirm_run = run
    if d.classifier is not None:
        fault, conf = isolate(co, detected, d.classifier.threshold)
    else:
        fault, conf = isolate(co, np.zeros(n, dtype=bool), 0.0)  # every sample "none"
    fields = {
        "sample": np.arange(n),
        "time_s": t,
        "residuals": e,
        "combined": re,
        "detected": detected,
        "fault": fault,
        "confidence": conf,
        "class_outputs": co,
        "warming_up": warm,
        "predicted": pred,
        "raw_residuals": ys - pred,
    }
    return fields, st


def _missing(d, st: OnlineState, tv: np.ndarray, cv: np.ndarray | None) -> np.ndarray:
    """Missing samples before each diagnosed row, the first counted from the state's last
    sample (when the model runs), as ``step`` counts them."""
    if not st.started:
        return batch_gaps(tv, cv, d.sample_time_s, d.max_gap_samples)
    lt = np.nan if st.last_t is None else st.last_t
    lc = 0 if st.last_c is None else st.last_c
    pc = None if cv is None else np.concatenate(([lc], cv))
    m = batch_gaps(np.concatenate(([lt], tv)), pc, d.sample_time_s, d.max_gap_samples)[1:]
    c0 = None if cv is None else int(cv[0])
    m[0] = missing_before(
        float(tv[0]), c0, st.last_t, st.last_c, d.sample_time_s, d.max_gap_samples
    )
    return m


PREDICT_BLOCK = 8192  # rows of classifier outputs at a time (its temporaries: 50 x 8 B a row)


def _predict(clf, er: np.ndarray) -> np.ndarray:
    """The classifier's unfiltered outputs for the filtered residuals er, in blocks."""
    if len(er) <= PREDICT_BLOCK:
        return clf.predict_raw(er)
    out = np.empty((len(er), len(FAULTS)))
    for k in range(0, len(er), PREDICT_BLOCK):
        out[k : k + PREDICT_BLOCK] = clf.predict_raw(er[k : k + PREDICT_BLOCK])
    return out


def _one_start(d, st, cont, rows, m, t, us, ys, cnt, pred, e, co, warm, kern, eq8):
    """The rows of one start of the model (going on from ``st`` when ``cont``): fills pred, e,
    co and warm for them; returns the online state after the last."""
    # The model's steps: each row's inputs on its own step, on the second half of the samples
    # missing before it and on the first half of those after it (the first half of those
    # before the first row: the state's last inputs).
    h = (m + 1) // 2
    rep = (m - h) + 1 + np.append(h[1:], 0)
    pos = np.cumsum(1 + m) - 1  # the rows' places among the model's steps
    steps = np.repeat(us[rows], rep, axis=0)
    runner = d.model.runner()
    if cont:
        steps = np.vstack((np.repeat(np.array([st.last_us]), h[0], axis=0), steps))
        pr = runner.run_scaled(steps, None, compiled=kern, state=st.src)[pos]
    else:
        pr = runner.run_scaled(steps, ys[rows[0]], compiled=kern)[pos]
    pred[rows] = pr
    n = len(rows)
    # holds after an input step inside a gap
    du = np.zeros(n)
    if n > 1:
        du[1:] = np.abs(us[rows[1:]] - us[rows[:-1]]).max(1)
    if cont and m[0] > 0:
        du[0] = np.abs(us[rows[0]] - np.asarray(st.last_us)).max()
    ev = (m > 0) & (du > d.gap_step_tol)
    ends = np.zeros(n, dtype=np.int64)
    at = np.flatnonzero(ev)
    ends[at] = at + np.minimum(d.gap_hold_base + d.gap_hold_per * m[at], d.max_gap_samples)
    if cont:
        ends[0] = max(ends[0], st.hold_left)
    reach = np.maximum.accumulate(ends)
    fed = reach <= np.arange(n)
    e0 = np.asarray(st.e) if cont else np.zeros(3)
    co0 = st.co_array if cont else np.zeros(len(FAULTS))
    fr = rows[fed]
    if len(fr):
        er = eq8(ys[fr] - pr[fed], d.detector.filter_x, e0=e0)
        e[fr] = er
        if d.classifier is not None and kern is not None:
            co[fr] = kern.classify(d.classifier, er, d.class_filter_x, co0)
        elif d.classifier is not None:
            co[fr] = eq8(_predict(d.classifier, er), d.class_filter_x, e0=co0)
    if not fed.all():  # held through the rows after an input step in a gap
        seen = np.maximum.accumulate(np.where(fed, np.arange(n), -1))
        held = seen >= 0
        e[rows[held]] = e[rows[seen[held]]]
        co[rows[held]] = co[rows[seen[held]]]
        e[rows[~held]] = e0  # before the first fed row: the state's values
        co[rows[~held]] = co0
    since0 = st.since_start if cont else 0
    warm[rows[max(d.warmup_samples - since0, 0) :]] = False
    tr = t[rows]
    tr = tr[np.isfinite(tr)]
    last_t = st.last_t if cont else None
    if len(tr):
        last_t = float(tr.max()) if last_t is None else max(last_t, float(tr.max()))
    last = rows[-1]
    return OnlineState(
        started=True,
        src=runner.end_state,
        e=tuple(float(v) for v in e[last]),
        co=co[last].copy(),
        last_t=last_t,
        last_c=None if cnt is None else int(cnt[last]),
        last_us=(float(us[last, 0]), float(us[last, 1])),
        hold_left=max(int(reach[-1]) - n, 0),
        since_start=since0 + n,
    )
