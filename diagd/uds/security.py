"""UDS SecurityAccess (ISO 14229-1 service 0x27): seed and key, attempt counter, delay timer.

The key is ``HMAC-SHA256(secret, level || seed)`` truncated to ``key_len`` bytes, so a tester
that knows the configured secret computes it (`compute_key`, also usable as udsoncan's
``security_algo`` via `udsoncan_security_algo`) and nobody else can, even after seeing any
number of seed/key pairs. Seeds are fresh random bytes for every requestSeed.

`SecurityAccess` is the server-side state machine, free of I/O. Time comes from an injectable
monotonic clock (seconds), so tests can step through the delay timer without sleeping:

- requestSeed (odd sub-function) answers the seed, or all zeros when the level is already
  unlocked (ISO 14229-1: the tester then sends no key), or NRC 0x37 while the delay timer runs.
- sendKey (even sub-function, requestSeed's level + 1) without an outstanding seed of that level
  gets NRC 0x24 (requestSequenceError). A wrong key gets NRC 0x35 (invalidKey) and uses up the
  seed; the ``max_attempts``-th wrong key in a row gets NRC 0x36 (exceededNumberOfAttempts) and
  starts the delay timer (``delay_s``). Once it expires the counter starts again from zero.
- A right key unlocks the level and resets the attempt counter. `lock` (session change, S3
  timeout, ECU reset) locks everything again but keeps the counter and the timer, so that
  switching sessions is no way around them.
- With a ``store`` (a `diagd.uds.ports.SecurityStateStore`, the daemon's `DtcStore`) the counter
  and the end of the delay timer (wall-clock seconds) are written before each answer that
  changes them and read back at start, so restarting the daemon (even ``kill -9``) is no way
  around them either. A timer read back is capped at ``delay_s`` (a clock set back cannot
  stretch it).

`load_secret_file` reads the secret, refusing a file that group or others may read.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from diagd.errors import DiagdError

if TYPE_CHECKING:
    from diagd.uds.ports import SecurityStateStore

# Negative response codes used here (ISO 14229-1 Table A.1).
NRC_CONDITIONS_NOT_CORRECT = 0x22
NRC_REQUEST_SEQUENCE_ERROR = 0x24
NRC_INVALID_KEY = 0x35
NRC_EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37

OK = 0


def compute_key(secret: bytes, seed: bytes, level: int = 1, key_len: int = 16) -> bytes:
    """The key for ``seed`` at security ``level`` (the requestSeed sub-function, odd)."""
    if not 1 <= key_len <= 32:
        raise ValueError(f"key_len {key_len} outside 1..32 (HMAC-SHA256 gives 32 bytes)")
    if level % 2 == 0:  # the sendKey sub-function names the same level
        level -= 1
    mac = hmac.new(bytes(secret), bytes([level & 0x7F]) + bytes(seed), hashlib.sha256)
    return mac.digest()[:key_len]


class SecretFileError(DiagdError, ValueError):
    """The SecurityAccess secret file cannot be used; the message is one line naming it."""


def load_secret_file(path: str | Path) -> bytes:
    """The secret in ``path`` (surrounding whitespace stripped). Refused (`SecretFileError`)
    when group or others have any permission on it: it must be ``chmod 600``."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SecretFileError(
                f"UDS secret file {p} is accessible by group/others "
                f"(mode {stat.S_IMODE(mode):04o}): run chmod 600 {p}"
            )
        return p.read_bytes().strip()
    except OSError as exc:
        raise SecretFileError(f"UDS secret file {p}: {exc.strerror or exc}") from None


def udsoncan_security_algo(level: int, seed: bytes, params: dict) -> bytes:
    """udsoncan ``security_algo``: ``params`` = ``{"secret": bytes, "key_len": int}``."""
    return compute_key(params["secret"], seed, level, int(params.get("key_len", 16)))


@dataclass(frozen=True)
class SecurityConfig:
    """SecurityAccess settings. ``secret`` None disables the service (NRC 0x22 to requests)."""

    secret: bytes | None = None
    levels: tuple[int, ...] = (1,)  # requestSeed sub-functions offered (odd, 0x01..0x41)
    seed_len: int = 16  # bytes
    key_len: int = 16  # bytes
    max_attempts: int = 3  # wrong keys in a row before NRC 0x36 and the delay timer
    delay_s: float = 10.0  # delay timer after exceeded attempts, s
    boot_delay_s: float = 0.0  # delay timer armed at start (ISO 14229-1 allows it), s

    def __post_init__(self) -> None:
        if self.secret is not None and len(self.secret) < 8:
            raise ValueError("the SecurityAccess secret must be at least 8 bytes")
        if any(lv % 2 == 0 or not 1 <= lv <= 0x41 for lv in self.levels):
            raise ValueError(f"security levels must be odd, 0x01..0x41: {self.levels}")
        if not 4 <= self.seed_len <= 32 or not 1 <= self.key_len <= 32:
            raise ValueError("seed_len must be 4..32 and key_len 1..32 bytes")
        if self.max_attempts < 1 or self.delay_s < 0 or self.boot_delay_s < 0:
            raise ValueError("max_attempts must be >= 1 and the delays >= 0")


