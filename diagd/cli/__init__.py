"""`diagd` command line: the live daemon by default, plus subcommands.

Each subcommand lives in ``diagd/cli/<name>.py`` and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` to a ``run(args) -> int``. The live daemon's options are
the top-level options (``diagd --channel vcan0``).

Start-up stays light: only the chosen subcommand's module is imported (``diagd replay ...``
imports ``diagd.cli.replay`` and nothing of train, fleet or report), and `diagd --help` lists the
subcommands from ``SUBCOMMANDS`` without importing any (tests/cli/test_startup.py checks that the
table says what each module registers). The heavy libraries (python-can, cantools, numpy, numba)
are imported by the code that uses them, when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable

from diagd import __version__, startup
from diagd.cli.options import HelpFormatter, Parser, exit_codes
from diagd.errors import DiagdError

# Subcommands, in the order --help lists them, each with the line --help shows for it (the
# `help=` its module's register() gives).
SUBCOMMANDS = {
    "demo": "run the virtual ECU and the daemon together on an embedded bus (start here)",
    "replay": "diagnose recorded CAN logs (candump -L and python-can formats)",
    "train": "train a model file from recorded logs",
    "evaluate": "score a model on a recorded log against its ground truth",
    "report": "PNG figures of a run (residuals, thresholds, classifier, confusion matrix)",
    "monitor": "live terminal view of the bus: signals, residuals vs thresholds, DTCs",
    "config": "check a configuration file (TOML), or print a commented example",
    "fleet": "diagnose many vehicles' logs on a Dask cluster, results as Parquet",
    "fleet-report": "figures of `diagd fleet` results (DTCs, drift, vehicles x faults)",
    "signals": "draft (suggest) or check a vehicle's signal map against its DBC and logs",
}


DESCRIPTION = (
    "Engine air-path fault diagnosis on the CAN bus. Without a subcommand, diagd runs as a "
    "daemon on a live bus: it decodes ECM_AirPath/ECM_Actuation frames, runs the "
    "independent RBF engine model, detects and isolates faults, keeps DTCs and answers UDS."
)


def build_parser(
    commands: Iterable[str] | None = None, *, daemon: bool = True
) -> argparse.ArgumentParser:
    """The `diagd` parser. ``commands``: the subcommands whose modules are imported and whose
    parsers are built (default: all); the others are listed by name and help line only, which
    is all `diagd --help` shows of them. ``daemon`` False: without the daemon's options (the
    top-level ones) and without the other subcommands' names, for a command line that starts
    with its subcommand (see :func:`parse`)."""
    if not daemon:
        parser = Parser(prog="diagd", description=DESCRIPTION, formatter_class=HelpFormatter)
        sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
        for name in commands or ():
            _register(sub, name)
        return parser
    from diagd.cli import live

    real = set(SUBCOMMANDS if commands is None else commands)
    parser = Parser(
        prog="diagd",
        description=DESCRIPTION,
        epilog=live.LIVE_EPILOG
        + "\n"
        + exit_codes()
        + "\nStart with `diagd demo` (no setup needed). `diagd SUBCOMMAND --help` for details.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"diagd {__version__}")
    live.add_arguments(parser)
    parser.set_defaults(func=live.run)
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for name, help_line in SUBCOMMANDS.items():
        if name not in real:
            sub.add_parser(name, help=help_line, add_help=False)  # never parsed: see main()
        else:
            _register(sub, name)
    return parser


def _register(sub: argparse._SubParsersAction, name: str) -> None:
    """Import subcommand ``name``'s module and add its parser to ``sub``."""
    module = f"diagd.cli.{name.replace('-', '_')}"  # fleet-report: diagd/cli/fleet_report.py
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return  # not built yet
        raise
    mod.register(sub)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line, importing only the chosen subcommand's module: a first pass with
    every subcommand a stub finds which one is chosen (and answers `diagd --help` and
    `--version` itself), the second parses with that one's real parser. A command line that
    starts with its subcommand (`diagd replay ...`, the usual form) has no daemon option to
    parse before it: one pass, with that subcommand's parser alone (replay's start-up does not
    pay for the daemon's options, 10-15 ms)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        return build_parser((argv[0],), daemon=False).parse_args(argv)
    parser = build_parser(())
    first, _ = parser.parse_known_args(argv)
    if first.command is not None:
        parser = build_parser((first.command,))
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default: the program's own arguments) and return its exit
    status. As the program itself (``argv`` None), a command that sets ``exit_at_once`` (replay)
    ends the process here, see :func:`_exit_at_once`. The garbage collector waits out the
    start-up of a command in ``_HELD_UNTIL_READY`` (`diagd.startup`)."""
    startup.hold(freeze=argv is None)
    try:
        args = parse(argv)
        if getattr(args, "command", None) not in _HELD_UNTIL_READY:
            startup.ready()
        rc = _run(args)
    finally:
        startup.ready()
    if argv is None and getattr(args, "exit_at_once", False):
        _exit_at_once(rc)
    return rc


# The commands whose start-up runs without the garbage collector: they call
# diagd.cli.components.build_components, which lets it run again once the DBC, the model and
# the DTC memory are loaded (None: the live daemon). Any other command: after the parse.
_HELD_UNTIL_READY = {"replay", "demo", None}


def _exit_at_once(rc: int) -> None:
    """End the process with status ``rc`` without the interpreter's teardown: freeing every
    module and object, then LLVM's own (20-30 ms after a replay that loaded the compiled
    kernels, a twentieth of a long replay). Only for a command that has closed what it
    opened (replay closes its trace, events and store before it returns); the standard
    streams are flushed here, and if that fails the normal exit reports it as it would."""
    import os

    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return
    if "logging" in sys.modules:
        sys.modules["logging"].shutdown()
    os._exit(rc)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("diagd: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `diagd ... | head`: the reader left; nothing to report, and no error on exit.
        _silence_stdout()
        return 0
    except DiagdError as exc:
        # Every error diagd raises on purpose ends here, once: one line, exit 2.
        print(f"diagd: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # A file we were told to read or write (events, trace, store, output folder).
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"diagd: error: cannot use{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1


def _silence_stdout() -> None:
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
