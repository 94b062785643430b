"""Margin sweep of the default preset on the validation set (method.md, Detection table).

Builds the default model's data once (python -m diagd.build_default_model's seeds), retrains
with each detector setting and scores it with bench/generalisation.py's evaluate() on the
validation seeds 400-423 and the 20-minute fault-free seed 500.
"""

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from generalisation import VALIDATION_FAR_SEED, VALIDATION_SEEDS, evaluate

from diagd.build_default_model import HEALTHY_SEEDS, fault_training_scenarios
from diagd.build_default_model import VALIDATION_SEEDS as VS
from diagd.diagnosis.train import DefaultSettings, train_diagnoser
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

h = load_scenario("healthy")
healthy = [simulate(dataclasses.replace(h, seed=s)) for s in HEALTHY_SEEDS]
val = [simulate(dataclasses.replace(h, seed=s)) for s in VS]
faults = [(r, r.fault) for r in map(simulate, fault_training_scenarios())]
rows = [
    ("1.5", dict(margin=1.5)),
    ("1.75", dict(margin=1.75)),
    ("2.0", dict(margin=2.0)),
    ("1.2 x max (quantile 1.0)", dict(margin=1.2, quantile=1.0)),
    ("1.5, X = 0.95", dict(margin=1.5, filter_x=0.95, class_filter_x=0.95)),
]
for name, kw in rows:
    d, _ = train_diagnoser(healthy, faults, "default", val, settings=DefaultSettings(**kw))
    r = evaluate(d, VALIDATION_SEEDS, VALIDATION_FAR_SEED)
    print(
        f"| {name} | {r['tdr_ge_0.10']:.3f} | {r['tdr_lt_0.10']:.3f} | {r['far_20min']:.5f} | {r['median_delay_s']:.2f} s |",
        flush=True,
    )
