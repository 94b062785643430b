"""The diagnoser: independent engine model + residual detector + fault classifier.

Online: ``Diagnoser.step(sample) -> Verdict`` (the daemon, 50 Hz). Batch: ``Diagnoser.run(arrays)``
(replay, evaluation) gives the same verdicts as stepping through the samples one by one, as
``VerdictArrays``.

Start and restart: the free-running model starts from the first measured sample after
construction or ``reset()`` (the daemon calls it after a communication loss) and then feeds
back its own predictions only. For the first ``warmup_samples`` after a (re)start the verdicts
are flagged ``warming_up`` and never ``detected``: the model's start-up transient and the
filters are still settling. Sample indices keep counting across a ``reset()``.

Missing samples: the decoder drops bad frames, so consecutive samples can be 40, 60 ... ms
apart. The model is a difference equation in 20 ms steps, so before diagnosing a sample that
comes ``m = round(dt / sample_time_s) - 1`` samples late (1 <= m <= ``max_gap_samples``) the
free-running model is advanced through the m missing steps with the last inputs held (it needs
only inputs): each missing sample takes the inputs of the nearer real sample (the earlier one on
a tie), which halves the timing error when an input steps inside the gap (held inputs and
linear interpolation both gave more false alarms on gapped healthy runs). The residual and
classifier filters see real samples only (a missing sample has no measurement, so it is
neither evidence of a fault nor of health: the filters hold), and the warm-up counts real
samples. When an input stepped inside the gap, when it stepped is unknown, so the model's
transient is off for a few samples: the filters also hold (last values, alarms and isolation
from them) for ``min(3 + 2 m, max_gap_samples)`` real samples after it. A longer gap restarts the model (as ``reset()``). ``dt <= 0`` or a
non-finite time is taken as consecutive; the reference time is the latest one seen since the
(re)start. A sample with a non-finite signal is not diagnosed: its verdict is ``warming_up``,
not detected, with the filters' held values, and the model state is untouched (the next good
sample bridges it as a missing sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diagd.diagnosis import modelfile
from diagd.diagnosis.classify import FaultClassifier, isolate
from diagd.diagnosis.detect import (
    DetectorConfig,
    ResidualDetector,
    alarms,
    combined_residual,
    eq8_filter,
)
from diagd.diagnosis.model import EngineModel
from diagd.schema import FAULTS, NO_FAULT, SAMPLE_TIME_S, Sample, Verdict

_FAULT_NAMES = FAULTS
# The daemon's communication timeout (0.5 s = 25 samples) resets the diagnoser anyway; a gap
# up to that is bridged by advancing the model, a longer one restarts it.
MAX_GAP_SAMPLES = 25


@dataclass
class VerdictArrays:
    """Batch verdicts: one row per sample, same meaning as ``Verdict``'s fields."""

    sample: np.ndarray  # int (N,)
    time_s: np.ndarray  # (N,)
    residuals: np.ndarray  # (N, 3) filtered, scaled, CHANNELS order
    combined: np.ndarray  # (N,)
    detected: np.ndarray  # bool (N,)
    fault: np.ndarray  # object (N,): FAULTS member or "none"
    confidence: np.ndarray  # (N,)
    class_outputs: np.ndarray  # (N, 5) filtered classifier outputs (zeros without a classifier)
    warming_up: np.ndarray  # bool (N,)
    predicted: np.ndarray  # (N, 3) free-running model outputs, scaled
    raw_residuals: np.ndarray  # (N, 3) unfiltered scaled residuals

    def __len__(self) -> int:
        return len(self.sample)

    def verdict(self, k: int) -> Verdict:
        r = self.residuals[k]
        return Verdict(
            sample=int(self.sample[k]),
            time_s=float(self.time_s[k]),
            residuals=(float(r[0]), float(r[1]), float(r[2])),
            combined=float(self.combined[k]),
            detected=bool(self.detected[k]),
            fault=str(self.fault[k]),
            confidence=float(self.confidence[k]),
            class_outputs=tuple(float(v) for v in self.class_outputs[k]),
            warming_up=bool(self.warming_up[k]),
        )


def _field(arrays, name: str) -> np.ndarray:
    v = arrays[name] if isinstance(arrays, dict) else getattr(arrays, name)
    return np.asarray(v, dtype=float)


def _time_gap(dt: float, sample_time_s: float, max_gap: int) -> int:
    """Samples missing in a time gap dt (s); max_gap + 1 for anything longer than bridgeable."""
    if not (dt > 0.0 and math.isfinite(dt)):
        return 0  # duplicated or backward time stamps: taken as consecutive
    q = dt / sample_time_s
    if q > max_gap + 2:  # surely too long; also keeps round() finite
        return max_gap + 1
    return max(round(q) - 1, 0)


