"""`diagd report TRACE.csv [--truth CSV] [--log LOG] [--model M] --out DIR`: PNG figures of a run.

Like the paper's Figures 7 to 12: the three filtered residuals with their detection thresholds
and the injected fault windows shaded, the combined residual (eq. 9) with its threshold, the
five classifier outputs with the isolation threshold, and the per-sample confusion matrix.
Needs matplotlib (``pip install 'diagd[plot]'``).
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diagd.cli.options import DBC_HELP, HelpFormatter
from diagd.errors import DiagdError
from diagd.schema import (
    CHANNELS,
    FAULTS,
    NO_FAULT,
    RESIDUAL_UNITS,
    SAMPLE_TIME_S,
    TRACE_COLUMNS,
)

EPILOG = """\
examples:
  diagd demo --out demo
  diagd report demo/trace.csv --truth demo/truth.csv --log demo/bus.log --out demo/figures

Figures written (PNG):
  residuals.png             filtered residuals and thresholds (paper Fig. 8), fault windows shaded
  residuals_unfiltered.png  the same before filtering (Fig. 7); needs --log
  combined.png              combined residual and its threshold (Fig. 9), detected samples marked
  classifier.png            the five classifier outputs and the 0.5 threshold (Fig. 12); with
                            --log all five outputs (the model re-run on the log), without it only
                            the isolated fault's confidence, which is all a trace holds
  confusion.png             per-sample confusion matrix over fault-present samples; needs --truth
