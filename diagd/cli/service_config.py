"""The daemon's configuration file (TOML, ``diagd --config FILE``): keys, checks, precedence.

The keys are the live daemon's own options, one table: every long option of
`diagd.cli.live.add_arguments` with ``-`` as ``_`` at the top level (``interface = "socketcan"``,
``metrics_port = 9108``, ``no_uds = true``; an alias such as ``max_runtime`` names the same
option), values as on the command line (TOML numbers for numbers, ``0x7E1`` included; a relative
path is relative to the file's folder). The calibration settings a tester may also write over
UDS go in ``[detection]`` and ``[isolation]`` (``detection.threshold_scale`` etc., the keys of
`diagd.diagnosis.calibration`).

Precedence, highest first: the command line, the file, the environment (``CAN_INTERFACE``...,
``DIAGD_UDS_SECRET``), ``~/.canrc``. For the calibration: the values written over UDS (kept in the
DTC store) win over the file's until they are cleared from the store, and the file's over the
model file's own. An unknown key is an error naming the nearest known key.
"""

from __future__ import annotations

import argparse
import difflib
import sys
import textwrap
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.diagnosis.calibration import KEYS as CALIBRATION_KEYS
from diagd.diagnosis.calibration import SettingError, check
from diagd.errors import DiagdError

GIVEN = "_given_options"  # namespace attribute: dests given on the command line
NOT_IN_FILE = {"help", "version", "config"}  # options that are no config keys
# Example values for `diagd config example` where an option has no default (checked against
# the table by the tests: a key here that is no option fails).
EXAMPLES: dict[str, Any] = {
    "interface": "socketcan",
    "channel": "can0",
    "bitrate": 500000,
    "port": 43113,
    "dbc": "/etc/diagd/engine.dbc",
    "model": "/etc/diagd/model.npz",
    "store": "/var/lib/diagd/dtc.sqlite3",
    "events": "-",
    "events_max_bytes": 10 * 1024 * 1024,
    "uds_secret_file": "/etc/diagd/uds-secret",
    "duration": 3600.0,
    "metrics_port": 9108,
    "ambient_kpa": 84.5,
    "ambient_degc": -5.0,
}
# UDS IDs default to the model's signal map, else these (diagd.can.signalmap.DEFAULT_UDS)
_UDS_EXAMPLES = {"uds_rx": 0x7E1, "uds_tx": 0x7E9, "uds_functional": 0x7DF}


class ConfigError(DiagdError):
    """A configuration file is unreadable, not TOML, or has an unknown key or a bad value."""


@dataclass
class Config:
    """A checked configuration file: option values by argparse dest, calibration by key."""

    path: Path
    options: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, float] = field(default_factory=dict)


# -- the table: the live parser's actions ---------------------------------------------------------
def option_table(actions: Iterable[argparse.Action]) -> dict[str, argparse.Action]:
    """Config key -> action, for every long option (aliases included) of ``actions``."""
    table: dict[str, argparse.Action] = {}
    for a in actions:
        if a.dest in NOT_IN_FILE or a.dest == argparse.SUPPRESS or not a.option_strings:
            continue
        for opt in a.option_strings:
            if opt.startswith("--"):
                table[opt[2:].replace("-", "_")] = a
    return table


def primary_key(action: argparse.Action) -> str:
    return next(o for o in action.option_strings if o.startswith("--"))[2:].replace("-", "_")


def track_given(actions: Iterable[argparse.Action]) -> None:
    """Make each action note its dest in ``namespace._given_options`` when it appears on the
    command line, so the file fills in only what the command line did not say."""
    for a in actions:
        if not isinstance(a, _Tracked):
            a.__class__ = _tracked(type(a))


class _Tracked:
    pass


_TRACKED: dict[type, type] = {}


def _tracked(cls: type) -> type:
    if cls not in _TRACKED:

        def __call__(self, parser, namespace, values, option_string=None):
            given = getattr(namespace, GIVEN, None)
            if given is None:
                given = set()
                setattr(namespace, GIVEN, given)
            given.add(self.dest)
            return cls.__call__(self, parser, namespace, values, option_string)

        _TRACKED[cls] = type(cls.__name__, (cls, _Tracked), {"__call__": __call__})
    return _TRACKED[cls]


