"""One log, one model: the replay's DTC events, counts and per-minute residual statistics.

:func:`diagnose_log` is ``diagd replay LOG`` as a library call, for one log on its own: a fresh
session (decoder, diagnoser, in-memory DTC memory, one operation cycle started as ``diagd
replay`` starts it), the log replayed in bulk (:func:`diagd.runtime.bulk_replay.replay_batch`:
one file in memory, about 60 bytes a frame), every ``dtc_status`` event kept with the DTC's
freeze frame, and the verdicts summed up per minute (:class:`diagd.fleet.minutes.MinuteStats`).
Its DTCs and counts are those ``diagd replay LOG --json`` prints.

A log that cannot be diagnosed raises a :class:`diagd.errors.DiagdError`: the log readers'
``LogError`` (missing, unknown format, a .gz that expands too far), or :class:`NotDiagnosable`
(no frame read: not a CAN log; no complete engine sample: wrong DBC, wrong bus or wrong file).
The model and DBC are loaded once per process and path (:func:`load_parts`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from diagd.errors import DiagdError


class NotDiagnosable(DiagdError):
    """The log was read but holds nothing to diagnose (no frame, or no complete engine sample)."""


@dataclass
class LogResult:
    """What one log gave: counts as ``diagd replay --json`` reports them, DTC changes, minutes."""

    path: str
    frames: int = 0
    samples: int = 0
    accepted: int = 0
    rejected: int = 0
    ignored: int = 0
    bad_lines: int = 0
    cycles: int = 1
    first_time_s: float | None = None
    last_time_s: float | None = None
    dtcs: list[dict[str, Any]] = field(default_factory=list)  # code, status, occurrence
    events: list[dict[str, Any]] = field(default_factory=list)  # dtc_status + freeze frame
    minutes: list[dict[str, Any]] = field(default_factory=list)  # MinuteStats rows
    decoder: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0


def _key(path: str | Path | None, model: bool) -> tuple | None:
    """Cache key of a model (its .npz) or DBC file: path, size and modification time."""
    if path is None:
        return None
    p = Path(path)
    if model:
        p = p.with_suffix(".npz") if p.suffix in (".npz", ".json") else p.with_name(p.name + ".npz")
    try:
        st = p.stat()
    except OSError:
        return (os.fspath(path), -1, -1)  # load_parts says what is wrong
    return (os.fspath(path), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=64)
def _parts(model: tuple | None, dbc: tuple | None) -> dict[str, Any]:
    from diagd.diagnosis import modelfile

    return modelfile.load_parts(model[0] if model else None, dbc_path=dbc[0] if dbc else None)


def load_parts(model: str | Path | None, dbc: str | Path | None) -> dict[str, Any]:
    """The model file's ``Diagnoser`` arguments, read once per process and file version (a
    new Diagnoser is built from them for each log).

    :raises diagd.diagnosis.modelfile.ModelFileError: as ``Diagnoser.from_file``."""
    return _parts(_key(model, True), _key(dbc, False))


def build_session(model: str | Path | None = None, dbc: str | Path | None = None):
    """(session, dtc manager, diagnoser) for one log, as ``diagd replay`` builds them: DTCs in
    memory only, nothing transmitted."""
    from diagd.can.dbc import load_database
    from diagd.can.sources import decoder_for, signal_map_of
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.dtc.manager import DtcManager
    from diagd.runtime.events import EventLog
    from diagd.runtime.session import DiagSession

    db = load_database(dbc)
    diagnoser = Diagnoser(**load_parts(model, dbc))
    # Any, as diagd.cli.live.make_session passes them: the session's ports are narrower
    # protocols than these classes' own signatures spell out
    dtc: Any = DtcManager(store=None, sample_time_s=diagnoser.sample_time_s)
    decoder: Any = decoder_for(db, signal_map_of(diagnoser.signals))  # a vehicle's map too
    session = DiagSession(decoder=decoder, diagnoser=diagnoser, dtc=dtc, events=EventLog())
    return session, dtc, diagnoser


def diagnose_log(
    path: str | Path,
    *,
    model: str | Path | None = None,
    dbc: str | Path | None = None,
    name: str | None = None,
    strict: bool = False,
    ambient_kpa: float | None = None,
    ambient_degc: float | None = None,
) -> LogResult:
    """Replay one log file (a local path) and return what it gave (module docstring).

    ``name``: how messages call the log (e.g. its URL, where ``path`` is a local copy).
    ``ambient_kpa`` / ``ambient_degc``: the run's ambient pressure, kPa, and temperature, degC,
    as ``diagd replay --ambient-kpa/--ambient-degc`` (used by a model trained for other
    ambients; None: not known).

    :raises DiagdError: the log cannot be diagnosed (module docstring), the model or the DBC
        cannot be loaded."""
    from diagd.dtc.snapshot import SNAPSHOT_FIELDS
    from diagd.dtc.status import STATUS_REPORTED
    from diagd.fleet.minutes import MinuteStats
    from diagd.runtime.bulk_replay import replay_batch
    from diagd.runtime.replay import replay

    t_start = time.perf_counter()
    shown = name or os.fspath(path)
    session, dtc, diagnoser = build_session(model, dbc)
    diagnoser.set_ambient(ambient_kpa, ambient_degc)
    det = diagnoser.detector
    sink = MinuteStats(det.hi, det.lo, det.combined)
    events: list[dict[str, Any]] = []

    def on_event(rec: dict[str, Any]) -> None:
        if rec["event"] != "dtc_status":
            return
        row = {
            k: rec.get(k)
            for k in ("code", "dtc", "kind", "old_status", "new_status", "what", "time_s",
                      "occurrence", "fdc", "confidence")
        }  # fmt: skip
        record = dtc.record(rec["code"])
        snap = record.snapshot if record is not None else None
        for f in SNAPSHOT_FIELDS:
            row[f"ff_{f}"] = snap.get(f) if snap else None
        events.append(row)

    session.events.subscribe(on_event)
    dtc.start_operation_cycle()
    run = replay_batch if session.decoder.bulk_replay else replay  # a vehicle map: streamed
    summary = run([os.fspath(path)], session, trace=sink, strict=strict)  # type: ignore[arg-type]
    sink.close()
    _check(summary, shown, session.decoder)
    dec = summary.decoder
    res = LogResult(
        path=shown,
        frames=summary.frames,
        samples=summary.samples,
        accepted=int(dec.get("accepted", 0)),
        rejected=int(dec.get("rejected", 0)),
        ignored=int(dec.get("ignored", 0)),
        bad_lines=summary.bad_lines,
        cycles=1 + len(summary.cycles),
        first_time_s=summary.first_time_s,
        last_time_s=summary.last_time_s,
        dtcs=[
            {"code": r.code, "status": int(r.status), "occurrence": int(r.occurrence)}
            for r in dtc.records()
            if r.status & STATUS_REPORTED
        ],
        events=events,
        minutes=sink.minutes,
        decoder=dict(dec),
    )
    res.wall_s = time.perf_counter() - t_start
    return res


def _check(summary: Any, shown: str, decoder: Any = None) -> None:
    """NotDiagnosable where ``diagd replay`` says the input cannot be diagnosed."""
    fs = summary.per_file[0]
    if fs.frames == 0 and fs.bad_lines:
        raise NotDiagnosable(
            f"{shown}: not a CAN log (no frame read; {fs.bad_lines} unreadable record(s), "
            f"from {fs.first_bad} on)"
        )
    if summary.samples:
        return
    if not summary.frames:
        held = "no frames at all"
    else:
        top = summary.frame_ids.most_common(4)
        held = f"{summary.frames} frames with IDs " + ", ".join(f"0x{i:X}" for i, _ in top)
        if len(summary.frame_ids) > len(top):
            held += f" and {len(summary.frame_ids) - len(top)} more"
    why = decoder.why_no_samples() if decoder is not None else None
    if why is not None:  # a vehicle's map names the message or signal that is missing
        raise NotDiagnosable(f"{shown}: no complete engine sample: {why}")
    from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID

    want = f"0x{AIRPATH_ID:03X} and 0x{ACTUATION_ID:03X}"
    raise NotDiagnosable(
        f"{shown}: no complete engine sample: it holds {held}; the DBC expects {want} "
        "(wrong DBC, wrong bus, or wrong file?)"
    )
