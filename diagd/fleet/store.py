"""RESULTS/: three Parquet datasets written so that a run appends, resumes and never half-writes.

``logs.parquet``, ``dtc_events.parquet`` and ``residuals.parquet`` are folders of part files
(``pyarrow.parquet.read_table("RESULTS/logs.parquet")`` reads one whole). The client writes one
*batch* at a time (``part-<run>-<n>.parquet`` in each folder): every file goes to a hidden
temporary name first and is renamed into place (atomic on one filesystem), the ``logs`` part
last. A batch exists when its ``logs`` part does: opening the store removes temporary files and
the other tables' parts of batches whose ``logs`` part never arrived (a run killed between two
renames), so RESULTS holds whole logs only. One run at a time holds ``RESULTS/.lock``.

Times: where a log's stamps are absolute (after 2000-01-01), ``first_frame``, ``last_frame``,
``time`` are UTC timestamps (null otherwise); ``elapsed_s`` and ``duration_s`` count seconds
from the log's first frame either way. The ``logs`` table keeps every attempt: a log whose
error had no content hash is tried again by the next run and gets a second row;
:meth:`ResultStore.current_logs` gives the latest row per path.
"""

from __future__ import annotations

import os
import secrets
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from diagd.dtc.snapshot import SNAPSHOT_FIELDS
from diagd.dtc.status import Status
from diagd.fleet.deps import FleetError
from diagd.fleet.minutes import STAT_COLUMNS

ABSOLUTE_MIN_S = 946_684_800.0  # 2000-01-01: earlier stamps are taken as relative
TS = pa.timestamp("us", tz="UTC")
_ID = [("run", pa.string()), ("vehicle", pa.string()), ("path", pa.string()),
       ("sha256", pa.string())]  # fmt: skip

LOGS = pa.schema(
    _ID
    + [
        ("size_bytes", pa.int64()),
        ("format", pa.string()),
        ("first_frame", TS),
        ("last_frame", TS),
        ("first_time_s", pa.float64()),
        ("duration_s", pa.float64()),
        ("frames", pa.int64()),
        ("samples", pa.int64()),
        ("frames_accepted", pa.int64()),
        ("frames_rejected", pa.int64()),
        ("frames_ignored", pa.int64()),
        ("bad_lines", pa.int64()),
        ("cycles", pa.int32()),
        (
            "dtcs",
            pa.list_(
                pa.struct(
                    [("code", pa.string()), ("status", pa.uint8()), ("occurrence", pa.int32())]
                )
            ),
        ),
        ("confirmed", pa.list_(pa.string())),
        ("model", pa.string()),
        ("model_sha256", pa.string()),
        ("dbc_sha256", pa.string()),
        ("error", pa.string()),
        ("wall_s", pa.float64()),
        ("worker", pa.string()),
        ("finished", TS),
        ("ambient_kpa", pa.float64()),  # the ambient the log was replayed with (null: not known)
        ("ambient_degc", pa.float64()),
    ]
)
_FF = [f for f in SNAPSHOT_FIELDS if f not in ("time_s", "sample")]
DTC_EVENTS = pa.schema(
    _ID
    + [
        ("code", pa.string()),
        ("dtc", pa.string()),
        ("fault", pa.string()),
        ("old_status", pa.uint8()),
        ("new_status", pa.uint8()),
        ("what", pa.list_(pa.string())),
        ("time", TS),
        ("elapsed_s", pa.float64()),
        ("occurrence", pa.int32()),
        ("fdc", pa.int16()),
        ("confidence", pa.float64()),
        ("ff_time", TS),
        ("ff_elapsed_s", pa.float64()),
        ("ff_sample", pa.int64()),
    ]
    + [(f"ff_{f}", pa.float64()) for f in _FF]
)
RESIDUALS = pa.schema(
    _ID
    + [
        ("cycle", pa.int32()),
        ("minute", pa.int32()),
        ("time", TS),
        ("elapsed_s", pa.float64()),
        ("samples", pa.int32()),
        ("trusted", pa.int32()),
        ("detections", pa.int32()),
    ]
    + [(c, pa.float64()) for c in STAT_COLUMNS]
)
SCHEMAS: dict[str, pa.Schema] = {"logs": LOGS, "dtc_events": DTC_EVENTS, "residuals": RESIDUALS}


def utc_us(t: float | None, t0: float | None) -> int | None:
    """A log time stamp (s) as UTC microseconds, None where the log's stamps are relative."""
    if t is None or t0 is None or t0 < ABSOLUTE_MIN_S:
        return None
    return int(round(t * 1e6))


def new_run_id() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(3)


