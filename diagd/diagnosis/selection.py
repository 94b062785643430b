"""Model structure chosen on the user's data: regressor lags per channel, node count, ridge.

Candidates are judged by what the diagnoser lives on, the *free-running* error on held-out
healthy runs (the model started from the measurements and never corrected), as the paper
judges its models. The search is deterministic and counted in candidates (``budget``): one
candidate = two models fitted, one per fold, each run free on the other fold (about 2 s for 10
minutes of driving here). It starts from the default structure and walks coordinate by coordinate:

1. per channel, in turn, other input/output lags (one channel's lags changed at a time);
2. the node count per network;
3. the ridge (the prior's ``delta``: ridge = 1/delta);
4. speed reading the fuel command low-passed (the port-wall film's lag, which speed follows:
   ``diagd.diagnosis.inputfilters``), at a few time constants.

A change is kept when the sum over channels of tail / starting tail falls by more than
``KEEP_MARGIN``, the tail being the 99th percentile of the absolute eq. 8 filtered
free-running error (where the thresholds are set; the MAE rewards a model that is close on
average and far off at its worst), cross-validated over two folds of the healthy runs so that
every sample judges a model that did not learn it. The 99.9th percentile of a 3-minute
validation part, the rule before 2026-12-24, rested on a few excursions: the search kept lucky
candidates, and Set A's detection spread 0.81-0.96 over three k-means draws (docs/method.md).
Every candidate tried is reported with its validation MAE and tail.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from diagd.diagnosis.detect import eq8_filter
from diagd.diagnosis.model import INPUTS, EngineModel, ModelConfig, free_run_residuals

U_LAG_CHOICES: tuple[tuple[int, ...], ...] = (
    (0, 1), (1,), (0, 1, 2), (1, 2), (0,), (0, 1, 2, 3), (1, 2, 3), (0, 2),
)  # fmt: skip
# Lag sets without 1: a slow channel's increment is mostly sensor noise, which y(k-1) shares
# (see diagd.diagnosis.train.DEFAULT_MODEL).
Y_LAG_CHOICES: tuple[tuple[int, ...], ...] = ((1, 2), (1,), (1, 2, 3), (2,), (1, 2, 3, 4), (2, 3))
CENTRE_CHOICES = (12, 8, 16, 24)
DELTA_CHOICES = (1e8, 1e5, 1e3)
# Time constants (s) of the low-passed fuel speed may read: the film's lag is 0.05-1.5 s, mostly
# 0.2-0.6 (docs/engine-model.md). Measured on four engines (docs/method.md): 0.3 s lowered the
# speed channel's tail on three, 0.2 + 0.6 s on the same three.
FUEL_FILTER_CHOICES_S: tuple[tuple[float, ...], ...] = ((0.3,), (0.2, 0.6), (0.6,))
DEFAULT_BUDGET = 40
# The 99th percentile: the 99.9th of ten minutes rests on a handful of excursions, and 40
# candidates kept on such a noisy score chose the lucky ones (fresh-run tails up to twice the
# validation's); 0.9999 had chosen models whose thresholds failed on one engine (FAR 0.0036).
TAIL_QUANTILE = 0.99
# A move is kept when it lowers the score (3.0 at the start) by more than this: smaller gains
# are within the score's noise between two draws of the same structure.
KEEP_MARGIN = 0.03


@dataclass(frozen=True)
class Candidate:
    what: str  # e.g. "temperature u_lags (0, 1)"
    config: ModelConfig
    mae: tuple[float, ...]  # free-running validation MAE per channel (scaled)
    score: float  # sum of tail / starting tail
    kept: bool
    tail: tuple[float, ...] = ()  # TAIL_QUANTILE of |filtered free-running error| per channel


@dataclass(frozen=True)
class Selection:
    config: ModelConfig
    model: EngineModel
    start_mae: tuple[float, ...]
    mae: tuple[float, ...]
    candidates: tuple[Candidate, ...]
    start_tail: tuple[float, ...] = ()
    tail: tuple[float, ...] = ()


def free_run_errors(
    model: EngineModel,
    runs: Sequence[tuple[np.ndarray, np.ndarray]],
    warmup: int,
    filter_x: float = 0.9,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(MAE, tail) per channel (scaled) of the free-running error over held-out runs (u, y):
    the tail is the TAIL_QUANTILE of its absolute value after the eq. 8 filter (filter_x)."""
    return _errors([free_run_residuals(model, u, y) for u, y in runs], warmup, filter_x)


def _errors(errs: list[np.ndarray], warmup: int, filter_x: float):
    raw = np.vstack([e[warmup:] for e in errs])
    filt = np.vstack([eq8_filter(e, filter_x)[warmup:] for e in errs])
    mae = tuple(float(v) for v in np.mean(np.abs(raw), axis=0))
    tail = tuple(float(v) for v in np.quantile(np.abs(filt), TAIL_QUANTILE, axis=0))
    return mae, tail


Move = tuple[str, Any]  # ("u" | "y", (channel, lags)), ("centres", n), ("delta", d), ("fuel", taus)


