"""Generalisation of a model on scenarios it never trained or tuned on: `python bench/generalisation.py`.

* 24 fault scenarios, seeds 1000-1023 (training uses 100-305, the paper scenario seed 1), each
  6000 samples with all five faults in shuffled order, random windows of 200-400 samples and
  magnitudes from 0.05 to 0.20 (each fault meets each magnitude 4 times);
* one fault-free run of 20 minutes (60000 samples), seed 2000, for the false alarm rate.

Prints per-sample TDR and isolation accuracy for magnitudes >= 0.10 and below, FAR, detection
delays, per-fault x magnitude detection and the smallest magnitude each fault is detected at.
`--json` prints the numbers as JSON; `--model PATH` scores another model file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from diagd.diagnosis.metrics import score
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import FAULTS, NO_FAULT

SCENARIO_SEEDS = tuple(range(1000, 1024))
FAR_SEED = 2000
# The same generator with other seeds: the validation set the default settings were chosen on
# (`--validation`); the test seeds above are only scored, never tuned on.
VALIDATION_SEEDS = tuple(range(400, 424))
VALIDATION_FAR_SEED = 500
FAR_SAMPLES = 60000
MAGNITUDES = (0.05, 0.075, 0.10, 0.125, 0.15, 0.20)
TARGETS = {"tdr": 0.95, "isolation": 0.90, "far": 0.001, "median_delay_s": 0.5}


def scenarios(seeds=SCENARIO_SEEDS):
    """The generalisation scenarios (virtual_ecu Scenarios), one per seed."""
    from virtual_ecu.scenario import FaultSpec, load_scenario

    base = load_scenario("paper")
    out = []
    for n, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(FAULTS))
        start = 1000 + int(rng.integers(0, 200))
        faults = []
        for w, i in enumerate(order):
            length = int(rng.integers(200, 401))
            mag = MAGNITUDES[(n + 2 * i + w * 0) % len(MAGNITUDES)]
            faults.append(FaultSpec(FAULTS[i], start, start + length, mag))
            start += length + int(rng.integers(400, 600))
        out.append(dataclasses.replace(base, name=f"gen-{seed}", seed=seed, faults=tuple(faults)))
    return out


def evaluate(diag: Diagnoser, seeds=SCENARIO_SEEDS, far_seed: int = FAR_SEED, engine=None) -> dict:
    """Score ``diag`` on the scenarios of ``seeds`` and a 20-minute fault-free run, simulated on
    ``engine`` (a virtual_ecu Engine; None: Set A)."""
    from functools import partial

    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    if engine is not None:
        simulate = partial(simulate, params=engine.params, sensors=engine.sensors)

    events, det_f, cor_f, iso_f = [], {True: 0, False: 0}, {True: 0, False: 0}, {True: 0, False: 0}
    n_f = {True: 0, False: 0}
    sim_s = diag_s = 0.0
    for sc in scenarios(seeds):
        t0 = time.perf_counter()
        r = simulate(sc)
        t1 = time.perf_counter()
        v = diag.run(r)
        diag_s += time.perf_counter() - t1
        sim_s += t1 - t0
        s = score(v, r.fault, r.magnitude)
        for ev in s["events"]:
            ev["seed"] = sc.seed
            events.append(ev)
        valid = ~v.warming_up
        faulty = (r.fault != NO_FAULT) & valid
        for big in (True, False):
            sel = faulty & ((r.magnitude >= 0.1 - 1e-9) == big)
            n_f[big] += int(sel.sum())
            det_f[big] += int((sel & v.detected).sum())
            iso_f[big] += int((sel & v.detected).sum())
            cor_f[big] += int((sel & v.detected & (v.fault == r.fault)).sum())
    h = load_scenario("healthy")
    t0 = time.perf_counter()
    r = simulate(dataclasses.replace(h, seed=far_seed, samples=FAR_SAMPLES))
    t1 = time.perf_counter()
    v = diag.run(r)
    far_run_s = time.perf_counter() - t1
    valid = ~v.warming_up
    far = float(v.detected[valid].mean())
    episodes = detection_episodes(v.detected & valid)
    delays = [e["delay_s"] for e in events if e["delay_s"] is not None]
    big_delays = [
        e["delay_s"] for e in events if e["delay_s"] is not None and e["magnitude"] >= 0.1 - 1e-9
    ]
    table = {}
    for f in FAULTS:
        table[f] = {}
        for m in MAGNITUDES:
            evs = [e for e in events if e["fault"] == f and abs(e["magnitude"] - m) < 1e-9]
            if not evs:
                continue
            table[f][f"{m:.3f}"] = {
                "events": len(evs),
                "detected": sum(e["detected"] for e in evs),
                "tdr": float(np.mean([e["tdr"] for e in evs])),
                "isolation": float(np.mean([e["isolation"] or 0.0 for e in evs])),
                "median_delay_s": float(
                    np.median([e["delay_s"] for e in evs if e["delay_s"] is not None])
                )
                if any(e["detected"] for e in evs)
                else None,
            }
    smallest = {}
    for f in FAULTS:
        ok = [
            float(m)
            for m, row in table[f].items()
            if row["detected"] == row["events"] and row["tdr"] >= 0.5
        ]
        smallest[f] = min(ok) if ok else None
    return {
        "scenarios": len(seeds),
        "seeds": [min(seeds), max(seeds)],
        "far_seed": far_seed,
        "events": len(events),
        "tdr_ge_0.10": det_f[True] / n_f[True],
        "isolation_ge_0.10": cor_f[True] / max(iso_f[True], 1),
        "tdr_lt_0.10": det_f[False] / n_f[False],
        "isolation_lt_0.10": cor_f[False] / max(iso_f[False], 1),
        "far_20min": far,
        "far_false_alarms": int(v.detected[valid].sum()),
        "far_samples": int(valid.sum()),
        # false alarms as `diagd train --false-alarms-per-hour` counts them: episodes
        "far_episodes": episodes,
        "far_episodes_per_h": episodes / (FAR_SAMPLES * 0.02 / 3600.0),
        "median_delay_s": float(np.median(delays)) if delays else None,
        "median_delay_ge_0.10_s": float(np.median(big_delays)) if big_delays else None,
        "missed_events": [
            {k: e[k] for k in ("seed", "fault", "magnitude", "start")}
            for e in events
            if not e["detected"]
        ],
        "per_fault_magnitude": table,
        "smallest_detected_magnitude": smallest,
        "timing_s": {"simulate": sim_s, "diagnose": diag_s, "far_run_diagnose": far_run_s},
    }


def detection_episodes(detected: np.ndarray) -> int:
    """Detection episodes in a boolean per-sample series (diagd.diagnosis.metrics)."""
    from diagd.diagnosis.metrics import detection_episodes as episodes

    return episodes(detected)


def format_table(res: dict) -> str:
    def ok(v, target, lower_is_better=False):
        good = v <= target if lower_is_better else v >= target
        return "met" if good else "MISSED"

    t = TARGETS
    lines = [
        f"generalisation: {res['scenarios']} scenarios, {res['events']} fault events "
        f"(seeds {res['seeds'][0]}-{res['seeds'][1]}), fault-free run {res['far_samples']} samples "
        f"(seed {res['far_seed']})",
        "| metric | target | measured | |",
        "|---|---|---|---|",
        f"| per-sample TDR, m >= 0.10 | >= {t['tdr']} | {res['tdr_ge_0.10']:.4f} | {ok(res['tdr_ge_0.10'], t['tdr'])} |",
        f"| isolation accuracy, m >= 0.10 | >= {t['isolation']} | {res['isolation_ge_0.10']:.4f} | {ok(res['isolation_ge_0.10'], t['isolation'])} |",
        f"| FAR, 20 min fault-free | <= {t['far']} | {res['far_20min']:.5f} ({res['far_false_alarms']} samples, {res['far_episodes']} episodes) | {ok(res['far_20min'], t['far'], True)} |",
        f"| median detection delay (all events) | <= {t['median_delay_s']} s | {res['median_delay_s']:.2f} s | {ok(res['median_delay_s'], t['median_delay_s'], True)} |",
        f"| per-sample TDR, m < 0.10 | (report) | {res['tdr_lt_0.10']:.4f} | |",
        f"| isolation accuracy, m < 0.10 | (report) | {res['isolation_lt_0.10']:.4f} | |",
        "",
        "per fault and magnitude: events detected/total, mean per-sample TDR, mean isolation, median delay",
        "| fault | " + " | ".join(f"m={m:.3f}" for m in MAGNITUDES) + " | smallest detected |",
        "|---|" + "---|" * len(MAGNITUDES) + "---|",
    ]
    for f, row in res["per_fault_magnitude"].items():
        cells = []
        for m in MAGNITUDES:
            c = row.get(f"{m:.3f}")
            if c is None:
                cells.append("-")
                continue
            d = "-" if c["median_delay_s"] is None else f"{c['median_delay_s']:.2f}s"
            cells.append(f"{c['detected']}/{c['events']} {c['tdr']:.2f} {c['isolation']:.2f} {d}")
        sm = res["smallest_detected_magnitude"][f]
        lines.append(
            f"| {f} | " + " | ".join(cells) + f" | {'none' if sm is None else f'{sm:.3f}'} |"
        )
    if res["missed_events"]:
        lines.append(
            "missed events: "
            + ", ".join(
                f"{e['fault']} m={e['magnitude']:.3f} (seed {e['seed']})"
                for e in res["missed_events"]
            )
        )
    return "\n".join(lines)


TRAIN_SEEDS = (100, 101, 102, 103, 104)  # 5 x 2 minutes of healthy driving per engine


def train_on_engine(engine, minutes: int = 10, model_seed: int = 0):
    """A model trained as `diagd train` trains (budget 40, 0.1 false alarms/h) on ``minutes``
    of ``engine``'s healthy driving (2-minute runs) and its paper-scenario fault run.
    ``model_seed``: the k-means seed of the networks (`diagd train` uses 0)."""
    from diagd.diagnosis.train import DEFAULT_MODEL, train_diagnoser
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    def sim(sc):
        return simulate(sc, engine.params, sensors=engine.sensors)

    h = load_scenario("healthy")
    healthy = [sim(dataclasses.replace(h, seed=s)) for s in TRAIN_SEEDS[: max(1, minutes // 2)]]
    run = sim(load_scenario("paper"))
    cfg = dataclasses.replace(DEFAULT_MODEL, seed=model_seed)
    return train_diagnoser(
        healthy, [(run, run.fault)], budget=40, false_alarms_per_hour=0.1, model_config=cfg
    )


def engine_rows(names, as_json: bool = False, model_seed: int = 0) -> int:
    """One row per engine (module docstring of --engine)."""
    from diagd.diagnosis.calibrate import CalibrationError
    from virtual_ecu.engine import load_engine, shipped_engines

    if names == ["all"]:
        names = ["set_a", *shipped_engines()]
    rows = []
    if not as_json:
        print(ROW_HEADER, flush=True)
    for name in names:
        engine = load_engine(name)
        t0 = time.perf_counter()
        diag, rep = train_on_engine(engine, model_seed=model_seed)
        train_s = time.perf_counter() - t0
        res = evaluate(diag, engine=engine)
        try:
            short, _ = train_on_engine(engine, minutes=2, model_seed=model_seed)
            r2 = _far_only(short, engine)
            two = f"FAR {r2:.5f}"
        except CalibrationError as exc:
            two = f"refused: {str(exc)[:80]}"
        per_fault = {f: _fault_tdr(res, f) for f in FAULTS}
        rows.append({"engine": name, "train_s": train_s, "mae": list(rep.validation_mae),
                     "two_minutes": two, "per_fault_tdr_ge_0.10": per_fault, **res})  # fmt: skip
        if not as_json:
            print(_row(rows[-1]), flush=True)
    if as_json:
        print(json.dumps(rows, indent=2))
    return 0


def _far_only(diag, engine) -> float:
    from virtual_ecu.scenario import load_scenario
    from virtual_ecu.simulate import simulate

    h = load_scenario("healthy")
    r = simulate(dataclasses.replace(h, seed=FAR_SEED, samples=FAR_SAMPLES), engine.params,
                 sensors=engine.sensors)  # fmt: skip
    v = diag.run(r)
    return float(v.detected[~v.warming_up].mean())


def _fault_tdr(res: dict, fault: str) -> float | None:
    """Mean per-sample TDR of ``fault``'s events with m >= 0.10, weighted by their count."""
    cells = [c for m, c in res["per_fault_magnitude"][fault].items() if float(m) >= 0.1 - 1e-9]
    n = sum(c["events"] for c in cells)
    return sum(c["tdr"] * c["events"] for c in cells) / n if n else None


