"""`diagd` with no subcommand: the daemon on a live bus.

Imported for every `diagd` command line (the top-level options are the daemon's), so at the
top it imports only what the options need: the bus, the DBC, the model and the diagnosis
libraries are imported when the daemon starts (`run`, `build_components`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from diagd.cli import service_config
from diagd.cli.components import _err, build_components, make_session
from diagd.cli.options import (
    Parser,
    add_ambient,
    add_bus_options,
    add_duration,
    bus_args,
    use_ambient,
)
from diagd.dtc.status import STATUS_REPORTED
from diagd.errors import DiagdError
from diagd.views.status_text import dtc_change_line, status_short

LIVE_EPILOG = """\
examples:
  diagd --channel vcan0                      SocketCAN (create vcan0 first, see README)
  diagd -i udp_multicast --events ev.jsonl   several processes on one machine, no SocketCAN
  CAN_INTERFACE=virtual diagd ...            bus settings from the environment or ~/.canrc
  diagd --config /etc/diagd/diagd.toml       options from a file (`diagd config example`)
  diagd --metrics-port 9108                  Prometheus metrics on 127.0.0.1:9108/metrics
"""

RELOADABLE = {"model"}  # config keys a SIGHUP applies; the others need a restart


class LiveError(DiagdError):
    """A live option that cannot be used as given."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    first = len(parser._actions)
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="read the options below from this TOML file (`diagd config example`); options "
        "given on the command line win over it, it wins over the environment",
    )
    add_bus_options(parser)
    live = parser.add_argument_group("daemon")
    live.add_argument("--dbc", type=Path, help="CAN database (default: the shipped engine.dbc)")
    live.add_argument("--model", type=Path, help="model file (default: the shipped model)")
    live.add_argument(
        "--store",
        type=Path,
        help="DTC memory, SQLite (default: $XDG_STATE_HOME/diagd/dtc.sqlite3)",
    )
    live.add_argument("--events", help="append events as JSON lines to this file ('-': stdout)")
    live.add_argument(
        "--events-max-bytes",
        type=_positive_int,
        metavar="N",
        help="rotate the events file when it reaches N bytes (FILE.1, FILE.2, ...)",
    )
    live.add_argument(
        "--events-keep",
        type=_positive_int,
        default=5,
        metavar="K",
        help="rotated events files to keep",
    )
    uds = parser.add_argument_group("UDS / OBD-II server (ISO-TP, see docs/uds.md)")
    uds.add_argument("--no-uds", action="store_true", help="do not answer UDS/OBD requests")
    uds.add_argument(
        "--uds-rx", type=_can_id, metavar="ID",
        help="physical request ID (default: the model's signal map [uds], else 0x7E1)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-tx", type=_can_id, metavar="ID",
        help="response ID (default: the signal map's, else 0x7E9)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-functional", type=_can_id, metavar="ID",
        help="functional (OBD-II) request ID (default: the signal map's, else 0x7DF)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-secret-file",
        type=Path,
        metavar="F",
        help="SecurityAccess secret (>= 8 bytes, file contents); without it 0x27 and writes "
        "(0x2E) are refused. Also $DIAGD_UDS_SECRET",
    )
    metrics = parser.add_argument_group("metrics (Prometheus, see docs/monitoring.md)")
    metrics.add_argument(
        "--metrics-port",
        type=_port,
        metavar="PORT",
        help="serve Prometheus metrics over HTTP on this port (0: any free port; default: none)",
    )
    metrics.add_argument(
        "--metrics-address",
        default="127.0.0.1",
        metavar="ADDR",
        help="address the metrics are served on ('::1' under the shipped systemd unit)",
    )
    add_ambient(live)
    add_duration(live, "until SIGINT/SIGTERM (scripted runs: stop after S seconds)")
    live.add_argument(
        "-q", "--quiet", action="store_true", help="print only errors, not each DTC change"
    )
    service_config.track_given(parser._actions[first:])


def live_parser() -> argparse.ArgumentParser:
    """A parser with exactly the live options: the table of the config file's keys."""
    parser = Parser(prog="diagd", add_help=False)
    add_arguments(parser)
    return parser


