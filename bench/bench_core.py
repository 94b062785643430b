"""Core benchmark: training time, per-sample online inference, batch replay throughput.

`python bench/bench_core.py` prints:
* training time of the default preset on the shipped model's data (simulation not counted)
  and of the paper preset (sequential RLS, the paper's settings);
* Diagnoser.step per sample (the daemon's 50 Hz hot path), against a peer measured in the same
  run: one bare numpy matrix-vector product of the same size (the floor of any numpy step);
* Diagnoser.run throughput on a 60000-sample run (replay's batch path).
Aims (issue 3): training < 10 s, step < 50 us, replay >= 75k samples/s.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from diagd.build_default_model import (
    FAULT_SEEDS,
    HEALTHY_SEEDS,
    VALIDATION_SEEDS,
    fault_training_scenarios,
)
from diagd.diagnosis.pipeline import Diagnoser
from diagd.diagnosis.train import train_diagnoser
from diagd.schema import Sample


def best_of(fn, repeat=3):
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def main() -> int:
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    h = load_scenario("healthy")
    t0 = time.perf_counter()
    healthy = [simulate(dataclasses.replace(h, seed=s)) for s in HEALTHY_SEEDS]
    validation = [simulate(dataclasses.replace(h, seed=s)) for s in VALIDATION_SEEDS]
    faults = [simulate(sc) for sc in fault_training_scenarios()]
    sim_s = time.perf_counter() - t0
    n_train = (
        sum(len(r) for r in healthy) + sum(len(r) for r in validation) + sum(len(r) for r in faults)
    )
    print(f"training data: {n_train} samples simulated in {sim_s:.1f} s (not counted below)")

    labelled = [(r, r.fault) for r in faults]
    t_def = best_of(lambda: train_diagnoser(healthy, labelled, "default", validation), repeat=2)
    print(
        f"train default preset ({len(HEALTHY_SEEDS)} healthy + {len(VALIDATION_SEEDS)} validation + "
        f"{len(FAULT_SEEDS)} fault runs): {t_def:.2f} s   (aim < 10 s)"
    )
    paper = load_scenario("paper")
    pr = simulate(paper)
    t_pap = best_of(lambda: train_diagnoser([healthy[0]], [(pr, pr.fault)], "paper"), repeat=1)
    print(f"train paper preset (1 healthy run, RLS per sample): {t_pap:.2f} s")

    diag = Diagnoser.from_file()
    samples = [
        Sample(
            float(pr.time_s[k]),
            k % 16,
            float(pr.map_kpa[k]),
            float(pr.mat_degc[k]),
            float(pr.speed_rpm[k]),
            float(pr.throttle_deg[k]),
            float(pr.fuel_gps[k]),
        )
        for k in range(len(pr))
    ]

    def online():
        diag.reset()
        for s in samples:
            diag.step(s)

    t_step = best_of(online) / len(samples)
    M = diag._runner._M
    w = np.ones(M.shape[1])
    n_peer = 20000

    def peer():
        for _ in range(n_peer):
            M @ w

    t_peer = best_of(peer) / n_peer
    print(f"Diagnoser.step: {t_step * 1e6:.1f} us/sample   (aim < 50 us; 50 Hz needs 20000 us)")
    print(
        f"  peer: one {M.shape[0]}x{M.shape[1]} numpy matvec {t_peer * 1e6:.2f} us -> step = {t_step / t_peer:.1f} matvecs"
    )

    long = simulate(dataclasses.replace(h, seed=2001, samples=60000))
    t_run = best_of(lambda: diag.run(long), repeat=2)
    print(
        f"Diagnoser.run on {len(long)} samples: {t_run:.2f} s = {len(long) / t_run / 1e3:.0f}k samples/s   (aim >= 75k/s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