COUNTER_MODULUS = 16  # E2E profile 2 alive counter
# Longer than this (in time) is a restart even when the counter cannot confirm it: the counter
# has wrapped at least twice, so it can no longer tell how many samples are missing.
COUNTER_TRUST_SAMPLES = 2 * COUNTER_MODULUS


def _reconcile(n_time: int, n_ctr: int, max_gap: int) -> int:
    """Missing samples from the time gap and the counter gap (module docstring of _missing)."""
    if n_time > COUNTER_TRUST_SAMPLES:
        return max_gap + 1
    if n_time >= COUNTER_MODULUS and (n_time - n_ctr) % COUNTER_MODULUS == 0:
        return n_time
    return n_ctr


def _counter_of(sample) -> int | None:
    """The sample's alive counter 0..15, or None when it has none (e.g. a simulation row)."""
    c = getattr(sample, "counter", None)
    if c is None:
        return None
    try:
        c = int(c)
    except (TypeError, ValueError):
        return None
    return c if 0 <= c <= 15 else None


def _counter_array(arrays, n: int) -> np.ndarray | None:
    """The alive counters of a batch (SampleArrays have them; simulation results do not)."""
    try:
        c = arrays["counter"] if isinstance(arrays, dict) else arrays.counter
    except (KeyError, AttributeError):
        return None
    c = np.asarray(c)
    if c.shape != (n,) or not np.issubdtype(c.dtype, np.integer):
        return None
    if len(c) and (c.min() < 0 or c.max() > 15):
        return None
    return c.astype(np.int64)


