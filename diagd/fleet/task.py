"""What a Dask worker runs for one log: fetch it, hash it, skip or diagnose it, return rows.

:func:`run_job` takes a :class:`LogJob` and returns plain dicts (picklable, small): the
``logs`` row, the ``dtc_events`` rows and the ``residuals`` rows of that log, times still as
the log's own seconds (:mod:`diagd.fleet.store` turns them into UTC timestamps). It never
raises for a log that fails: the failure is the row's ``error``.

Where the log is read from: a local path (protocol ``file``) directly; any other fsspec URL is
streamed into a temporary file next to the worker (so memory stays one file's frames, the
bulk replay's), hashed on the way; a ``memory://`` log arrives as bytes with the job (the
memory filesystem exists only in the client's process).

Errors of the log itself (unreadable, unknown format, not a CAN log, no engine sample) keep the
log's SHA-256, so a re-run skips it as done; errors of the setup (the model, the DBC, storage
that did not answer, anything unexpected) have no SHA-256, so a re-run tries the log again.
"""

from __future__ import annotations

import hashlib
import os
import socket
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diagd.fleet.sources import Blob, log_suffix

CHUNK = 1 << 20


@dataclass(frozen=True)
class LogJob:
    """One log to diagnose, with everything a worker needs (no shared disk assumed)."""

    url: str
    protocol: str
    fs_path: str
    vehicle: str
    model: Blob
    dbc: Blob
    expected_sha256: str | None = None  # a previous run's hash of this path: skip if equal
    data: bytes | None = None  # memory:// logs: the bytes themselves
    strict: bool = False
    ambient_kpa: float | None = None  # the log's ambient pressure, kPa (None: not known)
    ambient_degc: float | None = None  # and temperature, degC (diagd.fleet.ambients)


def _work_dir() -> Path:
    try:
        from distributed import get_worker

        root = Path(get_worker().local_directory)
    except (ImportError, ValueError):
        root = Path(tempfile.gettempdir())
    d = root / "diagd-fleet"
    d.mkdir(parents=True, exist_ok=True)
    return d


@contextmanager
def local_copy(job: LogJob, work: Path):
    """(local path, sha256 hex, size) of the job's log; a temporary copy is removed after."""
    suffix = log_suffix(job.fs_path) or ".log"
    if job.data is not None:
        fd, tmp = tempfile.mkstemp(suffix=suffix, dir=work)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(job.data)
            yield tmp, hashlib.sha256(job.data).hexdigest(), len(job.data)
        finally:
            os.unlink(tmp)
        return
    if job.protocol == "file":
        h, n = hashlib.sha256(), 0
        with open(job.fs_path, "rb") as f:
            while block := f.read(CHUNK):
                h.update(block)
                n += len(block)
        yield job.fs_path, h.hexdigest(), n
        return
    import fsspec

    fs, path = fsspec.core.url_to_fs(job.url)
    fd, tmp = tempfile.mkstemp(suffix=suffix, dir=work)
    try:
        h, n = hashlib.sha256(), 0
        with os.fdopen(fd, "wb") as dst, fs.open(path, "rb") as src:
            while block := src.read(CHUNK):
                h.update(block)
                dst.write(block)
                n += len(block)
        yield tmp, h.hexdigest(), n
    finally:
        os.unlink(tmp)


def base_row(job: LogJob) -> dict[str, Any]:
    """The ``logs`` row of a job before anything is known."""
    return {
        "vehicle": job.vehicle,
        "path": job.url,
        "sha256": None,
        "size_bytes": None,
        "format": log_suffix(job.fs_path),
        "first_time_s": None,
        "last_time_s": None,
        "frames": 0,
        "samples": 0,
        "frames_accepted": 0,
        "frames_rejected": 0,
        "frames_ignored": 0,
        "bad_lines": 0,
        "cycles": 0,
        "dtcs": [],
        "model": job.model.name,
        "model_sha256": job.model.sha256,
        "dbc_sha256": job.dbc.sha256,
        "error": None,
        "wall_s": 0.0,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "ambient_kpa": job.ambient_kpa,
        "ambient_degc": job.ambient_degc,
    }


def run_job(job: LogJob) -> dict[str, Any]:
    """Diagnose one log (module docstring). Returns ``{"log": row, "events": [...],
    "minutes": [...], "skipped": bool}``."""
    from diagd.can.logerrors import LogError
    from diagd.errors import DiagdError
    from diagd.fleet.diagnose import NotDiagnosable, diagnose_log

    t0 = time.perf_counter()
    row = base_row(job)
    out: dict[str, Any] = {"log": row, "events": [], "minutes": [], "skipped": False}
    work = _work_dir()
    try:
        model = job.model.materialize(work / "blobs")
        dbc = job.dbc.materialize(work / "blobs")
        with local_copy(job, work) as (local, sha, size):
            row["sha256"], row["size_bytes"] = sha, size
            if job.expected_sha256 is not None and sha == job.expected_sha256:
                out["skipped"] = True
                return out
            try:
                res = diagnose_log(
                    local, model=model, dbc=dbc, name=job.url, strict=job.strict,
                    ambient_kpa=job.ambient_kpa, ambient_degc=job.ambient_degc,
                )  # fmt: skip
            except (LogError, NotDiagnosable) as exc:
                row["error"] = str(exc).replace(str(local), job.url)
                return out
    except DiagdError as exc:  # model, DBC: not the log's fault, so no hash: retried
        row["sha256"] = None
        row["error"] = f"setup: {exc}"
        return out
    except Exception as exc:  # storage, or a bug: retried on the next run too
        row["sha256"] = None
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
        return out
    finally:
        row["wall_s"] = time.perf_counter() - t0
    row.update(
        first_time_s=res.first_time_s,
        last_time_s=res.last_time_s,
        frames=res.frames,
        samples=res.samples,
        frames_accepted=res.accepted,
        frames_rejected=res.rejected,
        frames_ignored=res.ignored,
        bad_lines=res.bad_lines,
        cycles=res.cycles,
        dtcs=res.dtcs,
    )
    out["events"] = res.events
    out["minutes"] = res.minutes
    return out
