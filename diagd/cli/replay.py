"""`diagd replay LOG...`: the daemon's pipeline on recorded logs, as fast as it can go."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from diagd.dtc.status import STATUS_REPORTED, status_names
from diagd.views.status_text import STATUS_LEGEND, status_short

EPILOG = """\
examples:
  diagd replay run.log --trace trace.csv         score it later against a truth CSV
  candump -L can0 | diagd replay - --events -    live from a pipe, events on stdout
  diagd replay a.log b.asc c.blf --strict        stop (exit 2) at the first bad line

Formats: candump -L (.log, or '-' for stdin), parsed line by line; .asc .blf .csv .trc .mf4 .db
(and .gz) through python-can. Replay keeps DTCs in memory unless --store is given.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="diagnose recorded CAN logs (candump -L and python-can formats)",
        description="Run the full diagnosis (decoder, model, detector, classifier, DTCs) on logs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="log file(s), or - for standard input")
    p.add_argument("--trace", help="write one CSV row per sample here ('-': stdout)")
    p.add_argument("--events", help="append events as JSON lines here ('-': stdout)")
    p.add_argument("--strict", action="store_true", help="stop at the first bad line, exit 2")
    p.add_argument("--dbc", type=Path, help="CAN database (default: the shipped engine.dbc)")
    p.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    p.add_argument("--store", type=Path, help="persist DTCs to this SQLite file (default: memory)")
    p.add_argument(
        "--stream",
        action="store_true",
        help="process frame by frame as the live daemon does (default for '-'; files are "
        "processed in bulk, same results, several times faster)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--quiet", "-q", action="store_true", help="no summary, only errors")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diagd.can.logerrors import LogError, LogLineError
    from diagd.cli.live import build_components, make_session
    from diagd.runtime.events import EventLog
    from diagd.runtime.replay import replay, replay_batch
    from diagd.runtime.trace import TraceWriter
    from diagd.views.progress import Progress

    parts = build_components(args, store_default=False)
    events = EventLog(args.events)
    trace = TraceWriter(args.trace) if args.trace else None
    session = make_session(parts, events)
    parts["dtc"].start_operation_cycle()
    t0 = time.perf_counter()
    rc = 0
    try:
        bulk = not args.stream and "-" not in args.logs
        with Progress(
            None, "replay", unit="frames", enabled=None if not args.quiet else False
        ) as bar:
            if bulk:
                summary = replay_batch(
                    args.logs, session, trace=trace, strict=args.strict, progress=bar
                )
            else:
                summary = replay(
                    args.logs, session, trace=trace, strict=args.strict, progress=bar.update
                )
    except LogLineError as exc:
        print(f"diagd replay: {exc}", file=sys.stderr)
        rc = 2
        summary = None
    except LogError as exc:
        print(f"diagd replay: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if trace is not None:
            trace.close()
        parts["dtc"].flush()
        if parts["store"] is not None:
            parts["store"].close()
        events.close()
    if summary is None:
        return rc
    wall = time.perf_counter() - t0
    records = [
        r for r in parts["dtc"].records() if r.status & STATUS_REPORTED
    ]  # pending/confirmed/failed-since
    if args.json:
        out = {
            "files": summary.files,
            "frames": summary.frames,
            "samples": summary.samples,
            "bad_lines": summary.bad_lines,
            "decoder": summary.decoder,
            "wall_s": round(wall, 3),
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
        _print_summary(summary, records, wall)
    return rc


def _print_summary(summary, records, wall: float) -> None:
    dec = summary.decoder
    rate = summary.frames / wall if wall > 0 else float("inf")
    print(
        f"replayed {summary.frames} frames ({summary.samples} samples) from "
        f"{len(summary.files)} file(s) in {wall:.2f} s ({rate:,.0f} frames/s)"
    )
    print(
        f"frames accepted {dec.get('accepted', 0)}, rejected {dec.get('rejected', 0)}, "
        f"ignored {dec.get('ignored', 0)}; bad lines {summary.bad_lines}"
    )
    for line in summary.bad_lines_shown[:5]:
        print(f"  {line}")
    if not records:
        print("DTCs: none")
        return
    print(f"{'DTC':<7} {'status':<6} {'occ':>3}  bits")
    for r in records:
        print(f"{r.code:<7} 0x{r.status:02X}   {r.occurrence:>3}  {status_short(r.status)}")
    print(f"({STATUS_LEGEND})")
