"""What a diagnosis session uses of its parts, as `typing.Protocol` s naming exactly those members.

`diagd.can.decoder.FrameDecoder` is a `SampleSource`, `diagd.diagnosis.pipeline.Diagnoser` an
`OnlineDiagnoser`, `diagd.dtc.manager.DtcManager` a `DtcSink` and `diagd.can.txframes.TxEncoder`
a `DiagFrames`; tests may pass anything with the same members.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import can
    import numpy as np

    from diagd.can.arrays import SampleArrays
    from diagd.diagnosis.pipeline import VerdictArrays
    from diagd.schema import Sample, Verdict


class DecoderCounters(Protocol):
    accepted: int
    rejected: int
    rejected_by_reason: Mapping[str, int]

    def as_dict(self) -> dict[str, Any]: ...


class SampleSource(Protocol):
    """Frames in, complete samples out (None while a sample is incomplete or a frame is bad)."""

    @property
    def stats(self) -> DecoderCounters: ...

    @property
    def last_rejection(self) -> object | None: ...  # str() is one line for the user

    def feed(self, msg: can.Message) -> Sample | None: ...

    def reset(self) -> None: ...

    # a batch of frames, as feed() frame by frame (bulk replay)
    def decode_arrays(
        self,
        ids: Any,
        data: Any,
        timestamps: Any,
        *,
        lengths: Any = None,
        flags: Any = None,
        first_index: int | None = None,
        outcome: np.ndarray | None = None,
    ) -> tuple[SampleArrays, DecoderCounters]: ...


class OnlineDiagnoser(Protocol):
    """One verdict per sample; ``reset`` restarts the free-running model from measurements."""

    def step(self, sample: Sample) -> Verdict: ...

    def reset(self) -> None: ...

    # a whole run at once, as step() sample by sample (bulk replay)
    def run(self, arrays: Any, restarts: Any = None) -> VerdictArrays: ...


class DtcChangeView(Protocol):
    dtc: int
    new_status: int
    fault_class: str
    confidence: float
    occurrence: int
    fdc: int

    def to_dict(self) -> dict[str, Any]: ...


class DtcRecordView(Protocol):
    dtc: int
    status: int
    fault_class: str
    confidence: float
    occurrence: int
    fdc: int


class DtcSink(Protocol):
    """The DTC memory as a session drives it; each call returns the status changes it made."""

    persist_errors: int  # writes to the store that failed (the records stay dirty, retried)
    last_persist_error: str | None

    @property
    def comm_timeout_s(self) -> float: ...  # U0100's silence, s (inf: the table has none)

    @property
    def quiet(self) -> bool: ...  # a sample without detection would change nothing

    def update(self, verdict: Verdict, signals: Any = None) -> Sequence[DtcChangeView]: ...

    def note(self, verdict: Verdict, signals: Any = None) -> None: ...

    def communication_lost(self, time_s: float) -> Sequence[DtcChangeView]: ...

    def communication_restored(self, time_s: float) -> Sequence[DtcChangeView]: ...

    def frame_stats(
        self, time_s: float, accepted: int, rejected: int
    ) -> Sequence[DtcChangeView]: ...

    def records(self) -> Sequence[DtcRecordView]: ...

    def start_operation_cycle(self, time_s: float | None = None) -> Sequence[DtcChangeView]: ...


class DiagFrames(Protocol):
    """diagd's own DIAG_* frames, encoded (diagd.can.txframes.TxEncoder)."""

    def dtc(
        self,
        dtc: int,
        status: int,
        fault_class: int | str,
        confidence: float,
        occurrence: int,
        fdc: int,
        timestamp: float = 0.0,
    ) -> can.Message: ...

    def residuals(
        self, residuals: tuple[float, float, float], combined: float, timestamp: float = 0.0
    ) -> can.Message: ...

    def status(
        self,
        state: str,
        active_dtcs: int,
        accepted: int,
        rejected: int,
        samples: int,
        timestamp: float = 0.0,
    ) -> can.Message: ...
