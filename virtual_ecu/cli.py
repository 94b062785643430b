"""`virtual-ecu`: the simulated engine ECU on a CAN bus, or recorded to a log file.

Exit codes: 0 done (also after Ctrl-C/SIGTERM), 1 bus or file trouble, 2 usage or scenario error.
Errors are one line on stderr, never a traceback. ``run``/``record`` take ``--signals FILE --dbc
DBC`` to encode the engine into a vehicle's own messages (:mod:`virtual_ecu.vehicle`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from diagd import __version__
from diagd.can.busconfig import BusOpenError, describe, open_bus, resolve_bus_config
from diagd.cli.options import HelpFormatter, Parser, add_bus_options, bus_args, exit_codes
from diagd.errors import DiagdError
from virtual_ecu.engine import load_engine, shipped_engines
from virtual_ecu.frames import DEFAULT_START_TIME
from virtual_ecu.scenario import BUILTIN_SCENARIOS, ScenarioError, load_scenario

PROG = "virtual-ecu"

EPILOG_MAIN = """\
examples:
  virtual-ecu scenarios                                  list the built-in scenarios
  virtual-ecu scenarios --show paper > my.toml           start your own scenario file
  virtual-ecu record --scenario paper --out run.log --truth truth.csv
  virtual-ecu run --interface virtual --channel diagd --speed max
  virtual-ecu run --channel vcan0 --scenario my.toml --loop
  virtual-ecu record --signals docs/examples/vehicle/vehicle.signals.toml \\
      --dbc docs/examples/vehicle/vehicle.dbc --out vehicle.log --truth vehicle-truth.csv

Frames follow dbc/engine.dbc: every 20 ms ECM_AirPath (0x100) then ECM_Actuation (0x101),
both AUTOSAR E2E profile 2 protected. With --signals FILE --dbc DBC they are a vehicle's own
messages instead, each at its DBC cycle time (docs/scenarios.md, "A vehicle's own DBC").
`virtual-ecu COMMAND --help` for details.
"""

EPILOG_RUN = """\
The bus comes from --interface/--channel/--bitrate, else CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE,
else ~/.canrc, else socketcan on vcan0. Without SocketCAN use --interface udp_multicast (other
processes on this machine) or --interface virtual (this process only).

examples:
  virtual-ecu run                                        paper scenario on vcan0, real time
  virtual-ecu run --interface udp_multicast --scenario healthy --loop
  virtual-ecu run --channel vcan0 --speed 10 --seed 7    10x real time, another excitation
  CAN_INTERFACE=udp_multicast virtual-ecu run --speed max
  virtual-ecu run --signals vehicle.signals.toml --dbc vehicle.dbc   a vehicle's messages

Ctrl-C or SIGTERM stops cleanly (the bus is shut down, a summary is printed).
"""

EPILOG_RECORD = """\
The log gets the timestamps the frames would have had (ECM_AirPath of sample k at
1700000000 + 0.02 k s, ECM_Actuation 300 us later). The same scenario and seed give the same bytes.
The suffix picks the format: .log candump -L (.log.gz compressed), else any python-can format
(.asc .blf .csv .trc .db).

