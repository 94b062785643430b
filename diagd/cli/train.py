"""`diagd train --healthy LOG [--faults LOG --truth CSV] [--preset paper|default] --out MODEL`.

Decodes candump logs with the DBC, trains the independent engine model on the healthy log(s)
(the last third of each held out for validation and thresholds), the fault classifier on the
labelled fault log, and writes MODEL (.npz + .json).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a model file from recorded logs",
        description="Train the engine model, thresholds and fault classifier from candump logs.",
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
    p.add_argument("--dbc", type=Path, help="CAN database (default: the shipped engine.dbc)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diagd.can.dbc import DbcError
    from diagd.can.logerrors import LogError
    from diagd.cli.evaluate import TruthError, align_truth, load_log, read_truth
    from diagd.diagnosis.train import train_diagnoser

    faults = args.faults or []
    truths = args.truth or []
    if len(faults) != len(truths):
        print(
            f"diagd train: give one --truth CSV per --faults log ({len(faults)} logs, {len(truths)} truth files)",
            file=sys.stderr,
        )
        return 2
    from diagd.views.progress import Progress

    bar = Progress(len(args.healthy) + len(faults) + 1, "reading logs", unit="steps")
    try:
        healthy = []
        for path in args.healthy:
            bar.update(label=f"reading {path}")
            arrays, _ = load_log([path], args.dbc)
            if len(arrays) < 100:
                raise TruthError(f"{path}: only {len(arrays)} valid samples, need at least 100")
            healthy.append(arrays)
        labelled = []
        for path, tpath in zip(faults, truths, strict=True):
            bar.update(label=f"reading {path}")
            arrays, _ = load_log([path], args.dbc)
            labels, _ = align_truth(arrays.time_s, tpath, read_truth(tpath), counter=arrays.counter)
            labelled.append((arrays, labels))
        bar.update(label=f"training ({args.preset} preset)")
        diag, rep = train_diagnoser(
            healthy,
            labelled,
            preset=args.preset,
            meta={"trained_from": [str(p) for p in args.healthy + faults]},
        )
        out = diag.save(args.out, dbc_path=args.dbc)
        bar.close()
    except (LogError, DbcError, TruthError) as exc:
        bar.close()
        print(f"diagd train: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"diagd train: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    mae = ", ".join(f"{v:.4f}" for v in rep.validation_mae)
    print(
        f"wrote {out} (+ .json): preset {rep.preset}, {rep.train_samples} training samples, "
        f"{rep.validation_samples} validation, {rep.fault_samples} labelled faulty; "
        f"validation free-running MAE (speed, pressure, temperature) {mae}; {rep.seconds:.2f} s"
    )
    for note in rep.notes:
        print(f"note: {note}")
    return 0