Thresholds come from the model file (--model, default the shipped one): use the model that
produced the trace.
"""

MISSING_MATPLOTLIB = "diagd report needs matplotlib: pip install 'diagd[plot]'"


class ReportInputError(DiagdError):
    """A trace, truth or log file cannot be used; the message names the file and the problem."""


@dataclass
class Trace:
    """The --trace CSV as arrays (one row per sample)."""

    path: Path
    sample: np.ndarray  # int (N,)
    time_s: np.ndarray  # (N,) timestamp of the sample in the log, s
    residuals: np.ndarray  # (N, 3) filtered, scaled, CHANNELS order
    combined: np.ndarray  # (N,)
    detected: np.ndarray  # bool (N,)
    fault: np.ndarray  # object (N,)
    confidence: np.ndarray  # (N,)
    elapsed_s: np.ndarray  # (N,) s since the log's first frame (the truth CSV's base)

    def __len__(self) -> int:
        return len(self.sample)


def read_trace(path: str | Path) -> Trace:
    """Parse and check a --trace CSV; raises ReportInputError naming the file (and line)."""
    p = Path(path)
    if not p.exists():
        raise ReportInputError(f"trace file {p} does not exist")
    if p.is_dir():
        raise ReportInputError(f"trace file {p} is a directory, not a CSV file")
    try:
        fh = p.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise ReportInputError(f"cannot read trace file {p}: {exc.strerror or exc}") from None
    valid_faults = {*FAULTS, NO_FAULT}
    cols: list[list] = [[] for _ in TRACE_COLUMNS]
    elapsed: list[float] = []
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader, None)
            if header is None:
                raise ReportInputError(f"trace file {p} is empty (want a diagd --trace CSV)")
            got = tuple(h.strip() for h in header)
            ncols = len(got)  # traces from before elapsed_s and the physical columns: nine
            el_col = got.index("elapsed_s") if "elapsed_s" in got else None
            if got[: len(TRACE_COLUMNS)] != TRACE_COLUMNS:
                missing = [c for c in TRACE_COLUMNS if c not in got]
                what = f"missing {', '.join(missing)}" if missing else "columns out of order"
                raise ReportInputError(
                    f"{p}:1: not a diagd --trace CSV ({what}); header must be "
                    f"{','.join(TRACE_COLUMNS)}, got {','.join(header)[:100]!r}"
                )
            for line, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) != ncols:
                    raise ReportInputError(f"{p}:{line}: expected {ncols} columns, got {len(row)}")
                try:
                    vals = (
                        int(row[0]),
                        float(row[1]),
                        float(row[2]),
                        float(row[3]),
                        float(row[4]),
                        float(row[5]),
                        int(row[6]),
                        row[7],
                        float(row[8]),
                    )
                except ValueError:
                    raise ReportInputError(
                        f"{p}:{line}: a value is not a number ({','.join(row)[:80]!r})"
                    ) from None
                if vals[7] not in valid_faults:
                    raise ReportInputError(f"{p}:{line}: unknown fault {vals[7][:30]!r}")
                if vals[6] not in (0, 1):
                    raise ReportInputError(f"{p}:{line}: detected must be 0 or 1")
                for c, v in zip(cols, vals, strict=True):
                    c.append(v)
                if el_col is not None:
                    try:
                        elapsed.append(float(row[el_col]))
                    except ValueError:
                        raise ReportInputError(f"{p}:{line}: elapsed_s is not a number") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ReportInputError(f"{p}: not a readable CSV file ({exc})") from None
    if not cols[0]:
        raise ReportInputError(f"{p}: no sample rows after the header")
    sample = np.array(cols[0], dtype=np.int64)
    if (np.diff(sample) <= 0).any():
        bad = int(np.flatnonzero(np.diff(sample) <= 0)[0]) + 3
        raise ReportInputError(f"{p}:{bad}: sample numbers must increase")
    return Trace(
        path=p,
        sample=sample,
        time_s=np.array(cols[1]),
        residuals=np.column_stack([cols[2], cols[3], cols[4]]),
        combined=np.array(cols[5]),
        detected=np.array(cols[6], dtype=bool),
        fault=np.array(cols[7], dtype=object),
        confidence=np.array(cols[8]),
        elapsed_s=np.array(elapsed) if elapsed else np.array(cols[1]) - cols[1][0],
    )


def warming_up(trace: Trace, warmup_samples: int, gap_s: float = 0.5) -> np.ndarray:
    """Samples the diagnoser flags as warming up: the first ``warmup_samples`` after the start,
    after each new operation cycle (``elapsed_s`` back to 0) and after a silence over
    ``gap_s`` (the model restarts there)."""
    n = len(trace)
    starts = [0]
    if n > 1:
        back = np.flatnonzero(np.diff(trace.elapsed_s) < 0) + 1
        gaps = np.flatnonzero(np.diff(trace.time_s) > gap_s) + 1
        starts += sorted(set(back.tolist()) | set(gaps.tolist()))
    warm = np.zeros(n, dtype=bool)
    for a in starts:
        warm[a : a + max(int(warmup_samples), 0)] = True
    return warm


def truth_for_trace(trace: Trace, truth_path: str | Path) -> tuple[np.ndarray, str]:
    """Per-row truth labels of the trace, and how they were matched.

    A trace recorded in real time (20 ms between samples) is matched by timestamp, as
    ``diagd evaluate`` does, so samples lost on the bus do not shift the truth; a trace from a
    faster-than-real-time run (``diagd demo``) or a replay of one is matched by sample number.
    """
    from diagd.cli.evaluate import TruthError, align_truth, read_truth

    try:
        truth = read_truth(truth_path)
    except TruthError as exc:
        raise ReportInputError(str(exc)) from None
    t_samples, labels, _ = truth
    dt = float(np.median(np.diff(trace.time_s))) if len(trace) > 1 else 0.0
    if abs(dt - SAMPLE_TIME_S) < 0.2 * SAMPLE_TIME_S:
        try:
            lab, _ = align_truth(trace.time_s, truth_path, truth)
        except TruthError as exc:
            raise ReportInputError(str(exc)) from None
        return lab, "by timestamp"
    pos = np.searchsorted(t_samples, trace.sample)
    ok = (pos < len(t_samples)) & (t_samples[np.minimum(pos, len(t_samples) - 1)] == trace.sample)
    if not ok.all():
        bad = int(trace.sample[np.flatnonzero(~ok)[0]])
        raise ReportInputError(
            f"{truth_path}: no truth row for trace sample {bad} (the truth has "
            f"{len(t_samples)} rows); is it the truth file of this run?"
        )
    return labels[pos], "by sample number"


def rerun(trace: Trace, log_paths, diagnoser, dbc=None):
    """Re-run the diagnoser on the trace's log.

    Returns (VerdictArrays, mismatch): mismatch is "" when the re-run reproduces the trace (the
    same run through the same model: residuals to the trace's printed precision, and the same
    detections and isolations), else a short description of what differs.
    """
    from diagd.can.dbc import DbcError
    from diagd.can.logerrors import LogError
    from diagd.can.signalmap import SignalMapError
    from diagd.cli.evaluate import gap_restarts, load_log

    try:
        arrays, _ = load_log(log_paths, dbc, diagnoser.signals)
    except (LogError, DbcError, SignalMapError) as exc:
        raise ReportInputError(str(exc)) from None
    names = ", ".join(map(str, log_paths))
    if len(arrays) != len(trace):
        raise ReportInputError(
            f"{names} decodes to {len(arrays)} samples but trace {trace.path} has {len(trace)} "
            "rows; is it the log of this trace?"
        )
    v = diagnoser.run(arrays, restarts=gap_restarts(arrays.time_s))
    diffs = []
    # The trace prints 6 significant digits: more than that is another engine model or run.
    d_re = float(np.max(np.abs(v.combined - trace.combined)))
    if d_re > 1e-4 * max(1.0, float(np.max(trace.combined))):
        diffs.append(f"combined residual differs by up to {d_re:.3g}")
    n_det = int((v.detected != trace.detected).sum())
    if n_det:
        diffs.append(f"detection differs on {n_det} samples")
    n_iso = int((v.fault != trace.fault).sum())
    if n_iso:
        diffs.append(f"isolated fault differs on {n_iso} samples")
    return v, "; ".join(diffs)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="PNG figures of a run (residuals, thresholds, classifier, confusion matrix)",
        description=(
            "PNG figures of a diagnosed run, like the paper's Figures 7 to 12. "
            "Needs matplotlib: pip install 'diagd[plot]'."
        ),
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "trace", type=Path, metavar="TRACE.csv", help="a --trace CSV (diagd replay/demo)"
    )
    p.add_argument("--truth", type=Path, metavar="CSV", help="its truth CSV: shade fault windows")
    p.add_argument(
        "--log",
        nargs="+",
        type=Path,
        metavar="LOG",
        help="the log the trace came from: re-run the model for all five classifier outputs",
    )
    p.add_argument("--model", type=Path, help="model file for thresholds (default: shipped)")
    p.add_argument("--dbc", type=Path, help=DBC_HELP)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the PNGs")
    p.add_argument("--quiet", "-q", action="store_true", help="print only errors")
    p.set_defaults(func=run)


def _err(msg: str) -> int:
    print(f"diagd report: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from diagd.views import plots

    try:
        plots.require_matplotlib()
    except plots.PlotUnavailable:
        print(MISSING_MATPLOTLIB, file=sys.stderr)
        return 2
    from diagd.diagnosis.modelfile import ModelFileError
    from diagd.diagnosis.pipeline import Diagnoser

    try:
        trace = read_trace(args.trace)
        labels, how = (None, "")
        if args.truth is not None:
            labels, how = truth_for_trace(trace, args.truth)
        diag = Diagnoser.from_file(args.model, dbc_path=args.dbc)
        verdicts, mismatch = (None, "")
        if args.log:
            verdicts, mismatch = rerun(trace, args.log, diag, args.dbc)
    except ReportInputError as exc:
        return _err(str(exc))
    except ModelFileError as exc:
        return _err(f"model: {exc}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _err(f"cannot create output folder {args.out}: {exc.strerror or exc}")

    model_name = str(args.model) if args.model else "the shipped default model"
    notes: list[str] = []
    if how:
        notes.append(f"truth matched {how}")
    if mismatch:
        print(
            f"diagd report: warning: re-running {model_name} on the log does not reproduce the "
            f"trace ({mismatch}): was the trace made with another model? The unfiltered-residual "
            "and classifier figures show the re-run; the thresholds drawn are this model's",
            file=sys.stderr,
        )
        notes.append("re-run differs from trace")
    cfg = diag.detector
    span = diag.model.scaling_.y_span
    phys = ", ".join(
        f"{c} +{h * k:.3g}/-{lo * k:.3g} {u}"
        for c, h, lo, k, u in zip(CHANNELS, cfg.hi, cfg.lo, span, RESIDUAL_UNITS, strict=True)
    )
    sub = f"{trace.path.name}; thresholds from {model_name}: {phys}"
    x = trace.sample
    written: list[Path] = []

    def put(fig, name: str) -> None:
        written.append(plots.save(fig, args.out / name))

    put(
        plots.residuals_figure(x, trace.residuals, cfg.hi, cfg.lo, labels, subtitle=sub),
        "residuals.png",
    )
    if verdicts is not None:
        put(
            plots.residuals_figure(
                x,
                verdicts.raw_residuals,
                cfg.hi,
                cfg.lo,
                labels,
                filtered=False,
                subtitle=f"re-run of {model_name} on {', '.join(p.name for p in args.log)} "
                "(thresholds apply to the filtered residuals)",
            ),
            "residuals_unfiltered.png",
        )
    put(
        plots.combined_figure(
            x, trace.combined, cfg.combined, labels, trace.detected, subtitle=sub
        ),
        "combined.png",
    )
    threshold = diag.classifier.threshold if diag.classifier is not None else 0.5
    if verdicts is not None:
        csub = f"re-run of {model_name} on {', '.join(p.name for p in args.log)}"
        put(
            plots.classifier_figure(
                x, verdicts.class_outputs, threshold, labels, trace.fault, subtitle=csub
            ),
            "classifier.png",
        )
    else:
        put(
            plots.classifier_figure(
                x,
                None,
                threshold,
                labels,
                trace.fault,
                trace.confidence,
                subtitle=f"{trace.path.name}; give --log for all five outputs",
            ),
            "classifier.png",
        )
    if labels is not None:
        # The samples `diagd evaluate` scores: warm-up after each (re)start left out.
        scored = ~warming_up(trace, diag.warmup_samples)
        counts = plots.confusion_counts(labels[scored], trace.fault[scored])
        free = (labels == NO_FAULT) & scored
        fa = int((trace.detected & free).sum())
        fi = int(((trace.fault != NO_FAULT) & free).sum())
        csub = (
            f"{trace.path.name}; fault-free samples after warm-up: {int(free.sum())}, of them "
            f"detected {fa}, isolated to a fault {fi}"
        )
        if not args.quiet:
            print(
                f"scored {int(scored.sum())} samples (warm-up left out, as diagd evaluate): "
                f"{int(((labels != NO_FAULT) & scored).sum())} faulty, {int(free.sum())} "
                f"fault-free, {fa} false-alarm samples"
            )
        put(plots.confusion_figure(counts, subtitle=csub), "confusion.png")
    elif not args.quiet:
        print("no --truth given: no fault windows and no confusion matrix", file=sys.stderr)

    if not args.quiet:
        extra = f" ({'; '.join(notes)})" if notes else ""
        print(f"wrote {len(written)} figures to {args.out}{extra}:")
        for p in written:
            print(f"  {p}")
    return 0