def tables_of(results: list[dict[str, Any]], run: str) -> dict[str, pa.Table]:
    """The three tables of task results (``diagd.fleet.task.run_job``)."""
    logs, events, minutes = [], [], []
    now = int(time.time() * 1e6)
    for r in results:
        lg = r["log"]
        t0, t1 = lg["first_time_s"], lg["last_time_s"]
        ident = {"run": run, "vehicle": lg["vehicle"], "path": lg["path"], "sha256": lg["sha256"]}
        row = {k: lg.get(k) for k in LOGS.names if k in lg}
        row.update(ident)
        row["first_frame"] = utc_us(t0, t0)
        row["last_frame"] = utc_us(t1, t0)
        row["duration_s"] = (t1 - t0) if t0 is not None and t1 is not None else None
        row["confirmed"] = [
            d["code"] for d in lg["dtcs"] if d["status"] & int(Status.CONFIRMED_DTC)
        ]
        row["finished"] = now
        logs.append(row)
        for e in r["events"]:
            ev = {**ident, **{k: e.get(k) for k in ("code", "dtc", "old_status", "new_status",
                                                   "what", "occurrence", "fdc", "confidence")}}  # fmt: skip
            ev["fault"] = e.get("kind")
            ev["time"] = utc_us(e["time_s"], t0)
            ev["elapsed_s"] = e["time_s"] - t0 if t0 is not None else None
            ft = e.get("ff_time_s")
            ev["ff_time"] = utc_us(ft, t0)
            ev["ff_elapsed_s"] = ft - t0 if ft is not None and t0 is not None else None
            ev["ff_sample"] = e.get("ff_sample")
            for f in _FF:
                ev[f"ff_{f}"] = e.get(f"ff_{f}")
            events.append(ev)
        for m in r["minutes"]:
            row = {**ident, **m}
            start = t0 + m["elapsed_s"] if t0 is not None else None
            row["time"] = utc_us(start, t0)
            minutes.append(row)
    return {
        "logs": pa.Table.from_pylist(logs, schema=LOGS),
        "dtc_events": pa.Table.from_pylist(events, schema=DTC_EVENTS),
        "residuals": pa.Table.from_pylist(minutes, schema=RESIDUALS),
    }


class ResultStore:
    """RESULTS/ (module docstring). ``lock=False`` opens it for reading only (fleet-report)."""

    def __init__(self, out: str | Path, *, lock: bool = True) -> None:
        self.out = Path(out)
        self._lock_fh: Any = None
        if lock:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
                for name in SCHEMAS:
                    (self.out / f"{name}.parquet").mkdir(exist_ok=True)
            except OSError as exc:
                raise FleetError(f"cannot create {self.out}: {exc.strerror or exc}") from None
            self._take_lock()
            self._clean()
        elif not (self.out / "logs.parquet").is_dir():
            raise FleetError(f"{self.out}: no fleet results here (no logs.parquet folder)")
        self.seq = 0

    # -- one run at a time ------------------------------------------------------------------
    def _take_lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover (Windows: no lock)
            return
        fh = open(self.out / ".lock", "a+")  # noqa: SIM115 (held until close)
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            who = fh.read().strip()
            fh.close()
            raise FleetError(
                f"{self.out} is in use by another diagd fleet run ({who or 'unknown pid'})"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._lock_fh = fh

    def close(self) -> None:
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- parts ------------------------------------------------------------------------------
    def _dir(self, name: str) -> Path:
        return self.out / f"{name}.parquet"

    def _parts(self, name: str) -> dict[str, Path]:
        d = self._dir(name)
        if not d.is_dir():
            return {}
        return {
            p.name[len("part-") : -len(".parquet")]: p for p in sorted(d.glob("part-*.parquet"))
        }

    def committed(self) -> set[str]:
        """Batch ids whose logs part is in place."""
        return set(self._parts("logs"))

    def _clean(self) -> None:
        done = self.committed()
        for name in SCHEMAS:
            for p in self._dir(name).glob(".part-*"):
                p.unlink(missing_ok=True)
            for batch, p in self._parts(name).items():
                if batch not in done:
                    p.unlink(missing_ok=True)

    def write(self, results: list[dict[str, Any]], run: str) -> str | None:
        """Write one batch (logs part last); returns its id, None for no results."""
        if not results:
            return None
        tables = tables_of(results, run)
        self.seq += 1
        batch = f"{run}-{self.seq:05d}"
        first = not any(self._parts(n) for n in ("dtc_events", "residuals"))
        for name in ("dtc_events", "residuals", "logs"):
            t = tables[name]
            if t.num_rows == 0 and name != "logs" and not first:
                continue  # an empty part only to give a new dataset its schema
            final = self._dir(name) / f"part-{batch}.parquet"
            tmp = final.with_name(f".{final.name}.tmp")
            pq.write_table(t, tmp, compression="zstd")
            os.replace(tmp, final)
        return batch

    # -- reading ----------------------------------------------------------------------------
    def read(self, name: str, columns: list[str] | None = None) -> pa.Table:
        """A table's committed rows (all of them, or ``columns``)."""
        done = self.committed()
        files = [str(p) for b, p in self._parts(name).items() if b in done]
        schema = SCHEMAS[name]
        if not files:
            t = schema.empty_table()
            return t.select(columns) if columns else t
        return ds.dataset(files, schema=schema, format="parquet").to_table(columns=columns)

    def current_logs(self, columns: list[str] | None = None) -> pa.Table:
        """The latest ``logs`` row of each path."""
        cols = None if columns is None else sorted(set(columns) | {"path", "finished"})
        t = self.read("logs", cols)
        if t.num_rows == 0:
            return t if columns is None else t.select(columns)
        t = t.sort_by([("finished", "ascending")])
        t = t.append_column("_i", pa.array(range(t.num_rows), pa.int64()))
        last = t.group_by("path").aggregate([("_i", "max")]).column("_i_max")
        idx = pc.take(last, pc.sort_indices(last))  # rows in the order they finished
        t = t.take(idx).drop_columns(["_i"])
        return t if columns is None else t.select(columns)

    def done_index(self) -> tuple[set[str], dict[str, tuple[int | None, str]]]:
        """(content hashes already done, path -> (size, hash) of its latest done row)."""
        t = self.read("logs", ["path", "size_bytes", "sha256", "finished"])
        t = t.filter(pc.is_valid(t.column("sha256")))
        t = t.sort_by([("finished", "ascending")])
        shas = set(t.column("sha256").to_pylist())
        by_path = {
            p: (s, h)
            for p, s, h in zip(
                t.column("path").to_pylist(),
                t.column("size_bytes").to_pylist(),
                t.column("sha256").to_pylist(),
                strict=True,
            )
        }
        return shas, by_path
