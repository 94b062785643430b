"""`diagd monitor`: a live terminal view of a diagd bus (signals, residuals, DTCs, heartbeat).

Read-only: it opens the bus, receives and never sends. On a terminal it redraws a few times a
second until Ctrl-C (or --duration); when stdout is not a terminal, or with --once, it listens
quietly and prints one plain snapshot at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import can

from diagd.cli.options import DBC_HELP, HelpFormatter, add_bus_options, add_duration, bus_args

BUS_ERROR_BACKOFF_S = 0.5  # between receive attempts while the bus raises errors
REFRESH_S = 0.25  # 4 redraws a second: readable, and cheap next to 150 frames/s
ONCE_DEFAULT_S = 2.0  # long enough to catch a DIAG_Status heartbeat (1/s)

EPILOG = """\
examples:
  diagd monitor --channel vcan0                 beside `diagd --channel vcan0` and the ECU
  diagd monitor -i udp_multicast                the bus of `diagd -i udp_multicast`
  diagd monitor -i udp_multicast --once         listen 2 s, print one snapshot, exit
  diagd monitor --duration 10 > snapshot.txt    not a terminal: one snapshot after 10 s

What it shows: ECM_AirPath/ECM_Actuation signals (E2E CRC checked), the daemon's filtered
residuals from DIAG_Residuals as bars against the detection thresholds of the model file
(--model: use the daemon's), the DTC table from DIAG_DTC with the ISO 14229 status bits, and
the DIAG_Status heartbeat. It only listens: nothing is sent on the bus.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor",
        help="live terminal view of the bus: signals, residuals vs thresholds, DTCs",
        description=(
            "A live, read-only terminal view of a diagd bus. On a terminal it redraws four\n"
            "times a second until Ctrl-C or --duration; when output is not a terminal, or with\n"
            "--once, it listens quietly and prints one plain snapshot at the end."
        ),
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    add_bus_options(p, suppress=True)
    p.add_argument("--dbc", type=Path, help=DBC_HELP)
    p.add_argument("--model", type=Path, help="model file for the thresholds (default: shipped)")
    p.add_argument(
        "--once",
        action="store_true",
        help=f"listen --duration seconds (default {ONCE_DEFAULT_S:g}), print one snapshot, exit",
    )
    add_duration(p, "until Ctrl-C")
    p.add_argument("--no-color", action="store_true", help="no ANSI colours (also NO_COLOR)")
    p.set_defaults(func=run)


def _err(msg: str) -> int:
    print(f"diagd monitor: error: {msg}", file=sys.stderr)
    return 2


def load_thresholds(model_path: Path | None, dbc_path: Path | None):
    """Thresholds of a model file and its signal map (plain data, None: engine.dbc's):
    (Thresholds, None, signals), or (None, reason, None) when unavailable."""
    from diagd.diagnosis.modelfile import ModelFileError
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.views.monitor import Thresholds

    try:
        diag = Diagnoser.from_file(model_path, dbc_path=dbc_path)
    except ModelFileError as exc:
        return None, str(exc), None
    name = str(model_path) if model_path is not None else "the shipped model"
    env = diag.envelope
    if env is not None:  # the bus does not say which cell a sample is in: show the nominal
        f = env.factors
        name += f" (nominal: per operating cell x {f.min():.2f}-{f.max():.2f})"
    spans = diag.model.scaling_.y_span
    return Thresholds.from_detector(diag.detector, source=name, spans=spans), None, diag.signals


def watch(
    bus,
    monitor,
    *,
    duration_s: float | None,
    draw: Callable[[float], None] | None,
    stop: threading.Event,
    clock: Callable[[], float] = time.time,
) -> None:
    """Receive frames into ``monitor`` until ``stop`` is set or ``duration_s`` has passed,
    calling ``draw(now_s)`` every REFRESH_S when given."""
    t_end = None if duration_s is None else time.monotonic() + duration_s
    next_draw = time.monotonic()
    while not stop.is_set():
        mono = time.monotonic()
        if t_end is not None and mono >= t_end:
            break
        if draw is not None and mono >= next_draw:
            draw(clock())
            next_draw = mono + REFRESH_S
        wait = 0.05 if draw is None else next_draw - mono
        if t_end is not None:
            wait = min(wait, t_end - mono)
        try:
            msg = bus.recv(timeout=max(0.0, min(wait, 0.1)))
            # Drain what is queued before the next redraw, so 150 frames/s never lag the view.
            while msg is not None:
                monitor.feed(msg, clock())
                if draw is not None and time.monotonic() >= next_draw:
                    break
                msg = bus.recv(timeout=0.0)
        except (can.CanError, OSError) as exc:
            # An interface that goes down is shown, not fatal: it may come back.
            monitor.bus_error(exc, clock())
            stop.wait(BUS_ERROR_BACKOFF_S)


class _Screen:
    """Full-screen redraws with plain ANSI: alternate screen, cursor hidden, restored on exit."""

    def __init__(self, out: TextIO, color: bool) -> None:
        self.out = out
        self.color = color

    def __enter__(self) -> _Screen:
        self.out.write("\x1b[?1049h\x1b[?25l")
        self.out.flush()
        return self

    def __exit__(self, *exc) -> None:
        self.out.write("\x1b[?25h\x1b[?1049l")
        self.out.flush()

    def draw(self, lines: list[str]) -> None:
        size = shutil.get_terminal_size((100, 40))
        shown = lines[: max(1, size.lines - 1)]
        # Home, then each line cleared to its end, then clear below: no flicker, no scroll.
        self.out.write("\x1b[H" + "".join(f"{ln}\x1b[K\n" for ln in shown) + "\x1b[J")
        self.out.flush()


def run(args: argparse.Namespace) -> int:
    from diagd.can.busconfig import BusOpenError, describe, open_bus, resolve_bus_config
    from diagd.can.dbc import DbcError, load_database
    from diagd.views.monitor import BusMonitor, render

    if args.duration is not None and not args.duration > 0:
        return _err(f"--duration must be a positive number of seconds, got {args.duration:g}")
    try:
        db = load_database(args.dbc)
    except DbcError as exc:
        return _err(str(exc))
    thresholds, why, stored_map = load_thresholds(args.model, args.dbc)
    if thresholds is None and args.model is not None:
        return _err(why)
    try:
        cfg = resolve_bus_config(**bus_args(args))
        bus = open_bus(cfg)
    except BusOpenError as exc:
        return _err(str(exc))

    out = sys.stdout
    live = out.isatty() and not args.once
    color = live and not args.no_color and not os.environ.get("NO_COLOR")
    duration = (
        args.duration if args.duration is not None else (ONCE_DEFAULT_S if args.once else None)
    )
    from diagd.can.signalmap import SignalMapError
    from diagd.can.sources import signal_map_of

    try:  # the model's signal map: a vehicle's messages and diagd's moved IDs
        smap = signal_map_of(stored_map)
        monitor = BusMonitor(db, thresholds, bus=describe(cfg), now_s=time.time(), signals=smap)
    except (SignalMapError, DbcError) as exc:
        bus.shutdown()
        return _err(str(exc))
    monitor.state.no_thresholds_why = why or ""
    stop = threading.Event()

    def _on_signal(_signum, _frame) -> None:
        stop.set()

    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    try:
        if live:
            with _Screen(out, color) as screen:

                def draw(now_s: float) -> None:
                    size = shutil.get_terminal_size((100, 40))
                    lines = render(monitor.state, now_s, width=size.columns, color=color)
                    if len(lines) + 2 < size.lines:
                        lines += ["", "Ctrl-C quits"]
                    screen.draw(lines)

                watch(bus, monitor, duration_s=duration, draw=draw, stop=stop)
        else:
            watch(bus, monitor, duration_s=duration, draw=None, stop=stop)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        bus.shutdown()
    # The last view stays readable after the alternate screen is gone (and is the whole output
    # when not on a terminal).
    width = shutil.get_terminal_size((100, 40)).columns if out.isatty() else 100
    st = monitor.state
    print("\n".join(render(st, time.time(), width=width, color=False)), file=out)
    if st.total_frames == 0:
        print(
            f"diagd monitor: no frames received on {describe(cfg)}; is anything sending there?",
            file=sys.stderr,
        )
    return 0
