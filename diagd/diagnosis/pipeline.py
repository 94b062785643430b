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
from them) for ``min(3 + 2 m, max_gap_samples)`` real samples after it. A longer gap restarts the model (as ``reset()``), and so does an ECU restart (its alive counter
back at 0 on time, or a silence after which the counter goes on); how many are missing, from
time and the alive counter together, is ``diagd.diagnosis.gaps``' (a counter jump on a frame
that comes on time is a glitch: nothing missing). ``dt <= 0`` or a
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

from diagd.diagnosis import batchrun, kernels, modelfile, stepkernel
from diagd.diagnosis.ambient import (
    AMBIENT_DEGC_RANGE,
    AMBIENT_KPA_RANGE,
    AmbientCompensation,
    off_reference,
    plausible,
)
from diagd.diagnosis.batchrun import io_arrays  # noqa: F401  (its old home: train, tests)
from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import (
    DetectorConfig,
    ResidualDetector,
)
from diagd.diagnosis.envelope import ThresholdEnvelope
from diagd.diagnosis.gaps import _counter_of, missing_before
from diagd.diagnosis.model import EngineModel
from diagd.schema import FAULTS, NO_FAULT, SAMPLE_TIME_S, Sample, Verdict, slots_constructor

_FAULT_NAMES = FAULTS
# Verdict(sample, time_s, residuals, ...) by position, for the compiled step
_new_verdict = slots_constructor(Verdict)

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


