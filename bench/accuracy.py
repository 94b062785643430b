"""The model's accuracy against the paper's Table 2: `python bench/accuracy.py`.

Free-running MAE (scaled by the model's own scaling, as Table 2) per channel on noise-free runs
(``sensor_rel_sd = 0``) of the paper scenario's healthy part: samples 150 to 3000, from the end of
the 3 s warm-up to the first fault window. ``--seeds`` runs the paper scenario with other seeds
(the paper's own: 1); ``--model`` scores another model file; ``--engine`` simulates another engine.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from diagd.diagnosis.pipeline import Diagnoser, io_arrays
from diagd.schema import CHANNELS

PAPER_TABLE2 = (0.0014, 0.013, 0.0047)  # speed, pressure, temperature
WARMUP, FIRST_FAULT = 150, 3000


def noise_free_mae(diag: Diagnoser, seeds=(1,), engine=None) -> tuple[float, ...]:
    """Mean absolute free-running error per channel (scaled) over the healthy part of noise-free
    paper-scenario runs of ``seeds``, each started from its first sample."""
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    base = load_scenario("paper")
    model = diag.model
    errs = []
    for seed in seeds:
        sc = dataclasses.replace(base, seed=seed, sensor_rel_sd=0.0, samples=FIRST_FAULT, faults=())
        r = simulate(sc) if engine is None else simulate(sc, engine.params, sensors=engine.sensors)
        _, u, y = io_arrays(r)
        e = model.scaling_.y(y) - model.simulate(u, y[0])
        errs.append(e[WARMUP:FIRST_FAULT])
    return tuple(float(v) for v in np.mean(np.abs(np.vstack(errs)), axis=0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="model file (default: the shipped model)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1], help="paper-scenario seeds")
    ap.add_argument("--engine", help="a shipped engine name or TOML file (default: Set A)")
    args = ap.parse_args(argv)
    engine = None
    if args.engine:
        from virtual_ecu.engine import load_engine

        engine = load_engine(args.engine)
    mae = noise_free_mae(Diagnoser.from_file(args.model), args.seeds, engine)
    print("| channel | paper (Table 2) | this model | at or below |\n|---|---|---|---|")
    for name, p, m in zip(CHANNELS, PAPER_TABLE2, mae, strict=True):
        print(f"| {name} | {p} | {m:.4f} | {'yes' if m <= p else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