def config_table() -> dict[str, argparse.Action]:
    return service_config.option_table(live_parser()._actions)


def _positive_int(text: str) -> int:
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1: {text}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port outside 0..65535: {text}")
    return v


def _can_id(text: str) -> int:
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CAN ID: {text!r} (e.g. 0x7E1)") from None
    if not 0 <= v <= 0x7FF:
        raise argparse.ArgumentTypeError(f"11-bit CAN IDs only: {text}")
    return v


def run(args: argparse.Namespace) -> int:
    from diagd.can.busconfig import BusOpenError, describe, open_bus, resolve_bus_config
    from diagd.can.reconnect import ResilientBus
    from diagd.runtime.daemon import Daemon, OwnFrames
    from diagd.runtime.events import EventLog
    from diagd.runtime.notify import SystemdNotify

    cli_view = dict(vars(args))  # the command line alone, before the file: what SIGHUP re-reads
    calibration = _load_config(args)
    if args.events_max_bytes is not None and args.events in (None, "-"):
        raise LiveError("--events-max-bytes rotates an events file: give --events FILE")
    try:
        cfg = resolve_bus_config(**bus_args(args))
    except BusOpenError as exc:
        return _err(str(exc))
    parts = build_components(args)
    events = EventLog(args.events, max_bytes=args.events_max_bytes, keep=args.events_keep)
    if parts["store_moved"] is not None:
        print(
            f"diagd: warning: DTC store was unreadable, moved to {parts['store_moved']}",
            file=sys.stderr,
        )

    def on_bus_error(exc: Exception) -> None:
        events.emit("bus_error", time.time(), error=f"{type(exc).__name__}: {exc}")

    def on_reconnect(n: int) -> None:
        events.emit("bus_reconnected", time.time(), reconnects=n)

    # Receive only what the daemon consumes: on SocketCAN the kernel then drops the rest of a
    # busy vehicle bus (and our own frames) before they wake us; elsewhere python-can filters.
    ids = parts["ids"]
    wanted = []
    if not args.no_uds:
        wanted += [ids["physical_rx"], ids["functional_rx"]]
    watch = frozenset({ids["status_id"]})  # another daemon sends DIAG_Status too (OwnFrames)
    wanted += sorted(watch)
    filters = parts["decoder"].frame_filters()
    filters += [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in wanted]
    try:
        bus = ResilientBus(
            lambda: open_bus(cfg, can_filters=filters),
            on_error=on_bus_error,
            on_reconnect=on_reconnect,
        )
    except BusOpenError as exc:
        return _err(str(exc))
    own = OwnFrames(bus.send, watch, loopback=cfg.get("interface") == "udp_multicast")
    session = make_session(parts, events, send=own.send, clock=time.time)
    _subscribe_lines(events, quiet=args.quiet)
    parts["dtc"].start_operation_cycle(time.time())
    own_ids = frozenset({ids["dtc_id"], ids["residuals_id"], ids["status_id"], ids["physical_tx"]})
    metrics = None
    if args.metrics_port is not None:
        metrics = _metrics(args, session, bus, parts["diagnoser"])
    service = LiveService(args, cli_view, session, parts, events, metrics, calibration)
    daemon = Daemon(
        bus, session, own_ids=own_ids, own=own, service=SystemdNotify(),
        on_reload=service.reload,
        on_latency=metrics.observe_latency if metrics is not None else None,
        compiled=True,  # the compiled step (numba); numpy when it cannot be loaded
    )  # fmt: skip
    for problem in service.apply_settings():
        events.emit("setting_ignored", time.time(), problem=problem)
    uds = None
    if not args.no_uds:
        try:
            uds = service.uds = _start_uds(args, daemon, parts, service.applier, events)
        except (ValueError, OSError) as exc:
            daemon.stop()
            bus.shutdown()
            if metrics is not None:
                metrics.close()
            return _err(f"cannot start the UDS server: {exc}")
    daemon.install_signal_handlers()
    started: dict[str, Any] = {
        "bus": describe(cfg), "uds": uds is not None, "compiled": daemon.compiled,
    }  # fmt: skip
    if metrics is not None and metrics.address is not None:
        started["metrics"] = _hostport(*metrics.address)
    if args.config is not None:
        started["config"] = str(args.config)
    events.emit("started", time.time(), **started)
    if not args.quiet:
        print(
            f"diagd: listening on {describe(cfg)}"
            + (
                f", UDS on 0x{ids['physical_rx']:03X}/0x{ids['functional_rx']:03X} -> "
                f"0x{ids['physical_tx']:03X}"
                if uds
                else ""
            )
            + (f", events -> {args.events}" if args.events else "")
            + (f", metrics on {_hostport(*metrics.address)}" if metrics and metrics.address else "")
            + ". Ctrl-C to stop.",
            file=sys.stderr,
        )
    daemon.ready()  # READY=1: the bus is open, the model loaded, UDS answering
    try:
        daemon.run(duration_s=args.duration)
    finally:
        if uds is not None:
            uds.stop()
        daemon.stop()
        with session.lock:
            parts["dtc"].end_operation_cycle(time.time())
            parts["dtc"].flush()
        st = parts["decoder"].stats
        bad = getattr(bus, "rejected", 0)  # datagrams the bus itself refused (udp_multicast)
        events.emit(
            "stopped",
            time.time(),
            samples=session.stats.samples,
            frames_accepted=st.accepted,
            frames_rejected=st.rejected,
            bus_rejected=bad if isinstance(bad, int) else 0,
            samples_held=session.stats.held,
            dtc_tail_results=parts["dtc"].tail_results,
        )
        if metrics is not None:
            metrics.close()
        bus.shutdown()
        if parts["store"] is not None:
            parts["store"].close()
        events.close()
    if not args.quiet:
        print(
            f"diagd: stopped after {session.stats.samples} samples "
            f"({st.accepted} frames accepted, {st.rejected} rejected)",
            file=sys.stderr,
        )
        for r in parts["dtc"].records():
            if r.status & STATUS_REPORTED:
                print(
                    f"  {r.code}  {r.kind:<13} status 0x{r.status:02X}  {status_short(r.status)}",
                    file=sys.stderr,
                )
    return 0


