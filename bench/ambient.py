"""A healthy drive up a mountain: what the shipped model makes of it. `python bench/ambient.py`

A measurement for docs/method.md ("Considered, not built"): 20 minutes of fault-free driving
(seed 77) while the ambient pressure falls linearly from 101.3 kPa to ``--end`` kPa (84.5: about
1,500 m), run through the shipped model as it is, and with the measured manifold pressure
divided by the ambient ratio (what a known ambient pressure could correct without a model of
the engine's own response). Printed per quarter of the drive: the share of samples detected,
the mean filtered residual per channel; the DTCs the drive confirms; and, over the last
quarter, how much slower the engine runs than on the same drive at sea level and how much of
that the model predicts. ``--model`` scores another model file.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--end", type=float, default=84.5, help="ambient at the end, kPa")
    ap.add_argument("--model", help="model file (default: the shipped model)")
    args = ap.parse_args(argv)
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    sc = dataclasses.replace(
        load_scenario("healthy"), seed=77, samples=60000, ambient_kpa=(101.3, args.end)
    )
    r = simulate(sc)
    sea = simulate(dataclasses.replace(sc, ambient_kpa=None))
    ratio = r.ambient_kpa / 101.3
    diag = Diagnoser.from_file(args.model)
    for name, run in (("as measured", r), ("MAP / ambient ratio", dataclasses.replace(r, map_kpa=r.map_kpa / ratio))):  # fmt: skip
        v = diag.run(run)
        dtc = DtcManager()
        for k in range(len(r)):
            dtc.update(v.verdict(k))
        confirmed = sorted(x.code for x in dtc.records() if x.status & 0x08)
        det = v.detected & ~v.warming_up
        print(f"{name}: DTCs confirmed {confirmed or 'none'}")
        for q in range(4):
            a, b = q * len(r) // 4, (q + 1) * len(r) // 4
            res = np.nanmean(v.residuals[a:b], axis=0)
            print(
                f"  quarter {q + 1} (ambient {r.ambient_kpa[a]:.1f}-{r.ambient_kpa[b - 1]:.1f} kPa): "
                f"detected {det[a:b].mean():.3f}, mean residual speed/pressure/temperature "
                + ", ".join(f"{x:+.4f}" for x in res)
            )
    last = slice(3 * len(r) // 4, len(r))
    span = diag.model.scaling_.y_span[0]
    drop = float(np.mean(r.speed_rpm[last] - sea.speed_rpm[last]))
    pred = float(np.mean(diag.run(r).predicted[last, 0] - diag.run(sea).predicted[last, 0]))
    print(
        f"last quarter: the engine {drop:+.0f} rpm against sea level, the model {pred * span:+.0f} rpm"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
