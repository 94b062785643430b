"""`diagd evaluate --log LOG --truth CSV [--model MODEL] [--json]`: score a model on a recorded run.

Prints the free-running MAE per channel (scaled, as the paper's Table 2), the per-sample true
detection rate, false alarm rate and isolation accuracy, the detection delay of every fault
event and the 5x5 confusion matrix (see ``diagd.diagnosis.metrics``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from diagd.cli.options import DBC_HELP, HelpFormatter, add_ambient, exit_codes, use_ambient
from diagd.errors import DiagdError
from diagd.schema import (
    CHANNELS,
    FAULTS,
    NO_FAULT,
    RESIDUAL_UNITS,
    SAMPLE_TIME_S,
    TRUTH_COLUMNS,
)

# A time gap longer than this between samples restarts the model, as the daemon does after a
# communication loss.
RESTART_GAP_S = 0.5


class TruthError(DiagdError):
    """A truth CSV is missing, malformed or does not match the log."""


def read_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample (int), fault labels (object), magnitude) from a ``sample,time_s,fault,magnitude`` CSV."""
    p = Path(path)
    try:
        fh = p.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise TruthError(f"cannot read truth file {p}: {exc.strerror or exc}") from None
    samples, labels, mags = [], [], []
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise TruthError(f"{p}: empty truth file") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise TruthError(f"{p}:1: not a CSV file ({exc})") from None
        if tuple(h.strip() for h in header) != TRUTH_COLUMNS:
            raise TruthError(
                f"{p}:1: header must be {','.join(TRUTH_COLUMNS)}, got {','.join(header)[:80]}"
            )
        valid = set(FAULTS) | {NO_FAULT}
        try:
            for line, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) != 4:
                    raise TruthError(f"{p}:{line}: expected 4 columns, got {len(row)}")
                try:
                    k, m = int(row[0]), float(row[3])
                except ValueError:
                    raise TruthError(
                        f"{p}:{line}: sample must be an integer and magnitude a number"
                    ) from None
                if row[2] not in valid:
                    raise TruthError(f"{p}:{line}: unknown fault {row[2][:30]!r}")
                samples.append(k)
                labels.append(row[2])
                mags.append(m)
        except (csv.Error, UnicodeDecodeError) as exc:
            raise TruthError(f"{p}: not a readable CSV ({exc})") from None
    if not samples:
        raise TruthError(f"{p}: no truth rows")
    s = np.array(samples)
    if (np.diff(s) <= 0).any():
        raise TruthError(f"{p}: sample numbers must increase")
    return s, np.array(labels, dtype=object), np.array(mags)


def sample_numbers(
    time_s: np.ndarray, counter: np.ndarray | None = None, sample_time_s: float = SAMPLE_TIME_S
) -> np.ndarray:
    """Sample number of each decoded sample, counting from 0 at the first.

    With alive counters (what a log decodes to) the counter steps decide, so a log recorded
    faster than real time (``diagd demo``) lines up with its truth as well as a real-time one;
    the time gap decides only gaps of 16 samples or more where it agrees with the counter, as
    in the diagnoser (``diagd.diagnosis.pipeline``). Without counters, time alone.
    """
    t = np.asarray(time_s, dtype=float)
    n = len(t)
    if n == 0:
        return np.zeros(0, dtype=int)
    dt = np.diff(t)
    by_time = np.maximum(np.rint(np.where(np.isfinite(dt), dt, 0.0) / sample_time_s), 1).astype(int)
    if counter is None:
        steps = by_time
    else:
        c = np.asarray(counter, dtype=int)
        by_ctr = np.diff(c) % 16
        by_ctr = np.where(by_ctr == 0, 16, by_ctr)  # same counter again: a full wrap
        agree = (by_time >= 16) & ((by_time - by_ctr) % 16 == 0)
        steps = np.where(agree, by_time, by_ctr)
    return np.concatenate(([0], np.cumsum(steps)))


