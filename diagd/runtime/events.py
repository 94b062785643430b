"""Event log: JSON lines, one object per event, flushed as written so a crash loses nothing.

Every event has ``event`` (its kind), ``time_s`` (bus time: the frame timestamp live, the log
timestamp in replay) and, once the first frame has set the origin, ``elapsed_s`` (seconds since
the first frame of the current operation cycle: of the log file in replay, the truth CSV's base). Kinds: ``started``, ``stopped``, ``detection``, ``detection_cleared``,
``isolation``, ``dtc_status``, ``communication_lost``, ``communication_restored``,
``bad_frames`` (periodic summary), ``bad_lines`` (replay), ``operation_cycle`` (replay: the
next file, or time stamps going back), ``bus_error``, ``bus_reconnected``.
"""

from __future__ import annotations

import json
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


class EventLog:
    """Thread-safe JSON-lines writer; also calls subscribers (e.g. the demo's progress view)."""

    def __init__(self, path: str | Path | None = None, *, stream: IO[str] | None = None) -> None:
        self._lock = threading.Lock()
        self._own = False
        self._fh: IO[str] | None = None
        if path is not None and str(path) == "-":
            self._fh = sys.stdout
        elif path is not None:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._fh = p.open("a", encoding="utf-8", buffering=1)
            self._own = True
        elif stream is not None:
            self._fh = stream
        self._subscribers: list[Callable[[dict[str, Any]], None]] = []
        self.counts: dict[str, int] = {}
        self.origin_s: float | None = None
        self.write_error: str | None = None  # why events stopped being written, if they did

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
                try:
                    self._fh.write(json.dumps(rec, default=_jsonable) + "\n")
                    self._fh.flush()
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
    import os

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
