"""Training orchestration on arrays (no I/O): engine model, thresholds, classifier -> Diagnoser.

Presets:

* ``paper``: the paper's form and settings exactly: one network, 12 Gaussian nodes, inputs
  (u(k-1), y(k-1)), absolute outputs, RLS with mu = 0.98, P(0) = 1e8 I, w(0) = 1e-6, trained
  on the first 4000 samples of the healthy run (the rest is its validation); the paper's
  thresholds; classifier 50 nodes, RLS mu = 1.0, P(0) = 1e5 I on the fault run's filtered
  residuals with the Figure 10 targets; isolation threshold 0.5. The eq. 8 constant X is not
  given in the paper: we use 0.9.
* ``default``: chosen on validation data (see docs/method.md): per-channel networks predicting
  the increment with a linear part, current input for pressure and temperature, two or three
  own-output lags (speed: lag 2 only, see ``DEFAULT_MODEL``); thresholds from fault-free
  validation residuals; a classifier on residuals normalised by the thresholds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from diagd.diagnosis.ambient import AmbientCompensation, zero_flow_pressure
from diagd.diagnosis.calibrate import CalibrationError, calibrate_thresholds
from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import PAPER_DETECTOR, eq8_filter, thresholds_from_validation
from diagd.diagnosis.envelope import fit_envelope, side_excursions
from diagd.diagnosis.model import EngineModel, ModelConfig, free_run_residuals
from diagd.diagnosis.pipeline import Diagnoser, io_arrays
from diagd.diagnosis.selection import select_structure
from diagd.schema import NO_FAULT, SAMPLE_TIME_S

PRESETS = ("paper", "default")

PAPER_MODEL = ModelConfig(
    form="absolute",
    shared=True,
    n_centres=12,
    u_lags=((1,), (1,), (1,)),
    y_lags=((1,), (1,), (1,)),
    linear=False,
    bias=False,
    solver="rls",
    mu=0.98,
    delta=1e8,
    w0=1e-6,
)

# Speed sees its outputs from two samples back, not one: its increment y(k) - y(k-1) is mostly
# the sensor noise e(k) - e(k-1), which a regressor y(k-1) shares (e(k-1)), so a fit on it learns
# the noise and the free-running model drifts (errors in variables). Measured on the validation
# seeds (400-423, 500; bench/generalisation.py --validation): per-sample detection 0.956 -> 0.972,
# the injector fault at m = 0.10 0.76 -> 0.87, false alarms 0.00042 -> 0.00037 (docs/method.md).
DEFAULT_MODEL = ModelConfig(
    form="incremental",
    shared=False,
    n_centres=12,
    u_lags=((1, 2), (0, 1), (0, 1, 2)),
    y_lags=((2,), (1, 2), (1, 2, 3)),
    linear=True,
    bias=True,
    solver="batch",
    mu=1.0,
    delta=1e8,
)

# The default with the speed channel reading only the fuel and its own past: the structure that
# holds at another altitude once the manifold pressure is referred to the training ambient
# (diagd.diagnosis.ambient). The throttle's air flow falls with the ambient, so a speed model
# that reads the throttle (or the pressure, referred) expects sea-level torque at altitude.
# It costs accuracy at the training altitude, so it is used only when the ambient is known.
AMBIENT_MODEL = replace(
    DEFAULT_MODEL,
    u_inputs=((1,), (0, 1), (0, 1)),
    y_channels=((0,), (0, 1, 2), (0, 1, 2)),
)


@dataclass(frozen=True)
class DefaultSettings:
    """Detector/classifier settings of the default preset (chosen on validation data)."""

    filter_x: float = 0.9
    class_filter_x: float = 0.9
    quantile: float = 0.9999
    margin: float = 1.75
    warmup_samples: int = 150  # 3 s: the speed transient of a cold start settles (see method.md)
    classifier_centres: int = 50
    classifier_delta: float = 1e5
    classifier_inputs: str = "direction"
    classifier_min_norm: float = 1.0
    classifier_min_width: float = 0.3
    # with a false-alarm calibration: thresholds per operating cell (diagd.diagnosis.envelope)
    threshold_envelope: bool = True
    # ... and the verdicts held this long after an input above its trained range, s (the
    # model extrapolates there; ThresholdEnvelope.hold_above_s)
    hold_above_s: float = 2.0
    # ... and a detection confirmed after this many alarms in a row, the thresholds
    # calibrated for it (DetectorConfig.confirm_samples)
    confirm_samples: int = 3


@dataclass
class TrainReport:
    preset: str
    train_samples: int
    validation_samples: int
    fault_samples: int
    seconds: float
    validation_mae: tuple[float, ...] = ()  # free-running model, per channel (CHANNELS order)
    notes: list[str] = field(default_factory=list)
    selection: Any = None  # diagd.diagnosis.selection.Selection, when a search ran
    calibration: Any = None  # diagd.diagnosis.calibrate.Calibration, when calibrated
    warnings: list[str] = field(default_factory=list)


def _split_runs(runs, frac: float):
    """Each run's first ``frac`` for training, the rest for validation (paper: 4000 / 2000)."""
    tr, va = [], []
    for t, u, y in runs:
        n = int(round(len(t) * frac))
        tr.append((t[:n], u[:n], y[:n]))
        va.append((t[n:], u[n:], y[n:]))
    return tr, va


