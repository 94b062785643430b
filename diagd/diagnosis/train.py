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
  own-output lags; thresholds from fault-free validation residuals; a classifier on residuals
  normalised by the thresholds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import PAPER_DETECTOR, eq8_filter, thresholds_from_validation
from diagd.diagnosis.model import EngineModel, ModelConfig
from diagd.diagnosis.pipeline import Diagnoser, io_arrays
from diagd.schema import NO_FAULT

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

DEFAULT_MODEL = ModelConfig(
    form="incremental",
    shared=False,
    n_centres=12,
    u_lags=((1,), (0, 1), (0, 1, 2)),
    y_lags=((1, 2), (1, 2), (1, 2, 3)),
    linear=True,
    bias=True,
    solver="batch",
    mu=1.0,
    delta=1e8,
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


@dataclass
class TrainReport:
    preset: str
    train_samples: int
    validation_samples: int
    fault_samples: int
    seconds: float
    validation_mae: tuple[float, ...] = ()  # free-running model, per channel (CHANNELS order)
    notes: list[str] = field(default_factory=list)


def _split_runs(runs, frac: float):
    """Each run's first ``frac`` for training, the rest for validation (paper: 4000 / 2000)."""
    tr, va = [], []
    for t, u, y in runs:
        n = int(round(len(t) * frac))
        tr.append((t[:n], u[:n], y[:n]))
        va.append((t[n:], u[n:], y[n:]))
    return tr, va


def free_run_residuals(model: EngineModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unfiltered scaled residuals (N, 3) of the free-running model started at sample 0."""
    return model.scaling_.y(y) - model.simulate(u, y[0])


def train_diagnoser(
    healthy,
    faults=(),
    preset: str = "default",
    validation=(),
    settings: DefaultSettings | None = None,
    model_config: ModelConfig | None = None,
    meta: dict | None = None,
) -> tuple[Diagnoser, TrainReport]:
    """Train a Diagnoser.

    healthy: fault-free runs (sample arrays: dicts, ``SampleArrays`` or ``SimResult``s) for the
    model. faults: (arrays, labels) pairs, labels per sample ("none" or a FAULTS member), for
    the classifier. validation: fault-free runs for thresholds and validation; when empty, each
    healthy run's last third (paper: its last 2000 of 6000) is held out for it.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(PRESETS)}")
    t0 = time.perf_counter()
    s = settings or DefaultSettings()
    h = [io_arrays(a) for a in healthy]
    if not h:
        raise ValueError("need at least one healthy run")
    v = [io_arrays(a) for a in validation]
    notes = []
    if not v:
        h, v = _split_runs(h, 4000 / 6000)
        notes.append("validation: last third of each healthy run")
    cfg = model_config or (PAPER_MODEL if preset == "paper" else DEFAULT_MODEL)
    model = EngineModel(cfg).fit([r[1] for r in h], [r[2] for r in h])

    warm = s.warmup_samples
    val_res = [free_run_residuals(model, u, y) for _, u, y in v]
    mae = tuple(float(x) for x in np.mean(np.abs(np.vstack([r[warm:] for r in val_res])), axis=0))
    if preset == "paper":
        det = replace(PAPER_DETECTOR)
        class_x = PAPER_DETECTOR.filter_x
    else:
        e = np.vstack([eq8_filter(r, s.filter_x)[warm:] for r in val_res])
        det = thresholds_from_validation(e, s.filter_x, s.quantile, s.margin)
        class_x = s.class_filter_x

    clf = None
    n_fault = 0
    if faults:
        E, L = [], []
        for arrays, labels in faults:
            _, u, y = io_arrays(arrays)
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
    diag = Diagnoser(
        model,
        det,
        clf,
        class_filter_x=class_x,
        warmup_samples=warm,
        preset=preset,
        meta=info,
    )
    rep = TrainReport(
        preset=preset,
        train_samples=sum(len(r[0]) for r in h),
        validation_samples=sum(len(r[0]) for r in v),
        fault_samples=n_fault,
        seconds=time.perf_counter() - t0,
        validation_mae=mae,
        notes=notes,
    )
    return diag, rep