def align_truth(
    time_s: np.ndarray, truth_path, truth, counter=None, sample_time_s: float = SAMPLE_TIME_S
) -> tuple[np.ndarray, np.ndarray]:
    """Truth label and magnitude for each decoded sample.

    The first decoded sample is taken as the first truth row; later samples are placed by
    :func:`sample_numbers` (so samples lost in the log leave their truth rows unused).
    """
    t_samples, labels, mags = truth
    idx = sample_numbers(time_s, counter, sample_time_s) + int(t_samples[0])
    pos = np.searchsorted(t_samples, idx)
    ok = (pos < len(t_samples)) & (t_samples[np.minimum(pos, len(t_samples) - 1)] == idx)
    if not ok.all():
        bad = int(np.flatnonzero(~ok)[0])
        raise TruthError(
            f"{truth_path}: no truth row for decoded sample {bad} (sample number {idx[bad]}); "
            "is it the truth file of this log?"
        )
    return labels[pos], mags[pos]


SETTLE_S = 3.0  # far_settled leaves out this long after each fault (150 samples of 20 ms)


def gap_restarts(time_s: np.ndarray, gap_s: float = RESTART_GAP_S) -> list[int]:
    """Sample indices after a time gap longer than gap_s."""
    return [int(i) + 1 for i in np.flatnonzero(np.diff(np.asarray(time_s)) > gap_s)]