def stretched_lags(cfg: ModelConfig, k: float) -> ModelConfig:
    """``cfg`` with each regressor's lags reaching as far back in time at sample times k x 20 ms:
    a lag range a..L (a = 0, 1 or 2) becomes a..max(a, 1, round(L / k)); the first lag stays
    (0: the current input, 2: no output one sample back). The structure search starts there;
    measured on two vehicles (2026-12-23, docs/vehicles.md): at 10 ms, 8 candidates gave
    detection 0.93 from the stretched start against 0.78 from the 20 ms one; at 100 ms, 40 gave
    0.975 against 0.91."""

    def one(lags: tuple[int, ...]) -> tuple[int, ...]:
        top = max(lags)
        if top == 0:
            return lags
        return tuple(range(min(lags), max(min(lags), 1, round(top / k)) + 1))

    return replace(
        cfg,
        u_lags=tuple(one(v) for v in cfg.u_lags),
        y_lags=tuple(one(v) for v in cfg.y_lags),
    )


def train_diagnoser(
    healthy,
    faults=(),
    preset: str = "default",
    validation=(),
    settings: DefaultSettings | None = None,
    model_config: ModelConfig | None = None,
    meta: dict | None = None,
    *,
    budget: int = 0,
    false_alarms_per_hour: float | None = None,
    force: bool = False,
    sample_time_s: float = SAMPLE_TIME_S,
    ambient_kpa: float | None = None,
    ambient_degc: float | None = None,
) -> tuple[Diagnoser, TrainReport]:
    """Train a Diagnoser.

    healthy: fault-free runs (sample arrays: dicts, ``SampleArrays`` or ``SimResult``s) for the
    model. faults: (arrays, labels) pairs, labels per sample ("none" or a FAULTS member), for
    the classifier. validation: fault-free runs for thresholds and validation; when empty, each
    healthy run's last third (paper: its last 2000 of 6000) is held out for it.
    budget: candidates for the structure search (``diagd.diagnosis.selection``; 0: the preset's
    structure as it is). false_alarms_per_hour: thresholds calibrated for this episode rate
    (``diagd.diagnosis.calibrate``; None: the preset's quantile x margin rule).

    sample_time_s: the runs' sample period, s. The default preset's settings are in 20 ms
    samples (``DefaultSettings``); at another period the filters keep their time constants
    (x ** (sample_time_s / 0.02)) and the warm-up its 3 s, and the default structure's lags
    reach as far back in time (:func:`stretched_lags`). The paper preset stays per sample.

    ambient_kpa: the healthy driving's ambient pressure, kPa, when known (a run's own
    ``ambient_kpa`` array, where plausible, comes first): the model is then trained to hold at
    other altitudes (``AMBIENT_MODEL`` as the structure unless ``model_config`` is given, the
    manifold pressure referred to this ambient, ``diagd.diagnosis.ambient``); None: the model
    holds at the training altitude only. Not for the paper preset.
    ambient_degc: the healthy driving's ambient temperature, degC, when known (a run's own
    ``ambient_degc`` array comes first): as ``ambient_kpa``, for other ambient temperatures
    (the manifold temperature referred to it too); either or both.

    :raises CalibrationError: too little healthy data for the calibration, unless ``force``.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(PRESETS)}")
    t0 = time.perf_counter()
    s = settings or DefaultSettings()
    if not healthy:
        raise ValueError("need at least one healthy run")
    notes = []
    ambient = None
    if ambient_kpa is not None or ambient_degc is not None:
        if preset == "paper":
            raise ValueError("the paper preset has no ambient compensation")
        ambient = ambient_compensation(healthy, ambient_kpa, ambient_degc)
        referred = "pressure" if ambient_degc is None else "pressure and temperature"
        notes.append(
            f"ambient: manifold {referred} referred to {ambient.describe()} "
            f"(zero-flow pressure {ambient.map_zero_kpa:.1f} kPa); speed reads the fuel only"
        )
    io = partial(io_arrays, ambient=ambient, ambient_kpa=ambient_kpa, ambient_degc=ambient_degc)
    h = [io(a) for a in healthy]
    v = [io(a) for a in validation]
    if not v:
        h, v = _split_runs(h, 4000 / 6000)
        notes.append("validation: last third of each healthy run (the MAE above)")
    base = AMBIENT_MODEL if ambient is not None else DEFAULT_MODEL
    cfg = model_config or (PAPER_MODEL if preset == "paper" else base)
    if preset != "paper" and sample_time_s != SAMPLE_TIME_S:
        k = sample_time_s / SAMPLE_TIME_S  # the settings' time constants, kept in seconds
        if model_config is None:
            cfg = stretched_lags(cfg, k)
        s = replace(
            s,
            filter_x=s.filter_x**k,
            class_filter_x=s.class_filter_x**k,
            warmup_samples=max(1, round(s.warmup_samples / k)),
            confirm_samples=max(1, round(s.confirm_samples / k)),
        )
    warm = s.warmup_samples
    selection = None
    if budget > 0 and preset != "paper":
        selection = select_structure(
            [(u, y) for _, u, y in h], [(u, y) for _, u, y in v], cfg, budget=budget,
            warmup=warm, filter_x=s.filter_x, sample_time_s=sample_time_s,
        )  # fmt: skip
        model = selection.model
        notes.append(
            f"structure chosen from {len(selection.candidates)} candidates: "
            + describe_config(selection.config)
        )
    else:
        model = EngineModel(cfg).fit([r[1] for r in h], [r[2] for r in h])

    val_res = [free_run_residuals(model, u, y) for _, u, y in v]
    mae = tuple(float(x) for x in np.mean(np.abs(np.vstack([r[warm:] for r in val_res])), axis=0))
    calibration = None
    envelope = None
    warnings: list[str] = []
    if preset == "paper":
        det = replace(PAPER_DETECTOR)
        class_x = PAPER_DETECTOR.filter_x
    else:
        filt = [eq8_filter(r, s.filter_x)[warm:] for r in val_res]
        e = np.vstack(filt)
        det = thresholds_from_validation(e, s.filter_x, s.quantile, s.margin)
        class_x = s.class_filter_x
        if false_alarms_per_hour is not None:
            # The diagnoser's model learns from all the healthy driving, and the thresholds come
            # from that same model's free-running residuals over all of it (and the validation
            # runs, when given apart). Fold models were other k-means draws on half the data:
            # their tails, not the running model's, set the thresholds, and Set A's detection
            # spread 0.81-0.96 over three draws (docs/method.md).
            # A network has ~25 weights on ~30,000 samples, so its own residuals are not
            # optimistic: see :func:`own_residuals`.
            cfg_final = selection.config if selection is not None else cfg
            full = [io(a) for a in healthy]
            model = EngineModel(cfg_final).fit([r[1] for r in full], [r[2] for r in full])
            judged = full + ([io(a) for a in validation] if validation else [])
            try:
                envelope, calibration = calibrate_model(
                    model, judged, s, sample_time_s, false_alarms_per_hour
                )
                det = calibration.detector
                if envelope is not None:
                    notes.append(envelope.describe())
            except CalibrationError as exc:
                if not force:
                    raise
                warnings.append(f"{exc}; trained anyway (--force) with quantile thresholds")

    clf = None
    n_fault = 0
    if faults:
        E, L = [], []
        for arrays, labels in faults:
            _, u, y = io(arrays)
            e = eq8_filter(free_run_residuals(model, u, y), det.filter_x)
            E.append(e[warm:])
            L.append(np.asarray(labels, dtype=object)[warm:])
            n_fault += int((np.asarray(labels, dtype=object) != NO_FAULT).sum())
        if preset == "paper":
            clf = FaultClassifier(n_centres=50, mu=1.0, delta=1e5, solver="rls")
        else:
            scale = tuple(max(a, b) for a, b in zip(det.hi, det.lo, strict=True))
            clf = FaultClassifier(
                n_centres=s.classifier_centres,
                mu=1.0,
                delta=s.classifier_delta,
                solver="batch",
                input_scale=scale,
                inputs=s.classifier_inputs,
                min_norm=s.classifier_min_norm,
                min_width=s.classifier_min_width,
            )
        clf.fit(np.vstack(E), np.concatenate(L))
    else:
        notes.append("no fault run: detection only, faults are not isolated")

    info = dict(meta or {})
    info.setdefault("validation_mae", list(mae))
    if selection is not None:
        info["selection"] = {
            "start_mae": list(selection.start_mae),
            "mae": list(selection.mae),
            "start_tail": list(selection.start_tail),
            "tail": list(selection.tail),
            "candidates": [
                {"what": c.what, "mae": list(c.mae), "tail": list(c.tail), "kept": c.kept}
                for c in selection.candidates
            ],
        }
    if calibration is not None:
        info["calibration"] = calibration.to_dict()
    if warnings:
        info["warnings"] = warnings
    diag = Diagnoser(
        model,
        det,
        clf,
        class_filter_x=class_x,
        warmup_samples=warm,
        preset=preset,
        meta=info,
        ambient=ambient,
        envelope=envelope,
    )
    rep = TrainReport(
        preset=preset,
        train_samples=sum(len(r[0]) for r in h),
        validation_samples=sum(len(r[0]) for r in v),
        fault_samples=n_fault,
        seconds=time.perf_counter() - t0,
        validation_mae=mae,
        notes=notes,
        selection=selection,
        calibration=calibration,
        warnings=warnings,
    )
    return diag, rep


def ambient_compensation(
    healthy, ambient_kpa: float | None, ambient_degc: float | None = None
) -> AmbientCompensation:
    """The compensation for healthy runs driven at ``ambient_kpa`` (kPa) and ``ambient_degc``
    (degC; either may be None: not known): the zero-flow pressure from all of them (absolute
    pressures, so their own ambient does not matter).

    Raises AmbientError when it cannot be estimated (docs/method.md, "Ambient pressure")."""
    ref = None if ambient_kpa is None else float(ambient_kpa)
    ref_t = None if ambient_degc is None else float(ambient_degc)
    AmbientCompensation(ref, 0.0, ref_degc=ref_t)  # checks the ranges
    t, u, y = (np.concatenate(c) for c in zip(*(io_arrays(a) for a in healthy), strict=True))
    p0 = zero_flow_pressure(y[:, 1], y[:, 2], y[:, 0], u[:, 1])
    return AmbientCompensation(ref, p0, ref_degc=ref_t)


def calibrate_model(
    model: EngineModel,
    runs,
    s: DefaultSettings,
    sample_time_s: float,
    false_alarms_per_hour: float,
    **envelope_kw,
):
    """The thresholds ``diagd train`` gives ``model`` from the healthy (t, u, y) ``runs``: its own
    filtered free-running residuals, the operating cells' factors (when
    ``s.threshold_envelope``; ``envelope_kw`` go to :func:`fit_envelope`, e.g. ``bins``) and the
    tail fit for ``false_alarms_per_hour``. Returns (ThresholdEnvelope or None, Calibration).

    :raises CalibrationError: too little healthy driving for the tail fit."""
    filt, desc = own_residuals_with_descriptors(model, runs, s.filter_x, s.warmup_samples)
    envelope, scales = None, None
    if s.threshold_envelope:
        envelope = fit_envelope(
            desc, [side_excursions(f) for f in filt], hold_above_s=s.hold_above_s, **envelope_kw
        )
        scales = [envelope.scale(d[:, 0], d[:, 1]) for d in desc]
    calibration = calibrate_thresholds(
        filt, s.filter_x, sample_time_s, false_alarms_per_hour, scales=scales,
        confirm_samples=s.confirm_samples,
    )  # fmt: skip
    return envelope, calibration


def own_residuals(model: EngineModel, runs, filter_x: float, warm: int) -> list[np.ndarray]:
    """Filtered free-running residuals (warm-up removed) of ``model`` over the (t, u, y) runs.

    For the calibration these are the runs the model learnt from: its free-running error is
    not what the fit minimised (that is the one-step error), and a network's ~25 weights on
    ~30,000 samples leave it no room to learn the noise: tests/diagnosis/test_own_residuals.py
    (in-sample against unseen 99th percentile 1.02 / 1.07 / 0.93 on Set A), and per-sample
    false alarms <= 0.0008 on 20 unseen minutes for five engines x three k-means draws
    (``bench/generalisation.py --engine all --model-seed 0``, 1, 2)."""
    return own_residuals_with_descriptors(model, runs, filter_x, warm)[0]


def own_residuals_with_descriptors(model: EngineModel, runs, filter_x: float, warm: int):
    """:func:`own_residuals` and, per run, the envelope's descriptor (N, 2): the scaled
    throttle and the model's own predicted speed (``diagd.diagnosis.envelope``)."""
    sc = model.scaling_
    filt, desc = [], []
    for _, u, y in runs:
        pred = model.simulate(u, y[0])
        filt.append(eq8_filter(sc.y(y) - pred, filter_x)[warm:])
        desc.append(np.column_stack([sc.u(u)[:, 0], pred[:, 0]])[warm:])
    return filt, desc