With --signals FILE --dbc DBC the log holds the vehicle's messages the map reads, each at its
GenMsgCycleTime (else the map's sample_time), simulated on a step that serves every period
(the gcd, e.g. 10 ms); message i of a step is stamped i x 300 us after the step. The truth CSV
stays on the map's sample_time grid: row k at time_s = k x sample_time.

examples:
  virtual-ecu record --scenario paper --out paper.log --truth paper-truth.csv
  virtual-ecu record --scenario healthy --seed 11 --out train11.log
  virtual-ecu record --scenario my.toml --out run.blf
  virtual-ecu record --signals docs/examples/vehicle/vehicle.signals.toml \\
      --dbc docs/examples/vehicle/vehicle.dbc --out vehicle.log --truth vehicle-truth.csv
"""


def _speed(text: str) -> float | None:
    t = text.strip().lower()
    if t == "realtime":
        return 1.0
    if t == "max":
        return None
    try:
        k = float(t.rstrip("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid speed {text!r}: use realtime, max or a factor such as 10"
        ) from None
    if not k > 0 or k != k or k == float("inf"):
        raise argparse.ArgumentTypeError(f"invalid speed {text!r}: the factor must be > 0")
    return k


def _start_time(text: str) -> float:
    if text.strip().lower() == "now":
        return round(time.time(), 6)
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid start time {text!r}: seconds since the epoch, or now"
        ) from None
    if not 0 <= v < 1e11:
        raise argparse.ArgumentTypeError(f"invalid start time {text!r}: use 0 <= S < 1e11")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid seed {text!r}: use an integer >= 0") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"invalid seed {text!r}: use an integer >= 0")
    return v


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog=PROG,
        description=(
            "A virtual engine ECU: a Hendricks mean value engine model (random throttle,\n"
            "feed-forward fuel, optional faults) whose sensor readings are broadcast as CAN\n"
            "frames per dbc/engine.dbc (or a vehicle's DBC and signal map), live on any\n"
            "python-can bus or recorded to a log file."
        ),
        epilog=EPILOG_MAIN + "\n" + exit_codes(),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    scen_help = (
        f"built-in name ({', '.join(BUILTIN_SCENARIOS)}) or path of a TOML file "
        "(schema: docs/scenarios.md); default: paper"
    )
    eng_help = (
        f"engine: set_a (default), a shipped one ({', '.join(shipped_engines())}) or a TOML "
        "file (schema: docs/engine-model.md)"
    )
    run = sub.add_parser(
        "run",
        help="broadcast a scenario on a CAN bus",
        description="Broadcast a scenario's frames on a CAN bus, paced in real time by default.",
        epilog=EPILOG_RUN,
        formatter_class=HelpFormatter,
    )
    add_bus_options(run)
    run.add_argument("--scenario", "-s", default="paper", help=scen_help)
    run.add_argument(
        "--engine",
        "-e",
        metavar="ENGINE",
        help=eng_help,
    )
    run.add_argument("--seed", type=_seed, help="override the scenario's seed")
    run.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        metavar="realtime|max|K",
        help="realtime (default), max (as fast as possible) or K times real time",
    )
    run.add_argument(
        "--loop",
        action="store_true",
        help="repeat forever, loop i with seed + i (fresh excitation)",
    )
    _add_vehicle_options(run)
    run.add_argument("--quiet", "-q", action="store_true", help="no start/stop lines on stderr")
    run.set_defaults(func=cmd_run)

    rec = sub.add_parser(
        "record",
        help="write a scenario's frames to a log file (no bus needed)",
        description="Simulate a scenario and write its frames to a log file and its ground truth\n"
        "to CSV (columns sample,time_s,fault,magnitude).",
        epilog=EPILOG_RECORD,
        formatter_class=HelpFormatter,
    )
    rec.add_argument("--scenario", "-s", default="paper", help=scen_help)
    rec.add_argument(
        "--engine",
        "-e",
        metavar="ENGINE",
        help=eng_help,
    )
    rec.add_argument("--seed", type=_seed, help="override the scenario's seed")
    rec.add_argument(
        "--out", "-o", required=True, help="log file: .log (candump -L) or .asc/.blf/..."
    )
    rec.add_argument("--truth", "-t", help="ground-truth CSV file")
    rec.add_argument("--channel", default="vcan0", help="channel name written in the log (vcan0)")
    rec.add_argument(
        "--start-time",
        type=_start_time,
        default=DEFAULT_START_TIME,
        metavar="S",
        help="timestamp of the first frame, s since the epoch, or 'now' (default 1700000000)",
    )
    _add_vehicle_options(rec)
    rec.set_defaults(func=cmd_record)

    sc = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios or print one as TOML",
        description="List the built-in scenarios, or print one (or a file, validated) as TOML.",
        epilog="examples:\n  virtual-ecu scenarios\n  virtual-ecu scenarios --show paper > my.toml\n"
        "  virtual-ecu scenarios --show my.toml      check a file and show it with all defaults",
        formatter_class=HelpFormatter,
    )
    sc.add_argument("--show", metavar="SCENARIO", help="print this scenario as TOML")
    sc.set_defaults(func=cmd_scenarios)
    return parser


def _add_vehicle_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--signals",
        metavar="FILE",
        help="signal map TOML of a vehicle (e.g. docs/examples/vehicle/vehicle.signals.toml): "
        "encode the engine into the "
        "vehicle's messages it names instead of engine.dbc's; needs --dbc",
    )
    p.add_argument(
        "--dbc",
        metavar="DBC",
        help="the vehicle's DBC file whose messages and signals --signals names",
    )


class UsageError(DiagdError):
    """A wrong combination of options."""


def _vehicle(args: argparse.Namespace, engine):
    """The VehicleEncoder of --signals/--dbc, or None without them (errors exit 2)."""
    signals, dbc = getattr(args, "signals", None), getattr(args, "dbc", None)
    if signals is None and dbc is None:
        return None
    if dbc is None:
        raise UsageError("--signals needs --dbc DBC: the vehicle's DBC whose signals the map names")
    if signals is None:
        raise UsageError("--dbc needs --signals FILE: the signal map saying which signals to send")
    from virtual_ecu.mvem import SET_A
    from virtual_ecu.vehicle import VehicleEncoder, load_vehicle

    smap, db = load_vehicle(signals, dbc)
    return VehicleEncoder(smap, db, engine.params if engine else SET_A)


def _describe_vehicle(args: argparse.Namespace, veh) -> str:
    periods = "/".join(f"{m.period_s * 1000:g}" for m in veh.messages)
    return (
        f"vehicle {args.dbc} ({len(veh.messages)} messages at {periods} ms, "
        f"{veh.step_s * 1000:g} ms step)"
    )


def _err(msg: str) -> None:
    print(f"{PROG}: error: {msg}", file=sys.stderr)


def _engine(args: argparse.Namespace):
    name = getattr(args, "engine", None)
    return None if name is None else load_engine(name)


def _load(args: argparse.Namespace):
    sc = load_scenario(args.scenario)
    if getattr(args, "seed", None) is not None:
        sc = sc.with_seed(args.seed)
    return sc


def cmd_scenarios(args: argparse.Namespace) -> int:
    if args.show:
        sys.stdout.write(load_scenario(args.show).to_toml())
        return 0
    for name, sc in BUILTIN_SCENARIOS.items():
        faults = ", ".join(f"{f.kind} {f.start}-{f.stop} m={f.magnitude:g}" for f in sc.faults)
        print(f"{name:8s} {sc.samples} samples, seed {sc.seed}: {sc.description}")
        if faults:
            print(f"{'':8s} faults: {faults}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from virtual_ecu.record import RecordError, record

    sc = _load(args)
    engine = _engine(args)
    veh = _vehicle(args, engine)
    t = time.perf_counter()
    from diagd.views.progress import Progress

    try:
        with Progress(sc.samples, "simulating", unit="samples") as bar:
            summary = record(
                sc, args.out, args.truth, channel=args.channel, start_time=args.start_time,
                progress=bar.update, engine=engine, vehicle=veh,
            )  # fmt: skip
    except RecordError as exc:
        _err(str(exc))
        return 1
    wall = time.perf_counter() - t
    extra = f", truth {summary.truth_path}" if summary.truth_path else ""
    clip = f", {summary.clipped} values clipped to the DBC range" if summary.clipped else ""
    where = f", {_describe_vehicle(args, veh)}" if veh is not None else ""
    print(
        f"{PROG}: wrote {summary.frames} frames ({summary.samples} samples, scenario "
        f"{sc.name}, seed {sc.seed}, engine {engine.name if engine else 'set_a'}{where}) to "
        f"{summary.out_path}{extra}{clip} in {wall:.2f} s",
        file=sys.stderr,
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from virtual_ecu.broadcast import BroadcastError, broadcast

    sc = _load(args)
    engine = _engine(args)  # a bad engine file is an error before the bus opens
    veh = _vehicle(args, engine)  # so is a bad map or DBC
    cfg = resolve_bus_config(**bus_args(args))
    bus = open_bus(cfg)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    # Ctrl-C and SIGTERM set the stop event: the pacing wait wakes at once and the bus is shut down
    old = (
        {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        if _main_thread()
        else None
    )
    pace = (
        "max" if args.speed is None else ("realtime" if args.speed == 1.0 else f"{args.speed:g}x")
    )
    if not args.quiet:
        print(
            f"{PROG}: scenario {sc.name} (seed {sc.seed}, {sc.samples} samples, "
            f"{sc.duration_s:g} s) on {describe(cfg)} at {pace}{', looping' if args.loop else ''}"
            + (f", {_describe_vehicle(args, veh)}" if veh is not None else ""),
            file=sys.stderr,
        )
    t = time.monotonic()
    stats = None
    rc = 0
    # --loop simulates the next loop in a background thread; a short GIL switch interval keeps
    # the pacing thread within ~2 ms of its deadlines meanwhile (5 ms default: ~10 ms late)
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        stats = broadcast(
            bus, sc, speed=args.speed, loop=args.loop, stop=stop, engine=engine, vehicle=veh
        )
    except KeyboardInterrupt:
        stop.set()
    except BroadcastError as exc:
        _err(str(exc))
        rc = 1
    finally:
        sys.setswitchinterval(old_switch)
        bus.shutdown()
        for signum, handler in (old or {}).items():
            signal.signal(signum, handler)
    if not args.quiet:
        if stats is None:
            print(f"{PROG}: stopped", file=sys.stderr)
        else:
            print(
                f"{PROG}: sent {stats.frames} frames ({stats.samples} "
                f"{'samples' if veh is None else f'steps of {veh.step_s * 1000:g} ms'}) in "
                f"{time.monotonic() - t:.1f} s"
                + (f", {stats.send_errors} send errors" if stats.send_errors else "")
                + (
                    f", {stats.late_samples} samples sent more than one period late "
                    "(the machine was too busy to keep the pace)"
                    if stats.late_samples
                    else ""
                )
                + (f", {stats.clipped} values clipped to the DBC range" if stats.clipped else "")
                + (", stopped" if stats.stopped else ""),
                file=sys.stderr,
            )
    return rc


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        _err(str(exc))
        return 2
    except BusOpenError as exc:
        _err(str(exc))
        return 1
    except DiagdError as exc:
        _err(str(exc))
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `virtual-ecu scenarios --show paper | head`
        return 0


if __name__ == "__main__":
    sys.exit(main())
