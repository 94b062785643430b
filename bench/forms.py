"""Model forms on the validation runs (method.md, model table): free-running MAE and 99.9th pct
abs error per channel (scaled), validation seeds 200-201, first 150 samples (warm-up) left out."""

import dataclasses

import numpy as np

from diagd.diagnosis.model import EngineModel
from diagd.diagnosis.pipeline import io_arrays
from diagd.diagnosis.train import DEFAULT_MODEL, PAPER_MODEL, free_run_residuals
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

h = load_scenario("healthy")
runs = {
    s: io_arrays(simulate(dataclasses.replace(h, seed=s)))
    for s in list(range(100, 110)) + [200, 201]
}
base = dataclasses.replace(DEFAULT_MODEL, u_lags=((1,), (1,), (1,)), y_lags=((1,), (1,), (1,)))
upk = dataclasses.replace(base, u_lags=((1,), (0, 1), (1,)))
lag2 = dataclasses.replace(upk, y_lags=((1, 2), (1, 2), (1, 2)))
# the default until 2026-12-24: speed u(k-1), y(k-1), y(k-2)
before = dataclasses.replace(DEFAULT_MODEL, u_lags=((1,),) + DEFAULT_MODEL.u_lags[1:],
                             y_lags=((1, 2),) + DEFAULT_MODEL.y_lags[1:])  # fmt: skip
rows = [
    ("paper form, RLS mu 0.98 (1 run)", PAPER_MODEL, [100]),
    (
        "paper form, LS mu 1 (1 run)",
        dataclasses.replace(PAPER_MODEL, solver="batch", mu=1.0),
        [100],
    ),
    ("incremental + linear, u(k-1), y(k-1)", base, range(100, 105)),
    ("+ u(k) for pressure", upk, range(100, 105)),
    ("+ 2 output lags", lag2, range(100, 105)),
    ("+ u(k..k-2), 3 output lags for temperature", before, range(100, 105)),
    ("+ speed: u(k-1), u(k-2), y(k-2) only (default)", DEFAULT_MODEL, range(100, 105)),
    ("+ 2 output lags, 24 nodes", dataclasses.replace(lag2, n_centres=24), range(100, 105)),
    ("+ 2 output lags, 6 nodes", dataclasses.replace(lag2, n_centres=6), range(100, 105)),
    ("default, 10 training runs", DEFAULT_MODEL, range(100, 110)),
]
for name, cfg, seeds in rows:
    m = EngineModel(cfg).fit([runs[s][1] for s in seeds], [runs[s][2] for s in seeds])
    e = np.abs(np.vstack([free_run_residuals(m, runs[s][1], runs[s][2])[150:] for s in (200, 201)]))
    mae, p = e.mean(axis=0), np.percentile(e, 99.9, axis=0)
    print(
        f"| {name} | {', '.join(f'{x:.4f}' for x in mae)} | {', '.join(f'{x:.3f}' for x in p)} |",
        flush=True,
    )
