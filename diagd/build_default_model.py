"""Rebuild the shipped default model, reproducibly: ``python -m diagd.build_default_model``.

Data (all simulated with ``virtual_ecu``, seeds disjoint from every test and benchmark):

* healthy training: 5 fault-free runs of 6000 samples, seeds 100-104;
* healthy validation (thresholds, model choice): 2 runs, seeds 200-201;
* classifier training: 6 fault runs, seeds 300-305, each with the five faults in the paper's
  windows in a shuffled order and magnitudes 0.05-0.20.

The paper scenario (seed 1) and the generalisation scenarios (seeds from 1000) are never used.
Writes ``diagd/models/default.npz`` and ``default.json`` (or ``--out PATH``); the same code and
virtual_ecu give byte-identical files on a CPU with the same SIMD level as the one that built
them. numpy's vector loops and BLAS kernels round sums in an order that depends on the CPU
(AVX-512 or AVX2; the shipped files of 2026-12-24 were built on an AVX2 AMD EPYC): measured
on that machine against files built with AVX-512, the model weights agree to 3e-11 and the
classifier's to 1.6e-6 (1e-7 of their size), and the paper log
sets the same five DTCs (measured with ``--check``, which rebuilds in a temporary folder and
says which case holds, and ``diagd replay`` of ``virtual-ecu record``'s paper log).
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


CHECK_RTOL = 1e-5  # --check: largest difference / largest magnitude, per array


def compare(built: Path, shipped: Path) -> tuple[bool, list[str]]:
    """(within tolerance, one line per array or number that differs) of two model files."""
    import json
    import math

    a, b = np.load(built, allow_pickle=False), np.load(shipped, allow_pickle=False)
    lines, ok = [], set(a.files) == set(b.files)
    if not ok:
        lines.append(f"arrays differ: {sorted(set(a.files) ^ set(b.files))}")
    for k in sorted(set(a.files) & set(b.files)):
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype:
            ok = False
            lines.append(f"{k}: shape/dtype {x.shape} {x.dtype} vs {y.shape} {y.dtype}")
        elif not np.array_equal(x, y):
            d = float(np.max(np.abs(x.astype(float) - y.astype(float))))
            rel = d / max(float(np.max(np.abs(y))), 1e-300)
            ok &= rel <= CHECK_RTOL
            lines.append(f"{k} {x.shape}: largest difference {d:.3g} ({rel:.2g} of its size)")

    def numbers(v, path=""):
        if isinstance(v, dict):
            for key, w in v.items():
                yield from numbers(w, f"{path}.{key}" if path else key)
        elif isinstance(v, list):
            for i, w in enumerate(v):
                yield from numbers(w, f"{path}[{i}]")
        else:
            yield path, v

    ja = dict(numbers(json.loads(built.with_suffix(".json").read_text())))
    jb = dict(numbers(json.loads(shipped.with_suffix(".json").read_text())))
    skip = ("seconds", "sha256", "checksum")  # what a rebuild changes by nature
    for key in sorted(set(ja) | set(jb)):
        if any(s in key for s in skip):
            continue
        u, v = ja.get(key), jb.get(key)
        if u == v:
            continue
        if isinstance(u, float) and isinstance(v, float) and math.isclose(u, v, rel_tol=CHECK_RTOL):
            lines.append(f"{key}: {u!r} vs {v!r}")
        else:
            ok = False
            lines.append(f"{key}: {u!r} vs {v!r} (not within {CHECK_RTOL:g})")
    return ok, lines


def check(shipped: Path, preset: str) -> int:
    """``--check``: rebuild into a temporary folder and compare with ``shipped``."""
    import filecmp
    import tempfile

    shipped = shipped.with_suffix(".npz")
    with tempfile.TemporaryDirectory() as tmp:
        diag, _ = build(preset)
        built = diag.save(Path(tmp) / "default.npz")
        same = all(
            filecmp.cmp(built.with_suffix(s), shipped.with_suffix(s), shallow=False)
            for s in (".npz", ".json")
        )
        if same:
            print(f"{shipped}: rebuilt byte for byte")
            return 0
        ok, lines = compare(built, shipped)
    for line in lines[:40]:
        print(f"  {line}")
    if ok:
        print(f"{shipped}: rebuilt within {CHECK_RTOL:g} of each array's size, not byte for "
              "byte (this CPU rounds sums in another order than the one that built it)")  # fmt: skip
        return 0
    print(f"{shipped}: the rebuild differs (above): the code or the data changed", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m diagd.build_default_model", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--out", default=str(Path(__file__).resolve().parent / "models" / "default.npz")
    )
    ap.add_argument("--preset", default="default", choices=("paper", "default"))
    ap.add_argument(
        "--check",
        action="store_true",
        help="rebuild in a temporary folder and compare with the files at --out: exit 0 when "
        f"equal byte for byte or within {CHECK_RTOL:g} of each array's size (another CPU's "
        "rounding), 1 otherwise",
    )
    args = ap.parse_args(argv)
    if args.check:
        return check(Path(args.out), args.preset)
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
