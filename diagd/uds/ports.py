"""What the diagnostic server uses of the rest of diagd, as `typing.Protocol` s naming exactly the
members it touches: the DTC memory and its records, the settings store, the SecurityAccess state
store, the effects of ECUReset / CommunicationControl / routine 0xF001 (`EcuControl`), and (for
`diagd.uds.server.UdsServer.for_daemon`) the daemon, its session and its diagnoser.

`diagd.dtc.manager.DtcManager` is a `DtcMemory` (and a `SettingsStore`), `diagd.dtc.store.DtcStore`
a `SettingsStore` and a `SecurityStateStore`, `diagd.runtime.daemon.Daemon` a `DaemonPort` (and
so an `EcuControl`), its `DiagSession` a `LiveSession` and `diagd.diagnosis.pipeline.Diagnoser`
a `RunningDiagnoser`; nothing here imports them (the runtime is above this layer).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import can

    from diagd.diagnosis.detect import DetectorConfig
    from diagd.diagnosis.envelope import ThresholdEnvelope
    from diagd.diagnosis.model import EngineModel
    from diagd.schema import Sample, Verdict


# -- DTC memory and settings (UdsHandler) ------------------------------------------------------
class SettingsStore(Protocol):
    """Where WriteDataByIdentifier persists the setting DIDs and ReadDataByIdentifier reads them."""

    def get_setting(self, key: str, default: Any = None) -> Any: ...

    def set_setting(self, key: str, value: Any) -> None: ...


class DtcRecordView(Protocol):
    """One DTC as 0x19 and the OBD-II modes report it (diagd.dtc's ``DtcRecord``)."""

    @property
    def code(self) -> str: ...  # e.g. "P0106"; OBD-II reports the P codes

    @property
    def dtc(self) -> int: ...  # 3-byte DTC number

    @property
    def status(self) -> int: ...  # ISO 14229-1 status byte

    @property
    def fdc(self) -> int: ...

    @property
    def occurrence(self) -> int: ...

    @property
    def aging(self) -> int: ...

    @property
    def max_fdc_since_clear(self) -> int: ...

    @property
    def snapshot(self) -> Mapping[str, Any] | None: ...  # the freeze frame, SNAPSHOT_FIELDS


class DtcMemory(SettingsStore, Protocol):
    """The DTC memory the handler serves (0x14, 0x19, OBD-II 01/03/04/07); its settings are the
    default settings store."""

    @property
    def status_availability_mask(self) -> int: ...

    @property
    def persist_errors(self) -> int: ...  # store write failures so far

    @property
    def last_persist_error(self) -> str | None: ...

    def records(self) -> Sequence[DtcRecordView]: ...

    def record(self, dtc: int) -> DtcRecordView | None: ...

    def by_status_mask(self, mask: int) -> Sequence[DtcRecordView]: ...

    def count_by_status_mask(self, mask: int) -> int: ...

    def clear(self, group: int) -> object: ...  # ValueError for an unknown group

    def set_status_updates(self, enabled: bool) -> None: ...  # ControlDTCSetting (0x85)


# -- SecurityAccess state that survives a restart (diagd.uds.security) --------------------------
class SecurityStateStore(Protocol):
    """Where the SecurityAccess attempt counter and delay timer persist (`DtcStore`'s table)."""

    def load_security_state(self) -> tuple[int, float | None]: ...  # attempts, delay end (unix s)

    def save_security_state(
        self, failed_attempts: int, delay_until_unix_s: float | None
    ) -> None: ...


# -- effects outside the handler (0x11, 0x28, routine 0xF001) -----------------------------------
class EcuControl(Protocol):
    """What ECUReset, CommunicationControl and routine 0xF001 do to the daemon around the server.

    Called from the server's thread; each returns quickly. ``ecu_reset`` runs after the positive
    response has been sent."""

    def ecu_reset(self, kind: str) -> None: ...  # "hard" | "soft"

    def set_diag_transmission(self, enabled: bool) -> None: ...  # diagd's own DIAG frames

    def restart_model(self) -> None: ...


# -- the daemon (UdsServer.for_daemon, session_live_data, diagnoser_setting_defaults) ----------
class DetectorSettings(Protocol):
    @property
    def filter_x(self) -> float: ...

    @property
    def combined(self) -> float: ...


class ClassifierSettings(Protocol):
    @property
    def threshold(self) -> float: ...


class RunningDiagnoser(Protocol):
    """The diagnoser whose values the setting DIDs read before any write, and whose model and
    thresholds the self-test (routine 0xF000) uses."""

    @property
    def detector(self) -> DetectorSettings | DetectorConfig: ...

    @property
    def classifier(self) -> ClassifierSettings | None: ...  # None: detection only

    @property
    def model(self) -> EngineModel: ...

    @property
    def warmup_samples(self) -> int: ...

    @property
    def sample_time_s(self) -> float: ...

    @property
    def envelope(self) -> ThresholdEnvelope | None: ...  # thresholds per operating cell


class DecoderCounters(Protocol):
    @property
    def accepted(self) -> int: ...

    @property
    def rejected(self) -> int: ...


class FrameDecoderView(Protocol):
    @property
    def stats(self) -> DecoderCounters: ...


class SessionCounters(Protocol):
    @property
    def samples(self) -> int: ...


class LiveSession(Protocol):
    """The daemon's diagnosis session, read under its ``lock`` for the live-data DIDs."""

    @property
    def lock(self) -> AbstractContextManager[Any]: ...

    @property
    def last_verdict(self) -> Verdict | None: ...

    @property
    def last_sample(self) -> Sample | None: ...

    @property
    def decoder(self) -> FrameDecoderView: ...

    @property
    def stats(self) -> SessionCounters: ...

    @property
    def state(self) -> str: ...

    @property
    def diagnoser(self) -> RunningDiagnoser: ...

    @property
    def dtc(self) -> DtcMemory: ...

    # Sees every (sample, verdict); for_daemon chains the self-test's sample history onto it.
    on_verdict: Callable[[Sample, Verdict], None] | None


class DaemonPort(EcuControl, Protocol):
    """The daemon the server joins: its bus, its notifier, its session, and the `EcuControl`
    effects."""

    @property
    def bus(self) -> can.BusABC: ...

    @property
    def notifier(self) -> can.Notifier: ...

    @property
    def session(self) -> LiveSession: ...
