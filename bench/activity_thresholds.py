"""Would thresholds that depend on the throttle's activity buy sensitivity? `python bench/activity_thresholds.py`

A measurement, not a feature (docs/method.md, "Considered, not built"). The shipped model's
eq. 8 filtered residuals on four healthy runs (seeds 200-203) are split by throttle activity
(|throttle step| per sample, low-passed with a 1 s time constant) at its median and 80th
percentile; each part gets thresholds by the default rule (1.75 x the 99.99th percentile of each
side). Printed: the thresholds per part, and per-sample detection per fault (m >= 0.10) on the
validation scenarios (seeds 400-423) and the FAR on the validation 20-minute run (seed 500),
with one set of thresholds for all samples and with the per-part ones.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import generalisation as gen  # noqa: E402

from diagd.diagnosis.detect import eq8_filter  # noqa: E402
from diagd.diagnosis.pipeline import Diagnoser, io_arrays  # noqa: E402
from diagd.diagnosis.train import free_run_residuals  # noqa: E402

QUANTILE, MARGIN, X = 0.9999, 1.75, 0.9


def activity(u: np.ndarray) -> np.ndarray:
    """|throttle step| per sample (deg), low-passed with a = 0.98 (1 s at 20 ms)."""
    du = np.abs(np.diff(u[:, 0], prepend=u[0, 0]))
    out = np.empty_like(du)
    s = 0.0
    for k, v in enumerate(du):
        s = 0.98 * s + 0.02 * v
        out[k] = s
    return out


def bands(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) per channel by the default rule."""
    hi = np.quantile(np.maximum(e, 0), QUANTILE, axis=0) * MARGIN
    lo = np.quantile(np.maximum(-e, 0), QUANTILE, axis=0) * MARGIN
    return hi, lo


def main() -> int:
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    model = Diagnoser.from_file(None).model
    h = load_scenario("healthy")

    def filtered(r):
        _, u, y = io_arrays(r)
        return eq8_filter(free_run_residuals(model, u, y), X), activity(u)

    parts = [filtered(simulate(dataclasses.replace(h, seed=s))) for s in (200, 201, 202, 203)]
    E = np.vstack([e[150:] for e, _ in parts])
    A = np.concatenate([a[150:] for _, a in parts])
    edges = np.quantile(A, [0.0, 0.5, 0.8, 1.0])
    edges[0], edges[-1] = -np.inf, np.inf
    per_part = []
    for b in range(3):
        sel = (edges[b] <= A) & (edges[b + 1] > A)
        per_part.append(bands(E[sel]))
        hi, lo = per_part[-1]
        print(f"activity part {b} ({sel.sum()} samples): hi {hi.round(4)} lo {lo.round(4)}")
    one = bands(E)
    print(f"one set for all samples: hi {one[0].round(4)} lo {one[1].round(4)}")

    def detect(e, a, binned: bool) -> np.ndarray:
        if not binned:
            return ((e > one[0]) | (-e > one[1])).any(1)
        b = np.clip(np.searchsorted(edges, a, side="right") - 1, 0, 2)
        hi = np.array([per_part[i][0] for i in b])
        lo = np.array([per_part[i][1] for i in b])
        return ((e > hi) | (-e > lo)).any(1)

    far_e, far_a = filtered(simulate(dataclasses.replace(h, seed=500, samples=60000)))
    runs = [(r, *filtered(r)) for r in map(simulate, gen.scenarios(gen.VALIDATION_SEEDS))]
    for binned in (False, True):
        tdr: dict[str, list[float]] = {}
        for r, e, a in runs:
            d = detect(e, a, binned)
            for f in sorted(set(r.fault) - {"none"}):
                w = (r.fault == f) & (r.magnitude >= 0.1 - 1e-9)
                if w.any():
                    tdr.setdefault(f, []).append(float(d[w].mean()))
        far = float(detect(far_e[150:], far_a[150:], binned).mean())
        name = "per activity part" if binned else "one set"
        cells = ", ".join(f"{f} {np.mean(v):.3f}" for f, v in tdr.items())
        print(f"{name}: FAR {far:.5f}; detection m >= 0.10: {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
