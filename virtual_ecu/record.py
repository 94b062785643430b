"""Record a scenario to a CAN log file (and its ground truth to CSV) without any bus.

``.log`` is written directly in candump ``-L`` format, one frame a line,
``(1700000000.000000) vcan0 100#0011223344556677``: fast and byte-for-byte reproducible;
``.log.gz`` is the same, gzip-compressed with a fixed header (still reproducible).
Any other suffix python-can knows (``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.db``, ``.mf4``, ...)
goes through ``can.Logger``; those writers may stamp headers with the wall clock, so only ``.log``
(and python-can's ``.csv``) are guaranteed to be identical for the same scenario and seed.

The truth CSV has the columns ``sample,time_s,fault,magnitude``: the 0-based sample index, the
sample's time in seconds since the start of the run (its ECM_AirPath frame is stamped
``start_time + time_s``), the fault kind or ``none``, and the fault's relative magnitude.

With a ``vehicle`` (:class:`virtual_ecu.vehicle.VehicleEncoder`) the frames are the vehicle's
messages at their own periods, simulated on the encoder's step; the truth CSV stays on the signal
map's ``sample_time`` grid: row k is diagnosis period k at ``time_s = k * sample_time`` (the
frames of that step are stamped from ``start_time + time_s`` on).
"""

from __future__ import annotations

import gzip
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID
from diagd.errors import DiagdError
from diagd.schema import TRUTH_COLUMNS
from virtual_ecu.engine import Engine
from virtual_ecu.frames import (
    ACTUATION_OFFSET_S,
    DEFAULT_CHANNEL,
    DEFAULT_START_TIME,
    FrameEncoder,
    iter_payloads,
    messages,
)
from virtual_ecu.scenario import Scenario
from virtual_ecu.simulate import SimResult, simulate
from virtual_ecu.vehicle import VehicleEncoder, frame_time, iter_frames, vehicle_messages


class RecordError(DiagdError):
    """The output could not be written (message names the file)."""


@dataclass(frozen=True)
class RecordSummary:
    out_path: Path
    truth_path: Path | None
    samples: int
    frames: int
    clipped: int  # values clipped into their DBC range while encoding
    step_s: float | None = None  # with a vehicle: the simulation step (else the sample time)


def iter_candump_lines(
    result: SimResult,
    start_time: float = DEFAULT_START_TIME,
    channel: str = DEFAULT_CHANNEL,
    encoder: FrameEncoder | None = None,
    chunk: int = 2048,
) -> Iterator[str]:
    """The run as candump -L text, in chunks of ``chunk`` samples (two lines each)."""
    ts = result.scenario.sample_time
    ap_prefix = f") {channel} {AIRPATH_ID:03X}#"
    ac_prefix = f") {channel} {ACTUATION_ID:03X}#"
    lines: list[str] = []
    append = lines.append
    for k, ap, ac in iter_payloads(result, encoder):
        t = start_time + k * ts
        append(f"({t:.6f}{ap_prefix}{ap.hex().upper()}\n")
        append(f"({t + ACTUATION_OFFSET_S:.6f}{ac_prefix}{ac.hex().upper()}\n")
        if len(lines) >= 2 * chunk:
            yield "".join(lines)
            lines.clear()
    if lines:
        yield "".join(lines)


def candump_lines(
    result: SimResult,
    start_time: float = DEFAULT_START_TIME,
    channel: str = DEFAULT_CHANNEL,
    encoder: FrameEncoder | None = None,
) -> list[str]:
    """The run as candump -L lines (with newlines)."""
    text = "".join(iter_candump_lines(result, start_time, channel, encoder))
    return text.splitlines(keepends=True)


def truth_lines(result: SimResult) -> Iterator[str]:
    """The truth CSV (header and one row per sample, with newlines)."""
    yield ",".join(TRUTH_COLUMNS) + "\n"
    for k, (t, f, m) in enumerate(
        zip(result.time_s.tolist(), result.fault.tolist(), result.magnitude.tolist(), strict=True)
    ):
        yield f"{k},{t:.6f},{f},{m:.6g}\n"


def vehicle_candump_lines(
    result: SimResult,
    encoder: VehicleEncoder,
    start_time: float = DEFAULT_START_TIME,
    channel: str = DEFAULT_CHANNEL,
    chunk: int = 4096,
    counter: list[int] | None = None,
) -> Iterator[str]:
    """A vehicle run (``encoder.simulate``) as candump -L text in chunks of ``chunk`` frames:
    3-digit standard IDs, 8-digit extended IDs, ``ID##1DATA`` for CAN FD (bit rate switch).
    ``counter``, when given, gets the number of frames appended."""
    heads = {}
    for m in encoder.messages:
        fid = f"{m.frame_id:08X}" if m.is_extended else f"{m.frame_id:03X}"
        heads[m.slot] = f") {channel} {fid}#" + ("#1" if m.is_fd else "")
    lines: list[str] = []
    append = lines.append
    n = 0
    for j, m, data in iter_frames(result, encoder):
        append(f"({frame_time(encoder, j, m, start_time):.6f}{heads[m.slot]}{data.hex().upper()}\n")
        if len(lines) >= chunk:
            n += len(lines)
            yield "".join(lines)
            lines.clear()
    n += len(lines)
    if counter is not None:
        counter.append(n)
    if lines:
        yield "".join(lines)


