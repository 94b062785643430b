"""`diagd config`: check a daemon configuration file, or print a commented example of one."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from diagd.cli import service_config
from diagd.cli.options import HelpFormatter, Parser

EPILOG = """\
examples:
  diagd config example > /etc/diagd/diagd.toml   every key, commented out, with its help
  diagd config check /etc/diagd/diagd.toml       before `systemctl reload diagd`
  diagd --config /etc/diagd/diagd.toml           the daemon; options given here win over the file
  diagd config clear-settings --store S.sqlite3  UDS-written settings out: the file's apply again

The file's keys are the daemon's long options with "-" as "_" (docs/service.md).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "config",
        help="check a configuration file (TOML), or print a commented example",
        description="The daemon's configuration file: `diagd --config FILE` (docs/service.md).",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    actions = p.add_subparsers(dest="config_action", metavar="ACTION", required=True)
    c = actions.add_parser(
        "check",
        help="check FILE: TOML, known keys (the nearest one named), values; exit 2 if not",
        formatter_class=HelpFormatter,
    )
    c.add_argument("file", type=Path, metavar="FILE")
    c.set_defaults(func=run_check)
    e = actions.add_parser(
        "example", help="print a commented file with every key", formatter_class=HelpFormatter
    )
    e.set_defaults(func=run_example)
    cl = actions.add_parser(
        "clear-settings",
        help="remove the calibration settings written over UDS from the DTC store, so the "
        "configuration file's apply again (from the next start or SIGHUP)",
        formatter_class=HelpFormatter,
    )
    cl.add_argument(
        "--store", type=Path, help="DTC store (default: $XDG_STATE_HOME/diagd/dtc.sqlite3)"
    )
    cl.add_argument("keys", nargs="*", metavar="KEY", help="only these (default: all)")
    cl.set_defaults(func=run_clear_settings)


def live_parser() -> argparse.ArgumentParser:
    """A parser with exactly the live daemon's options: the table of config keys."""
    from diagd.cli import live

    parser = Parser(prog="diagd", add_help=False)
    live.add_arguments(parser)
    return parser


def run_check(args: argparse.Namespace) -> int:
    table = service_config.option_table(live_parser()._actions)
    cfg = service_config.read(args.file, table)
    print(
        f"{args.file}: ok ({len(cfg.options)} options, {len(cfg.calibration)} calibration "
        "settings; the model and the bus are checked when the daemon starts or reloads)"
    )
    return 0


def run_clear_settings(args: argparse.Namespace) -> int:
    from diagd.dtc.store import DtcStore

    with DtcStore(args.store) as store:
        gone = store.clear_settings(args.keys or None)
    print(
        f"{store.path}: removed {len(gone)} setting(s)" + (f": {', '.join(gone)}" if gone else "")
    )
    return 0


def run_example(args: argparse.Namespace) -> int:
    sys.stdout.write(service_config.example(live_parser(), _model_defaults()))
    return 0


def _model_defaults() -> dict[str, float]:
    """The shipped model's calibration values (read from its JSON; nothing else loaded)."""
    try:
        from diagd.resources import default_model_path

        meta = json.loads(default_model_path().with_suffix(".json").read_text(encoding="utf-8"))
        out = {
            "detection.threshold_scale": 1.0,
            "detection.combined_threshold": round(float(meta["detector"]["combined"]), 6),
            "detection.filter_x": float(meta["detector"]["filter_x"]),
        }
        if meta.get("classifier"):
            out["isolation.threshold"] = float(meta["classifier"]["threshold"])
        return out
    except (OSError, ValueError, KeyError, TypeError):
        return {"detection.threshold_scale": 1.0}
