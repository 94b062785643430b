"""`diagd` with no subcommand: the daemon on a live bus."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from diagd.can.busconfig import BusOpenError, describe, open_bus, resolve_bus_config
from diagd.can.dbc import DTC_ID, RESIDUALS_ID, STATUS_ID, DbcError, load_database
from diagd.cli.options import add_bus_options, add_duration, bus_args
from diagd.dtc.status import STATUS_REPORTED
from diagd.runtime.settings import SettingsApplier
from diagd.views.status_text import dtc_change_line, status_short

LIVE_EPILOG = """\
examples:
  diagd --channel vcan0                      SocketCAN (create vcan0 first, see README)
  diagd -i udp_multicast --events ev.jsonl   several processes on one machine, no SocketCAN
  CAN_INTERFACE=virtual diagd ...            bus settings from the environment or ~/.canrc
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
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
    uds = parser.add_argument_group("UDS / OBD-II server (ISO-TP, see docs/uds.md)")
    uds.add_argument("--no-uds", action="store_true", help="do not answer UDS/OBD requests")
    uds.add_argument(
        "--uds-rx", type=_can_id, default=0x7E1, metavar="ID",
        help="physical request ID (default 0x7E1)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-tx", type=_can_id, default=0x7E9, metavar="ID",
        help="response ID (default 0x7E9)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-functional", type=_can_id, default=0x7DF, metavar="ID",
        help="functional (OBD-II) request ID (default 0x7DF)",
    )  # fmt: skip
    uds.add_argument(
        "--uds-secret-file",
        type=Path,
        metavar="F",
        help="SecurityAccess secret (>= 8 bytes, file contents); without it 0x27 and writes "
        "(0x2E) are refused. Also $DIAGD_UDS_SECRET",
    )
    add_duration(live, "until SIGINT/SIGTERM (scripted runs: stop after S seconds)")
    live.add_argument(
        "-q", "--quiet", action="store_true", help="print only errors, not each DTC change"
    )


def _can_id(text: str) -> int:
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CAN ID: {text!r} (e.g. 0x7E1)") from None
    if not 0 <= v <= 0x7FF:
        raise argparse.ArgumentTypeError(f"11-bit CAN IDs only: {text}")
    return v


def _err(msg: str) -> int:
    print(f"diagd: error: {msg}", file=sys.stderr)
    return 2


def build_components(args: argparse.Namespace, *, store_default: bool = True) -> dict[str, Any]:
    """DBC, decoder, diagnoser, DTC manager (+ store) from the common options; raise SystemExit
    with a clear message on any of the newcomer errors (no model, wrong DBC, bad store)."""
    from diagd.can.decoder import FrameDecoder
    from diagd.diagnosis.modelfile import ModelFileError
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.dtc.manager import DtcManager
    from diagd.dtc.store import DtcStore, StoreError

    try:
        db = load_database(getattr(args, "dbc", None))
    except DbcError as exc:
        raise SystemExit(_err(str(exc))) from None
    try:
        diagnoser = Diagnoser.from_file(
            getattr(args, "model", None), dbc_path=getattr(args, "dbc", None)
        )
    except ModelFileError as exc:
        raise SystemExit(_err(str(exc))) from None
    store = None
    moved = None
    store_path = getattr(args, "store", None)
    if store_path is not None or store_default:
        try:
            store, moved = DtcStore.open_or_recover(store_path)
        except StoreError as exc:
            raise SystemExit(_err(str(exc))) from None
    dtc = DtcManager(store=store)
    return {
        "db": db,
        "decoder": FrameDecoder(db),
        "diagnoser": diagnoser,
        "dtc": dtc,
        "store": store,
        "store_moved": moved,
    }


def make_session(parts: dict[str, Any], events: Any, *, send: Any = None, **kw: Any) -> Any:
    """The DiagSession over build_components' parts; with ``send`` it also transmits the DIAG
    frames (live and demo), without it it only diagnoses (replay)."""
    from diagd.can.txframes import TxEncoder
    from diagd.runtime.session import DiagSession

    return DiagSession(
        decoder=parts["decoder"],
        diagnoser=parts["diagnoser"],
        dtc=parts["dtc"],
        events=events,
        tx=TxEncoder(parts["db"]) if send is not None else None,
        send=send,
        **kw,
    )


