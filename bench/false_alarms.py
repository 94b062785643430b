"""The calibration's false-alarm claim against long unseen healthy driving, per side:
`python bench/false_alarms.py [--hours H] [ENGINE ...]`

Per engine (default: Set A and the shipped family): a model trained as ``diagd train`` trains
(``bench/generalisation.py``'s ``train_on_engine``: 10 minutes of healthy driving, thresholds
for 0.1 false-alarm episodes per hour from the model's own residuals), then ``--hours`` of
unseen healthy driving (20-minute runs, seeds 3000 on). Printed per side of each channel and the
combined residual (divided by the threshold envelope's factors where the model has one): the
threshold, the fitted GPD shape, the episode rate the fit expects at the threshold and the rate
seen, the 99.9th percentile of the filtered excursions in the training
driving and in the unseen, and the largest unseen excursion. A false alarm is one episode
(``diagd.diagnosis.calibrate.episode_peaks``). docs/method.md, "False-alarm calibration".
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
    train_on_engine,
)


def _sides(diag, runs) -> list[list[np.ndarray]]:
    """Per side, the filtered free-running excursions of each run (3 s warm-up removed),
    divided by the model's threshold envelope where it has one (what its thresholds are for)."""
    from diagd.diagnosis.batchrun import io_arrays
    from diagd.diagnosis.calibrate import SIDES
    from diagd.diagnosis.envelope import side_excursions
    from diagd.diagnosis.train import own_residuals_with_descriptors

    out: list[list[np.ndarray]] = [[] for _ in SIDES]
    runs = [io_arrays(r) for r in runs]
    filt, desc = own_residuals_with_descriptors(
        diag.model, runs, diag.detector.filter_x, diag.warmup_samples
    )
    for f, d in zip(filt, desc, strict=True):
        x = side_excursions(f)
        if diag.envelope is not None:
            x = x / diag.envelope.scale(d[:, 0], d[:, 1])
        for i, side in enumerate(out):
            side.append(x[:, i])
    return out


def engine_rows(name: str, hours: float) -> list[str]:
    from diagd.diagnosis.calibrate import episode_peaks, expected_episodes_per_hour
    from virtual_ecu.engine import load_engine
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    e = load_engine(name)
    diag, rep = train_on_engine(e)
    cal = rep.calibration
    h = load_scenario("healthy")

    def sim(sc):
        return simulate(sc, e.params, sensors=e.sensors)

    train = [sim(dataclasses.replace(h, seed=s)) for s in TRAIN_SEEDS[:5]]
    unseen = [sim(dataclasses.replace(h, seed=3000 + i, samples=60000))
              for i in range(max(1, round(hours * 3)))]  # fmt: skip
    hours_u = sum(len(r) for r in unseen) * diag.sample_time_s / 3600.0
    episodes = sum(detection_episodes(v.detected & ~v.warming_up) for v in map(diag.run, unseen))
    rows = [f"{name}: {episodes} detection episodes in {hours_u:.2f} h of unseen healthy "
            f"driving = {episodes / hours_u:.2f}/h; calibrated for {cal.rate_per_hour:g}/h from "
            f"{cal.hours * 60:.1f} min"]  # fmt: skip
    tr, un = _sides(diag, train), _sides(diag, unseen)
    for f, xt, xu in zip(cal.fits, tr, un, strict=True):
        seen = sum(len(episode_peaks(x, f.threshold)) for x in xu) / hours_u
        q_t = float(np.quantile(np.concatenate(xt), 0.999))
        q_u = float(np.quantile(np.concatenate(xu), 0.999))
        rows.append(
            f"  {f.side:<15} threshold {f.threshold:.4f} (shape {f.shape:+.2f}): expected "
            f"{expected_episodes_per_hour(f, cal.hours, f.threshold):.3f}/h, seen {seen:.2f}/h; "
            f"99.9th percentile training {q_t:.4f}, unseen {q_u:.4f}; largest unseen "
            f"{max(float(x.max()) for x in xu):.4f}"
        )
    return rows


def main(argv=None) -> int:
    hours = ("--hours", {"type": float, "default": 2.0, "help": "unseen healthy driving, h"})
    return per_engine(argv, __doc__, lambda name, a: engine_rows(name, a.hours), [hours])


if __name__ == "__main__":
    sys.exit(main())
