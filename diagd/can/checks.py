"""What the frame checks decide, shared by the streaming and the batch decoder.

The reasons a frame is dropped, the outcome codes of the batch path, the frame flag bits,
the plausibility limits and their validation, the rejection record (:class:`FrameIssue`), the
counters (:class:`DecoderStats`), the state carried from frame to frame (:class:`DecoderState`)
and the rejection texts both paths must word identically.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

# Reasons a frame is dropped; ``rejected`` is their sum. ``counter_jump`` is an event (the frame
# may still be used), counted in the same dict for the daemon's bad-frame summaries; how many
# samples a jump means (none, when time shows no gap) is the diagnoser's to judge.
DROP_REASONS: tuple[str, ...] = (
    "kind", "length", "crc", "range", "decode", "unpaired", "duplicate",
)  # fmt: skip
# A valid ECM_AirPath with the last one's alive counter and values, less than this after it,
# is that sample again (a repeated frame: the bus, a gateway or a logger sent it twice): dropped as
# ``duplicate``, and so is the ECM_Actuation that repeats the last one. 1.5 sample times:
# the same counter later than that is the counter's own business (15 samples lost).
DUPLICATE_WINDOW_S = 0.03
COUNTER_JUMP = "counter_jump"
REASONS: tuple[str, ...] = (*DROP_REASONS, COUNTER_JUMP)
# What became of a frame (decode_arrays ``outcome``): part of a sample, ignored, a pending
# ECM_AirPath at the end of the batch, or dropped for a DROP_REASONS reason.
OUTCOMES: tuple[str, ...] = ("sample", "ignored", "pending", *DROP_REASONS)

# Plausibility limits (field -> (low, high), physical units in the names), intersected with the
# DBC min/max. Wider than any operating point of the engine, tighter than the raw encoding.
DEFAULT_LIMITS: dict[str, tuple[float, float]] = {
    "speed_rpm": (300.0, 9000.0),
    "map_kpa": (10.0, 200.0),
    "mat_degc": (-40.0, 150.0),
    "throttle_deg": (0.0, 90.0),
    "fuel_gps": (0.0, 6.5),
}

# Frame flags for the batch path (``flags`` array of decode_arrays).
FLAG_REMOTE = 1
FLAG_ERROR = 2
FLAG_FD = 4
FLAG_EXTENDED = 8

DEFAULT_MAX_PAIR_GAP_S = 0.1  # < 16 samples * 20 ms, so a counter wrap cannot alias a pair


def merge_limits(
    limits: Mapping[str, tuple[float, float] | None] | None,
) -> dict[str, tuple[float, float] | None]:
    """``limits`` merged over :data:`DEFAULT_LIMITS`; ValueError for unknown or bad ones."""
    merged: dict[str, tuple[float, float] | None] = dict(DEFAULT_LIMITS)
    if limits is not None:
        unknown = set(limits) - set(DEFAULT_LIMITS)
        if unknown:
            raise ValueError(
                f"unknown plausibility limit field(s) {sorted(unknown)}; "
                f"known: {sorted(DEFAULT_LIMITS)}"
            )
        merged.update(limits)
    for fname, lim in merged.items():
        if lim is not None and not (len(lim) == 2 and float(lim[0]) <= float(lim[1])):
            raise ValueError(f"plausibility limit of {fname} must be (low, high), got {lim!r}")
    return merged


def fmt_value(x: float) -> str:
    return f"{x:g}"


def unpaired_airpath_detail(counter: int) -> str:
    return f"ECM_AirPath (counter {counter}) not followed by its ECM_Actuation"


def unpaired_actuation_detail(counter: int, max_pair_gap_s: float) -> str:
    return (
        f"ECM_Actuation (counter {counter}) without a preceding ECM_AirPath with the same "
        f"counter within {fmt_value(max_pair_gap_s)} s"
    )


def duplicate_detail(name: str, counter: int) -> str:
    return f"{name} (counter {counter}) repeats the last one: a duplicate, dropped"


def counter_jump_detail(last: int, counter: int) -> str:
    """The text of a ``counter_jump``. The decoder does not judge the jump: the diagnoser's
    gap rules do, with the time (``diagd.diagnosis.gaps``: lost samples only when time shows
    them; a jump on time is a glitch; a jump to 0 on time an ECU restart)."""
    lost = (counter - last - 1) & 0x0F
    if lost == 15:
        return f"alive counter {last} -> {counter} (repeated, or 15 samples lost)"
    return f"alive counter {last} -> {counter} ({lost} sample(s) lost if time shows a gap)"


class FrameIssue(NamedTuple):
    """Why a frame was rejected (or where the alive counter jumped), for logs and events."""

    reason: str  # a REASONS member
    frame_id: int
    time_s: float  # timestamp of the frame concerned, s
    detail: str

    def __str__(self) -> str:
        return f"{self.reason}: frame 0x{self.frame_id:03X} at {self.time_s:.6f} s: {self.detail}"


@dataclass(slots=True)
class DecoderStats:
    """Frame counters since the decoder was made.

    ``frames == accepted + ignored + rejected + pending``: ``accepted`` counts frames that went
    into a sample (2 per sample), ``rejected`` frames dropped for a DROP_REASONS reason
    (including ``unpaired``: valid frames without a partner), ``pending`` a valid ECM_AirPath
    waiting for its ECM_Actuation (0 or 1). ``rejected_by_reason`` also holds
    ``counter_jump``, the number of alive-counter jumps (events, not dropped frames).
    """

    frames: int = 0
    accepted: int = 0
    ignored: int = 0
    samples: int = 0
    pending: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))

    @property
    def rejected(self) -> int:
        return sum(self.rejected_by_reason[r] for r in DROP_REASONS)

    @property
    def counter_jumps(self) -> int:
        return self.rejected_by_reason[COUNTER_JUMP]

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "accepted": self.accepted,
            "ignored": self.ignored,
            "rejected": self.rejected,
            "samples": self.samples,
            "pending": self.pending,
            "rejected_by_reason": dict(self.rejected_by_reason),
        }

    def snapshot(self) -> DecoderStats:
        """A copy that later counting does not change."""
        return DecoderStats(
            frames=self.frames,
            accepted=self.accepted,
            ignored=self.ignored,
            samples=self.samples,
            pending=self.pending,
            rejected_by_reason=dict(self.rejected_by_reason),
        )


# A valid ECM_AirPath waiting for its ECM_Actuation: (time_s, alive counter, (map_kpa, mat_degc,
# speed_rpm), frame index, whether its alive counter jumped).
PendingAirPath = tuple[float, int, tuple[float, ...], int, bool]


class DecoderState:
    """What a decoder carries from one frame (or batch) to the next.

    Its counters (``stats``), the pending ECM_AirPath and the alive counter of the last valid
    ECM_AirPath (None before the first one, or after ``reset``). The streaming decoder and
    its batch path (:mod:`diagd.can.batch_decode`) both read and update it, so they can be
    mixed.
    """

    __slots__ = ("stats", "pending", "last_counter", "last_airpath", "last_actuation")

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self.pending: PendingAirPath | None = None
        self.last_counter: int | None = None
        # the last valid ECM_AirPath's (time s, counter, values), duplicates included: a frame
        # equal to it (counter and values) within DUPLICATE_WINDOW_S is a duplicate
        self.last_airpath: tuple[float, int, tuple[float, ...]] | None = None
        # (counter, values) of the last valid frame when it was an ECM_Actuation (None: AirPath)
        self.last_actuation: tuple[int, tuple[float, ...]] | None = None

    @property
    def reasons(self) -> dict[str, int]:
        """The counters by reason (``stats.rejected_by_reason``, the same dict)."""
        return self.stats.rejected_by_reason


__all__ = [
    "COUNTER_JUMP",
    "DEFAULT_LIMITS",
    "DEFAULT_MAX_PAIR_GAP_S",
    "DROP_REASONS",
    "DUPLICATE_WINDOW_S",
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "OUTCOMES",
    "REASONS",
    "DecoderState",
    "DecoderStats",
    "FrameIssue",
    "PendingAirPath",
    "merge_limits",
]
