"""`diagd replay LOG...`: the daemon's pipeline on recorded logs, as fast as it can go."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from diagd.cli.options import DBC_HELP, HelpFormatter, add_ambient, exit_codes
from diagd.dtc.status import STATUS_REPORTED, status_names
from diagd.views.status_text import STATUS_LEGEND, status_short

EPILOG = """\
examples:
  diagd replay run.log --trace trace.csv         score it later against a truth CSV
  candump -L can0 | diagd replay - --events -    live from a pipe, events on stdout
  diagd replay a.log b.asc c.blf --strict        stop (exit 2) at the first bad line

Formats: candump -L (.log, or '-' for stdin), parsed line by line; .asc .blf .csv .trc .mf4 .db
(and .gz) through python-can. Replay keeps DTCs in memory unless --store is given.

Several logs, or one log whose time stamps go back (`cat a.log b.log`), are several drives:
each file and each backward jump starts a new operation cycle (the model restarts from the
measurements, the DTC memory carries over, one line on stderr says where). Bulk (the default
for files) and --stream give the same DTCs, trace and events.

""" + exit_codes()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="diagnose recorded CAN logs (candump -L and python-can formats)",
        description="Run the full diagnosis (decoder, model, detector, classifier, DTCs) on logs.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="log file(s), or - for standard input")
    p.add_argument("--trace", help="write one CSV row per sample here ('-': stdout)")
    p.add_argument("--events", help="append events as JSON lines here ('-': stdout)")
    p.add_argument("--strict", action="store_true", help="stop at the first bad line, exit 2")
    p.add_argument(
        "--keep-going",
        action="store_true",
        help="a file that is not a CAN log is a warning, not an error: go on with the others",
    )
    p.add_argument("--dbc", type=Path, help=DBC_HELP)
    p.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    p.add_argument("--store", type=Path, help="persist DTCs to this SQLite file (default: memory)")
    p.add_argument(
        "--stream",
        action="store_true",
        help="process frame by frame as the live daemon does (default for '-'; files are "
        "processed in bulk, same results, several times faster)",
    )
    add_ambient(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no summary, only errors")
    p.set_defaults(func=run, exit_at_once=True)  # it closes what it opens (diagd.cli.main)


# The thread counts OpenBLAS (numpy's BLAS) reads when it loads; any of them set: the user's.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def _one_blas_thread() -> None:
    """One BLAS thread for this process, unless the user chose (or numpy is loaded already).

    A replay's matrix products are small (8,192 x 7 by 7 x 50 for the classifier): OpenBLAS's
    threads hand them out and wait for each other, which on a shared 2-core machine cost
    3-4x the products themselves (measured: the in-process replay of 200,000 frames 0.80 s
    with them, 0.45-0.52 s without, at load 2-3). Each product's values are the same either
    way (the threads split the rows and columns, not the sums)."""
    if "numpy" not in sys.modules and not any(os.environ.get(v) for v in _BLAS_THREADS):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


def run(args: argparse.Namespace) -> int:
    _one_blas_thread()
    from diagd.can.logerrors import LogError, LogLineError
    from diagd.cli.components import build_components, make_session
    from diagd.runtime.bulk_replay import replay_batch
    from diagd.runtime.events import EventLog
    from diagd.runtime.replay import ReplayInterrupted, replay
    from diagd.runtime.trace import TraceWriter
    from diagd.views.progress import Progress

    parts = build_components(args, store_default=False, cached_dbc=True)
    spans = parts["diagnoser"].model.scaling_.y_span
    grid = getattr(parts["decoder"], "sample_time_s", None)  # a vehicle map's sampling grid
    trace = TraceWriter(args.trace, spans=spans, grid_s=grid) if args.trace else None
    events = EventLog(args.events)
    session = make_session(parts, events)

    def warn(rec: dict[str, Any]) -> None:
        if rec["event"] == "second_sender" and not args.quiet:
            print(f"diagd: warning: at {rec['time_s']:.3f} s {rec['what']}", file=sys.stderr)
        elif rec["event"] == "store_write_failed" and rec["failures"] == 1:
            print(f"diagd: error: {rec['error']} (DTCs kept in memory, retried)", file=sys.stderr)

    events.subscribe(warn)
    parts["dtc"].start_operation_cycle()
    t0 = time.perf_counter()
    rc = 0
    summary = None

    def on_cycle(info: dict[str, Any]) -> None:
        if not args.quiet:
            print(
                f"diagd: {info['file']}: new operation cycle at {info['time_s']:.6f} s "
                f"({info['reason']}; model restarted, DTC memory kept)",
                file=sys.stderr,
            )

    try:
        # a vehicle's map is sampled on a grid frame by frame (MappedDecoder): streaming only
        bulk = not args.stream and "-" not in args.logs and parts["decoder"].bulk_replay
        with Progress(
            None, "replay", unit="frames", enabled=None if not args.quiet else False
        ) as bar:
            kw = dict(trace=trace, strict=args.strict, on_cycle=on_cycle)
            if bulk:
                summary = replay_batch(args.logs, session, progress=bar, **kw)
            else:
                summary = replay(args.logs, session, progress=bar.update, **kw)
    except LogLineError as exc:
        print(f"diagd: error: {exc}", file=sys.stderr)
        rc = 2
    except LogError as exc:
        print(f"diagd: error: {exc}", file=sys.stderr)
        rc = 2
    except ReplayInterrupted as exc:
        s = exc.summary
        kept = f"; trace {args.trace} holds all {trace.rows} rows" if trace is not None else ""
        print(
            f"diagd: interrupted after {s.frames} frames ({s.samples} samples diagnosed){kept}"
            f"; DTC memory {'saved' if parts['store'] is not None else 'in memory only'}",
            file=sys.stderr,
        )
        rc = 130
    finally:
        if trace is not None:
            trace.close()
        if not parts["dtc"].flush():  # every DTC change written, or a loud failure
            print(
                f"diagd: error: {parts['dtc'].last_persist_error}; the DTC store lacks the "
                "latest changes",
                file=sys.stderr,
            )
            rc = rc or 1
        if parts["store"] is not None:
            parts["store"].close()
        events.close()
    if summary is None or rc == 130:
        return rc
    problem = _input_problem(summary, parts, keep_going=args.keep_going)
    if problem:
        print(f"diagd: error: {problem}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    records = [r for r in parts["dtc"].records() if r.status & STATUS_REPORTED]
    if args.json:
        out = {
            "files": summary.files,
            "frames": summary.frames,
            "samples": summary.samples,
            "bad_lines": summary.bad_lines,
            "cycles": 1 + len(summary.cycles),
            "decoder": summary.decoder,
            "wall_s": round(wall, 3),
            # detections isolated as another fault in a fault's tail, counted for that fault
            "dtc_tail_results": parts["dtc"].tail_results,
            "dtcs": [
                {
                    "code": r.code,
                    "status": r.status,
                    "bits": list(status_names(r.status)),
                    "occurrence": r.occurrence,
                }
                for r in records
            ],
        }
        print(json.dumps(out))
    elif not args.quiet:
        _print_summary(summary, records, wall, parts["dtc"].tail_results)
    return rc


def _input_problem(summary, parts, *, keep_going: bool) -> str | None:
    """Why the input cannot be diagnosed (one line), or None. A file with bad lines and no
    frame at all is not a CAN log; logs without one complete sample hold no engine frames."""
    for fs in summary.per_file:
        if fs.frames == 0 and fs.bad_lines:
            msg = (
                f"{fs.path}: not a CAN log (no frame read; {fs.bad_lines} unreadable "
                f"record(s), from {fs.first_bad} on; logs are candump -L text or a python-can "
                "format: .asc .blf .csv .trc .mf4 .db)"
            )
            if not keep_going:
                return msg
            print(f"diagd: warning: {msg}; going on (--keep-going)", file=sys.stderr)
    if summary.samples:
        return None
    why = parts["decoder"].why_no_samples()
    if why is not None:  # a vehicle's map: which message or signal is missing, by name
        return f"no complete engine sample in {', '.join(summary.files)}: {why}"
    db = parts["db"]
    want = ", ".join(
        f"{m.name} (0x{m.frame_id:03X})"
        for m in (db.get_message_by_name(n) for n in parts["signals"].message_names)
    )
    if not summary.frames:
        held = "no frames at all"
    else:
        top = summary.frame_ids.most_common(8)
        held = f"{summary.frames} frames with IDs " + ", ".join(f"0x{i:X}" for i, _ in top)
        if len(summary.frame_ids) > len(top):
            held += f" and {len(summary.frame_ids) - len(top)} more"
    return (
        f"no complete engine sample in {', '.join(summary.files)}: it holds {held}; the DBC "
        f"expects {want} (wrong DBC (--dbc), wrong bus, or wrong file?)"
    )


def _print_summary(summary, records, wall: float, tail_results: int = 0) -> None:
    dec = summary.decoder
    rate = summary.frames / wall if wall > 0 else float("inf")
    cycles = 1 + len(summary.cycles)
    print(
        f"replayed {summary.frames} frames ({summary.samples} samples) from "
        f"{len(summary.files)} file(s), {cycles} operation cycle(s), in {wall:.2f} s "
        f"({rate:,.0f} frames/s)"
    )
    print(
        f"frames accepted {dec.get('accepted', 0)}, rejected {dec.get('rejected', 0)}, "
        f"ignored {dec.get('ignored', 0)}; bad lines {summary.bad_lines}"
    )
    for line in summary.bad_lines_shown[:5]:
        print(f"  {line}")
    if tail_results:
        print(
            f"fault tails: {tail_results} detections isolated as another fault while the engine "
            "settled after one were counted for that fault (docs/dtcs.md)"
        )
    if not records:
        print("DTCs: none")
        return
    print(f"{'DTC':<7} {'status':<6} {'occ':>3}  bits")
    for r in records:
        print(f"{r.code:<7} 0x{r.status:02X}   {r.occurrence:>3}  {status_short(r.status)}")
    print(f"({STATUS_LEGEND})")
