"""Threshold designs against long unseen healthy driving and the faults, per engine:
`python bench/threshold_designs.py [--hours H] [--extra-hours X] [--model-seed S] [ENGINE ...]`

Per engine (default: Set A and the shipped family), the model ``diagd train`` trains
(``bench/generalisation.py``'s ``train_on_engine``: 10 minutes of healthy driving, thresholds for
0.1 false-alarm episodes per hour), then, with the same model and its residuals, other ways of
setting the thresholds, each scored on ``--hours`` of unseen healthy driving (20-minute runs,
seeds 3000 on: false-alarm episodes per hour) and on the 24 fault scenarios of
``bench/generalisation.py`` (per-sample detection for m >= 0.10, and of the injector and the air
leak alone). The designs:

- *as trained*: the model's own thresholds. The script checks that its detector reproduces
  ``Diagnoser.run``'s verdicts sample for sample on every run, so that the other rows are what
  diagd would do with those thresholds;
- every threshold times 1.2 and 1.4 (what a lower asked rate would give);
- each side at the top of its 90 % interval (the bootstrap of the tail fit);
- the operating cells 5 x 5 (``diagd train`` before 2026-12-25) or 8 x 8 (since), or their prior at
  300 effective samples (``diagd.diagnosis.envelope``);
- a detection confirmed after 8 or 16 alarms in a row (the calibration fitted to it);
- thresholds (cells and tail) from the ten minutes and ``--extra-hours`` more of healthy
  driving (seeds 4000 on) that the model did not learn from.

docs/method.md, "Thresholds alone do not reach the asked rate", has a run and what it shows.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from generalisation import (  # noqa: E402
    TRAIN_SEEDS,
    detection_episodes,
    per_engine,
    scenarios,
    train_on_engine,
)

from diagd.diagnosis.detect import confirmed, side_thresholds  # noqa: E402

BIG = 0.1 - 1e-9  # m >= 0.10


class Runs:
    """A set of runs as the detector sees them: per run the side excursions (N, 7), the
    envelope's descriptor (N, 2), the held (warm-up) mask, diagd's own verdicts and the truth."""

    def __init__(self, diag, results):
        from diagd.diagnosis.batchrun import io_arrays
        from diagd.diagnosis.envelope import side_excursions
        from diagd.schema import NO_FAULT

        self.rows = []
        for r in results:
            v = diag.run(r)
            us = diag.model.scaling_.u(io_arrays(r)[1])
            fault = np.asarray(r.fault, dtype=object)
            warm = np.asarray(v.warming_up, dtype=bool)
            self.rows.append({
                "x": side_excursions(v.residuals),
                "d": np.column_stack([us[:, 0], v.predicted[:, 0]]),
                "warm": warm,
                "detected": np.asarray(v.detected, dtype=bool),
                "fault": fault,
                # scored as bench/generalisation.py scores: held samples left out
                "big": (fault != NO_FAULT) & (np.asarray(r.magnitude) >= BIG) & ~warm,
            })  # fmt: skip
        self.hours = sum(len(row["x"]) for row in self.rows) * diag.sample_time_s / 3600.0


def detect(row, th: np.ndarray, env, k: int) -> np.ndarray:
    """The detector of ``diagd.diagnosis.batchrun`` on one run of :class:`Runs` (its alarms on
    the side excursions, then its confirmation)."""
    scale = 1.0 if env is None else env.scale(row["d"][:, 0], row["d"][:, 1])
    alarm = (row["x"] > th * scale).any(axis=1) & ~row["warm"]
    return confirmed(alarm, k)[0] & ~row["warm"]


def score(design, unseen: Runs, faults: Runs) -> str:
    th, env, k = design
    episodes = sum(detection_episodes(detect(r, th, env, k)) for r in unseen.rows)
    n, hit = {}, {}
    for r in faults.rows:
        d = detect(r, th, env, k)
        for f in ("all", "injector", "air_leak"):
            sel = r["big"] if f == "all" else r["big"] & (r["fault"] == f)
            n[f] = n.get(f, 0) + int(sel.sum())
            hit[f] = hit.get(f, 0) + int((sel & d).sum())
    tdr = {f: hit[f] / max(n[f], 1) for f in n}
    return (f"{episodes / unseen.hours:5.2f}/h ({episodes:3d}) | {tdr['all']:.3f} | "
            f"{tdr['injector']:.3f} | {tdr['air_leak']:.3f}")  # fmt: skip


def recalibrated(diag, healthy, *, bins=None, prior=None, confirm=None):
    """Cells and thresholds fitted as ``diagd train`` fits them
    (``diagd.diagnosis.train.calibrate_model``), on the ``healthy`` (t, u, y) runs, with one
    setting changed."""
    from diagd.diagnosis.train import DefaultSettings, calibrate_model

    det = diag.detector
    s = dataclasses.replace(
        DefaultSettings(),
        filter_x=det.filter_x,
        warmup_samples=diag.warmup_samples,
        hold_above_s=diag.envelope.hold_above_s,
        confirm_samples=confirm or det.confirm_samples,
    )
    kw = {k: v for k, v in (("bins", bins), ("prior", prior)) if v is not None}
    env, cal = calibrate_model(diag.model, healthy, s, diag.sample_time_s, 0.1, **kw)
    return side_thresholds(cal.detector), env, s.confirm_samples


def engine_rows(name: str, hours: float, extra_hours: float, model_seed: int = 0) -> list[str]:
    from diagd.diagnosis.batchrun import io_arrays
    from virtual_ecu.engine import load_engine
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    e = load_engine(name)
    diag, rep = train_on_engine(e, model_seed=model_seed)
    if diag.envelope is None or rep.calibration is None:
        return [f"{name}: the model has no calibrated thresholds per operating cell; skipped"]
    h = load_scenario("healthy")

    def sim(sc):
        return simulate(sc, e.params, sensors=e.sensors)

    def long_runs(seed0: int, h_: float):
        return [sim(dataclasses.replace(h, seed=seed0 + i, samples=60000))
                for i in range(max(1, round(h_ * 3)))]  # fmt: skip

    train = [io_arrays(sim(dataclasses.replace(h, seed=s))) for s in TRAIN_SEEDS[:5]]
    unseen = Runs(diag, long_runs(3000, hours))
    faults = Runs(diag, [sim(sc) for sc in scenarios()])
    th0, env0, k0 = side_thresholds(diag.detector), diag.envelope, diag.detector.confirm_samples
    same = all((detect(r, th0, env0, k0) == r["detected"]).all()
               for r in unseen.rows + faults.rows)  # fmt: skip
    high = np.array([f.high for f in rep.calibration.fits])
    designs = {
        "as trained": (th0, env0, k0),
        "thresholds x 1.2": (th0 * 1.2, env0, k0),
        "thresholds x 1.4": (th0 * 1.4, env0, k0),
        "each at its interval's top": (high, env0, k0),
        "cells 5 x 5 (diagd train before 2026-12-25)": recalibrated(diag, train, bins=5),
        "cells 8 x 8 (diagd train)": recalibrated(diag, train, bins=8),
        "cells' prior 300": recalibrated(diag, train, prior=300.0),
        "confirmed after 8": recalibrated(diag, train, confirm=8),
        "confirmed after 16": recalibrated(diag, train, confirm=16),
    }
    if extra_hours > 0:
        more = [io_arrays(r) for r in long_runs(4000, extra_hours)]
        designs[f"+{extra_hours:g} h healthy for the thresholds"] = recalibrated(diag, train + more)
    rows = [
        f"{name} (k-means seed {model_seed}): {unseen.hours:.1f} h unseen healthy, 24 fault scenarios; the detector here "
        f"{'reproduces' if same else 'DOES NOT reproduce'} diagd's verdicts as trained",
        "| design | false alarms (episodes) | detection m >= 0.10 | injector | air leak |",
        "|---|---|---|---|---|",
    ]
    rows += [f"| {what} | {score(d, unseen, faults)} |" for what, d in designs.items()]
    return rows


def main(argv=None) -> int:
    opts = [
        ("--hours", {"type": float, "default": 10.0, "help": "unseen healthy driving, h"}),
        ("--extra-hours", {"type": float, "default": 3.0,
                           "help": "more healthy driving for one design's thresholds, h "
                                   "(0: leave that design out)"}),
        ("--model-seed", {"type": int, "default": 0,
                          "help": "k-means seed of the networks (diagd train uses 0)"}),
    ]  # fmt: skip

    def rows(name, a):
        return engine_rows(name, a.hours, a.extra_hours, a.model_seed)

    return per_engine(argv, __doc__, rows, opts)


if __name__ == "__main__":
    sys.exit(main())