def run(args: argparse.Namespace) -> int:
    from diagd.can.reconnect import ResilientBus
    from diagd.runtime.daemon import Daemon, OwnFrames
    from diagd.runtime.events import EventLog

    try:
        cfg = resolve_bus_config(**bus_args(args))
    except BusOpenError as exc:
        return _err(str(exc))
    parts = build_components(args)
    events = EventLog(args.events)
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
    wanted = [
        parts["db"].get_message_by_name(name).frame_id for name in ("ECM_AirPath", "ECM_Actuation")
    ]
    if not args.no_uds:
        wanted += [args.uds_rx, args.uds_functional]
    watch = frozenset({STATUS_ID})  # another daemon sends DIAG_Status too (OwnFrames)
    wanted += sorted(watch)
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in wanted]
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
    if not args.quiet:
        # Each DTC change in the foreground, as `diagd demo` shows it (t: s since the first frame).
        def show(rec: dict[str, Any]) -> None:
            line = dtc_change_line(rec, rec.get("elapsed_s", 0.0))
            if rec["event"] in ("second_daemon", "second_sender"):
                line = f"diagd: warning: {rec['what']}"
            if line is not None:
                print(line, file=sys.stderr, flush=True)

        events.subscribe(show)
    parts["dtc"].start_operation_cycle(time.time())
    own_ids = frozenset({DTC_ID, RESIDUALS_ID, STATUS_ID, args.uds_tx})
    daemon = Daemon(bus, session, own_ids=own_ids, own=own)
    applier = SettingsApplier(parts["diagnoser"])
    if parts["store"] is not None:
        for problem in applier.apply(parts["store"].settings()):
            events.emit("setting_ignored", time.time(), problem=problem)
    uds = None
    if not args.no_uds:
        try:
            uds = _start_uds(args, daemon, parts, applier, events)
        except (ValueError, OSError) as exc:
            daemon.stop()
            bus.shutdown()
            return _err(f"cannot start the UDS server: {exc}")
    daemon.install_signal_handlers()
    events.emit("started", time.time(), bus=describe(cfg), uds=uds is not None)
    if not args.quiet:
        print(
            f"diagd: listening on {describe(cfg)}"
            + (
                f", UDS on 0x{args.uds_rx:03X}/0x{args.uds_functional:03X} -> 0x{args.uds_tx:03X}"
                if uds
                else ""
            )
            + (f", events -> {args.events}" if args.events else "")
            + ". Ctrl-C to stop.",
            file=sys.stderr,
        )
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
        events.emit(
            "stopped",
            time.time(),
            samples=session.stats.samples,
            frames_accepted=st.accepted,
            frames_rejected=st.rejected,
        )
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


def _start_uds(args, daemon, parts, applier, events) -> Any:
    import hashlib
    import os

    from diagd.resources import default_model_path
    from diagd.uds.config import UdsConfig
    from diagd.uds.security import SecurityConfig
    from diagd.uds.server import UdsServer

    secret = None
    if args.uds_secret_file is not None:  # refused unless chmod 600 (SecretFileError, 1 line)
        from diagd.uds.security import load_secret_file

        secret = load_secret_file(args.uds_secret_file)
    elif os.environ.get("DIAGD_UDS_SECRET"):
        secret = os.environ["DIAGD_UDS_SECRET"].encode()
    config = UdsConfig(
        physical_rxid=args.uds_rx,
        physical_txid=args.uds_tx,
        functional_rxid=args.uds_functional,
        security=SecurityConfig(secret=secret),
    )
    model_path = Path(args.model) if args.model else default_model_path()
    npz = model_path.with_suffix(".npz")
    model_hash = hashlib.sha256(npz.read_bytes()).hexdigest() if npz.is_file() else ""
    d = parts["diagnoser"]
    version = f"{d.preset} {d.meta.get('diagd_version', '')}".strip()

    def on_setting(key: str, value: float) -> None:
        with daemon.session.lock:
            applier.set(key, value)
        events.emit("setting_written", time.time(), key=key, value=value)

    return UdsServer.for_daemon(
        daemon, config=config, model_version=version, model_hash=model_hash,
        on_setting=on_setting,
    ).start()  # fmt: skip
