"""`diagd` with no subcommand: the daemon on a live bus."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from diagd.busconfig import BusOpenError, describe, open_bus, resolve_bus_config
from diagd.dbc import DTC_ID, RESIDUALS_ID, STATUS_ID, DbcError, load_database

LIVE_EPILOG = """\
examples:
  diagd --channel vcan0                      SocketCAN (create vcan0 first, see README)
  diagd -i udp_multicast --events ev.jsonl   several processes on one machine, no SocketCAN
  CAN_INTERFACE=virtual diagd ...            bus settings from the environment or ~/.canrc
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    bus = parser.add_argument_group(
        "bus (python-can; also CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE and ~/.canrc)"
    )
    bus.add_argument("--interface", "-i", help="python-can interface (default: socketcan)")
    bus.add_argument("--channel", "-c", help="channel (default: vcan0 for socketcan)")
    bus.add_argument("--bitrate", type=int, help="bit rate in bit/s, for interfaces that set it")
    bus.add_argument(
        "--port", type=int, help="udp_multicast port (default 43113; give each bench its own)"
    )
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
        "--no-uds", action="store_true", help="do not answer UDS/OBD requests on 0x7E1/0x7DF"
    )
    live.add_argument(
        "--max-runtime",
        type=float,
        metavar="S",
        help="stop by itself after S seconds (scripted runs); default: until SIGINT/SIGTERM",
    )
    live.add_argument("--quiet", "-q", action="store_true", help="print only errors")


def _err(msg: str) -> int:
    print(f"diagd: error: {msg}", file=sys.stderr)
    return 2


def build_components(args: argparse.Namespace, *, store_default: bool = True) -> dict[str, Any]:
    """DBC, decoder, diagnoser, DTC manager (+ store) from the common options; raise SystemExit
    with a clear message on any of the newcomer errors (no model, wrong DBC, bad store)."""
    from diagd.decoder import FrameDecoder
    from diagd.dtc import DtcManager
    from diagd.modelfile import ModelFileError
    from diagd.pipeline import Diagnoser
    from diagd.store import DtcStore, StoreError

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


def run(args: argparse.Namespace) -> int:
    from diagd.daemon import Daemon
    from diagd.events import EventLog
    from diagd.reconnect import ResilientBus
    from diagd.session import DiagSession
    from diagd.txframes import TxEncoder

    try:
        cfg = resolve_bus_config(args.interface, args.channel, args.bitrate, port=args.port)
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

    try:
        bus = ResilientBus(lambda: open_bus(cfg), on_error=on_bus_error, on_reconnect=on_reconnect)
    except BusOpenError as exc:
        return _err(str(exc))
    session = DiagSession(
        decoder=parts["decoder"],
        diagnoser=parts["diagnoser"],
        dtc=parts["dtc"],
        events=events,
        tx=TxEncoder(parts["db"]),
        send=bus.send,
        clock=time.time,
    )
    parts["dtc"].start_operation_cycle(time.time())
    own_ids = frozenset({DTC_ID, RESIDUALS_ID, STATUS_ID, 0x7E9})
    daemon = Daemon(bus, session, own_ids=own_ids)
    uds = None
    if not args.no_uds:
        uds = _start_uds(bus, daemon, session, parts)
    daemon.install_signal_handlers()
    events.emit("started", time.time(), bus=describe(cfg), uds=uds is not None)
    if not args.quiet:
        print(
            f"diagd: listening on {describe(cfg)}"
            + (", UDS on 0x7E1/0x7DF -> 0x7E9" if uds else "")
            + (f", events -> {args.events}" if args.events else "")
            + ". Ctrl-C to stop.",
            file=sys.stderr,
        )
    try:
        daemon.run(duration_s=args.max_runtime)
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
    return 0


def _start_uds(bus: Any, daemon: Any, session: Any, parts: dict[str, Any]) -> Any:
    try:
        from diagd import uds
    except ImportError:
        return None
    starter = getattr(uds, "start_for_daemon", None)
    if starter is None:
        return None
    return starter(bus=bus, notifier=daemon.notifier, session=session, parts=parts)