def io_arrays(arrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time_s (N,), u (N, 2): throttle_deg, fuel_gps, y (N, 3): speed_rpm, map_kpa, mat_degc)."""
    t = _field(arrays, "time_s")
    u = np.column_stack([_field(arrays, "throttle_deg"), _field(arrays, "fuel_gps")])
    y = np.column_stack([_field(arrays, n) for n in ("speed_rpm", "map_kpa", "mat_degc")])
    return t, u, y


class Diagnoser:
    """Model + detector + classifier, with the online state of one run.

    Parameters
    ----------
    model : a fitted ``EngineModel``.
    detector : ``DetectorConfig`` (filter constant, thresholds).
    classifier : a fitted ``FaultClassifier`` or None (detection only: faults stay "none").
    class_filter_x : eq. 8 constant for the classifier outputs.
    warmup_samples : samples after a (re)start flagged ``warming_up``.
    preset, meta : recorded in model files.
    sample_time_s : the model's step, s (``meta["sample_time_s"]`` if given, else 0.02 s).
    max_gap_samples : up to this many missing samples are bridged; more restart the model.
    gap_step_tol, gap_hold_base, gap_hold_per : after a bridged gap of m samples across which an
        input moved by more than gap_step_tol (scaled), the filters hold for the next
        min(gap_hold_base + gap_hold_per * m, max_gap_samples) samples (module docstring).
    """

    def __init__(
        self,
        model: EngineModel,
        detector: DetectorConfig,
        classifier: FaultClassifier | None = None,
        class_filter_x: float = 0.9,
        warmup_samples: int = 50,
        preset: str = "custom",
        meta: dict | None = None,
        sample_time_s: float | None = None,
        max_gap_samples: int = MAX_GAP_SAMPLES,
        gap_step_tol: float = 0.05,
        gap_hold_base: int = 3,
        gap_hold_per: int = 2,
    ):
        self.model = model
        self.detector = detector
        self.classifier = classifier
        self.class_filter_x = float(class_filter_x)
        self.warmup_samples = int(warmup_samples)
        self.preset = preset
        self.meta = dict(meta or {})
        st = sample_time_s if sample_time_s is not None else self.meta.get("sample_time_s")
        self.sample_time_s = float(st if st is not None else SAMPLE_TIME_S)
        if not (math.isfinite(self.sample_time_s) and self.sample_time_s > 0.0):
            raise ValueError(f"sample_time_s must be a positive number, got {st!r}")
        self.max_gap_samples = int(max_gap_samples)
        self.gap_step_tol = float(gap_step_tol)
        self.gap_hold_base = int(gap_hold_base)
        self.gap_hold_per = int(gap_hold_per)
        if self.max_gap_samples < 0:
            raise ValueError(f"max_gap_samples must be >= 0, got {max_gap_samples!r}")
        sc = model.scaling_
        self._u_lo = sc.u_lo
        self._u_inv = tuple(1.0 / (h - lo) for h, lo in zip(sc.u_hi, sc.u_lo, strict=True))
        self._y_lo = sc.y_lo
        self._y_inv = tuple(1.0 / (h - lo) for h, lo in zip(sc.y_hi, sc.y_lo, strict=True))
        self._count = 0
        self._runner = model.runner()
        self._det = ResidualDetector(detector)
        # the classifier's per-sample path, unfiltered outputs for (e0, e1, e2)
        self._class_raw = None if classifier is None else classifier.sample_predictor()
        self.reset()

    # -- files ----------------------------------------------------------------------------------
    @classmethod
    def from_file(
        cls, path: str | Path | None = None, dbc_path: str | Path | None = None
    ) -> Diagnoser:
        """Load a model file (default: the shipped ``diagd/models/default.npz``)."""
        return cls(**modelfile.load_parts(path, dbc_path=dbc_path))

    def save(self, path: str | Path, dbc_path: str | Path | None = None) -> Path:
        return modelfile.save_diagnoser(self, path, dbc_path=dbc_path)

    # -- online ---------------------------------------------------------------------------------
    def set_detector(self, detector: DetectorConfig) -> None:
        """Use other thresholds / filter constant from now on (a calibration written over UDS).

        The residual filters keep their state: a new threshold must not erase the history a
        running detection is built on. ``run`` uses the new settings too."""
        old = self._det
        self.detector = detector
        self._det = ResidualDetector(detector)
        self._det.e0, self._det.e1, self._det.e2 = old.e0, old.e1, old.e2

    def reset(self) -> None:
        """Restart the free-running model from the next sample (e.g. after a communication loss)."""
        self._runner.reset()
        self._det.reset()
        self._since_start = 0
        self._co = np.zeros(len(FAULTS))
        self._last_t: float | None = None  # latest finite time since the (re)start
        self._last_c: int | None = None  # alive counter of the last diagnosed sample
        self._last_us: np.ndarray | None = None  # scaled inputs of the last diagnosed sample
        self._hold_left = 0  # samples the filters still hold after an input step in a gap

    def _scaled(self, s: Sample):
        ul, ui, yl, yi = self._u_lo, self._u_inv, self._y_lo, self._y_inv
        us = np.array(((s.throttle_deg - ul[0]) * ui[0], (s.fuel_gps - ul[1]) * ui[1]))
        ys = (
            (s.speed_rpm - yl[0]) * yi[0],
            (s.map_kpa - yl[1]) * yi[1],
            (s.mat_degc - yl[2]) * yi[2],
        )
        return us, ys

    def _missing(self, t: float, counter: int | None = None) -> int:
        """Samples missing before one at time t (s) with alive counter ``counter`` (0..15).

        The counter is the witness for short gaps: a stream replayed or generated faster than
        real time has time stamps that say nothing about missing samples, and a frame delayed
        in a queue looks like a gap in time only. Time decides for gaps of 16 or more samples
        (the counter wraps), and only where it agrees with the counter modulo 16.
        """
        last = self._last_t
        if last is None or not math.isfinite(t):
            return 0
        dt = t - last
        lc = self._last_c
        if counter is None or lc is None:
            return _time_gap(dt, self.sample_time_s, self.max_gap_samples)
        return _reconcile(
            _time_gap(dt, self.sample_time_s, 1 << 40), (int(counter) - lc - 1) % 16,
            self.max_gap_samples,
        )  # fmt: skip

    def _skipped(self, k: int, time_s) -> Verdict:
        """Verdict of a sample that was not diagnosed (non-finite signal): filters held."""
        d = self._det
        e0, e1, e2 = d.e0, d.e1, d.e2
        try:
            t = float(time_s)
        except (TypeError, ValueError):
            t = math.nan
        return Verdict(
            sample=k,
            time_s=t,
            residuals=(e0, e1, e2),
            combined=math.sqrt(e0 * e0 + e1 * e1 + e2 * e2),
            detected=False,
            fault=NO_FAULT,
            confidence=0.0,
            class_outputs=tuple(self._co.tolist()),
            warming_up=True,
        )

    def step(self, sample: Sample) -> Verdict:
        """Diagnose one sample (river style: state is updated in place).

        Samples missing before it (time gap) are bridged or restart the model, a sample with a
        non-finite signal is skipped (module docstring).
        """
        k = self._count
        self._count += 1
        try:
            us, ys = self._scaled(sample)
            t = float(sample.time_s)
        except (TypeError, ValueError):
            return self._skipped(k, getattr(sample, "time_s", math.nan))
        if not (
            math.isfinite(us[0])
            and math.isfinite(us[1])
            and math.isfinite(ys[0])
            and math.isfinite(ys[1])
            and math.isfinite(ys[2])
        ):
            return self._skipped(k, t)
        runner = self._runner
        if runner.started:
            missing = self._missing(t, _counter_of(sample))
            if missing > self.max_gap_samples:
                self.reset()  # too long to bridge: restart from this sample
            elif missing:
                held = self._last_us
                assert held is not None  # set by every diagnosed sample since the start
                for j in range(1, missing + 1):
                    runner.step(held if 2 * j <= missing + 1 else us)
                if max(abs(us[0] - held[0]), abs(us[1] - held[1])) > self.gap_step_tol:
                    hold = min(
                        self.gap_hold_base + self.gap_hold_per * missing, self.max_gap_samples
                    )
                    self._hold_left = max(self._hold_left, hold)
        if math.isfinite(t):
            self._last_t = t if self._last_t is None else max(self._last_t, t)
        self._last_c = _counter_of(sample)
        self._last_us = us
        if runner.started:
            yh = runner.step(us)
        else:
            yh = runner.start(us, np.array(ys))
        r0 = ys[0] - float(yh[0])
        r1 = ys[1] - float(yh[1])
        r2 = ys[2] - float(yh[2])
        feed = self._hold_left == 0
        if feed:
            e0, e1, e2, re, alarm = self._det.update(r0, r1, r2)
        else:  # just after an input step inside a gap: the filters hold (module docstring)
            self._hold_left -= 1
            e0, e1, e2, re, alarm = self._det.held()
        warming = self._since_start < self.warmup_samples
        self._since_start += 1
        detected = alarm and not warming
        class_raw = self._class_raw
        if class_raw is not None and not feed:
            outs = tuple(self._co.tolist())
            conf = max(outs)
            best = outs.index(conf)
        elif class_raw is not None:
            raw = class_raw(e0, e1, e2)
            x = self.class_filter_x
            co = self._co = (1.0 - x) * raw + x * self._co
            outs = tuple(co.tolist())
            conf = max(outs)
            best = outs.index(conf)
        else:
            conf, best, outs = 0.0, 0, (0.0,) * len(FAULTS)
        if detected and conf >= (self.classifier.threshold if self.classifier else math.inf):
            fault = _FAULT_NAMES[best]
        else:
            fault, conf = NO_FAULT, 0.0
        return Verdict(
            sample=k,
            time_s=t,
            residuals=(e0, e1, e2),
            combined=re,
            detected=detected,
            fault=fault,
            confidence=conf,
            class_outputs=outs,
            warming_up=warming,
        )

    # -- batch ----------------------------------------------------------------------------------
    def _gaps(self, tv: np.ndarray, cv: np.ndarray | None = None) -> np.ndarray:
        """Missing samples before each of the diagnosed samples at times tv (one start), with
        alive counters cv (or None), as ``_missing`` sees them (latest finite time so far as the
        reference, the previous diagnosed sample's counter)."""
        if len(tv) == 0:
            return np.zeros(0, dtype=np.int64)
        tm = np.where(np.isfinite(tv), tv, -np.inf)
        prev = np.concatenate(([-np.inf], np.maximum.accumulate(tm)[:-1]))
        with np.errstate(invalid="ignore", over="ignore"):
            dt = tv - prev
            ok = np.isfinite(dt) & (dt > 0.0)
            q = np.where(ok, dt, 0.0) / self.sample_time_s
        cap = self.max_gap_samples + 1
        miss = np.where(q > self.max_gap_samples + 2, cap, np.maximum(np.rint(q) - 1.0, 0.0))
        n_time = np.where(ok, miss, 0.0).astype(np.int64)
        n_time[0] = 0  # the first row has no previous sample: it starts the model
        if cv is None:
            return n_time
        with np.errstate(invalid="ignore", over="ignore"):
            exact = np.where(ok, np.maximum(np.rint(np.minimum(q, 1e15)) - 1.0, 0.0), 0.0)
        exact = exact.astype(np.int64)
        c = np.asarray(cv, dtype=np.int64)
        n_ctr = np.zeros(len(c), dtype=np.int64)
        n_ctr[1:] = (c[1:] - c[:-1] - 1) % COUNTER_MODULUS
        m = COUNTER_MODULUS
        out = np.where((exact >= m) & ((exact - n_ctr) % m == 0), exact, n_ctr)
        out = np.where(exact > COUNTER_TRUST_SAMPLES, cap, out)
        out[0] = 0
        return out

    def _fed(self, m: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Which rows of one start feed the filters: not those within ``_hold_after(m)`` rows of
        a gap (m missing before the row) across which the inputs u (rows, 2) stepped."""
        n = len(m)
        du = np.zeros(n)
        if n > 1:
            du[1:] = np.abs(u[1:] - u[:-1]).max(1)
        ev = (m > 0) & (du > self.gap_step_tol)
        if not ev.any():
            return np.ones(n, dtype=bool)
        ends = np.zeros(n, dtype=np.int64)
        at = np.flatnonzero(ev)
        ends[at] = at + self._hold_after(m[at])
        return np.maximum.accumulate(ends) <= np.arange(n)

    def _hold_after(self, m):
        return np.minimum(self.gap_hold_base + self.gap_hold_per * m, self.max_gap_samples)

    def run(self, arrays, restarts=None) -> VerdictArrays:
        """Verdicts for a whole run, as if ``step`` saw every sample of a freshly reset diagnoser.

        arrays: anything with the sample fields as arrays (``diagd.can.arrays.SampleArrays``, a dict, a
        simulation result). restarts: sample indices where the model is restarted, as the daemon
        does after a communication loss (``reset()`` before that sample). Time gaps and
        non-finite samples are handled as ``step`` does.
        """
        t, u, y = io_arrays(arrays)
        cnt = _counter_array(arrays, len(t))
        n = len(t)
        sc = self.model.scaling_
        us, ys = sc.u(u), sc.y(y)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(us).all(1) & np.isfinite(ys).all(1)
        bounds = sorted({0, *(int(r) for r in (restarts or ()) if 0 < int(r) < n), n})
        pred = np.full((n, 3), np.nan)
        e = np.zeros((n, 3))
        warm = np.ones(n, dtype=bool)
        co = np.zeros((n, len(FAULTS)))
        nmax = self.max_gap_samples
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            idx = a + np.flatnonzero(valid[a:b])
            if len(idx) == 0:
                continue
            miss = self._gaps(t[idx], None if cnt is None else cnt[idx])
            cuts = [0, *np.flatnonzero(miss > nmax).tolist(), len(idx)]
            for p, q in zip(cuts[:-1], cuts[1:], strict=True):
                if p == q:
                    continue
                rows = idx[p:q]
                m = miss[p:q].copy()
                m[0] = 0  # a (re)start
                # The model's steps: each row's inputs on its own step, on the second half of
                # the samples missing before it and on the first half of those after it.
                h = (m + 1) // 2
                rep = (m - h) + 1 + np.append(h[1:], 0)
                pos = np.cumsum(1 + m) - 1  # the rows' places among the model's steps
                runner = self.model.runner()
                pr = runner.run_scaled(np.repeat(us[rows], rep, axis=0), ys[rows[0]])[pos]
                pred[rows] = pr
                fed = self._fed(m, us[rows])
                fr = rows[fed]
                er = eq8_filter(ys[fr] - pr[fed], self.detector.filter_x)
                e[fr] = er
                warm[rows[self.warmup_samples :]] = False
                if self.classifier is not None:
                    co[fr] = eq8_filter(self.classifier.predict_raw(er), self.class_filter_x)
                if not fed.all():  # held through the rows after an input step in a gap
                    last = np.maximum.accumulate(np.where(fed, np.arange(len(rows)), 0))
                    e[rows] = e[rows[last]]
                    co[rows] = co[rows[last]]
            # Skipped samples show the filters' held values (of the last diagnosed sample).
            bad = a + np.flatnonzero(~valid[a:b])
            if len(bad):
                last = np.searchsorted(idx, bad) - 1
                held = last >= 0
                e[bad[held]] = e[idx[last[held]]]
                co[bad[held]] = co[idx[last[held]]]
        re = combined_residual(e)
        detected = alarms(self.detector, e, re) & ~warm
        if self.classifier is not None:
            fault, conf = isolate(co, detected, self.classifier.threshold)
        else:
            fault, conf = np.full(n, NO_FAULT, dtype=object), np.zeros(n)
        self.reset()
        self._count = 0
        return VerdictArrays(
            sample=np.arange(n),
            time_s=t,
            residuals=e,
            combined=re,
            detected=detected,
            fault=fault,
            confidence=conf,
            class_outputs=co,
            warming_up=warm,
            predicted=pred,
            raw_residuals=ys - pred,
        )
