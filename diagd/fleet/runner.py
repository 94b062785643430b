"""A fleet run on Dask: the cluster, one task per log in a bounded window, results as they come.

:func:`connect` gives a ``distributed.Client``: to a LocalCluster of N single-threaded worker
processes (N = cores by default), or to a running scheduler (``tcp://host:8786``); a scheduler
that does not answer within the timeout is one :class:`~diagd.fleet.deps.FleetError` line.

:func:`run_fleet` plans a job per log (:func:`plan`: vehicle, model, the hash a previous run
saw at this path), submits at most ``window`` of them at once (so a million logs do not sit in
the scheduler, and memory:// bytes in the client stay bounded), and writes the results in
batches (:class:`~diagd.fleet.store.ResultStore`). A worker that dies mid-log is Dask's to
retry (``distributed.scheduler.allowed-failures``, 3 by default); a log that kills its worker
every time becomes an error row. Ctrl-C cancels what is in flight, writes what has arrived and
returns with ``interrupted`` set: RESULTS then holds whole logs only, and the same command
resumes.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

from diagd.fleet.ambients import Ambient, AmbientTable
from diagd.fleet.deps import FleetError, require
from diagd.fleet.sources import Blob, LogSource, ModelChoice, VehiclePattern, vehicle_of
from diagd.fleet.store import ResultStore, new_run_id
from diagd.fleet.task import LogJob, base_row, run_job

DUPLICATE = "duplicate: "  # error text of a log whose content another path already gave


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1


def connect(
    *, workers: int | None = None, scheduler: str | None = None, timeout_s: float = 10.0
) -> tuple[Any, Any]:
    """(client, cluster or None). :raises FleetError: the scheduler does not answer."""
    require()
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.CRITICAL)  # this side; workers below

    if scheduler:
        try:
            return Client(scheduler, timeout=timeout_s, set_as_default=False), None
        except (OSError, TimeoutError) as exc:
            raise FleetError(
                f"no Dask scheduler answers at {scheduler} within {timeout_s:g} s ({exc}); "
                "is dask-scheduler running there and the port open?"
            ) from None
        except (ValueError, TypeError) as exc:
            raise FleetError(f"--scheduler {scheduler}: not a scheduler address ({exc})") from None
    n = workers or cores()
    # Ctrl-C in a terminal reaches the whole process group: worker processes started with
    # SIGINT ignored (inherited) leave it to this client, which cancels and closes them.
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
    try:
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port where bokeh is installed (None binds 8787)
            silence_logs=logging.CRITICAL,  # a log that fails is a row, not a log line
        )
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    return Client(cluster, set_as_default=False), cluster


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def close(client: Any, cluster: Any) -> None:
    """Close what :func:`connect` opened, quietly (also after Ctrl-C)."""
    for thing in (client, cluster):
        if thing is None:
            continue
        try:
            thing.close(timeout=10)
        except Exception:
            pass


@dataclass
class RunStats:
    """What a run did; ``results`` counts logs answered this run (written, or skipped)."""

    total: int = 0
    diagnosed: int = 0
    failed: int = 0
    skipped: int = 0  # done before (same content hash)
    duplicates: int = 0
    frames: int = 0
    samples: int = 0
    written: int = 0
    interrupted: bool = False
    wall_s: float = 0.0
    threads: int = 0
    errors: list[str] = field(default_factory=list)  # the first few error texts

    @property
    def results(self) -> int:
        return self.diagnosed + self.failed + self.skipped + self.duplicates


def error_result(job: LogJob, message: str) -> dict[str, Any]:
    row = base_row(job)
    row["worker"] = None
    row["error"] = message
    return {"log": row, "events": [], "minutes": [], "skipped": False}


def plan(
    sources: list[LogSource],
    *,
    pattern: VehiclePattern | None,
    models: ModelChoice,
    dbc: Blob,
    done: set[str],
    by_path: dict[str, tuple[int | None, str]],
    strict: bool = False,
    ambients: AmbientTable | None = None,
) -> Iterator[LogJob | dict[str, Any]]:
    """A job per log, or a result straight away (no vehicle name; memory:// content done).
    ``ambients``: each log's ambient (``diagd.fleet.ambients``; None: not known)."""
    import hashlib

    for src in sources:
        vehicle = vehicle_of(src, pattern)
        model = models.for_vehicle(vehicle)
        amb = ambients.for_log(src.url, vehicle) if ambients is not None else Ambient()
        job = LogJob(src.url, src.protocol, src.fs_path, vehicle or "", model, dbc, strict=strict,
                     ambient_kpa=amb.ambient_kpa, ambient_degc=amb.ambient_degc)  # fmt: skip
        if vehicle is None:
            assert pattern is not None
            yield error_result(
                job, f"setup: the path does not match --vehicle-from {pattern.pattern!r}"
            )
            continue
        if src.protocol == "memory":
            import fsspec

            data = fsspec.filesystem("memory").cat_file(src.fs_path)
            sha = hashlib.sha256(data).hexdigest()
            if sha in done:
                yield {"log": {**base_row(job), "sha256": sha}, "skipped": True}
                continue
            yield replace(job, data=data)
            continue
        seen = by_path.get(src.url)
        if seen is not None and (src.size is None or seen[0] in (None, src.size)):
            job = replace(job, expected_sha256=seen[1])
        yield job


def run_fleet(
    items: Iterator[LogJob | dict[str, Any]],
    *,
    total: int,
    client: Any,
    store: ResultStore,
    done: set[str],
    batch_logs: int = 64,
    flush_s: float = 30.0,
    window: int | None = None,
    on_result: Callable[[RunStats], None] | None = None,
    task: Callable[[LogJob], dict[str, Any]] = run_job,
) -> RunStats:
    """Run every job on ``client``'s cluster and write the results (module docstring).
    ``task`` is the function the workers run (tests wrap it)."""
    from distributed import KilledWorker, as_completed

    t0 = time.perf_counter()
    run = new_run_id()
    stats = RunStats(total=total)
    stats.threads = sum(client.nthreads().values()) or 1
    window = window or 2 * stats.threads + 2
    inflight: dict[Any, tuple[Any, LogJob]] = {}
    buffer: list[dict[str, Any]] = []
    last_flush = time.monotonic()
    queue = iter(items)
    pending = as_completed(loop=client.loop)
    n_sub = 0

    def handle(res: dict[str, Any]) -> None:
        lg = res["log"]
        if res.get("skipped"):
            stats.skipped += 1
        else:
            sha = lg.get("sha256")
            if lg.get("error") is None and sha in done:
                lg["error"] = f"{DUPLICATE}same content as a log already diagnosed ({sha[:12]})"
                res["events"], res["minutes"] = [], []
            if lg.get("error"):
                if lg["error"].startswith(DUPLICATE):
                    stats.duplicates += 1
                else:
                    stats.failed += 1
                    if len(stats.errors) < 5:
                        stats.errors.append(lg["error"])
            else:
                stats.diagnosed += 1
                stats.frames += lg["frames"]
                stats.samples += lg["samples"]
            if sha is not None:
                done.add(sha)
            buffer.append(res)
        if on_result is not None:
            on_result(stats)

    def flush(force: bool = False) -> None:
        nonlocal buffer, last_flush
        if buffer and (
            force or len(buffer) >= batch_logs or time.monotonic() - last_flush > flush_s
        ):
            batch, buffer = buffer, []  # taken first: a write cut short is simply not there
            store.write(batch, run)
            stats.written += len(batch)
            last_flush = time.monotonic()

    def top_up() -> None:
        nonlocal n_sub
        while len(inflight) < window:
            item = next(queue, None)
            if item is None:
                return
            if isinstance(item, dict):
                handle(item)
                continue
            n_sub += 1
            fut = client.submit(task, item, key=f"diagd-fleet-{run}-{n_sub}", pure=False)
            inflight[fut.key] = (fut, item)
            pending.add(fut)

    try:
        top_up()
        flush()
        while inflight:
            fut = next(pending)
            _, job = inflight.pop(fut.key)
            try:
                res = fut.result()
            except KilledWorker:
                res = error_result(
                    job, "setup: the worker died each time it ran this log (out of memory?)"
                )
            except (Exception, asyncio.CancelledError) as exc:  # the cluster failing, not the task
                res = error_result(job, f"setup: {type(exc).__name__}: {exc}"[:500])
            fut.release()
            handle(res)
            top_up()
            flush()
        flush(force=True)
    except KeyboardInterrupt:
        stats.interrupted = True
        try:
            client.cancel([f for f, _ in inflight.values()], force=True)
        except Exception:
            pass
        flush(force=True)
    except Exception as exc:  # the scheduler went away (submitting failed): keep what arrived
        try:
            flush(force=True)
        finally:
            raise FleetError(
                f"the run stopped after {stats.results} of {total} logs ({type(exc).__name__}: "
                f"{exc}); what arrived is saved, run the same command again to resume"
            ) from exc
    stats.wall_s = time.perf_counter() - t0
    return stats
