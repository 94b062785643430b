"""What every diagnosing command builds from its options: the DBC, the signal map and decoder,
the diagnoser, the DTC manager and store (`build_components`), and the session over them
(`make_session`). Used by the live daemon, `diagd demo` and `diagd replay`; apart from
``diagd.cli.live`` so that replay does not import the daemon's option and config machinery.
Everything heavy is imported when these run."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from diagd import startup
from diagd.cli.options import use_ambient


def _err(msg: str) -> int:
    print(f"diagd: error: {msg}", file=sys.stderr)
    return 2


def build_components(
    args: argparse.Namespace, *, store_default: bool = True, cached_dbc: bool = False
) -> dict[str, Any]:
    """DBC, signal map, decoder, diagnoser, DTC manager (+ store) from the common options; raise
    SystemExit with a clear message on any of the newcomer errors (no model, wrong DBC, bad
    store). The model's signal map says what to read; diagd's own IDs come from the command
    line, else the map, else the defaults (``ids``). ``cached_dbc``: the DBC through the layout
    cache (``diagd.can.dbc_cache``; replay: cantools only where more than the layout is used)."""
    from diagd.can.dbc import DbcError, load_database
    from diagd.can.dbc_cache import open_database
    from diagd.can.signalmap import SignalMapError
    from diagd.can.sources import bus_ids, decoder_for, signal_map_of
    from diagd.diagnosis.modelfile import ModelFileError
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.dtc.manager import DtcManager

    def warn(msg: str) -> None:
        print(f"diagd: warning: {msg}", file=sys.stderr)

    try:
        db = (open_database if cached_dbc else load_database)(getattr(args, "dbc", None), warn=warn)
    except DbcError as exc:
        raise SystemExit(_err(str(exc))) from None
    try:
        diagnoser = Diagnoser.from_file(
            getattr(args, "model", None), dbc_path=getattr(args, "dbc", None)
        )
    except ModelFileError as exc:
        raise SystemExit(_err(str(exc))) from None
    for warning in diagnoser.meta.get("warnings") or ():  # e.g. trained with --force
        print(f"diagd: warning: the model file says: {warning}", file=sys.stderr)
    note = use_ambient(
        diagnoser, getattr(args, "ambient_kpa", None), getattr(args, "ambient_degc", None)
    )
    if note and not getattr(args, "quiet", False):
        print(f"diagd: note: {note}", file=sys.stderr)
    try:
        smap = signal_map_of(diagnoser.signals)
        decoder = decoder_for(db, smap)
    except (SignalMapError, DbcError) as exc:
        raise SystemExit(_err(str(exc))) from None
    # args stay as given: a SIGHUP compares them with the config file's
    ids = bus_ids(smap, {k: getattr(args, a, None) for k, a in _ID_OPTIONS.items()})
    store = None
    moved = None
    store_path = getattr(args, "store", None)
    if store_path is not None or store_default:
        from diagd.dtc.store import DtcStore, StoreError  # sqlite3: only with a store

        try:
            store, moved = DtcStore.open_or_recover(store_path)
        except StoreError as exc:
            raise SystemExit(_err(str(exc))) from None
    dtc = DtcManager(store=store, sample_time_s=diagnoser.sample_time_s)
    startup.ready()  # what lives as long as the run is made: the collector runs again
    return {
        "db": db,
        "signals": smap,
        "ids": ids,
        "decoder": decoder,
        "diagnoser": diagnoser,
        "dtc": dtc,
        "store": store,
        "store_moved": moved,
    }


# signal map [uds] key -> the option that overrides it
_ID_OPTIONS = {"physical_rx": "uds_rx", "physical_tx": "uds_tx", "functional_rx": "uds_functional"}


def make_session(parts: dict[str, Any], events: Any, *, send: Any = None, **kw: Any) -> Any:
    """The DiagSession over build_components' parts; with ``send`` it also transmits the DIAG
    frames (live and demo), without it it only diagnoses (replay)."""
    from diagd.runtime.session import DiagSession

    tx = None
    if send is not None:  # imported only then: the encoder imports python-can (replay: not)
        from diagd.can.txframes import TxEncoder

        tx = TxEncoder(parts["db"], parts["ids"])
    return DiagSession(
        decoder=parts["decoder"],
        diagnoser=parts["diagnoser"],
        dtc=parts["dtc"],
        events=events,
        tx=tx,
        send=send,
        **kw,
    )
