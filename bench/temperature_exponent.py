"""The pressure's temperature exponent per engine: `python bench/temperature_exponent.py [ENGINE ...]`

How ``diagd.diagnosis.ambient.MAP_TEMPERATURE_EXPONENT`` was chosen (docs/method.md, "Ambient
temperature"). Per engine (default: Set A and the shipped family): a model trained with the
ambient known (101.3 kPa at sea level, the engine's own ambient temperature) on 10 minutes of
healthy driving (``bench/generalisation.py``'s seeds) and the paper scenario's fault run, no
structure search; then a 20-minute healthy drive (seed 91) held at 0 and at 35 degC, diagnosed
with the exponent x = 0 and x = 0.5. Printed: the mean pressure residual (scaled) for both and
the x at which it crosses zero (linear in between), and the mean speed residual.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from generalisation import TRAIN_SEEDS, per_engine  # noqa: E402


def engine_row(name: str) -> list[str]:
    from diagd.diagnosis.train import train_diagnoser
    from virtual_ecu.engine import load_engine
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    e = load_engine(name)

    def sim(sc):
        return simulate(sc, e.params, sensors=e.sensors)

    h = load_scenario("healthy")
    healthy = [sim(dataclasses.replace(h, seed=s)) for s in TRAIN_SEEDS[:5]]
    run = sim(load_scenario("paper"))
    ta = e.params.t_a_k - 273.15
    diag, _ = train_diagnoser(
        healthy, [(run, run.fault)], ambient_kpa=e.params.p_a_bar * 100.0, ambient_degc=ta
    )
    comp = diag.ambient
    rows = []
    for t in (0.0, 35.0):
        drive = sim(dataclasses.replace(h, seed=91, samples=60000, ambient_degc=(t, t)))
        mean = {}
        for x in (0.0, 0.5):
            diag.ambient = dataclasses.replace(comp, map_temperature_exponent=x)
            v = diag.run(drive)
            mean[x] = np.nanmean(v.residuals[~v.warming_up], axis=0)
        e0, e5 = mean[0.0][1], mean[0.5][1]
        rows.append(
            f"{name:<16} {ta:6.2f} -> {t:4.0f} degC: pressure {e0:+.4f} (x = 0), {e5:+.4f} "
            f"(x = 0.5), zero at x = {0.5 * e0 / (e0 - e5):.2f}; speed {mean[0.5][0]:+.4f}"
        )
    return rows


def main(argv=None) -> int:
    return per_engine(argv, __doc__, lambda name, _args: engine_row(name))


if __name__ == "__main__":
    sys.exit(main())
