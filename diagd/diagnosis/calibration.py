"""The calibration settings a tester may change on a running diagnoser: keys and ranges, one table.

``detection.threshold_scale`` (factor on the model file's per-channel thresholds),
``detection.combined_threshold`` (eq. 9 threshold), ``detection.filter_x`` (eq. 8 constant) and
``isolation.threshold`` (classifier output needed to isolate a fault). The UDS DID table
(``diagd.uds.codecs``, writable DIDs 0xFD80..0xFD83) takes its write ranges from `RANGES`, and
``diagd.runtime.settings`` checks every value it applies with `check`, so a value the server
accepts is a value the diagnoser applies. docs/uds.md documents the ranges. Plain Python: no
numpy, no CAN.
"""

from __future__ import annotations

import math

from diagd.errors import DiagdError

KEYS: tuple[str, ...] = (
    "detection.threshold_scale",
    "detection.combined_threshold",
    "detection.filter_x",
    "isolation.threshold",
)
# key -> (lowest, highest) accepted value, both included, physical units.
RANGES: dict[str, tuple[float, float]] = {
    "detection.threshold_scale": (0.1, 10.0),
    "detection.combined_threshold": (0.001, 6.0),
    "detection.filter_x": (0.0, 0.9999),
    "isolation.threshold": (0.05, 0.95),
}


class SettingError(DiagdError, ValueError):
    """A setting key or value is not acceptable."""


def check(key: str, value: object) -> float:
    """``value`` as a float if ``key`` is a known setting and the value is within its range;
    `SettingError` otherwise (unknown key, not a number, not finite, out of range)."""
    if key not in RANGES:
        raise SettingError(f"unknown setting {key!r} (known: {', '.join(KEYS)})")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SettingError(f"setting {key}: not a number: {value!r}") from None
    lo, hi = RANGES[key]
    if not (math.isfinite(v) and lo <= v <= hi):
        raise SettingError(f"setting {key}={v} outside {lo}..{hi}")
    return v
