"""A healthy drive up a mountain, with and without ambient compensation: `python bench/ambient.py`

Healthy driving (seeds 77, 78; 20 minutes each) while the ambient pressure falls linearly from
101.3 kPa to ``--end`` kPa (84.5: about 1,500 m), and 20 minutes held at ``--end`` (seed 79),
diagnosed by

* the shipped model, as it is (it holds for its training altitude only);
* a model trained as ``diagd train --ambient-kpa 101.3`` would on the shipped model's training
  data (``diagd.build_default_model``: sea level only): the speed channel reads the fuel, not
  the throttle, and the manifold pressure is referred to 101.3 kPa; given the run's ambient
  per sample ("known") and not given ("not known");
* with ``--model PATH`` another model file instead of the shipped one.

With ``--temperature``: healthy driving (20 minutes each) held at ambient temperatures from
-10 to 35 degC (Set A's own is 23.85 degC, 297 K), one cooling from 23.85 to -5 degC, and two
of those drives' seeds at 23.85 degC (what remains at the training ambient), at sea level, diagnosed by the shipped model and by one trained as ``diagd train --ambient-kpa 101.3
--ambient-degc 23.85`` would, given the run's ambient temperature ("known") and not.

Printed per run: the DTCs confirmed, the share of samples detected per quarter of the drive,
and over the last quarter the mean filtered residual per channel. The compensated model's
score at sea level (the generalisation scenarios, ``bench/generalisation.py``) is printed with
``--sea-level``. Thresholds are the quantile rule of the default preset in both models.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from diagd.diagnosis.pipeline import Diagnoser  # noqa: E402
from diagd.dtc.manager import DtcManager  # noqa: E402


def compensated_model(ambient_degc: float | None = None):
    """The shipped model's training data, trained with the ambient known (101.3 kPa, and
    ``ambient_degc`` degC when given)."""
    from diagd import build_default_model as b
    from diagd.diagnosis.train import train_diagnoser
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    h = load_scenario("healthy")
    healthy = [simulate(dataclasses.replace(h, seed=s)) for s in b.HEALTHY_SEEDS]
    validation = [simulate(dataclasses.replace(h, seed=s)) for s in b.VALIDATION_SEEDS]
    faults = [simulate(sc) for sc in b.fault_training_scenarios()]
    diag, _ = train_diagnoser(
        healthy,
        [(r, r.fault) for r in faults],
        validation=validation,
        ambient_kpa=101.3,
        ambient_degc=ambient_degc,
    )
    return diag


def drive(diag: Diagnoser, run, label: str) -> None:
    v = diag.run(run)
    dtc = DtcManager()
    for k in range(len(run)):
        dtc.update(v.verdict(k))
    confirmed = sorted(x.code for x in dtc.records() if x.status & 0x08)
    det = v.detected & ~v.warming_up
    q = len(run) // 4
    shares = ", ".join(f"{det[i * q : (i + 1) * q].mean():.4f}" for i in range(4))
    res = ", ".join(f"{x:+.4f}" for x in np.nanmean(v.residuals[3 * q :], axis=0))
    print(f"  {label:<28} DTCs {confirmed or 'none'}; detected by quarter {shares}; "
          f"last quarter's mean residual speed/pressure/temperature {res}")  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--end", type=float, default=84.5, help="ambient at the end, kPa")
    ap.add_argument("--model", help="model file (default: the shipped model)")
    ap.add_argument(
        "--sea-level", action="store_true", help="also score the compensated model at sea level"
    )
    ap.add_argument(
        "--temperature",
        action="store_true",
        help="drives at other ambient temperatures instead of the climbs (module docstring)",
    )
    args = ap.parse_args(argv)
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    h = load_scenario("healthy")
    if args.temperature:
        return temperature_drives(h, args.model)
    runs = [
        (f"climb 101.3 -> {args.end:g} kPa, seed {s}",
         simulate(dataclasses.replace(h, seed=s, samples=60000, ambient_kpa=(101.3, args.end))))
        for s in (77, 78)
    ] + [(f"held at {args.end:g} kPa, seed 79",
          simulate(dataclasses.replace(h, seed=79, samples=60000,
                                       ambient_kpa=(args.end, args.end))))]  # fmt: skip
    shipped = Diagnoser.from_file(args.model)
    comp = compensated_model()
    for name, run in runs:
        print(name)
        drive(shipped, run, "shipped model")
        drive(comp, run, "compensated, ambient known")
        drive(comp, dataclasses.replace(run, ambient_kpa=None), "compensated, not known")
    if args.sea_level:
        from generalisation import evaluate, format_table

        print("the compensated model at sea level (bench/generalisation.py's scenarios):")
        print(format_table(evaluate(comp)))
    return 0


def temperature_drives(h, model_path) -> int:
    from virtual_ecu.mvem import SET_A
    from virtual_ecu.simulate import simulate

    ref_degc = SET_A.t_a_k - 273.15
    drives = [(f"held at {t:g} degC, seed {80 + i}", 80 + i, (t, t))
              for i, t in enumerate((-10.0, 0.0, 10.0, 35.0))]  # fmt: skip
    drives.append((f"cooling {ref_degc:g} -> -5 degC, seed 84", 84, (ref_degc, -5.0)))
    # the same driving at the training ambient: what is left when nothing differs
    drives += [(f"held at {ref_degc:g} degC (training), seed {s}", s, (ref_degc, ref_degc))
               for s in (80, 84)]  # fmt: skip
    shipped = Diagnoser.from_file(model_path)
    comp = compensated_model(ambient_degc=ref_degc)
    for name, seed, ramp in drives:
        run = simulate(dataclasses.replace(h, seed=seed, samples=60000, ambient_degc=ramp))
        print(name)
        drive(shipped, run, "shipped model")
        drive(comp, run, "compensated, ambient known")
        drive(comp, dataclasses.replace(run, ambient_degc=None), "compensated, not known")
    return 0


if __name__ == "__main__":
    sys.exit(main())