def vehicle_truth_lines(result: SimResult, encoder: VehicleEncoder) -> Iterator[str]:
    """The truth CSV of a vehicle run on the map's ``sample_time`` grid (one row a period)."""
    yield ",".join(TRUTH_COLUMNS) + "\n"
    ts = encoder.sample_time_s
    fault, mag = result.fault.tolist(), result.magnitude.tolist()
    for k, j in enumerate(encoder.diagnosis_samples(result)):
        yield f"{k},{k * ts:.6f},{fault[j]},{mag[j]:.6g}\n"


def _write_atomically(path: Path, lines: Iterable[str], gz: bool = False) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        if gz:  # mtime=0 and no file name in the header: the same bytes on every run
            with (
                open(tmp, "wb") as raw,
                gzip.GzipFile(fileobj=raw, mode="wb", filename="", mtime=0) as zf,
            ):
                for chunk in lines:
                    zf.write(chunk.encode("ascii"))
        else:
            with open(tmp, "w", encoding="ascii", newline="\n") as fh:
                fh.writelines(lines)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise RecordError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def record(
    scenario: Scenario,
    out_path: str | Path,
    truth_path: str | Path | None = None,
    *,
    start_time: float = DEFAULT_START_TIME,
    channel: str = DEFAULT_CHANNEL,
    result: SimResult | None = None,
    progress=None,
    engine: Engine | None = None,
    vehicle: VehicleEncoder | None = None,
) -> RecordSummary:
    """Simulate ``scenario`` (unless ``result`` is given) and write its frames and ground truth.

    ``progress``: optional callable taking the sample index, called during the simulation.
    ``vehicle``: encode into a vehicle's messages instead of engine.dbc (module docstring); a
    given ``result`` must then come from ``vehicle.simulate``."""
    out = Path(out_path)
    if out.is_dir():
        raise RecordError(f"cannot write {out}: it is a directory (give a file name, e.g. run.log)")
    if vehicle is not None:
        return _record_vehicle(
            scenario, out, truth_path, vehicle, start_time, channel, result, progress, engine
        )
    if result is not None:
        res = result
    elif engine is not None:
        res = simulate(scenario, engine.params, progress=progress, sensors=engine.sensors)
    else:
        res = simulate(scenario, progress=progress)
    enc = FrameEncoder()
    name = out.name.lower()
    if name.endswith(".log") or name.endswith(".log.gz"):
        lines = iter_candump_lines(res, start_time, channel, enc)
        _write_atomically(out, lines, gz=name.endswith(".gz"))
    else:
        _log_messages(out, messages(res, start_time, channel, enc))
    tpath = None
    if truth_path is not None:
        tpath = Path(truth_path)
        _write_atomically(tpath, truth_lines(res))
    return RecordSummary(out, tpath, len(res), 2 * len(res), enc.clipped)


def _log_messages(out: Path, msgs: Iterable[can.Message]) -> int:
    """Write ``msgs`` with python-can's writer for ``out``'s suffix; the number written."""
    try:
        logger = can.Logger(str(out))
    except ValueError as exc:
        raise RecordError(
            f"cannot write {out}: {exc} (use .log for candump -L, or .asc .blf .csv .trc ...)"
        ) from None
    except OSError as exc:
        raise RecordError(f"cannot write {out}: {exc.strerror or exc}") from None
    except (ImportError, NotImplementedError) as exc:  # e.g. .mf4 without asammdf
        raise RecordError(f"cannot write {out}: {exc}") from None
    n = 0
    try:
        for msg in msgs:
            logger.on_message_received(msg)
            n += 1
    finally:
        logger.stop()
    return n


def _record_vehicle(
    scenario, out, truth_path, vehicle, start_time, channel, result, progress, engine
) -> RecordSummary:
    vehicle.reset()
    clipped0 = vehicle.clipped
    res = result if result is not None else vehicle.simulate(scenario, engine, progress)
    name = out.name.lower()
    if name.endswith(".log") or name.endswith(".log.gz"):
        count: list[int] = []
        lines = vehicle_candump_lines(res, vehicle, start_time, channel, counter=count)
        _write_atomically(out, lines, gz=name.endswith(".gz"))
        frames = count[0]
    else:
        frames = _log_messages(out, vehicle_messages(res, vehicle, start_time, channel))
    tpath = None
    if truth_path is not None:
        tpath = Path(truth_path)
        _write_atomically(tpath, vehicle_truth_lines(res, vehicle))
    rows = len(vehicle.diagnosis_samples(res))
    return RecordSummary(out, tpath, rows, frames, vehicle.clipped - clipped0, vehicle.step_s)
