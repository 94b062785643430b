"""Core benchmark: training time, per-sample online inference, batch replay throughput.

`python bench/bench_core.py` prints:
* training time of the default preset on the shipped model's data (simulation not counted)
  and of the paper preset (sequential RLS, the paper's settings);
* Diagnoser.step per sample (the daemon's 50 Hz hot path), against a peer measured in the same
  run: one bare numpy matrix-vector product of the same size (the floor of any numpy step);
* Diagnoser.run throughput on a 60000-sample run (replay's batch path);
* each of step and run on the numpy path (the reference) and compiled (run: the llvmlite batch
  kernels; step: numba), and each one's load time cold (first compile, an empty cache) and warm
  (from the cache), in a fresh process.
Aims (issue 3): training < 10 s, step < 50 us, replay >= 75k samples/s; (issue 14) compiled:
step <= 5 us, batch >= 500k samples/s. Timings: the median of R runs (--repeat, default 3).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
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

REPEAT = 3


def best_of(fn, repeat=None):
    """The median wall time of ``repeat`` runs (the name is older than the median)."""
    out = []
    for _ in range(repeat or REPEAT):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


LOAD = """
import sys, time
import numpy
t0 = time.perf_counter()
from diagd.diagnosis import kernels
ok = kernels.load() if sys.argv[1] == "batch" else kernels.step_kernel()
assert ok is not None, kernels.failure() or kernels.step_failure()
print(time.perf_counter() - t0)
"""


def kernel_load_times(repeat: int, which: str) -> tuple[float, float]:
    """(cold, warm) seconds to get the ``which`` ("batch" or "step") kernels after numpy, in
    fresh processes: cold with empty compile caches (what the first run after install pays),
    warm from them."""
    cold, warm = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="bench-kernels-") as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache, DIAGD_KERNEL_CACHE_DIR=cache)
            env.pop("DIAGD_NO_JIT", None)
            for out in (cold, warm):
                r = subprocess.run([sys.executable, "-c", LOAD, which], env=env,
                                   capture_output=True, text=True, check=True)  # fmt: skip
                out.append(float(r.stdout.split()[-1]))
    return statistics.median(cold), statistics.median(warm)


def main() -> int:
    global REPEAT
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="median of R runs")
    REPEAT = ap.parse_args().repeat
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

    M = diag.model.stack_.M
    w = np.ones(M.shape[1])
    n_peer = 20000

    def peer():
        for _ in range(n_peer):
            M @ w

    for which, how in (("batch", "llvmlite"), ("step", "numba")):
        cold, warm = kernel_load_times(REPEAT, which)
        print(
            f"compiled {which} kernels ({how}): cold {cold:.2f} s (first compile, empty cache), "
            f"warm {warm:.2f} s (import {how} + load from the cache), in a fresh process"
        )
    res = {}
    for mode in (False, True):
        on = diag.use_compiled(mode)
        name = "compiled" if on else "numpy"
        t_peer = best_of(peer) / n_peer
        t_step = best_of(online) / len(samples)
        res[name] = (t_step, t_peer)
        print(
            f"Diagnoser.step, {name:8s}: {t_step * 1e6:5.1f} us/sample = {t_step / t_peer:4.1f} "
            f"peers (one {M.shape[0]}x{M.shape[1]} numpy matvec: {t_peer * 1e6:.2f} us)"
            + ("   (aim <= 5 us)" if on else "   (aim < 50 us)")
        )
    diag.use_compiled(None)

    long = simulate(dataclasses.replace(h, seed=2001, samples=60000))
    for mode in (False, True):
        on = diag.use_compiled(mode)
        t_run = best_of(lambda: diag.run(long))
        print(
            f"Diagnoser.run, {'compiled' if on else 'numpy':8s}: {len(long)} samples in "
            f"{t_run:.3f} s = {len(long) / t_run / 1e3:,.0f}k samples/s"
            + ("   (aim >= 500k/s)" if on else "   (aim >= 75k/s)")
        )
    diag.use_compiled(None)
    if "compiled" in res:
        (sc, pc), (sn, pn) = res["compiled"], res["numpy"]
        print(
            f"step: compiled {sn / sc:.1f}x faster than numpy (in peers: {sn / pn / (sc / pc):.1f}x)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
