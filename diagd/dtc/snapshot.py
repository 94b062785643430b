"""Freeze frames (UDS DTC snapshot record 0x01): the fields, and taking one from a sample.

A DTC's freeze frame is taken at its first failure and kept until a clear; `freeze_frame`
builds it from the latest verdict and the sample's physical values. Every field is a finite
float (``sample`` an int) or None where unknown, in `SNAPSHOT_FIELDS` order.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from diagd.schema import Verdict

# Freeze-frame fields, in this order (the UDS snapshot DIDs follow it). None where unknown.
SIGNAL_FIELDS: tuple[str, ...] = ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
SNAPSHOT_FIELDS: tuple[str, ...] = (
    "time_s",
    "sample",
    *SIGNAL_FIELDS,
    "res_speed",
    "res_pressure",
    "res_temperature",
    "res_combined",
    "confidence",
)


class SignalSource(Protocol):
    """A sample's physical values read by attribute (SIGNAL_FIELDS); `diagd.schema.Sample` is
    one. A missing or non-numeric value goes into the freeze frame as None."""

    @property
    def map_kpa(self) -> float: ...

    @property
    def mat_degc(self) -> float: ...

    @property
    def speed_rpm(self) -> float: ...

    @property
    def throttle_deg(self) -> float: ...

    @property
    def fuel_gps(self) -> float: ...


# A sample's physical values: a mapping by SIGNAL_FIELDS name, an object with those attributes,
# or None (a freeze frame without them).
Signals = Mapping[str, Any] | SignalSource | None


def finite_or_none(v: Any) -> float | None:
    """``v`` as a finite float, None if it is not a number or not finite."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def freeze_frame(time_s: float, verdict: Verdict | None, signals: Signals) -> dict[str, Any]:
    """Freeze frame at ``time_s`` from a verdict and signals (SNAPSHOT_FIELDS; None if unknown)."""
    snap: dict[str, Any] = dict.fromkeys(SNAPSHOT_FIELDS)
    snap["time_s"] = finite_or_none(time_s)
    v, sig = verdict, signals
    if v is not None:
        snap["sample"] = v.sample if isinstance(v.sample, int) else None
        res = tuple(v.residuals) if isinstance(v.residuals, Sequence) else ()
        for name, x in zip(("res_speed", "res_pressure", "res_temperature"), res, strict=False):
            snap[name] = finite_or_none(x)
        snap["res_combined"] = finite_or_none(v.combined)
        snap["confidence"] = finite_or_none(v.confidence)
    if sig is not None:
        for name in SIGNAL_FIELDS:
            value = sig.get(name) if isinstance(sig, Mapping) else getattr(sig, name, None)
            snap[name] = finite_or_none(value)
    return snap