# -- reading and checking -------------------------------------------------------------------------
def read(path: str | Path, table: Mapping[str, argparse.Action]) -> Config:
    """Read and check ``path``; `ConfigError` (one line, naming the file and the key) if not."""
    if sys.version_info >= (3, 11):  # imported here: every command builds the daemon's options
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read the config file {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file (TOML expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse(data, table, p)


def parse(data: Mapping[str, Any], table: Mapping[str, argparse.Action], path: Path) -> Config:
    cfg = Config(path=path)
    sections = _calibration_sections()
    unknown: list[str] = []
    for key, value in data.items():
        if key in sections and isinstance(value, dict):
            for sub, v in value.items():
                full = f"{key}.{sub}"
                if full not in CALIBRATION_KEYS:
                    unknown.append(full)
                    continue
                try:
                    cfg.calibration[full] = check(full, v)
                except SettingError as exc:
                    raise ConfigError(f"{path}: {exc}") from None
            continue
        action = table.get(key)
        if action is None:
            unknown.append(key)
            continue
        if action.dest in cfg.options:
            raise ConfigError(f"{path}: {key}: the same option is set twice (under two names)")
        cfg.options[action.dest] = _value(key, value, action, path)
    if unknown:
        known = sorted(set(table) | set(CALIBRATION_KEYS) | set(sections))
        raise ConfigError(f"{path}: " + "; ".join(_unknown(k, known) for k in unknown))
    return cfg


def _calibration_sections() -> set[str]:
    return {k.split(".")[0] for k in CALIBRATION_KEYS}


def _unknown(key: str, known: list[str]) -> str:
    near = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    if not near and "." in key:  # [detection] typo_key: match the part after the table
        head, _, tail = key.partition(".")
        cands = [k.partition(".")[2] for k in known if k.startswith(head + ".")]
        near = [f"{head}.{m}" for m in difflib.get_close_matches(tail, cands, n=1, cutoff=0.6)]
    hint = f" (did you mean {near[0]!r}?)" if near else " (see `diagd config example`)"
    return f"unknown key {key!r}{hint}"


def _value(key: str, value: Any, action: argparse.Action, path: Path) -> Any:
    where = f"{path}: {key}"
    if action.nargs == 0:  # store_true / store_false
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expects true or false, not {value!r}")
        return value if isinstance(action, argparse._StoreTrueAction) else not value
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise ConfigError(f"{where}: expects a string or a number, not {value!r}")
    conv = action.type
    try:
        if conv is Path:
            if not isinstance(value, str):
                raise ValueError(f"expects a path (a string), not {value!r}")
            out: Any = _relative_to(path, Path(value))
        elif conv is not None and callable(conv):
            out = conv(value if isinstance(value, str) else str(value))
        elif isinstance(value, str):
            out = value if action.dest != "events" else _events_path(path, value)
        else:
            raise ValueError(f"expects a string, not {value!r}")
    except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if action.choices is not None and out not in action.choices:
        raise ConfigError(f"{where}: {out!r} is not one of {', '.join(map(str, action.choices))}")
    return out


def _relative_to(path: Path, p: Path) -> Path:
    p = p.expanduser()
    return p if p.is_absolute() else (path.resolve().parent / p)


def _events_path(path: Path, value: str) -> str:
    return value if value == "-" else str(_relative_to(path, Path(value)))


# -- applying -------------------------------------------------------------------------------------
def apply(args: argparse.Namespace, cfg: Config) -> None:
    """Set every option of ``cfg`` that the command line did not give on ``args``."""
    given: set[str] = getattr(args, GIVEN, None) or set()
    for dest, value in cfg.options.items():
        if dest not in given:
            setattr(args, dest, value)


def changed(
    old: argparse.Namespace, new: argparse.Namespace, table: Mapping[str, argparse.Action]
) -> list[str]:
    """Config keys whose effective value differs between two namespaces (primary names)."""
    out = []
    for a in {id(a): a for a in table.values()}.values():
        if getattr(old, a.dest, None) != getattr(new, a.dest, None):
            out.append(primary_key(a))
    return sorted(out)


# -- the example ----------------------------------------------------------------------------------
HEADER = """\
# diagd configuration (TOML): `diagd --config FILE`; check it with `diagd config check FILE`.
# Keys are the daemon's long options with "-" as "_" (`diagd --help` says more about each).
# Precedence: the command line > this file > the environment (CAN_INTERFACE, CAN_CHANNEL,
# CAN_BITRATE, DIAGD_UDS_SECRET) > ~/.canrc. Relative paths are relative to this file's folder.
# SIGHUP (`systemctl reload diagd`) re-reads this file and the model file; a bad new model is
# refused and the old one keeps running. Every line below is commented out: uncomment to set.
"""


def example(parser: argparse.ArgumentParser, model_defaults: Mapping[str, float]) -> str:
    """A commented file with every key of ``parser``'s live options, by option group."""
    lines = [HEADER]
    for group in parser._action_groups:
        actions = [a for a in group._group_actions if option_table([a])]
        if not actions:
            continue
        lines.append(f"## {group.title}")
        for a in actions:
            help_text = (a.help or "").replace("%(default)s", str(a.default))
            if a.default not in (None, False, argparse.SUPPRESS) and "default" not in help_text:
                help_text += f" (default: {_toml(a.default)})"
            lines += textwrap.wrap(help_text, 98, initial_indent="# ", subsequent_indent="# ")
            aliases = [k for k, b in option_table([a]).items() if k != primary_key(a)]
            if aliases:
                lines.append(f"# (also: {', '.join(aliases)})")
            lines.append(f"#{primary_key(a)} = {_toml(_example_value(a))}")
        lines.append("")
    lines.append(
        "## calibration: on top of the model file's own values; values written over UDS (kept\n"
        "## in the DTC store) win over these until they are cleared from the store"
    )
    from diagd.diagnosis.calibration import RANGES

    section = None
    for key in CALIBRATION_KEYS:
        head, _, tail = key.partition(".")
        if head != section:
            lines.append(f"#[{head}]")
            section = head
        lo, hi = RANGES[key]
        lines.append(f"# {key}: {lo}..{hi}")
        lines.append(f"#{tail} = {_toml(model_defaults.get(key, 1.0))}")
    return "\n".join(lines) + "\n"


def _example_value(a: argparse.Action) -> Any:
    key = primary_key(a)
    if key in EXAMPLES:
        return EXAMPLES[key]
    if key in _UDS_EXAMPLES:
        return _HexInt(_UDS_EXAMPLES[key])
    if isinstance(a.default, int) and key.startswith("uds_"):
        return _HexInt(a.default)
    return a.default


class _HexInt(int):
    pass


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, _HexInt):
        return f"0x{v:03X}"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
