"""Rebuild the shipped default model, reproducibly: ``python -m diagd.build_default_model``.

Data (all simulated with ``virtual_ecu``, seeds disjoint from every test and benchmark):

* healthy training: 5 fault-free runs of 6000 samples, seeds 100-104;
* healthy validation (thresholds, model choice): 2 runs, seeds 200-201;
* classifier training: 6 fault runs, seeds 300-305, each with the five faults in the paper's
  windows in a shuffled order and magnitudes 0.05-0.20.

The paper scenario (seed 1) and the generalisation scenarios (seeds from 1000) are never used.
Writes ``diagd/models/default.npz`` and ``default.json`` (or ``--out PATH``); the same code and
virtual_ecu give byte-identical files.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from diagd.schema import FAULTS

HEALTHY_SEEDS = (100, 101, 102, 103, 104)
VALIDATION_SEEDS = (200, 201)
FAULT_SEEDS = (300, 301, 302, 303, 304, 305)
FAULT_MAGNITUDES = (0.05, 0.10, 0.15, 0.20)
# The paper's fault windows (0-based start of each 300-sample window).
WINDOW_STARTS = (3000, 3600, 4200, 4800, 5400)


def fault_training_scenarios():
    """The classifier's labelled fault runs (virtual_ecu Scenarios)."""
    from virtual_ecu.scenario import FaultSpec, load_scenario

    base = load_scenario("paper")
    out = []
    for n, seed in enumerate(FAULT_SEEDS):
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(FAULTS))
        faults = []
        for w, i in enumerate(order):
            mag = FAULT_MAGNITUDES[(n + w) % len(FAULT_MAGNITUDES)]
            a = WINDOW_STARTS[w]
            faults.append(FaultSpec(FAULTS[i], a, a + 300, mag))
        out.append(
            dataclasses.replace(base, name=f"train-faults-{seed}", seed=seed, faults=tuple(faults))
        )
    return out


def build(preset: str = "default"):
    """Simulate the training data and train; returns (Diagnoser, TrainReport)."""
    from diagd.diagnosis.train import train_diagnoser
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    h = load_scenario("healthy")
    healthy = [simulate(dataclasses.replace(h, seed=s)) for s in HEALTHY_SEEDS]
    validation = [simulate(dataclasses.replace(h, seed=s)) for s in VALIDATION_SEEDS]
    faults = [simulate(sc) for sc in fault_training_scenarios()]
    meta = {
        "built_by": "python -m diagd.build_default_model",
        "healthy_seeds": list(HEALTHY_SEEDS),
        "validation_seeds": list(VALIDATION_SEEDS),
        "fault_seeds": list(FAULT_SEEDS),
    }
    return train_diagnoser(
        healthy, [(r, r.fault) for r in faults], preset=preset, validation=validation, meta=meta
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m diagd.build_default_model", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--out", default=str(Path(__file__).resolve().parent / "models" / "default.npz")
    )
    ap.add_argument("--preset", default="default", choices=("paper", "default"))
    args = ap.parse_args(argv)
    diag, rep = build(args.preset)
    path = diag.save(args.out)
    print(
        f"wrote {path} and {path.with_suffix('.json').name}: trained in {rep.seconds:.2f} s, "
        f"validation MAE (speed, pressure, temperature) "
        + ", ".join(f"{v:.4f}" for v in rep.validation_mae)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