def _load_config(args: argparse.Namespace) -> dict[str, float]:
    """Fill ``args`` from ``--config`` (what the command line did not give); the file's
    calibration settings."""
    if getattr(args, "config", None) is None:
        return {}
    cfg = service_config.read(args.config, config_table())
    service_config.apply(args, cfg)
    return cfg.calibration


def _subscribe_lines(events: Any, *, quiet: bool) -> None:
    """What a person sees on stderr: each DTC change (unless quiet) and reload problems."""

    def show(rec: dict[str, Any]) -> None:
        kind = rec["event"]
        line: str | None
        if kind == "reload_refused":
            line = f"diagd: warning: reload refused, the running model is kept: {rec['error']}"
        elif kind == "reload_needs_restart":
            line = f"diagd: warning: changed, takes a restart: {', '.join(rec['keys'])}"
        elif quiet:
            return
        elif kind == "reloaded":
            line = f"diagd: reloaded, model {rec['model']} ({rec['model_version']})"
        elif kind in ("second_daemon", "second_sender"):
            line = f"diagd: warning: {rec['what']}"
        else:  # t: s since the first frame, as `diagd demo` shows it
            line = dtc_change_line(rec, rec.get("elapsed_s", 0.0))
        if line is not None:
            print(line, file=sys.stderr, flush=True)

    events.subscribe(show)


def _hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _metrics(args: argparse.Namespace, session: Any, bus: Any, diagnoser: Any) -> Any:
    from diagd.runtime.metrics import DaemonMetrics
    from diagd.runtime.reload import model_identity

    version, model_hash = model_identity(args.model, diagnoser)
    metrics = DaemonMetrics(
        session, bus=bus, model_version=version, model_hash=model_hash, preset=diagnoser.preset
    )
    try:
        metrics.serve(args.metrics_port, args.metrics_address)
    except DiagdError:
        bus.shutdown()
        raise
    return metrics


