"""A small progress bar for long work, drawn on stderr only when it is a terminal.

Quiet when output is not a TTY (pipes, CI, log files), so scripts see only the final summary.
Redraws at most 10 times a second; ``close()`` clears the line.
"""

from __future__ import annotations

import sys
import time
from typing import IO


class Progress:
    def __init__(
        self,
        total: int | None,
        label: str,
        *,
        unit: str = "",
        stream: IO[str] | None = None,
        enabled: bool | None = None,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.total = total
        self.label = label
        self.unit = unit
        self.n = 0
        self._t0 = time.monotonic()
        self._last = 0.0

    def update(self, n: int | None = None, *, label: str | None = None) -> None:
        """Set the count to ``n`` (default: one more); ``label`` names the current phase."""
        self.n = self.n + 1 if n is None else n
        if label is not None:
            self.label = label
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.1 and (self.total is None or self.n < self.total):
            return
        self._last = now
        rate = self.n / max(now - self._t0, 1e-9)
        if self.total:
            frac = min(self.n / self.total, 1.0)
            bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
            text = f"{self.label} [{bar}] {self.n:,}/{self.total:,} {self.unit} ({rate:,.0f}/s)"
        else:
            text = f"{self.label} {self.n:,} {self.unit} ({rate:,.0f}/s)"
        self.stream.write("\r\033[K" + text)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\r\033[K")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