class Diagnoser:
    """Model + detector + classifier, with the online state of one run.

    Parameters
    ----------
    model : a fitted ``EngineModel``.
    detector : ``DetectorConfig`` (filter constant, thresholds).
    classifier : a fitted ``FaultClassifier`` or None (detection only: faults stay "none").
    class_filter_x : eq. 8 constant for the classifier outputs.
    warmup_samples : samples after a (re)start flagged ``warming_up``.
    preset, meta, signals : recorded in model files (signals: the signal map, plain data).
    sample_time_s : the model's step, s (``meta["sample_time_s"]`` if given, else 0.02 s).
    ambient : ``AmbientCompensation`` of a model trained to hold at other altitudes and
        ambient temperatures, or None (the model holds at its training ambient only).
        ``set_ambient`` gives it the run's ambient pressure and temperature; a run's own
        ``ambient_kpa`` / ``ambient_degc`` arrays (``run``) or a sample's attributes
        (``step``) come first where plausible (``diagd.diagnosis.ambient.plausible``).
    envelope : ``ThresholdEnvelope``: the thresholds per operating cell (throttle x the
        model's predicted speed, ``diagd.diagnosis.envelope``), or None: as they are.
    max_gap_samples : up to this many missing samples are bridged; more restart the model.
    gap_step_tol, gap_hold_base, gap_hold_per : after a bridged gap of m samples across which an
        input moved by more than gap_step_tol (scaled), the filters hold for the next
        min(gap_hold_base + gap_hold_per * m, max_gap_samples) samples (module docstring).
    """

    # the online state (set by reset)
    _since_start: int
    _co: np.ndarray
    _last_t: float | None
    _last_c: int | None
    _last_us: tuple[float, float] | None
    _hold_left: int

    def __init__(
        self,
        model: EngineModel,
        detector: DetectorConfig,
        classifier: FaultClassifier | None = None,
        class_filter_x: float = 0.9,
        warmup_samples: int = 50,
        preset: str = "custom",
        meta: dict | None = None,
        signals: dict | None = None,
        sample_time_s: float | None = None,
        ambient: AmbientCompensation | None = None,
        envelope: ThresholdEnvelope | None = None,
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
        self.signals = signals  # the signal map (plain data) of the model's DBC; None: engine.dbc's
        st = sample_time_s if sample_time_s is not None else self.meta.get("sample_time_s")
        self.sample_time_s = float(st if st is not None else SAMPLE_TIME_S)
        if not (math.isfinite(self.sample_time_s) and self.sample_time_s > 0.0):
            raise ValueError(f"sample_time_s must be a positive number, got {st!r}")
        self.ambient = ambient
        self.envelope = envelope
        # samples held after an input outside its trained range (AmbientCompensation: below
        # or above it, away from the training ambient; ThresholdEnvelope: above it); one hold
        # length, the longer of the two
        hold_s = 0.0 if ambient is None else ambient.range_hold_s
        above_s = 0.0 if envelope is None else envelope.hold_above_s
        self.hold_above = above_s > 0.0
        self.range_hold_samples = round(max(hold_s, above_s) / self.sample_time_s)
        self._guard_left = 0
        self.ambient_kpa: float | None = None  # the run's ambient (set_ambient), kPa
        self.ambient_degc: float | None = None  # and degC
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
        self._det = self._detector_state(detector)
        self._confirm_run = 0  # alarms in a row (DetectorConfig.confirm_samples)
        self._bind_step()
        # the classifier's per-sample path, unfiltered outputs for (e0, e1, e2)
        self._class_raw = None if classifier is None else classifier.sample_predictor()
        self._compiled: bool | None = None  # use_compiled
        self._cstep: stepkernel.CompiledStep | None = None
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

    # -- compiled kernels -------------------------------------------------------------------------
    def use_compiled(self, on: bool | None = True) -> bool:
        """Run the per-sample recursions compiled (``diagd.diagnosis.kernels``) or on numpy.

        True: ``step`` and ``run`` compiled (loads the kernels now); False: both on numpy, the
        reference; None (the default): ``step`` on numpy, ``run`` compiled on long batches
        (``kernels.BATCH_MIN_SAMPLES``) or once the kernels are loaded. The running state
        carries over. Returns whether ``step`` is now compiled (False too when the kernels
        cannot be loaded: one warning, the numpy path; and for a model with low-passed inputs,
        ``ModelConfig.u_filters``, which the compiled step does not carry: its batch runs
        compiled, its step on numpy)."""
        self._compiled = on
        fn = kernels.step_kernel() if on and not self.model.config.u_filters else None
        if (fn is not None) != (self._cstep is not None):
            st = self.online_state()
            self._cstep = None if fn is None else stepkernel.CompiledStep(fn, self)
            self.set_online_state(st)
        return self._cstep is not None

    # -- ambient --------------------------------------------------------------------------------
    def set_ambient(self, ambient_kpa: float | None, ambient_degc: float | None = None) -> None:
        """The run's ambient pressure, kPa, and temperature, degC (fixed values per run; None:
        not known).

        Used only by a model with ``ambient`` compensation; a sample's own ambient comes first.
        Raises ValueError outside ``diagd.diagnosis.ambient.AMBIENT_KPA_RANGE`` /
        ``AMBIENT_DEGC_RANGE``."""
        for value, (lo, hi), what, unit in (
            (ambient_kpa, AMBIENT_KPA_RANGE, "pressure", "kPa"),
            (ambient_degc, AMBIENT_DEGC_RANGE, "temperature", "degC"),
        ):
            if value is not None and not lo <= float(value) <= hi:
                raise ValueError(f"ambient {what} must be {lo:g} to {hi:g} {unit}, got {value!r}")
        self.ambient_kpa = None if ambient_kpa is None else float(ambient_kpa)
        self.ambient_degc = None if ambient_degc is None else float(ambient_degc)

    def _ambient_of(self, sample) -> tuple[float | None, float | None]:
        """The ambient at ``sample`` (kPa, degC): its own where plausible
        (``diagd.diagnosis.ambient.plausible``), else the run's (or None), as
        ``diagd.diagnosis.ambient.ambients``."""
        a = getattr(sample, "ambient_kpa", None)
        tc = getattr(sample, "ambient_degc", None)
        return (
            a if plausible(a, AMBIENT_KPA_RANGE) else self.ambient_kpa,
            tc if plausible(tc, AMBIENT_DEGC_RANGE) else self.ambient_degc,
        )

    def _referred(self, sample) -> tuple[float, float]:
        """The sample's manifold pressure (kPa) and temperature (degC), referred to the
        training ambient where known (a model with ``ambient`` compensation only)."""
        comp = self.ambient
        if comp is None:
            return sample.map_kpa, sample.mat_degc
        a, tc = self._ambient_of(sample)
        m = comp.refer(sample.map_kpa, a, tc)
        return m, sample.mat_degc if comp.ref_degc is None else comp.refer_mat(sample.mat_degc, tc)

    def _held(self, u0: float, u1: float, sample) -> bool:
        """The range hold at a diagnosed sample with scaled inputs (u0, u1), counted down
        (``diagd.diagnosis.ambient.input_guard``)."""
        if (self.hold_above and (u0 > 1.0 or u1 > 1.0)) or (
            not (0.0 <= u0 <= 1.0 and 0.0 <= u1 <= 1.0)
            and off_reference(self.ambient, *self._ambient_of(sample))
        ):  # as ambient.guarded_rows
            self._guard_left = self.range_hold_samples
        if self._guard_left > 0:
            self._guard_left -= 1
            return True
        return False

    # -- online ---------------------------------------------------------------------------------
    def set_detector(self, detector: DetectorConfig) -> None:
        """Use other thresholds / filter constant from now on (a calibration written over UDS).

        The residual filters keep their state: a new threshold must not erase the history a
        running detection is built on. ``run`` uses the new settings too."""
        old = self._det
        self.detector = detector
        self._det = self._detector_state(detector)
        self._det.e0, self._det.e1, self._det.e2 = old.e0, old.e1, old.e2
        if self._cstep is not None:
            self._cstep.set_detector(detector, self.envelope)
        self._bind_step()

    def _bind_step(self) -> None:
        """``step`` confirms detections (``DetectorConfig.confirm_samples`` > 1) by an instance
        attribute over the method, so that a detector without (the shipped default) pays
        nothing for it on the per-sample path."""
        if self.detector.confirm_samples > 1:
            self.step = self._step_confirmed  # type: ignore[method-assign]
        else:
            self.__dict__.pop("step", None)

    def _step_confirmed(self, sample: Sample) -> Verdict:
        """``step`` with the detection confirmed after ``confirm_samples`` alarms in a row
        (``diagd.diagnosis.detect.confirmed``): an alarm not yet confirmed is a verdict without
        detection and without isolation."""
        v = Diagnoser.step(self, sample)
        k = self.detector.confirm_samples
        run = self._confirm_run = min(self._confirm_run + 1, k) if v.detected else 0
        if v.detected and run < k:
            return _new_verdict(
                v.sample, v.time_s, v.residuals, v.combined, False, NO_FAULT, 0.0,
                v.class_outputs, v.warming_up,
            )  # fmt: skip
        return v

    def _detector_state(self, detector: DetectorConfig) -> ResidualDetector:
        env = self.envelope
        return ResidualDetector(detector, None if env is None else env.table(detector))

    def reset(self) -> None:
        """Restart the free-running model from the next sample (e.g. after a communication loss)."""
        self._runner.reset()
        self._det.reset()
        if self._cstep is not None:
            self._cstep.reset()
        self._since_start = 0
        self._co = np.zeros(len(FAULTS))
        self._last_t = None  # latest finite time since the (re)start
        self._last_c = None  # alive counter of the last diagnosed sample
        self._last_us = None  # scaled inputs of the last diagnosed sample
        self._hold_left = 0  # samples the filters still hold after an input step in a gap
        self._guard_left = 0  # samples still held after an input outside its trained range
        self._confirm_run = 0

    def _scaled(self, s: Sample):
        ul, ui, yl, yi = self._u_lo, self._u_inv, self._y_lo, self._y_inv
        us = ((s.throttle_deg - ul[0]) * ui[0], (s.fuel_gps - ul[1]) * ui[1])
        m, tc = (s.map_kpa, s.mat_degc) if self.ambient is None else self._referred(s)
        ys = ((s.speed_rpm - yl[0]) * yi[0], (m - yl[1]) * yi[1], (tc - yl[2]) * yi[2])
        return us, ys

    def _missing(self, t: float, counter: int | None = None) -> int:
        """Samples missing before one at time t (s) with alive counter ``counter`` (0..15).

        Time and counter must agree (``diagd.diagnosis.gaps``): a jump of the counter on a
        frame that comes on time is a glitch, not a gap; a jump to 0 on time (an ECU restart),
        or a silence the counter does not show (an ECU that paused or restarted), restarts the
        model; a stream faster than real time has time stamps that say nothing, so there the
        counter decides; time decides for gaps of 16 or more samples (the counter wraps), and
        only where it agrees with the counter modulo 16.
        """
        return missing_before(
            t, counter, self._last_t, self._last_c, self.sample_time_s, self.max_gap_samples
        )

    def _skipped(self, k: int, time_s) -> Verdict:
        """Verdict of a sample that was not diagnosed (non-finite signal): filters held."""
        d, cs = self._det, self._cstep
        e0, e1, e2 = (d.e0, d.e1, d.e2) if cs is None else cs.e
        co = self._co if cs is None else cs.co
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
            class_outputs=tuple(co.tolist()),
            warming_up=True,
        )

    def step(self, sample: Sample) -> Verdict:
        """Diagnose one sample (river style: state is updated in place).

        Samples missing before it (time gap) are bridged or restart the model, a sample with a
        non-finite signal is skipped (module docstring).
        """
        if self._cstep is not None:
            return self._step_compiled(sample)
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
                guard, run = self._guard_left, self._confirm_run  # a restart for a gap keeps
                self.reset()  # too long to bridge: restart from this sample
                self._guard_left, self._confirm_run = guard, run  # the range hold and the run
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
        env = self.envelope
        cell = 0 if env is None else env.cell(us[0], float(yh[0]))
        if feed:
            e0, e1, e2, re, alarm = self._det.update(r0, r1, r2, cell)
        else:  # just after an input step inside a gap: the filters hold (module docstring)
            self._hold_left -= 1
            e0, e1, e2, re, alarm = self._det.held(cell)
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
        if self.range_hold_samples and self._held(us[0], us[1], sample):
            warming, detected = True, False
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

    def _step_compiled(self, sample: Sample) -> Verdict:
        """``step`` in one compiled call (``use_compiled``, ``diagd.diagnosis.stepkernel``)."""
        k = self._count
        self._count = k + 1
        c = getattr(sample, "counter", None)
        if type(c) is not int or not 0 <= c <= 15:
            c = _counter_of(sample)
            c = -1 if c is None else c
        cs = self._cstep
        assert cs is not None
        s = sample
        try:
            m, tc = (s.map_kpa, s.mat_degc) if self.ambient is None else self._referred(s)
            r = cs.fn(cs.fb, cs.ib, s.time_s, c, s.throttle_deg, s.fuel_gps, s.speed_rpm,
                      m, tc)  # fmt: skip
        except TypeError:  # not plain numbers: as the numpy path's arithmetic takes them
            try:
                t = float(s.time_s)
                p = [float(v - 0.0) for v in (s.throttle_deg, s.fuel_gps, s.speed_rpm)]
                m, tc = (s.map_kpa, s.mat_degc) if self.ambient is None else self._referred(s)
                p += [float(m - 0.0), float(tc - 0.0)]
            except (TypeError, ValueError):
                return self._skipped(k, getattr(s, "time_s", math.nan))
            r = cs.fn(cs.fb, cs.ib, t, c, *p)
        f = r[8]
        if self.range_hold_samples:  # the range hold, on diagnosed (all finite) samples only
            v = (s.throttle_deg, s.fuel_gps, s.speed_rpm, s.map_kpa, s.mat_degc)
            if all(math.isfinite(float(x)) for x in v):
                u0 = (float(s.throttle_deg) - self._u_lo[0]) * self._u_inv[0]
                u1 = (float(s.fuel_gps) - self._u_lo[1]) * self._u_inv[1]
                if self._held(u0, u1, s):
                    return _new_verdict(k, r[1], r[2:5], r[5], False, NO_FAULT, 0.0, r[10:], True)
        # Verdict(sample, time_s, residuals, combined, detected, fault, confidence,
        #         class_outputs, warming_up)
        return _new_verdict(
            k,
            r[1],
            r[2:5],
            r[5],
            r[6] > 0.0,
            NO_FAULT if f < 0.0 else _FAULT_NAMES[int(f)],
            r[9],
            r[10:],
            r[7] > 0.0,
        )

    # -- batch ----------------------------------------------------------------------------------
    @property
    def compiled_setting(self) -> bool | None:
        """What ``use_compiled`` was last given (None: the default)."""
        return self._compiled

    def run(self, arrays, restarts=None, resume: bool = False) -> VerdictArrays:
        """Verdicts for a whole run, as if ``step`` saw every sample of a freshly reset diagnoser.

        arrays: anything with the sample fields as arrays (``diagd.can.arrays.SampleArrays``, a dict, a
        simulation result). restarts: sample indices where the model is restarted, as the daemon
        does after a communication loss (``reset()`` before that sample). Time gaps and
        non-finite samples are handled as ``step`` does. ``resume``: go on from the online
        state instead (as ``step`` would after the samples seen so far) and leave it as ``step``
        would after the last one (a log in chunks: the same verdicts as at once); otherwise
        the diagnoser is reset afterwards.
        """
        fields, state = batchrun.run_batch(self, arrays, restarts, resume)
        if resume:
            self.set_online_state(state)
            self._count += len(fields["sample"])
        else:
            self.reset()
            self._count = 0
        return VerdictArrays(**fields)

    def online_state(self) -> batchrun.OnlineState:
        """What ``step`` carries to the next sample (``run(resume=True)`` goes on from it)."""
        if self._cstep is not None:
            s = self._cstep.get()
            return batchrun.OnlineState(
                **s, guard_left=self._guard_left, confirm_run=self._confirm_run
            )
        r = self._runner
        return batchrun.OnlineState(
            started=r.started,
            src=r.state if r.started else None,
            e=(self._det.e0, self._det.e1, self._det.e2),
            co=self._co.copy(),
            last_t=self._last_t,
            last_c=self._last_c,
            last_us=self._last_us,
            hold_left=self._hold_left,
            since_start=self._since_start,
            guard_left=self._guard_left,
            confirm_run=self._confirm_run,
        )

    def set_online_state(self, st: batchrun.OnlineState) -> None:
        """Take over an online state (from ``online_state`` or a batch)."""
        src = st.src if st.src is not None else np.zeros(len(self._runner.state))
        co = st.co_array
        if self._cstep is not None:
            self._cstep.put(
                {
                    "src": src, "started": st.started, "e": st.e, "co": co,
                    "last_t": st.last_t, "last_c": st.last_c, "last_us": st.last_us,
                    "hold_left": st.hold_left, "since_start": st.since_start,
                }
            )  # fmt: skip
        self._runner.set_state(src, st.started)
        self._det.e0, self._det.e1, self._det.e2 = st.e
        self._co = co.copy()
        self._last_t, self._last_c, self._last_us = st.last_t, st.last_c, st.last_us
        self._hold_left, self._since_start = st.hold_left, st.since_start
        self._guard_left = st.guard_left
        self._confirm_run = st.confirm_run