class SecurityAccess:
    """Server-side SecurityAccess state. Not thread-safe: the UDS handler serialises calls."""

    def __init__(
        self,
        config: SecurityConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        rng: Callable[[int], bytes] = os.urandom,
        store: SecurityStateStore | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.clock = clock
        self.rng = rng
        self.store = store
        self.wall_clock = wall_clock
        self.unlocked: int | None = None  # the unlocked level (requestSeed sub-function)
        self.failed_attempts = 0
        self.persist_errors = 0
        self.last_persist_error = ""
        self._seed: tuple[int, bytes] | None = None  # (level, seed) awaiting its key
        self._delay_until: float | None = None  # on `clock`
        self.boot()
        self._load()

    def boot(self) -> None:
        """What a (re)start does: locked, no seed; ``boot_delay_s`` arms the delay timer."""
        self.lock()
        if self.config.boot_delay_s:
            self._arm(self.config.boot_delay_s, persist=False)

    # -- persistence -------------------------------------------------------------------------
    def _load(self) -> None:
        if self.store is None:
            return
        try:
            attempts, until_unix = self.store.load_security_state()
        except Exception as exc:  # unreadable: start strict (as if the delay were running)
            self._persist_failed("load", exc)
            self._arm(self.config.delay_s, persist=False)
            return
        self.failed_attempts = max(0, min(int(attempts), self.config.max_attempts))
        if until_unix is not None:
            left = float(until_unix) - self.wall_clock()
            if left > 0:
                self._arm(min(left, self.config.delay_s), persist=False)
            else:  # the delay ran out while we were down: the counter starts again
                self.failed_attempts = 0
                self._save()

    def _save(self) -> None:
        if self.store is None:
            return
        until = None
        if self._delay_until is not None:
            until = self.wall_clock() + max(0.0, self._delay_until - self.clock())
        try:
            self.store.save_security_state(self.failed_attempts, until)
        except Exception as exc:  # kept in memory; counted for the handler's stats
            self._persist_failed("save", exc)

    def _persist_failed(self, what: str, exc: Exception) -> None:
        self.persist_errors += 1
        self.last_persist_error = f"security state {what}: {type(exc).__name__}: {exc}"

    def _arm(self, seconds: float, *, persist: bool = True) -> None:
        end = self.clock() + seconds
        if self._delay_until is None or end > self._delay_until:
            self._delay_until = end
        if persist:
            self._save()

    @property
    def available(self) -> bool:
        return self.config.secret is not None

    def supports(self, subfunction: int) -> bool:
        """Whether ``subfunction`` (requestSeed or sendKey, without bit 7) is offered."""
        level = subfunction if subfunction % 2 else subfunction - 1
        return level in self.config.levels

    def delay_active(self) -> bool:
        if self._delay_until is None:
            return False
        if self.clock() >= self._delay_until:
            self._delay_until = None
            self.failed_attempts = 0
            self._save()
            return False
        return True

    def delay_remaining_s(self) -> float:
        if not self.delay_active() or self._delay_until is None:
            return 0.0
        return max(0.0, self._delay_until - self.clock())

    def is_unlocked(self) -> bool:
        return self.unlocked is not None

    def lock(self) -> None:
        """Back to locked (session change, S3 timeout); counter and delay timer are kept."""
        self.unlocked = None
        self._seed = None

    def request_seed(self, level: int) -> tuple[int, bytes]:
        """``(OK, seed)`` or ``(NRC, b"")``. ``level`` is an offered odd sub-function."""
        if not self.available:
            return NRC_CONDITIONS_NOT_CORRECT, b""
        if self.delay_active():
            return NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED, b""
        if self.unlocked == level:
            self._seed = None
            return OK, bytes(self.config.seed_len)
        seed = self.rng(self.config.seed_len)
        if not any(seed):  # all zeros means "already unlocked" to the tester
            seed = b"\x01" + seed[1:]
        self._seed = (level, seed)
        return OK, seed

    def send_key(self, level: int, key: bytes) -> int:
        """OK or an NRC. ``level`` is the odd requestSeed sub-function this key answers."""
        if not self.available:
            return NRC_CONDITIONS_NOT_CORRECT
        if self._seed is None or self._seed[0] != level:
            return NRC_REQUEST_SEQUENCE_ERROR
        _, seed = self._seed
        self._seed = None  # one key per seed, right or wrong
        expected = compute_key(self.config.secret or b"", seed, level, self.config.key_len)
        if hmac.compare_digest(bytes(key), expected):
            self.unlocked = level
            if self.failed_attempts:
                self.failed_attempts = 0
                self._save()
            return OK
        self.failed_attempts += 1
        if self.failed_attempts >= self.config.max_attempts:
            self._arm(self.config.delay_s)  # persisted with the counter, before the answer
            return NRC_EXCEEDED_NUMBER_OF_ATTEMPTS
        self._save()
        return NRC_INVALID_KEY
