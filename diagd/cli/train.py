"""`diagd train --healthy LOG [--faults LOG --truth CSV] [--signals FILE --dbc DBC] --out MODEL`.

Decodes candump logs with the DBC (read through the signal map, default engine.dbc's), trains the independent engine model on the healthy log(s)
(structures judged by two-fold cross-validation over them; thresholds from the trained model's
own free-running residuals over all of them), the fault classifier on the
labelled fault log, and writes MODEL (.npz + .json).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from diagd.cli.options import HelpFormatter, add_ambient, exit_codes

DEFAULT_BUDGET = 40  # = diagd.diagnosis.selection.DEFAULT_BUDGET (tests/cli/test_train_search.py)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a model file from recorded logs",
        description="Train the engine model, thresholds and fault classifier from candump logs.",
        epilog="examples:\n"
        "  diagd train --healthy drive1.log drive2.log --faults faults.log --truth faults.csv "
        "--out my\n"
        "  diagd train --healthy short.log --out my --force      train on too little data anyway\n"
        "  diagd train --signals car.toml --dbc car.dbc --healthy car.log --out car\n"
        "                                     a vehicle's own DBC (docs/vehicles.md)\n"
        "  diagd train --healthy drive1.log drive2.log --ambient-kpa 101.3 --out alt\n"
        "                                     a model that holds at other altitudes; then\n"
        "                                     diagd replay mountain.log --model alt.npz --ambient-kpa 84.5\n"
        "  diagd train --healthy drive1.log --ambient-kpa 101.3 --ambient-degc 24 --out amb\n"
        "                                     and other ambient temperatures; then\n"
        "                                     diagd replay winter.log --model amb.npz --ambient-degc -5\n\n"
        "Healthy logs: dealt into two folds, each judging the structures fitted on the other;\n"
        "the thresholds come from the chosen model's free-running residuals over all of them.\n"
        "Too little healthy driving for the threshold fit, or fault runs in an operating range\n"
        "the healthy logs do not cover, stop training with one line saying what is missing.\n\n"
        + exit_codes(),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--healthy", required=True, nargs="+", metavar="LOG", help="fault-free log(s)")
    p.add_argument(
        "--faults", nargs="+", metavar="LOG", help="labelled fault log(s) for the classifier"
    )
    p.add_argument("--truth", nargs="+", metavar="CSV", help="truth CSV for each --faults log")
    p.add_argument(
        "--preset",
        choices=("paper", "default"),
        default="default",
        help="'default': the shipped model's form (one network per channel on its own "
        "increment, lags chosen on validation data); 'paper': the paper's form and settings "
        "exactly, for comparison (docs/method.md) (default: default)",
    )
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="MODEL",
        help="output model (.npz; .json beside it)",
    )
    p.add_argument(
        "--dbc",
        type=Path,
        help="CAN database of the logs (default: the shipped engine.dbc); the model keeps its "
        "SHA-256 and refuses any other DBC",
    )
    p.add_argument(
        "--signals",
        type=Path,
        metavar="FILE",
        help="signal map: which of the DBC's signals are speed, manifold pressure and "
        "temperature, throttle and fuel (docs/vehicles.md; `diagd signals suggest` drafts "
        "one); stored in the model (default: engine.dbc's map)",
    )
    p.add_argument(
        "--budget",
        type=int,
        default=DEFAULT_BUDGET,  # kept here so --help imports no numerics
        metavar="N",
        help="model structures to try (lags per channel, nodes, ridge), each judged by its "
        "free-running error on held-out healthy data (two folds; the 99th percentile after "
        "the detector's filter, where the thresholds sit; the MAE printed beside it); about 2 s "
        "each for 10 min of driving; 0 keeps the preset's structure",
    )
    p.add_argument(
        "--false-alarms-per-hour",
        type=float,
        default=0.1,
        metavar="R",
        help="thresholds calibrated on the healthy data (peaks over threshold, GPD tail) "
        "for R false-alarm episodes per hour of fault-free driving",
    )
    p.add_argument(
        "--fixed-thresholds",
        action="store_true",
        help="one threshold per side of each residual everywhere; by default they move with "
        "the operating point (8 x 8 cells of throttle and the model's predicted speed: wider "
        "where the healthy driving shows the model errs more or was sparse, narrower where "
        "it is well known; docs/method.md)",
    )
    add_ambient(p, training=True)
    p.add_argument(
        "--force",
        action="store_true",
        help="train even when the healthy data is too short or misses part of the operating "
        "range; the warning is stored in the model file and printed by diagd at start",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diagd.can.dbc import DbcError, load_database
    from diagd.can.logerrors import LogError
    from diagd.can.signalmap import SignalMapError, default_signal_map, load_signal_map
    from diagd.cli.evaluate import (
        TruthError,
        align_truth,
        detectability_lines,
        load_log,
        read_truth,
    )
    from diagd.diagnosis.ambient import AmbientError
    from diagd.diagnosis.calibrate import CalibrationError
    from diagd.diagnosis.train import (
        DefaultSettings,
        coverage_gaps,
        describe_config,
        train_diagnoser,
    )
    from diagd.schema import NO_FAULT

    faults = args.faults or []
    truths = args.truth or []
    if len(faults) != len(truths):
        print(
            f"diagd: error: give one --truth CSV per --faults log ({len(faults)} logs, "
            f"{len(truths)} truth files)",
            file=sys.stderr,
        )
        return 2
    from diagd.views.progress import Progress

    bar = Progress(len(args.healthy) + len(faults) + 1, "reading logs", unit="steps")
    try:
        smap = load_signal_map(args.signals) if args.signals else default_signal_map()
        smap.check_against(load_database(args.dbc))
        healthy = []
        for path in args.healthy:
            bar.update(label=f"reading {path}")
            arrays, _ = load_log([path], args.dbc, smap)
            if len(arrays) < 100:
                raise TruthError(f"{path}: only {len(arrays)} valid samples, need at least 100")
            healthy.append(arrays)
        labelled = []
        for path, tpath in zip(faults, truths, strict=True):
            bar.update(label=f"reading {path}")
            arrays, _ = load_log([path], args.dbc, smap)
            labels, _ = align_truth(
                arrays.time_s, tpath, read_truth(tpath), arrays.counter, smap.sample_time_s
            )
            labelled.append((arrays, labels))
        gaps = coverage_gaps(
            healthy, [a for a, _ in labelled], masks=[lab == NO_FAULT for _, lab in labelled]
        )
        coverage_warning = None
        if gaps:
            coverage_warning = (
                f"the fault runs visit {', '.join(gaps)}, which the healthy logs do not cover: "
                "record healthy driving there too"
            )
            if not args.force:
                raise TruthError(coverage_warning + " (or --force)")
        ambient_kpa, ambient_degc = args.ambient_kpa, args.ambient_degc
        if ambient_kpa is None and "ambient_kpa" in smap.roles:
            ambient_kpa = logged_ambient(healthy, "ambient_kpa")  # the map reads it: the logs'
        if ambient_degc is None and "ambient_degc" in smap.roles:
            ambient_degc = logged_ambient(healthy, "ambient_degc")
        bar.update(label=f"training ({args.preset} preset, {args.budget} structures)")
        diag, rep = train_diagnoser(
            healthy,
            labelled,
            preset=args.preset,
            settings=DefaultSettings(threshold_envelope=not args.fixed_thresholds),
            meta={"trained_from": [str(p) for p in args.healthy + faults]},
            budget=args.budget if args.preset != "paper" else 0,
            false_alarms_per_hour=args.false_alarms_per_hour if args.preset != "paper" else None,
            force=args.force,
            sample_time_s=smap.sample_time_s,
            ambient_kpa=ambient_kpa,
            ambient_degc=ambient_degc,
        )
        if args.signals:  # without: engine.dbc's map (null), so the shipped model rebuilds as is
            diag.signals = smap.to_dict()
            diag.meta["sample_time_s"] = smap.sample_time_s
        if coverage_warning:
            diag.meta.setdefault("warnings", []).append(
                coverage_warning + " (trained with --force)"
            )
        report = _detectability(diag, healthy, smap.sample_time_s)
        if report is not None:
            diag.meta["detectability"] = report
        out = diag.save(args.out, dbc_path=args.dbc)
        bar.close()
    except (LogError, DbcError, SignalMapError, TruthError, CalibrationError, AmbientError) as exc:
        bar.close()
        print(f"diagd: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"diagd: error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    mae = ", ".join(f"{v:.4f}" for v in rep.validation_mae)
    print(
        f"wrote {out} (+ .json): preset {rep.preset}, {rep.train_samples} training samples, "
        f"{rep.validation_samples} validation, {rep.fault_samples} labelled faulty; "
        f"validation free-running MAE (speed, pressure, temperature) {mae}; {rep.seconds:.2f} s"
    )
    for note in rep.notes:
        print(f"note: {note}")
    for note in ambient_notes(diag.ambient):
        print(f"note: {note}")
    if rep.selection is not None:
        sel = rep.selection
        print(
            f"structure: {describe_config(sel.config)}; cross-validated MAE "
            + ", ".join(f"{a:.4f} -> {b:.4f}" for a, b in zip(sel.start_mae, sel.mae, strict=True))
            + "; filtered error, 99th percentile, two folds (what the choice minimises) "
            + ", ".join(
                f"{a:.4f} -> {b:.4f}" for a, b in zip(sel.start_tail, sel.tail, strict=True)
            )
        )
        for c in sel.candidates:
            mark = "kept" if c.kept else "    "
            print(
                f"  {mark} {c.what:<34} MAE "
                + ", ".join(f"{v:.4f}" for v in c.mae)
                + "; p99 "
                + ", ".join(f"{v:.4f}" for v in c.tail)
            )
    if rep.calibration is not None:
        cal = rep.calibration
        print(
            f"thresholds for {cal.rate_per_hour:g} false alarms/h from {cal.hours * 60:.1f} min "
            "of healthy driving (the model's free-running residuals; GPD tail fit; 90 % interval"
            + ("; per unit of the operating cell's factor" if diag.envelope is not None else "")
            + _confirmation(diag)
            + "):"
        )
        for f in cal.fits:
            print(
                f"  {f.side:<15} {f.threshold:.4f} ({f.low:.4f}..{f.high:.4f}), "
                f"{f.peaks} episodes above {f.base:.4f}"
            )
        # the interval is the tail fit's; what other driving brings is not in it (measured over
        # 10 unseen hours: 0-2.2/h for 0.1/h on seven engines, docs/method.md, "Thresholds alone")
        print(
            f"note: the rate is extrapolated from {cal.hours * 60:.1f} min to "
            f"{1.0 / cal.rate_per_hour:g} h of driving, and driving unlike these logs can "
            "exceed it many times over: check it on hours of healthy logs (diagd evaluate)"
        )
    for line in detectability_lines(diag.meta.get("detectability"), where=""):
        print(line)
    for w in rep.warnings + ([] if not coverage_warning else [coverage_warning]):
        print(f"diagd: warning: {w}", file=sys.stderr)
    return 0


def ambient_notes(ambient=None) -> list[str]:
    """What the model knows of the ambient, a line each for pressure and temperature: a drive at another altitude moves the manifold
    pressure like a sensor fault (measured: a climb from 101.3 to 84.5 kPa over 20 minutes set a
    false P2279 at about 97 kPa, 400 m, with the model of `diagd train`), a day 10 K warmer the
    manifold temperature (bench/ambient.py --temperature)."""
    notes = []
    if ambient is not None and ambient.ref_kpa is not None:
        notes.append(
            f"trained for other altitudes: the manifold pressure is referred to "
            f"{ambient.ref_kpa:.1f} kPa; the run's ambient comes from the signal map's "
            "ambient_kpa, else from --ambient-kpa; a healthy drive at 1,500 m still raises "
            "some false alarms (docs/method.md, ambient pressure)"
        )
    else:
        notes.append(
            "ambient pressure not known (no [inputs] ambient_kpa in the signal map, no "
            "--ambient-kpa): the model holds for the altitude it was "
            "trained at; about 400 m higher or lower moves the manifold pressure like a fault "
            "(train with --ambient-kpa for other altitudes; docs/method.md, ambient pressure)"
        )
    if ambient is not None and ambient.ref_degc is not None:
        notes.append(
            f"trained for other ambient temperatures: the manifold temperature is referred to "
            f"{ambient.ref_degc:.1f} degC; the run's comes from the signal map's ambient_degc, "
            "else from --ambient-degc (docs/method.md, ambient temperature)"
        )
    else:
        notes.append(
            "ambient temperature not known (no [inputs] ambient_degc in the signal map, no "
            "--ambient-degc): the model holds for the ambient temperature it was trained at; "
            "a day 10 K warmer or colder moves the manifold temperature like a fault (train "
            "with --ambient-degc; docs/method.md, ambient temperature)"
        )
    return notes


def logged_ambient(healthy, name: str) -> float:
    """The healthy logs' median ambient pressure (kPa) or temperature (degC): their ``name``
    (``ambient_kpa``, ``ambient_degc``) samples within the plausible range."""
    import numpy as np

    from diagd.cli.evaluate import TruthError
    from diagd.diagnosis.ambient import AMBIENT_DEGC_RANGE, AMBIENT_KPA_RANGE

    lo, hi = AMBIENT_KPA_RANGE if name == "ambient_kpa" else AMBIENT_DEGC_RANGE
    parts = [getattr(a, name) for a in healthy if getattr(a, name, None) is not None]
    amb = np.concatenate(parts) if parts else np.empty(0)
    amb = amb[(amb >= lo) & (amb <= hi)]
    if not len(amb):
        raise TruthError(
            f"the signal map reads {name}, but no healthy log has a value in {lo:g}..{hi:g}"
        )
    return float(np.median(amb))


def _detectability(diag, healthy, sample_time_s: float) -> dict | None:
    """The detectability estimate on the last healthy run's last third, as JSON (the model learnt
    it too; its free-running residuals are not optimistic there: tests/diagnosis/
    test_own_residuals.py)."""
    from diagd.diagnosis.detectability import DetectabilityError, estimate_detectability

    a = healthy[-1]
    n = len(a)
    k = int(round(n * 4000 / 6000))
    part = {f: getattr(a, f)[k:] for f in ("time_s", "throttle_deg", "fuel_gps", "speed_rpm",
                                           "map_kpa", "mat_degc", "counter")}  # fmt: skip
    try:
        rep = estimate_detectability(
            diag.model, diag.detector, part, warmup_samples=diag.warmup_samples,
            sample_time_s=sample_time_s, envelope=diag.envelope,
        )  # fmt: skip
    except DetectabilityError:
        return None
    return {
        "samples": rep.samples,
        "magnitudes": list(rep.magnitudes),
        "channels": [
            {"channel": c.channel, "p99": c.p99, "threshold": c.threshold, "side": c.side,
             "min_fault": c.min_fault, "delay_s": c.delay_s}
            for c in rep.channels
        ],
    }  # fmt: skip


def _confirmation(diag) -> str:
    """The thresholds' confirmation rule, for the calibration's heading ('' when at once)."""
    k = diag.detector.confirm_samples
    if k <= 1:
        return ""
    return f"; a detection confirmed after {k} alarms in a row, {k * diag.sample_time_s:g} s"
