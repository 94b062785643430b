"""The systemd notification protocol (sd_notify), spoken without libsystemd.

systemd gives a ``Type=notify`` service the address of a Unix datagram socket in
``$NOTIFY_SOCKET`` (a path, or an abstract name when it starts with ``@``) and, with
``WatchdogSec=``, the watchdog period in ``$WATCHDOG_USEC`` (for the process ``$WATCHDOG_PID``
when that is set). The daemon sends newline-separated ``KEY=VALUE`` assignments as one datagram:
``READY=1`` once the bus is open and the model loaded, ``WATCHDOG=1`` from its main loop every
half period (so a hung loop is killed and restarted; a silent bus keeps the loop running and is
U0100, not a watchdog failure), ``STATUS=...`` (samples/s and the confirmed DTCs),
``RELOADING=1`` with ``MONOTONIC_USEC`` around a SIGHUP reload and ``STOPPING=1``.

Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op; a failed send (no socket,
a full queue: the socket is non-blocking) is counted in ``errors``, never raised and never
waited for: the notification socket must not stop diagnosis.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


class SystemdNotify:
    """One daemon's channel to systemd (``NOTIFY_SOCKET``); see the module docstring."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = _address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_interval_s = _watchdog_interval(env)
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields: object) -> bool:
        """One datagram of ``KEY=VALUE`` lines (keys as given, e.g. ``send(READY=1)``)."""
        return self.send_text("\n".join(f"{k}={_one_line(v)}" for k, v in fields.items()))

    def send_text(self, text: str) -> bool:
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # A reader that does not keep up must never block the main loop: a full
                # socket queue drops the message (counted), as a lost heartbeat would be.
                self._sock.setblocking(False)
            self._sock.sendto(text.encode("utf-8"), self.address)
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        fields: dict[str, object] = {"READY": 1}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.send(STATUS=text)

    def reloading(self) -> bool:
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.send(RELOADING=1, MONOTONIC_USEC=usec)

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, object] = {"STOPPING": 1}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _address(value: str) -> str | bytes | None:
    if not value:
        return None
    if value.startswith("@"):  # abstract namespace: a leading NUL byte instead of the '@'
        return b"\0" + value[1:].encode("utf-8")
    if value.startswith("/"):
        return value
    return None  # vsock:... and other transports are not spoken here


def _watchdog_interval(env: Mapping[str, str]) -> float | None:
    """Half the watchdog period, as sd_watchdog_enabled(3) advises; None when not for us."""
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if usec <= 0 or (pid and pid != str(os.getpid())):
        return None
    return usec / 2 / 1e6


def _one_line(v: object) -> str:
    return str(v).replace("\n", " ")


def status_line(state: str, samples_per_s: float, confirmed: list[str]) -> str:
    """The ``STATUS=`` text: ``running, 50.0 samples/s, confirmed DTCs: P0106 P0111``."""
    state_text = {
        "starting": "waiting for the engine's frames",
        "no_communication": "no communication (U0100)",
    }.get(state, state)
    dtcs = " ".join(confirmed) if confirmed else "none"
    return f"{state_text}, {samples_per_s:.1f} samples/s, confirmed DTCs: {dtcs}"