class LiveService:
    """What SIGHUP does to a running daemon (`reload`), and the calibration layers."""

    def __init__(self, args, cli_view, session, parts, events, metrics, calibration) -> None:
        from diagd.runtime.settings import SettingsApplier

        self.args = args
        self.cli_view = cli_view
        self.session = session
        self.parts = parts
        self.events = events
        self.metrics = metrics
        self.calibration = calibration  # the config file's [detection]/[isolation]
        self.applier = SettingsApplier(parts["diagnoser"])
        self.uds: Any = None

    def layers(self) -> tuple[dict[str, Any], ...]:
        """Calibration, lowest first: the file's, then those written over UDS (the store)."""
        store = self.parts["store"]
        return (self.calibration, store.settings() if store is not None else {})

    def apply_settings(self) -> list[str]:
        problems: list[str] = []
        for layer in self.layers():
            problems += self.applier.apply(layer)
        return problems

    def reload(self) -> None:
        """Re-read the config file and the model file; swap the model if it is good. A bad
        file is refused with a ``reload_refused`` event and nothing changes."""
        from diagd.diagnosis.pipeline import Diagnoser
        from diagd.runtime.reload import model_identity, swap_model

        args, events = self.args, self.events
        new = argparse.Namespace(**self.cli_view)
        try:
            calibration = _load_config(new)
            diagnoser = Diagnoser.from_file(new.model, dbc_path=args.dbc)
            # a change needs a restart
            use_ambient(
                diagnoser, getattr(args, "ambient_kpa", None), getattr(args, "ambient_degc", None)
            )
            version, model_hash = model_identity(new.model, diagnoser)
        except (DiagdError, OSError) as exc:
            events.emit("reload_refused", time.time(), error=str(exc))
            if self.metrics is not None:
                self.metrics.count_reload(False)
            return
        restart = [
            k for k in service_config.changed(args, new, config_table()) if k not in RELOADABLE
        ]
        self.calibration = calibration
        problems = swap_model(
            self.session, diagnoser, applier=self.applier, layers=self.layers(), uds=self.uds,
            model_version=version, model_hash=model_hash,
        )  # fmt: skip
        args.model = new.model
        now = time.time()
        for problem in problems:
            events.emit("setting_ignored", now, problem=problem)
        model = str(new.model) if new.model is not None else "(shipped)"
        events.emit(
            "reloaded", now, model=model, model_version=version, model_hash=model_hash,
            calibration=sorted(self.applier.current),
        )  # fmt: skip
        if restart:
            events.emit("reload_needs_restart", now, keys=restart)
        if self.metrics is not None:
            self.metrics.set_model(version=version, hash=model_hash, preset=diagnoser.preset)
            self.metrics.count_reload(True)


def _start_uds(args, daemon, parts, applier, events) -> Any:
    import os

    from diagd.runtime.reload import model_identity
    from diagd.uds.config import UdsConfig
    from diagd.uds.security import SecurityConfig
    from diagd.uds.server import UdsServer, diagnoser_setting_defaults

    secret = None
    if args.uds_secret_file is not None:  # refused unless chmod 600 (SecretFileError, 1 line)
        from diagd.uds.security import load_secret_file

        secret = load_secret_file(args.uds_secret_file)
    elif os.environ.get("DIAGD_UDS_SECRET"):
        secret = os.environ["DIAGD_UDS_SECRET"].encode()
    config = UdsConfig(
        physical_rxid=parts["ids"]["physical_rx"],
        physical_txid=parts["ids"]["physical_tx"],
        functional_rxid=parts["ids"]["functional_rx"],
        security=SecurityConfig(secret=secret),
        # before any write the DIDs read what runs: the model's values, the config file's over
        setting_defaults={**diagnoser_setting_defaults(parts["diagnoser"]), **applier.current},
    )
    version, model_hash = model_identity(args.model, parts["diagnoser"])

    def on_setting(key: str, value: float) -> None:
        with daemon.session.lock:
            applier.set(key, value)
        events.emit("setting_written", time.time(), key=key, value=value)

    return UdsServer.for_daemon(
        daemon, config=config, model_version=version, model_hash=model_hash,
        on_setting=on_setting,
    ).start()  # fmt: skip
