"""The diagnoser: independent engine model + residual detector + fault classifier.

Online: ``Diagnoser.step(sample) -> Verdict`` (the daemon, 50 Hz). Batch: ``Diagnoser.run(arrays)``
(replay, evaluation) gives the same verdicts as stepping through the samples one by one, as
``VerdictArrays``.

Start and restart: the free-running model starts from the first measured sample after
construction or ``reset()`` (the daemon calls it after a communication loss) and then feeds
back its own predictions only. For the first ``warmup_samples`` after a (re)start the verdicts
are flagged ``warming_up`` and never ``detected``: the model's start-up transient and the
filters are still settling. Sample indices keep counting across a ``reset()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diagd.classify import FaultClassifier, isolate
from diagd.detect import DetectorConfig, ResidualDetector, alarms, combined_residual, eq8_filter
from diagd.model import EngineModel
from diagd.schema import FAULTS, NO_FAULT, Sample, Verdict

_FAULT_NAMES = FAULTS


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
        return Verdict(
            sample=int(self.sample[k]),
            time_s=float(self.time_s[k]),
            residuals=tuple(float(v) for v in self.residuals[k]),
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
    ):
        self.model = model
        self.detector = detector
        self.classifier = classifier
        self.class_filter_x = float(class_filter_x)
        self.warmup_samples = int(warmup_samples)
        self.preset = preset
        self.meta = dict(meta or {})
        sc = model.scaling_
        self._u_lo = sc.u_lo
        self._u_inv = tuple(1.0 / (h - lo) for h, lo in zip(sc.u_hi, sc.u_lo, strict=True))
        self._y_lo = sc.y_lo
        self._y_inv = tuple(1.0 / (h - lo) for h, lo in zip(sc.y_hi, sc.y_lo, strict=True))
        self._count = 0
        self._runner = model.runner()
        self._det = ResidualDetector(detector)
        if classifier is not None:
            self._cM, self._cGt, self._cb = classifier._M, classifier._Gt, classifier._b
            self._cw = np.ones(7)
            self._cdir = classifier.inputs == "direction"
            sc = classifier.input_scale or (1.0, 1.0, 1.0)
            self._cinv = tuple(1.0 / v for v in sc)
        self.reset()

    # -- files ----------------------------------------------------------------------------------
    @classmethod
    def from_file(
        cls, path: str | Path | None = None, dbc_path: str | Path | None = None
    ) -> Diagnoser:
        """Load a model file (default: the shipped ``diagd/models/default.npz``)."""
        from diagd.modelfile import load_diagnoser

        return load_diagnoser(path, dbc_path=dbc_path)

    def save(self, path: str | Path, dbc_path: str | Path | None = None) -> Path:
        from diagd.modelfile import save_diagnoser

        return save_diagnoser(self, path, dbc_path=dbc_path)

    # -- online ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Restart the free-running model from the next sample (e.g. after a communication loss)."""
        self._runner.reset()
        self._det.reset()
        self._since_start = 0
        self._co = np.zeros(len(FAULTS))

    def _scaled(self, s: Sample):
        ul, ui, yl, yi = self._u_lo, self._u_inv, self._y_lo, self._y_inv
        us = np.array(((s.throttle_deg - ul[0]) * ui[0], (s.fuel_gps - ul[1]) * ui[1]))
        ys = (
            (s.speed_rpm - yl[0]) * yi[0],
            (s.map_kpa - yl[1]) * yi[1],
            (s.mat_degc - yl[2]) * yi[2],
        )
        return us, ys

    def step(self, sample: Sample) -> Verdict:
        """Diagnose one sample (river style: state is updated in place)."""
        us, ys = self._scaled(sample)
        if self._runner.started:
            yh = self._runner.step(us)
        else:
            yh = self._runner.start(us, np.array(ys))
        r0 = ys[0] - float(yh[0])
        r1 = ys[1] - float(yh[1])
        r2 = ys[2] - float(yh[2])
        e0, e1, e2, re, alarm = self._det.update(r0, r1, r2)
        warming = self._since_start < self.warmup_samples
        self._since_start += 1
        k = self._count
        self._count += 1
        detected = alarm and not warming
        if self.classifier is not None:
            w = self._cw
            if self._cdir:
                s0, s1, s2 = e0 * self._cinv[0], e1 * self._cinv[1], e2 * self._cinv[2]
                nrm = max(math.sqrt(s0 * s0 + s1 * s1 + s2 * s2), 1e-12)
                x0, x1, x2 = s0 / nrm, s1 / nrm, s2 / nrm
            else:
                x0, x1, x2 = e0, e1, e2
            w[0], w[1], w[2], w[3], w[4], w[5] = x0 * x0, x1 * x1, x2 * x2, x0, x1, x2
            raw = self._cGt @ np.exp(self._cM @ w) + self._cb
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
            time_s=float(sample.time_s),
            residuals=(e0, e1, e2),
            combined=re,
            detected=detected,
            fault=fault,
            confidence=conf,
            class_outputs=outs,
            warming_up=warming,
        )

    # -- batch ----------------------------------------------------------------------------------
    def run(self, arrays, restarts=None) -> VerdictArrays:
        """Verdicts for a whole run, as if ``step`` saw every sample of a freshly reset diagnoser.

        arrays: anything with the sample fields as arrays (``diagd.logs.SampleArrays``, a dict, a
        simulation result). restarts: sample indices where the model is restarted, as the daemon
        does after a communication loss (``reset()`` before that sample).
        """
        t, u, y = io_arrays(arrays)
        n = len(t)
        sc = self.model.scaling_
        us, ys = sc.u(u), sc.y(y)
        bounds = sorted({0, *(int(r) for r in (restarts or ()) if 0 < int(r) < n), n})
        pred = np.empty((n, 3))
        e = np.empty((n, 3))
        warm = np.zeros(n, dtype=bool)
        co = np.zeros((n, len(FAULTS)))
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            runner = self.model.runner()
            pred[a:b] = runner.run_scaled(us[a:b], ys[a])
            e[a:b] = eq8_filter(ys[a:b] - pred[a:b], self.detector.filter_x)
            warm[a : min(b, a + self.warmup_samples)] = True
            if self.classifier is not None:
                co[a:b] = eq8_filter(self.classifier.predict_raw(e[a:b]), self.class_filter_x)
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
