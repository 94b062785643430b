"""What the diagnostic server uses of the rest of diagd, as `typing.Protocol` s naming exactly the
members it touches: the DTC memory and its records, the settings store, and (for
`diagd.uds.server.UdsServer.for_daemon`) the daemon, its session and its diagnoser.

`diagd.dtc.manager.DtcManager` is a `DtcMemory` (and a `SettingsStore`), `diagd.dtc.store.DtcStore`
a `SettingsStore`, `diagd.runtime.daemon.Daemon` a `DaemonPort`, its `DiagSession` a
`LiveSession` and `diagd.diagnosis.pipeline.Diagnoser` a `RunningDiagnoser`; nothing here
imports them (the runtime is above this layer).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import can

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
    """The diagnoser whose values the setting DIDs read before any write."""

    @property
    def detector(self) -> DetectorSettings: ...

    @property
    def classifier(self) -> ClassifierSettings | None: ...  # None: detection only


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


class DaemonPort(Protocol):
    """The daemon the server joins: its bus, its notifier and its session."""

    @property
    def bus(self) -> can.BusABC: ...

    @property
    def notifier(self) -> can.Notifier: ...

    @property
    def session(self) -> LiveSession: ...
