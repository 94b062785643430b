"""Event log: JSON lines, one object per event, flushed as written so a crash loses nothing.

Every event has ``event`` (its kind), ``time_s`` (bus time: the frame timestamp live, the log
timestamp in replay) and, once the first frame has set the origin, ``elapsed_s`` (seconds since
the first frame of the current operation cycle: of the log file in replay, the truth CSV's base). Kinds: ``started``, ``stopped``, ``detection``, ``detection_cleared``,
``isolation``, ``dtc_status``, ``communication_lost``, ``communication_restored``,
``bad_frames`` (periodic summary), ``bad_lines`` (replay), ``operation_cycle`` (replay: the
next file, or time stamps going back), ``bus_error``, ``bus_reconnected``; the service adds
``reloaded``, ``reload_refused``, ``reload_needs_restart`` and ``metrics_serving``.

Rotation by size (``max_bytes``, the daemon's ``--events-max-bytes``): an event is written and
flushed first; once the file has reached ``max_bytes`` it is renamed, under the same lock that
writes, to ``FILE.1`` (``FILE.1`` to ``FILE.2``, ... the oldest beyond ``keep`` deleted) and a
new ``FILE`` is opened. No event is ever split or lost across a rotation: every line is whole in
exactly one file, and reading ``FILE.keep`` ... ``FILE.1``, ``FILE`` in that order gives the
events in the order they were emitted. A file may pass ``max_bytes`` by one line.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


class EventLog:
    """Thread-safe JSON-lines writer; also calls subscribers (e.g. the demo's progress view)."""

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        stream: IO[str] | None = None,
        max_bytes: int | None = None,
        keep: int = 5,
    ) -> None:
        self._lock = threading.Lock()
        self._own = False
        self._fh: IO[str] | None = None
        self.path: Path | None = None
        if max_bytes is not None and max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, not {max_bytes}")
        if keep < 1:
            raise ValueError(f"keep must be >= 1, not {keep}")
        self.max_bytes = max_bytes
        self.keep = keep
        self.rotations = 0
        self._size = 0
        if path is not None and str(path) == "-":
            self._fh = sys.stdout
        elif path is not None:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._open()
        elif stream is not None:
            self._fh = stream
        self._subscribers: list[Callable[[dict[str, Any]], None]] = []
        self.counts: dict[str, int] = {}
        self.origin_s: float | None = None
        self.write_error: str | None = None  # why events stopped being written, if they did

    def _open(self) -> None:
        assert self.path is not None
        self._fh = self.path.open("a", encoding="utf-8", buffering=1)
        self._own = True
        self._size = self._fh.tell()

    def _rotate(self) -> None:
        """Under ``_lock``, after a flushed write: FILE -> FILE.1 -> ... -> FILE.keep."""
        assert self.path is not None and self._fh is not None
        self._fh.close()
        self._fh = None
        base = str(self.path)
        try:
            for i in range(self.keep - 1, 0, -1):
                if os.path.exists(f"{base}.{i}"):
                    os.replace(f"{base}.{i}", f"{base}.{i + 1}")
            os.replace(base, f"{base}.1")
            self.rotations += 1
        finally:
            self._open()  # the old file again if a rename failed: events go on either way

    def set_origin(self, t: float) -> None:
        """Frame time (s) that ``elapsed_s`` counts from (the first frame of a cycle)."""
        self.origin_s = float(t)

    def subscribe(self, fn: Callable[[dict[str, Any]], None]) -> None:
        self._subscribers.append(fn)

    def emit(self, event: str, time_s: float, **fields: Any) -> dict[str, Any]:
        rec = {"event": event, "time_s": round(float(time_s), 6)}
        if self.origin_s is not None:
            rec["elapsed_s"] = round(float(time_s) - self.origin_s, 6)
        rec.update(fields)
        with self._lock:
            self.counts[event] = self.counts.get(event, 0) + 1
            if self._fh is not None:
                line = json.dumps(rec, default=_jsonable) + "\n"
                try:
                    self._fh.write(line)
                    self._fh.flush()
                    if self.max_bytes is not None and self.path is not None:
                        self._size += len(line.encode("utf-8"))
                        if self._size >= self.max_bytes:
                            try:
                                self._rotate()
                            except OSError as exc:
                                self.write_error = f"cannot rotate: {exc}"
                except BrokenPipeError:
                    # `--events - | head`: the reader left; diagnosis goes on, events stop.
                    self.write_error = "broken pipe"
                    self._fh = None
                    _silence_stdout()
        for fn in self._subscribers:
            fn(rec)
        return rec

    def close(self) -> None:
        with self._lock:
            if self._own and self._fh is not None:
                self._fh.close()
            self._fh = None


def _silence_stdout() -> None:
    """After a broken pipe on stdout, point it at /dev/null so the interpreter's final flush
    does not fail again (the Python docs' recipe for SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _jsonable(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, (set, tuple)):
        return list(obj)
    return str(obj)