ROW_HEADER = (
    "| engine | TDR m>=0.10 | isolation | per fault TDR (speed, MAP, MAT, injector, leak) "
    "| FAR 20 min (episodes) | median delay | 2 min healthy | validation MAE |\n"
    "|---|---|---|---|---|---|---|---|"
)


def _row(r: dict) -> str:
    pf = ", ".join("-" if v is None else f"{v:.2f}" for v in r["per_fault_tdr_ge_0.10"].values())
    d = r["median_delay_s"]
    return (
        f"| {r['engine']} | {r['tdr_ge_0.10']:.3f} | {r['isolation_ge_0.10']:.3f} | {pf} "
        f"| {r['far_20min']:.5f} ({r['far_episodes']}) | {'-' if d is None else f'{d:.2f} s'} "
        f"| {r['two_minutes']} "
        f"| {', '.join(f'{m:.4f}' for m in r['mae'])} |"
    )


def per_engine(argv, doc: str, rows, options=()) -> int:
    """A bench's main that prints ``rows(name, args)`` (lines) for each engine named on the
    command line (default: Set A and the shipped family); ``options``: (flag, argparse
    keywords) pairs it takes besides."""
    from virtual_ecu.engine import shipped_engines

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("engines", nargs="*", help="engine names or files (default: all shipped)")
    for flag, kw in options:
        ap.add_argument(flag, **kw)
    args = ap.parse_args(argv)
    for name in args.engines or ["set_a", *shipped_engines()]:
        for row in rows(name, args):
            print(row, flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="generalisation of a diagd model on unseen scenarios")
    ap.add_argument("--model", help="model file (default: the shipped model)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--validation",
        action="store_true",
        help="score the validation seeds (400-423, 500) instead",
    )
    ap.add_argument(
        "--engine",
        nargs="+",
        metavar="ENGINE",
        help="per engine (a shipped name, a TOML file, or 'all': Set A and the shipped family): "
        "train on 10 minutes of its healthy driving and one labelled fault run (as `diagd train` "
        "does: structure search, GPD thresholds for 0.1 false alarms/h), score, one row each; "
        "also trains on 2 minutes and reports its FAR or the refusal",
    )
    ap.add_argument(
        "--model-seed",
        type=int,
        default=0,
        metavar="N",
        help="with --engine: the networks' k-means seed (`diagd train` uses 0); other seeds "
        "show how much of a row is the draw of the Gaussians' centres",
    )
    args = ap.parse_args(argv)
    if args.engine:
        return engine_rows(args.engine, as_json=args.json, model_seed=args.model_seed)
    diag = Diagnoser.from_file(args.model)
    if args.validation:
        res = evaluate(diag, VALIDATION_SEEDS, VALIDATION_FAR_SEED)
    else:
        res = evaluate(diag)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