def load_log(paths, dbc=None, signals=None):
    """Decode logs with diagd.can.bulk through the decoder the signal map calls for (a
    SignalMap, the plain data a model file stores, or None: engine.dbc's).

    :raises diagd.can.logerrors.LogError: unreadable, or (vehicle maps) no sample, naming why.
    :raises DbcError, SignalMapError: the DBC or the map."""
    from diagd.can.bulk import read_samples
    from diagd.can.dbc import load_database
    from diagd.can.logerrors import LogError
    from diagd.can.signalmap import SignalMap
    from diagd.can.sources import decoder_for, signal_map_of

    smap = signals if isinstance(signals, SignalMap) else signal_map_of(signals)
    decoder = decoder_for(load_database(dbc), smap)
    arrays, stats = read_samples([str(p) for p in paths], decoder=decoder)
    why = decoder.why_no_samples()
    if why is not None:
        raise LogError(f"{', '.join(map(str, paths))}: no sample: {why}")
    return arrays, stats


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score a model on a recorded log against its ground truth",
        description=__doc__.split("\n")[0].split(": ", 1)[1],
        epilog="examples:\n  diagd evaluate run.log --truth truth.csv\n"
        "  diagd evaluate run.log --truth truth.csv --model my.npz --json\n\n"
        "Times are engine time: seconds since the log's first sample (the truth CSV's base).\n\n"
        + exit_codes(),
        formatter_class=HelpFormatter,
    )
    p.add_argument("logs", nargs="*", metavar="LOG", help="candump log(s) of one run")
    p.add_argument(
        "--log", nargs="+", metavar="LOG", dest="log_opt", help="the same, as an option (older)"
    )
    p.add_argument(
        "--truth", required=True, metavar="CSV", help="its truth CSV (virtual-ecu record --truth)"
    )
    p.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    p.add_argument("--dbc", type=Path, help=DBC_HELP)
    p.add_argument("--json", action="store_true", help="print the scores as JSON")
    add_ambient(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diagd.can.dbc import DbcError
    from diagd.can.logerrors import LogError
    from diagd.can.signalmap import SignalMapError
    from diagd.diagnosis.metrics import format_report, score
    from diagd.diagnosis.modelfile import ModelFileError
    from diagd.diagnosis.pipeline import Diagnoser

    logs = list(args.logs) + list(args.log_opt or [])
    if not logs:
        print("diagd: error: evaluate needs a LOG (see diagd evaluate --help)", file=sys.stderr)
        return 2
    try:
        diag = Diagnoser.from_file(args.model, dbc_path=args.dbc)
        arrays, stats = load_log(logs, args.dbc, diag.signals)
        if len(arrays) == 0:
            raise TruthError(f"no valid samples decoded from {', '.join(map(str, logs))}")
        st = diag.sample_time_s  # the model's diagnosis period (its signal map's sample_time)
        labels, mags = align_truth(
            arrays.time_s, args.truth, read_truth(args.truth), arrays.counter, st
        )
    except (ModelFileError, LogError, DbcError, SignalMapError, TruthError) as exc:
        print(f"diagd: error: {exc}", file=sys.stderr)
        return 2
    note = use_ambient(diag, args.ambient_kpa, args.ambient_degc)
    if note:
        print(f"diagd: note: {note}", file=sys.stderr)
    verdicts = diag.run(arrays, restarts=gap_restarts(arrays.time_s))
    # Delays in engine time (sample numbers), right also for a log recorded faster than real time.
    engine_t = sample_numbers(arrays.time_s, arrays.counter, st) * st
    verdicts = dataclasses.replace(verdicts, time_s=engine_t)
    s = score(verdicts, labels, mags, settle_samples=round(SETTLE_S / st))
    s["model"] = {
        "preset": diag.preset,
        "path": str(args.model) if args.model else "(shipped default)",
    }
    span = diag.model.scaling_.y_span
    s["units"] = dict(zip(CHANNELS, RESIDUAL_UNITS, strict=True))
    s["mae_physical"] = {c: s["mae"][c] * float(k) for c, k in zip(CHANNELS, span, strict=True)}
    s["thresholds_physical"] = {
        c: {"hi": float(h * k), "lo": float(lo * k)}
        for c, h, lo, k in zip(CHANNELS, diag.detector.hi, diag.detector.lo, span, strict=True)
    }
    if diag.envelope is not None:  # the thresholds above are per unit of the cell's factor
        s["threshold_envelope"] = diag.envelope.to_dict()
    for ev in s["events"]:
        ev["start_s"] = ev["start"] * st  # engine time since the first sample
    if diag.meta.get("detectability"):
        s["detectability"] = diag.meta["detectability"]
    warning = truth_mismatch(s, len(arrays), len(read_truth(args.truth)[0]))
    if warning:
        s["warning"] = warning
        print(f"diagd: warning: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(f"model: {s['model']['path']} (preset {diag.preset}); {len(arrays)} samples")
        if diag.envelope is not None:
            print(f"model: {diag.envelope.describe()}")
        print(format_report(s))
        print(
            "in physical units: free-running MAE "
            + ", ".join(
                f"{c} {s['mae_physical'][c]:.3g} {u}"
                for c, u in zip(CHANNELS, RESIDUAL_UNITS, strict=True)
            )
            + "; thresholds "
            + ", ".join(
                f"{c} +{t['hi']:.3g}/-{t['lo']:.3g} {u}"
                for (c, t), u in zip(s["thresholds_physical"].items(), RESIDUAL_UNITS, strict=True)
            )
        )
        for ev in s["events"]:
            print(f"  {ev['fault']:<13s} starts at t={ev['start_s']:.2f} s")
        for line in detectability_lines(s.get("detectability")):
            print(line)
    return 0


def detectability_lines(det: dict | None, where: str = ", from the model file") -> list[str]:
    """The model file's detectability estimate (``diagd train`` made it), as printed lines."""
    if not det:
        return []
    out = [f"detectability (sensor faults injected into healthy data{where}):"]
    for ch in det["channels"]:
        m, d = ch["min_fault"], ch.get("delay_s")
        out.append(
            f"  {ch['channel']:<12} smallest fault detected "
            + ("none up to 20 %" if m is None else f"{m:.0%}")
            + ("" if m is None or d is None else f" after {d:.2f} s (median)")
            + f", healthy p99 at {ch['p99'] / ch['threshold']:.0%} of its threshold"
        )
    return out


def truth_mismatch(s: dict, n_samples: int, n_truth: int) -> str | None:
    """A warning when the truth CSV does not look like this log's: far more or fewer rows than
    decoded samples, or faults in the truth that the model never sees while it alarms on the
    truth's fault-free samples (another run's truth)."""
    if n_truth and abs(n_truth - n_samples) > max(50, 0.05 * n_truth):
        return (
            f"the truth CSV has {n_truth} rows but the log decodes to {n_samples} samples: "
            "do they belong together?"
        )
    far, tdr = s.get("far") or 0.0, s.get("tdr") or 0.0
    if s["faulty_samples"] and tdr < 0.05:
        return (
            f"the model detects {tdr:.1%} of the truth's {s['faulty_samples']} faulty samples "
            f"(and alarms on {far:.1%} of its fault-free ones): is it the truth of this log, "
            "and the model of this engine?"
        )
    return None