def describe_config(cfg: ModelConfig) -> str:
    """One line: the lags per channel, nodes and ridge of a model structure."""
    names = ("speed", "pressure", "temperature")
    lags = "; ".join(
        f"{n} u{list(u)} y{list(y)}" for n, u, y in zip(names, cfg.u_lags, cfg.y_lags, strict=True)
    )
    fuel = "".join(
        f"; speed reads the fuel low-passed, tau {t:g} samples" for _, t in cfg.u_filters
    )
    return f"{lags}; {cfg.n_centres} nodes; ridge {1.0 / cfg.delta:g}{fuel}"


def coverage_gaps(
    healthy, others, bins: int = 8, min_share: float = 0.005, masks=None
) -> list[str]:
    """Operating ranges (throttle, deg; speed, rpm) that ``others`` (e.g. the fault runs) visit
    and the healthy runs do not (under ``min_share`` of their samples in that bin). ``masks``
    (one boolean array per run of ``others``) keeps only those samples: a fault run's
    fault-free ones, since a speed sensor reading 10 % high visits no speed of the engine."""

    def values(runs, col: tuple[str, int], keep=None) -> np.ndarray:
        out = []
        for i, a in enumerate(runs):
            _, u, y = io_arrays(a)
            v = (u if col[0] == "u" else y)[:, col[1]]
            out.append(v if keep is None else v[np.asarray(keep[i], dtype=bool)])
        return np.concatenate(out) if out else np.zeros(0)

    gaps = []
    for name, unit, col in (("throttle", "deg", ("u", 0)), ("speed", "rpm", ("y", 0))):
        hv, ov = values(healthy, col), values(others, col, masks)
        if len(hv) == 0 or len(ov) == 0:
            continue
        lo, hi = float(min(hv.min(), ov.min())), float(max(hv.max(), ov.max()))
        if not hi > lo:
            continue
        edges = np.linspace(lo, hi, bins + 1)
        hc = np.histogram(hv, edges)[0] / len(hv)
        oc = np.histogram(ov, edges)[0] / len(ov)
        for k in np.flatnonzero((hc < min_share) & (oc >= min_share)):
            gaps.append(f"{name} {edges[k]:.0f}-{edges[k + 1]:.0f} {unit}")
    return gaps
