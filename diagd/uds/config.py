"""What configures the diagnostic server and what its handler answers and counts: `UdsConfig`
(addresses, timing, security, setting defaults, self-test), `Reply` and `HandlerStats`."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import diagd
from diagd.diagnosis.detectability import MAGNITUDES
from diagd.uds.constants import NEGATIVE_RESPONSE
from diagd.uds.security import SecurityConfig


@dataclass(frozen=True)
class UdsConfig:
    """Addresses, timing and security of the diagnostic server. Times in milliseconds."""

    physical_rxid: int = 0x7E1  # tester -> diagd, physical requests
    physical_txid: int = 0x7E9  # diagd -> tester, every response
    functional_rxid: int = 0x7DF  # OBD-II / UDS functional requests (single frames)
    tx_padding: int | None = 0xAA  # pad every frame to 8 bytes (ISO 15765-4 wants full frames)
    # Advertised P2server_max. udsoncan applies it to the WHOLE (multi-frame) answer and we
    # share the daemon's notifier thread, so it has to cover thread hand-offs under load too:
    # bench/bench_uds.py measured outliers of 75-100 ms on a loaded 2-core machine.
    p2_ms: int = 150
    p2_star_ms: int = 5000  # advertised P2*server_max: after a 0x78
    pending_after_ms: float = 25.0  # send 0x78 when the answer is not ready by then
    s3_ms: int = 5000  # S3server: a non-default session without requests falls back
    max_read_dids: int = 8  # DIDs per ReadDataByIdentifier request
    security: SecurityConfig = field(default_factory=SecurityConfig)
    software_version: str = diagd.__version__
    system_name: str = "diagd air-path"
    setting_defaults: Mapping[str, float] = field(default_factory=dict)
    refuse_writes_while_detected: bool = True  # NRC 0x22: no threshold change mid-fault
    self_test_window_s: float = 300.0  # routine 0xF000 estimates over the last 5 minutes
    self_test_magnitudes: tuple[float, ...] = MAGNITUDES  # sensor faults it tries, x (1 + m)

    def __post_init__(self) -> None:
        for name in ("physical_rxid", "physical_txid", "functional_rxid"):
            v = getattr(self, name)
            if not 0 <= v <= 0x7FF:
                raise ValueError(f"UdsConfig.{name}={v:#x}: 11-bit CAN IDs only")
        if len({self.physical_rxid, self.physical_txid, self.functional_rxid}) != 3:
            raise ValueError("UdsConfig: the three CAN IDs must differ")
        if not 0 < self.pending_after_ms < self.p2_ms <= 0xFFFF:
            raise ValueError("UdsConfig: need 0 < pending_after_ms < p2_ms <= 65535")
        if not 0 < self.p2_star_ms <= 0xFFFF * 10:
            raise ValueError("UdsConfig: p2_star_ms outside 10..655350")
        if not self.self_test_window_s > 0 or not all(
            0 < m <= 2.5 for m in self.self_test_magnitudes
        ):
            raise ValueError("UdsConfig: self_test_window_s > 0, magnitudes in (0, 2.5]")


@dataclass(frozen=True, slots=True)
class Reply:
    """What the handler answers: ``payload`` (positive or negative response) and whether the
    standard says to keep it to ourselves (the server still sends it after a 0x78)."""

    payload: bytes | None
    suppressed: bool = False
    # Run once the response is sent (or would have been): ECUReset's reset.
    after: Callable[[], None] | None = None

    @property
    def nrc(self) -> int | None:
        p = self.payload
        return p[2] if p is not None and len(p) == 3 and p[0] == NEGATIVE_RESPONSE else None


@dataclass
class HandlerStats:
    requests: int = 0
    positive: int = 0
    negative: Counter = field(default_factory=Counter)  # NRC -> count
    suppressed: int = 0
    ignored: int = 0  # empty payloads (ISO-TP cannot produce them)
    internal_errors: int = 0  # a bug answered with NRC 0x10; see last_error
    settings_written: int = 0
    resets: int = 0  # ECUResets carried out
    hook_errors: int = 0  # an EcuControl effect that failed after its positive answer
    last_error: str = ""
    last_negative: str = ""  # e.g. "22 12 34 -> NRC 0x31 requestOutOfRange", for event logs
