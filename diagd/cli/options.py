"""One option convention for every `diagd` and `virtual-ecu` command: bus options, durations,
exit codes and help that shows each default (after python-can's and cantools' CLIs).

Bus options are the same everywhere: ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``,
``--port`` (udp_multicast). For the daemon they come before any subcommand (``diagd -c vcan0``);
commands that open a bus of their own accept them after the subcommand too, and either place
works (``diagd -c vcan0 monitor`` = ``diagd monitor -c vcan0``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

EXIT_CODES = """\
exit status:
  0    ok (faults found included; the daemon stopped by SIGTERM too)
  1    a runtime failure (the bus failed for good, a write failed){demo}
  2    usage or input error (bad option, unreadable or foreign file, log without engine frames)
  130  interrupted (Ctrl-C); what was kept is said on stderr
"""


DBC_HELP = (
    "CAN database (default: the shipped engine.dbc); a model trained on a vehicle's own DBC "
    "(`diagd train --signals`) reads the vehicle through its signal map and refuses any DBC "
    "but that one"
)


def exit_codes(demo: bool = False) -> str:
    extra = "; for demo also: an expected fault was missed" if demo else ""
    return EXIT_CODES.format(demo=extra)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps epilog layout and adds ``(default: X)`` to every option that has a default and
    does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default in (None, False, argparse.SUPPRESS)
            or isinstance(action, (argparse._HelpAction, argparse._VersionAction))
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors carry the one prefix of all diagd errors."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        prog = self.prog.split()[0]
        self.exit(2, f"{prog}: error: {message} (see {self.prog} --help)\n")


def add_bus_options(
    parser: argparse.ArgumentParser,
    *,
    env: str = "CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE",
    suppress: bool = False,
) -> None:
    """``-i/-c/-b/--port``. ``suppress``: leave unset values out of the namespace, so that a
    subcommand's copy does not overwrite the same option given before the subcommand."""
    d: dict[str, Any] = {"default": argparse.SUPPRESS} if suppress else {}
    bus = parser.add_argument_group(f"bus (python-can; also {env} and ~/.canrc)")
    bus.add_argument(
        "-i", "--interface", help="python-can interface (default: socketcan, or the configured)",
        **d,
    )  # fmt: skip
    bus.add_argument("-c", "--channel", help="channel (default: vcan0 for socketcan)", **d)
    bus.add_argument(
        "-b", "--bitrate", type=int, help="bit rate in bit/s, for interfaces that set it", **d
    )
    bus.add_argument(
        "--port",
        type=int,
        help="udp_multicast port (default 43113; give each bench its own port)",
        **d,
    )


def bus_args(args: argparse.Namespace) -> dict:
    """The bus options of ``args`` (absent ones as None), for ``resolve_bus_config``."""
    return {k: getattr(args, k, None) for k in ("interface", "channel", "bitrate", "port")}


def add_duration(parser: argparse._ActionsContainer, what: str, *, suppress: bool = False) -> None:
    """``--duration S`` (alias ``--max-runtime``): stop by itself after S seconds."""
    d: dict[str, Any] = {"default": argparse.SUPPRESS} if suppress else {}
    parser.add_argument(
        "--duration",
        "--max-runtime",
        dest="duration",
        type=_positive_seconds,
        metavar="S",
        help=f"stop by itself after S seconds; default: {what}",
        **d,
    )


def _positive_seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 seconds: {text!r}")
    return v


def speed(text: str) -> float | None:
    """``realtime`` (1), ``max`` (None: as fast as possible) or K times real time (K > 0)."""
    t = text.strip().lower()
    if t == "realtime":
        return 1.0
    if t == "max":
        return None
    try:
        v = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--speed takes realtime, max or a factor > 0, not {text!r}"
        ) from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"--speed must be > 0, not {text!r}")
    return v


# kept here, not imported from diagd.diagnosis.ambient, so that --help imports no numerics
_AMBIENT_KPA = (50.0, 110.0)
_AMBIENT_DEGC = (-50.0, 60.0)


