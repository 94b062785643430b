"""`diagd` command line: the live daemon by default, plus subcommands.

Each subcommand lives in ``diagd/cli/<name>.py`` and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` to a ``run(args) -> int``. The live daemon's options are
the top-level options (``diagd --channel vcan0``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from diagd import __version__
from diagd.cli.options import HelpFormatter, Parser, exit_codes
from diagd.errors import DiagdError

# Subcommand modules, in the order --help lists them.
SUBCOMMANDS = ("demo", "replay", "train", "evaluate", "report", "monitor", "config",
               "fleet", "fleet-report", "signals")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from diagd.cli import live

    parser = Parser(
        prog="diagd",
        description=(
            "Engine air-path fault diagnosis on the CAN bus. Without a subcommand, diagd runs as a "
            "daemon on a live bus: it decodes ECM_AirPath/ECM_Actuation frames, runs the "
            "independent RBF engine model, detects and isolates faults, keeps DTCs and answers UDS."
        ),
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
    for name in SUBCOMMANDS:
        module = f"diagd.cli.{name.replace('-', '_')}"  # fleet-report: diagd/cli/fleet_report.py
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:
                continue  # not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
