"""`diagd demo`: the virtual ECU and the daemon together on an embedded bus, no setup needed."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from diagd.cli.options import HelpFormatter, exit_codes, speed

EPILOG = """\
What happens: the virtual ECU runs the paper's scenario (6000 samples of 20 ms: five faults in
turn, Table 1 of the paper) on python-can's in-process virtual bus; diagd decodes every frame,
diagnoses, and keeps DTCs exactly as it does on a vehicle bus. A recorder on the same bus writes
the candump log, so you can replay it afterwards:

  diagd demo --out demo && diagd replay demo/bus.log --trace demo/replay-trace.csv
"""

EPILOG += "\n" + exit_codes(demo=True)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the virtual ECU and the daemon together on an embedded bus (start here)",
        description="Run the paper's fault scenario end to end, faster than real time.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--scenario", default="paper", help="built-in name or TOML file (default: paper)"
    )
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument(
        "--speed",
        type=speed,
        default=20.0,
        metavar="realtime|max|K",
        help="K times real time, realtime or max (default 20: the 120 s scenario in about 6 s)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("diagd-demo"), help="output folder (default ./diagd-demo)"
    )
    p.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    p.add_argument("--dbc", type=Path, help="CAN database (default: the shipped engine.dbc)")
    p.add_argument("--quiet", "-q", action="store_true", help="only the summary")
    p.set_defaults(func=run, store=None)


def run(args: argparse.Namespace) -> int:
    import can

    from diagd.can.dbc import DTC_ID, RESIDUALS_ID, STATUS_ID
    from diagd.cli.components import build_components, make_session
    from diagd.dtc.status import STATUS_REPORTED
    from diagd.runtime.daemon import Daemon
    from diagd.runtime.events import EventLog
    from diagd.runtime.trace import TraceWriter
    from diagd.views.status_text import STATUS_LEGEND, dtc_change_line, status_short
    from virtual_ecu.broadcast import broadcast
    from virtual_ecu.record import truth_lines
    from virtual_ecu.scenario import ScenarioError, load_scenario
    from virtual_ecu.simulate import simulate

    try:
        scenario = load_scenario(args.scenario)
        if args.seed is not None:
            scenario = scenario.with_seed(args.seed)
    except ScenarioError as exc:
        print(f"diagd: error: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name in ("dtc.sqlite3", "dtc.sqlite3-wal", "dtc.sqlite3-shm", "events.jsonl"):
        (out / name).unlink(missing_ok=True)
    args.store = out / "dtc.sqlite3"
    parts = build_components(args)
    (out / "truth.csv").write_text("".join(truth_lines(simulate(scenario))))

    channel = f"diagd-demo-{os.getpid()}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    rec_bus = can.Bus(interface="virtual", channel=channel)
    log_writer = can.Logger(str(out / "bus.log"))
    recorder = can.Notifier(rec_bus, [log_writer], timeout=0.1)

    events = EventLog(out / "events.jsonl")
    trace = TraceWriter(out / "trace.csv", spans=parts["diagnoser"].model.scaling_.y_span)
    tty = sys.stderr.isatty() and not args.quiet
    total = scenario.samples
    sample_time = scenario.sample_time

    session = make_session(
        parts, events, send=daemon_bus.send, on_verdict=trace.write, clock=time.time
    )

    def engine_time() -> float:
        return session.stats.samples * sample_time

    def show(rec: dict[str, Any]) -> None:
        line = None if args.quiet else dtc_change_line(rec, engine_time())
        if line is None:
            return
        if tty:
            sys.stderr.write("\r\033[K")
        print(line, file=sys.stderr)

    events.subscribe(show)
    parts["dtc"].start_operation_cycle(time.time())
    daemon = Daemon(
        daemon_bus, session, own_ids=frozenset({DTC_ID, RESIDUALS_ID, STATUS_ID, 0x7E9})
    )
    if not args.quiet:
        print(
            f"diagd demo: scenario {scenario.name!r} ({total} samples, "
            f"{total * sample_time:.0f} s of engine time) at "
            f"{'max speed' if args.speed is None else f'{args.speed:g}x real time'}; "
            "t = engine time, s since the start",
            file=sys.stderr,
        )
    ecu_done = threading.Event()
    ecu_error: list[str] = []

    def ecu() -> None:
        try:
            broadcast(ecu_bus, scenario, speed=args.speed)
        except Exception as exc:  # reported below
            ecu_error.append(f"{type(exc).__name__}: {exc}")
        finally:
            ecu_done.set()

    t_wall = time.perf_counter()
    threading.Thread(target=ecu, name="virtual-ecu", daemon=True).start()
    drain_deadline: list[float] = []  # [deadline, samples when it was set]

    def finished() -> bool:
        if tty:
            n = session.stats.samples
            bar = int(30 * n / total)
            v = session.last_verdict
            state = v.fault if v is not None and v.detected else "-"
            sys.stderr.write(
                f"\r\033[K  [{'#' * bar}{'.' * (30 - bar)}] {n}/{total} samples, "
                f"t={n * sample_time:6.1f} s, isolated: {state}"
            )
            sys.stderr.flush()
        if not ecu_done.is_set():
            return False
        # Stop once everything sent was diagnosed; while the daemon still catches up (--speed
        # max sends faster than it diagnoses), wait as long as samples keep coming.
        n = session.stats.samples
        if not drain_deadline or n > drain_deadline[1]:
            drain_deadline[:] = [time.monotonic() + 0.3, n]
        return n >= total or time.monotonic() > drain_deadline[0]

    interrupted = False
    try:
        daemon.run(until=finished)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        daemon.stop()
        recorder.stop()
        log_writer.stop()
        with session.lock:
            parts["dtc"].flush()
        trace.close()
        events.close()
        for b in (ecu_bus, daemon_bus, rec_bus):
            b.shutdown()
    wall = time.perf_counter() - t_wall
    if tty:
        sys.stderr.write("\r\033[K")
    if ecu_error:
        print(f"diagd demo: the virtual ECU failed: {ecu_error[0]}", file=sys.stderr)
    records = [r for r in parts["dtc"].records() if r.status & STATUS_REPORTED]
    st = parts["decoder"].stats
    print(
        f"\n{session.stats.samples} samples diagnosed in {wall:.1f} s "
        f"({st.accepted} frames accepted, {st.rejected} rejected)"
    )
    expected = {f.kind for f in scenario.faults}
    print(f"\n{'DTC':<6} {'fault':<13} {'status':<6} {'occ':>3}  {'status bits':<24} expected")
    seen = set()
    for r in records:
        seen.add(r.kind)
        exp = "yes" if r.kind in expected else "NO (false alarm)"
        print(
            f"{r.code:<6} {r.kind:<13} 0x{r.status:02X}   {r.occurrence:>3}  "
            f"{status_short(r.status):<24} {exp}"
        )
    reached = engine_time()
    not_reached = set()
    for kind in sorted(expected - seen):
        start = min(f.start for f in scenario.faults if f.kind == kind) * sample_time
        if interrupted and start >= reached:
            not_reached.add(kind)
            what = f"not reached (starts at t={start:.1f} s)"
            print(f"{'-':<6} {kind:<13} {'-':<6} {'-':>3}  {what}")
        else:
            print(f"{'-':<6} {kind:<13} {'-':<6} {'-':>3}  {'not set':<24} MISSED")
    if not records and not expected:
        print("(none)")
    print(f"({STATUS_LEGEND})")
    print(f"\nbus log    {out / 'bus.log'}   (diagd replay {out / 'bus.log'})")
    print(f"trace      {out / 'trace.csv'}")
    print(
        f"truth      {out / 'truth.csv'}   (diagd evaluate --log {out / 'bus.log'} --truth {out / 'truth.csv'})"
    )
    print(f"events     {out / 'events.jsonl'}")
    print(f"DTC store  {out / 'dtc.sqlite3'}")
    if parts["store"] is not None:
        parts["store"].close()
    if interrupted:
        print(
            f"diagd: interrupted at t={reached:.1f} s of {total * sample_time:.0f} s"
            + (f", before the {', '.join(sorted(not_reached))} window(s)" if not_reached else "")
            + f"; kept: the bus log, the trace ({trace.rows} rows), events and DTC store above",
            file=sys.stderr,
        )
        return 130
    ok = not ecu_error and seen == expected
    return 0 if ok else 1
