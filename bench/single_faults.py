"""Which DTCs a single fault confirms: `python bench/single_faults.py [--model M] [--tail-s S]`.

For docs/dtcs.md ("A fault's tail"): each of the five faults alone, 300 samples (6 s) from
sample 1000 of a 3000-sample healthy drive, seeds 5000-5009, magnitudes 0.10 / 0.15 / 0.20 by
seed; the verdicts of the model go through a fresh DTC memory. Printed per fault: how often
each set of confirmed DTCs came out, and the detected samples after the fault ended.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter

import numpy as np

from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import TAIL_S, DtcManager
from diagd.schema import FAULTS

SEEDS = tuple(range(5000, 5010))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="model file (default: the shipped model)")
    ap.add_argument("--tail-s", type=float, default=TAIL_S, help="DtcManager tail_s (0: off)")
    args = ap.parse_args(argv)
    from virtual_ecu.scenario import FaultSpec, load_scenario
    from virtual_ecu.simulate import simulate

    diag = Diagnoser.from_file(args.model)
    base = load_scenario("healthy")
    tails = []
    for fault in FAULTS:
        sets: Counter = Counter()
        for seed in SEEDS:
            m = (0.10, 0.15, 0.20)[seed % 3]
            spec = FaultSpec(fault, 1000, 1300, m)
            r = simulate(dataclasses.replace(base, seed=seed, samples=3000, faults=(spec,)))
            v = diag.run(r)
            dtc = DtcManager(tail_s=args.tail_s, sample_time_s=diag.sample_time_s)
            for k in range(len(r)):
                dtc.update(v.verdict(k))
            sets[" ".join(sorted(x.code for x in dtc.records() if x.status & 0x08))] += 1
            tails.append(int(v.detected[1300:].sum()))
        print(f"{fault:<13} " + "; ".join(f"{c or 'none'}: {n}" for c, n in sets.most_common()))
    print(f"detected after the fault ended: mean {np.mean(tails):.0f}, most {max(tails)} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
