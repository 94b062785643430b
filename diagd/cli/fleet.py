"""`diagd fleet LOG|GLOB|URL... --out RESULTS`: diagnose a fleet's logs on a Dask cluster."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from diagd.cli.options import DBC_HELP, HelpFormatter, add_ambient, exit_codes

EPILOG = """\
examples:
  diagd fleet 'uploads/*/*.log' --out results --vehicle-from '{vehicle}/{date}.log'
  diagd fleet s3://bucket/logs/ --out results --scheduler tcp://head:8786 --models models/
  diagd fleet 'uploads/*/*.log' --out results --ambients ambients.csv --ambient-degc 20
  diagd fleet-report results --out figures

One task per log, each replayed in bulk on a Dask worker (one log's frames in memory, about 60
bytes a frame). Results are Parquet datasets in RESULTS/ (logs, dtc_events, residuals; see
docs/fleet.md). A log that fails is a row with an error and the run goes on (exit 0); running
the same command again skips every log already done (by content SHA-256), so an interrupted
run resumes. Needs the fleet extra: pip install 'diagd[fleet]'.

Ambients (for a model trained with diagd train --ambient-kpa/--ambient-degc): --ambients CSV
gives them per vehicle or per log, header vehicle,log,ambient_kpa,ambient_degc (a row names a
vehicle or a log: its path or URL as listed, or its file name; an empty cell is not known), e.g.
  vehicle,log,ambient_kpa,ambient_degc
  van-07,,84.5,
  ,uploads/van-07/2026-12-01.log,,-4
A log takes each value from its own row, else its vehicle's, else --ambient-kpa/--ambient-degc;
the logs table keeps each log's (ambient_kpa, ambient_degc). A model trained without them
ignores them. A log already done is skipped whatever its ambient: use another RESULTS to
replay it with another.

""" + exit_codes()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fleet",
        help="diagnose many vehicles' logs on a Dask cluster, results as Parquet",
        description="Replay every log (local paths, globs, folders, fsspec URLs) on a Dask "
        "cluster and collect DTC events and per-minute residual statistics per vehicle.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument("logs", nargs="+", metavar="LOG|GLOB|URL", help="logs, globs, folders, URLs")
    p.add_argument("--out", required=True, type=Path, metavar="RESULTS", help="results folder")
    p.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    p.add_argument(
        "--models",
        type=Path,
        metavar="DIR",
        help="per-vehicle models: DIR/{vehicle}.npz where there is one, else --model",
    )
    p.add_argument("--dbc", type=Path, help=DBC_HELP)
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=_positive, metavar="N", help="local worker processes (default: cores)"
    )
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786"
    )
    p.add_argument(
        "--connect-timeout", type=float, default=10.0, metavar="S",
        help="seconds to wait for --scheduler to answer",
    )  # fmt: skip
    p.add_argument(
        "--vehicle-from",
        metavar="PATTERN",
        help="vehicle from the path's last segments, e.g. '{vehicle}/{date}.log' (default: the "
        "file's stem)",
    )
    p.add_argument(
        "--batch-logs", type=_positive, default=64, metavar="N",
        help="write a part file every N logs (and every 30 s)",
    )  # fmt: skip
    add_ambient(p, during="of every log (--ambients: per vehicle or log)")
    p.add_argument(
        "--ambients", type=Path, metavar="CSV",
        help="per-vehicle or per-log ambient pressure and temperature (below)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the run and summary as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress, no summary")
    p.set_defaults(func=run)


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return v


def run(args: argparse.Namespace) -> int:
    from diagd.fleet.deps import require

    require()
    from diagd.can.dbc import load_database
    from diagd.fleet import ambients, runner, sources, summary
    from diagd.fleet.diagnose import load_parts
    from diagd.fleet.store import ResultStore
    from diagd.views.progress import Progress

    def warn(msg: str) -> None:
        print(f"diagd: warning: {msg}", file=sys.stderr)

    pattern = sources.VehiclePattern(args.vehicle_from) if args.vehicle_from else None
    if args.dbc is not None:
        load_database(args.dbc)  # DbcError: one line, before any cluster starts
    parts = load_parts(args.model, args.dbc)  # ModelFileError likewise (per-vehicle: per log)
    models = sources.ModelChoice(args.model, args.models)
    fixed = ambients.Ambient(args.ambient_kpa, args.ambient_degc)
    table = ambients.AmbientTable(args.ambients, default=fixed)
    if parts.get("ambient") is None and table.gives_any:
        warn(
            "the ambients given are ignored for logs of the default model: it was not trained "
            "for another ambient (diagd train --ambient-kpa / --ambient-degc)"
        )
    dbc = sources.dbc_blob(args.dbc)
    logs = sources.expand_sources(args.logs, warn=warn)
    with ResultStore(args.out) as store:
        done, by_path = store.done_index()
        items = runner.plan(
            logs, pattern=pattern, models=models, dbc=dbc, done=done, by_path=by_path,
            ambients=table,
        )  # fmt: skip
        client, cluster = runner.connect(
            workers=args.workers, scheduler=args.scheduler, timeout_s=args.connect_timeout
        )
        try:
            threads = sum(client.nthreads().values())
            if not args.quiet:
                where = args.scheduler or "a local cluster"
                print(
                    f"diagd: fleet: {len(logs)} log(s) on {threads} worker thread(s) of "
                    f"{where}; results in {args.out}",
                    file=sys.stderr,
                )
            with Progress(
                len(logs), "fleet", unit="logs", enabled=False if args.quiet else None
            ) as bar:

                def on_result(st: runner.RunStats) -> None:
                    bar.update(st.results, label=f"fleet ({st.frames:,} frames)")

                stats = runner.run_fleet(
                    items, total=len(logs), client=client, store=store, done=done,
                    batch_logs=args.batch_logs, on_result=on_result,
                )  # fmt: skip
        finally:
            runner.close(client, cluster)
        if stats.interrupted:
            print(
                f"diagd: interrupted: {stats.written} log(s) of this run saved in {args.out} "
                f"({len(logs) - stats.results} not done); run the same command again to resume",
                file=sys.stderr,
            )
            return 130
        s = summary.summarize(store)
    if args.json:
        print(json.dumps({"run": _run_dict(stats), "summary": s}, default=str))
    elif not args.quiet:
        for line in _run_lines(stats):
            print(line)
        for line in summary.summary_lines(s):
            print(line)
    return 0


def _run_dict(st: Any) -> dict[str, Any]:
    return {
        "logs": st.total,
        "diagnosed": st.diagnosed,
        "failed": st.failed,
        "skipped": st.skipped,
        "duplicates": st.duplicates,
        "frames": st.frames,
        "samples": st.samples,
        "wall_s": round(st.wall_s, 3),
        "threads": st.threads,
        "errors": st.errors,
    }


def _run_lines(st: Any) -> list[str]:
    rate = st.frames / st.wall_s if st.wall_s > 0 else 0.0
    lines = [
        f"this run: {st.diagnosed} log(s) diagnosed ({st.frames:,} frames) in {st.wall_s:.1f} s "
        f"({rate:,.0f} frames/s on {st.threads} worker thread(s)); {st.skipped} already done, "
        f"{st.duplicates} duplicate(s), {st.failed} failed"
    ]
    lines += [f"  failed: {e}" for e in st.errors]
    return lines