def _moves(base: ModelConfig, sample_time_s: float = 0.02) -> list[Move]:
    """The coordinate moves in the order they are tried (round robin over the channels, so a
    small budget treats them alike)."""
    per_channel: list[list[Move]] = [[], [], []]
    for c in range(3):
        for u in U_LAG_CHOICES:
            if u != base.u_lags[c]:
                per_channel[c].append(("u", (c, u)))
        for y in Y_LAG_CHOICES:
            if y != base.y_lags[c]:
                per_channel[c].append(("y", (c, y)))
    moves: list[Move] = []
    for k in range(max(len(p) for p in per_channel)):
        for c in (2, 1, 0):  # temperature first: the channel that fits worst on a new engine
            if k < len(per_channel[c]):
                moves.append(per_channel[c][k])
    # structure-wide settings go first after the first round of lags, so a small budget
    # still tries them
    head, tail = moves[:6], moves[6:]
    wide: list[Move] = [("centres", n) for n in CENTRE_CHOICES if n != base.n_centres]
    wide += [("delta", d) for d in DELTA_CHOICES if d != base.delta]
    fuel: list[Move] = [
        ("fuel", tuple(t / sample_time_s for t in taus)) for taus in FUEL_FILTER_CHOICES_S
    ]
    return head + wide + fuel + tail


def _apply(cfg: ModelConfig, move: Move) -> tuple[ModelConfig, str]:
    kind, arg = move
    names = ("speed", "pressure", "temperature")
    if kind == "u":
        c, lags = arg
        u = list(cfg.u_lags)
        u[c] = lags
        return dataclasses.replace(cfg, u_lags=tuple(u)), f"{names[c]} input lags {lags}"
    if kind == "y":
        c, lags = arg
        y = list(cfg.y_lags)
        y[c] = lags
        return dataclasses.replace(cfg, y_lags=tuple(y)), f"{names[c]} output lags {lags}"
    if kind == "fuel":
        return with_fuel_filters(cfg, arg), "speed reads the fuel low-passed, tau " + ", ".join(
            f"{t:g}" for t in arg
        ) + " samples"
    if kind == "centres":
        return dataclasses.replace(cfg, n_centres=int(arg)), f"{arg} nodes"
    return dataclasses.replace(cfg, delta=float(arg)), f"ridge {1.0 / float(arg):g}"


def with_fuel_filters(cfg: ModelConfig, taus: Sequence[float]) -> ModelConfig:
    """``cfg`` with the fuel command low-passed at each time constant (samples) as inputs that
    speed reads (replacing any filters before), the other channels reading what they read."""
    n_base = len(INPUTS)
    every = tuple(range(n_base))
    reads = [tuple(j for j in r if j < n_base) for r in (cfg.u_inputs or (every,) * 3)]
    reads[0] = reads[0] + tuple(range(n_base, n_base + len(taus)))
    fuel = INPUTS.index("fuel")
    filters = tuple((fuel, float(t)) for t in taus)
    return dataclasses.replace(cfg, u_filters=filters, u_inputs=tuple(reads))


def cross_validated_errors(
    cfg: ModelConfig,
    folds: tuple[Sequence[tuple[np.ndarray, np.ndarray]], Sequence[tuple[np.ndarray, np.ndarray]]],
    warmup: int,
    filter_x: float = 0.9,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(MAE, tail) per channel as :func:`free_run_errors`, over both folds' runs, each judged by
    a model of structure ``cfg`` fitted on the other fold."""
    errs = []
    for fit_on, judge in ((folds[0], folds[1]), (folds[1], folds[0])):
        m = EngineModel(cfg).fit([u for u, _ in fit_on], [y for _, y in fit_on])
        errs += [free_run_residuals(m, u, y) for u, y in judge]
    return _errors(errs, warmup, filter_x)


def select_structure(
    train: Sequence[tuple[np.ndarray, np.ndarray]],
    validation: Sequence[tuple[np.ndarray, np.ndarray]],
    base: ModelConfig,
    *,
    budget: int = DEFAULT_BUDGET,
    warmup: int = 150,
    filter_x: float = 0.9,
    sample_time_s: float = 0.02,
) -> Selection:
    """Search from ``base`` within ``budget`` candidates; ``train``/``validation``: runs as
    (u (N, 2), y (N, 3)) in physical units; ``filter_x``: the eq. 8 filter the tails are
    judged after (the detector's). Deterministic for the same data and budget.

    Each candidate is judged by two-fold cross-validation: the runs of ``train`` and
    ``validation`` together, dealt alternately into two folds, each fold judged free-running
    by the candidate fitted on the other, so every sample is held-out once. The returned
    ``model`` is the chosen structure fitted on ``train``."""
    runs = list(train) + list(validation)
    folds = (runs[0::2], runs[1::2])

    best_cfg = base
    start, start_tail = cross_validated_errors(base, folds, warmup, filter_x)
    norm = np.maximum(np.asarray(start_tail), 1e-12)
    best_score = float(np.sum(np.asarray(start_tail) / norm))
    best_mae, best_tail = start, start_tail
    tried: list[Candidate] = []
    for move in _moves(base, sample_time_s)[: max(int(budget), 0)]:
        cfg, what = _apply(best_cfg, move)
        try:
            mae, tail = cross_validated_errors(cfg, folds, warmup, filter_x)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            continue  # a structure this data cannot fit: not a candidate
        score = float(np.sum(np.asarray(tail) / norm))
        kept = bool(np.isfinite(score) and score < best_score - KEEP_MARGIN)
        tried.append(Candidate(what, cfg, mae, score, kept, tail))
        if kept:
            best_cfg, best_score = cfg, score
            best_mae, best_tail = mae, tail
    model = EngineModel(best_cfg).fit([u for u, _ in train], [y for _, y in train])
    return Selection(best_cfg, model, start, best_mae, tuple(tried), start_tail, best_tail)
