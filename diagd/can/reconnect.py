"""A bus that survives its back end failing: reopen with exponential backoff, never raise in recv.

The daemon's ``can.Notifier`` and the ISO-TP stack sit on one bus object for the daemon's whole
life. When the underlying bus raises (adapter unplugged, interface down), ``ResilientBus``
closes it, reports the error, and reopens it from its factory with backoff (0.1 s doubling to
5 s) while ``recv`` keeps returning ``None``; ``send`` raises ``can.CanOperationError`` while the
bus is down, which callers count and drop.

A datagram that cannot be unpacked is one rejected frame, not a bus failure: python-can's
``udp_multicast`` bus raises ``CanOperationError("could not unpack received message")`` (from
msgpack's or ``can.Message``'s error, e.g. an error frame with an ID above 29 bits) for any
datagram on its port that is not a packed frame. That datagram is already consumed and the
socket is fine, so ``ResilientBus`` counts it in ``rejected`` (the last one's error in
``last_rejected``; ``on_rejected`` is called) and keeps the bus open; only an error of the bus
itself (the socket's ``OSError``, a closed bus, anything else) closes and reopens it. The
daemon counts ``rejected`` with the decoder's rejected frames toward U0401
(`diagd.runtime.daemon`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import can

BACKOFF_START_S = 0.1
BACKOFF_MAX_S = 5.0
# What python-can's udp_multicast bus says about one received datagram (it was consumed).
_DATAGRAM_ERRORS = (
    "could not unpack received message",
    "Timestamp nanoseconds field was out of range",
    "Timestamp microseconds field was out of range",
    "Only requested a single extra field",
    "received control message type that was not requested",
)


def is_rejected_datagram(exc: BaseException) -> bool:
    """True for a recv error about one received datagram (it cannot be unpacked), False for an
    error of the bus (an OSError of its socket underneath, a closed bus, anything else)."""
    if not isinstance(exc, can.CanOperationError):
        return False
    cause = exc.__cause__
    if isinstance(cause, OSError):
        return False
    return str(exc).startswith(_DATAGRAM_ERRORS)


def _one_line(exc: BaseException) -> str:
    """``could not unpack received message (ExtraData: unpack(b) received extra data.)``"""
    cause = exc.__cause__
    text = f"{exc} ({type(cause).__name__}: {cause})" if cause is not None else str(exc)
    return text.splitlines()[0][:200] if text else type(exc).__name__


class ResilientBus(can.BusABC):
    def __init__(
        self,
        factory: Callable[[], can.BusABC],
        *,
        on_error: Callable[[Exception], None] | None = None,
        on_reconnect: Callable[[int], None] | None = None,
        on_rejected: Callable[[Exception], None] | None = None,
        backoff_start_s: float = BACKOFF_START_S,
        backoff_max_s: float = BACKOFF_MAX_S,
        **kwargs: Any,
    ) -> None:
        self._factory = factory
        self._on_error = on_error
        self._on_reconnect = on_reconnect
        self._on_rejected = on_rejected
        self._backoff_start_s = backoff_start_s
        self._backoff_max_s = backoff_max_s
        self._lock = threading.RLock()
        self._inner: can.BusABC | None = factory()  # first open: errors go to the caller
        self._backoff_s = backoff_start_s
        self._next_try = 0.0
        self.errors = 0
        self.reconnects = 0
        self.rejected = 0  # received datagrams that were no frame (bus kept open)
        self.last_rejected = ""  # why the last one was refused, one line
        self.channel_info = getattr(self._inner, "channel_info", "resilient")
        # BusABC keeps no channel: name the wrapped bus's (its type wants one, not None)
        super().__init__(channel=self.channel_info, **kwargs)

    @property
    def connected(self) -> bool:
        return self._inner is not None

    def _fail(self, exc: Exception) -> None:
        with self._lock:
            self.errors += 1
            inner, self._inner = self._inner, None
            self._next_try = time.monotonic() + self._backoff_s
        if inner is not None:
            try:
                inner.shutdown()
            except Exception:
                pass
        if self._on_error is not None:
            self._on_error(exc)

    def _try_reopen(self) -> bool:
        now = time.monotonic()
        if now < self._next_try:
            return False
        try:
            inner = self._factory()
        except Exception:
            with self._lock:
                self._backoff_s = min(self._backoff_s * 2, self._backoff_max_s)
                self._next_try = now + self._backoff_s
            return False
        with self._lock:
            self._inner = inner
            self._backoff_s = self._backoff_start_s
            self.reconnects += 1
        if self._on_reconnect is not None:
            self._on_reconnect(self.reconnects)
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        inner = self._inner
        if inner is None and not self._try_reopen():
            # Sleep a bounded time so the notifier thread does not spin while we are down.
            time.sleep(min(timeout if timeout is not None else 0.1, 0.1))
            return None, False
        inner = self._inner
        if inner is None:
            return None, False
        try:
            return inner.recv(timeout), False
        except Exception as exc:
            if is_rejected_datagram(exc):  # one bad datagram: a rejected frame, bus fine
                self.rejected += 1
                self.last_rejected = _one_line(exc)
                if self._on_rejected is not None:
                    self._on_rejected(exc)
                return None, False
            self._fail(exc)  # any other back end error: the bus is down until reopened
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        inner = self._inner
        if inner is None:
            raise can.CanOperationError("bus is down (reconnecting)")
        try:
            inner.send(msg, timeout)
        except can.CanOperationError:
            raise
        except Exception as exc:
            self._fail(exc)
            raise can.CanOperationError(f"bus send failed: {exc}") from exc

    def shutdown(self) -> None:
        with self._lock:
            inner, self._inner = self._inner, None
            self._next_try = float("inf")
        if inner is not None:
            inner.shutdown()
        super().shutdown()