def _ranged(what: str, unit: str, bounds: tuple[float, float], hint: str = ""):
    """An argparse type: a number of ``unit`` within ``bounds``, else a message naming both."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {what} in {unit}: {text!r}") from None
        lo, hi = bounds
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(
                f"an ambient {what} is {lo:g} to {hi:g} {unit}{hint}, not {text!r}"
            )
        return v

    return parse


_ambient_kpa = _ranged("pressure", "kPa", _AMBIENT_KPA, " (sea level 101.3, 1,500 m about 84.5)")
_ambient_degc = _ranged("temperature", "degC", _AMBIENT_DEGC)


def add_ambient(
    parser: argparse._ActionsContainer, training: bool = False, during: str = "during the run"
) -> None:
    """``--ambient-kpa KPA`` and ``--ambient-degc DEGC``: the ambient (barometric) pressure and
    the ambient temperature the log(s) were driven at (``during``: which, in the help)."""
    if training:
        what = (
            "ambient (barometric) pressure the healthy logs were driven at, kPa: the model is "
            "then trained to hold at other altitudes (speed reads the fuel, not the throttle; "
            "the manifold pressure is referred to this ambient; away from it, verdicts are held "
            "where an input leaves its trained range), at some cost in sensitivity at this one "
            "(docs/method.md, ambient pressure); default: the signal map's ambient_kpa (the "
            "healthy logs' median) if it reads one, else not known: the model holds for the "
            "training altitude only"
        )
        what_t = (
            "ambient temperature the healthy logs were driven at, degC: as --ambient-kpa, for "
            "other ambient temperatures (the manifold temperature, and the pressure's share of "
            "it, referred to this one; docs/method.md, ambient temperature); default: the "
            "signal map's ambient_degc (the healthy logs' median) if it reads one, else not "
            "known: the model holds for the training temperature only"
        )
    else:
        what = (
            f"ambient (barometric) pressure {during}, kPa, for a model trained with "
            "--ambient-kpa (its manifold pressure is referred to the training ambient); "
            "default: the training ambient (sea level 101.3, 1,500 m about 84.5)"
        )
        what_t = (
            f"ambient temperature {during}, degC, for a model trained with "
            "--ambient-degc (its manifold temperature and pressure are referred to the "
            "training ambient); default: the training ambient temperature"
        )
    parser.add_argument(
        "--ambient-kpa", type=_ambient_kpa, metavar="KPA", dest="ambient_kpa", help=what
    )
    parser.add_argument(
        "--ambient-degc", type=_ambient_degc, metavar="DEGC", dest="ambient_degc", help=what_t
    )


def use_ambient(diag, ambient_kpa: float | None, ambient_degc: float | None = None) -> str | None:
    """Give ``diag`` the run's ambient pressure (kPa) and temperature (degC; each None: not
    known); returns a note for stderr when the pairing of model and options deserves one,
    else None."""
    comp = diag.ambient
    given = [f"--ambient-kpa {ambient_kpa:g}"] if ambient_kpa is not None else []
    given += [f"--ambient-degc {ambient_degc:g}"] if ambient_degc is not None else []
    if comp is None:
        if not given:
            return None
        return (
            f"{' and '.join(given)} ignored: the model was not trained for another ambient "
            "(diagd train --ambient-kpa / --ambient-degc) and holds at its training ambient only"
        )
    diag.set_ambient(ambient_kpa, ambient_degc)
    notes = []
    if comp.ref_kpa is None and ambient_kpa is not None:
        notes.append(f"--ambient-kpa {ambient_kpa:g} ignored: the model was trained without it")
    if comp.ref_degc is None and ambient_degc is not None:
        notes.append(f"--ambient-degc {ambient_degc:g} ignored: the model was trained without it")
    if comp.ref_kpa is not None and ambient_kpa is None:
        notes.append(
            f"the model refers the manifold pressure to the ambient; none given "
            f"(--ambient-kpa): samples without one of their own are taken at the training "
            f"ambient, {comp.ref_kpa:.1f} kPa"
        )
    if comp.ref_degc is not None and ambient_degc is None:
        notes.append(
            f"the model refers the manifold temperature to the ambient; none given "
            f"(--ambient-degc): samples without one of their own are taken at the training "
            f"ambient, {comp.ref_degc:.1f} degC"
        )
    return "; ".join(notes) or None
