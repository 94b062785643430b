"""Ambient pressure compensation: the manifold pressure referred to the training altitude.

At a fixed throttle, the throttle's air flow scales with the ambient pressure p_a, and the
manifold pressure with it (the pressure ratio p/p_a is what the throttle sets), except for
the residual-gas offset of the speed-density port flow, m_ap ~ (p - p0) n / T. So the measured
pressure is referred to the training ambient ``ref_kpa`` as

    p' = p0 + (p - p0) * ref_kpa / p_a

with ``p0`` (``map_zero_kpa``) the pressure at which the port flow extrapolates to zero,
estimated from the healthy driving (:func:`zero_flow_pressure`). Engine speed needs no such
map: the engine's torque follows the fuel it burns and the absolute manifold pressure, and at
altitude (fuel, absolute pressure, speed) stay where they were at sea level, only at another
throttle. A model whose speed channel reads fuel and its own speed only
(``diagd.diagnosis.train.AMBIENT_MODEL``) therefore holds at altitude; one that reads the
throttle does not (docs/method.md, "Ambient pressure").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A barometric pressure outside this band (kPa) is not an ambient on a road: sea level is
# 101.3, 5,000 m about 54, the deepest depression about 87 and the highest surface 108.
AMBIENT_KPA_RANGE = (50.0, 110.0)


class AmbientError(ValueError):
    """The healthy driving cannot give an ambient compensation (the message says why)."""


@dataclass(frozen=True)
class AmbientCompensation:
    """How the manifold pressure is referred to the training ambient (module docstring).

    ref_kpa: the healthy training drive's ambient pressure, kPa.
    map_zero_kpa: manifold pressure at which the port air flow extrapolates to zero, kPa.
    range_hold_s: away from the training ambient (:func:`off_reference`), the verdicts are
        held (not detected, flagged ``warming_up``) while an input (throttle, fuel) was outside
        its trained range within the last range_hold_s seconds, s; 0: never. At altitude the
        low-throttle driving needs less fuel than any at sea level, and the networks
        extrapolate there (:func:`out_of_range`, :func:`input_guard`).
    """

    ref_kpa: float
    map_zero_kpa: float
    range_hold_s: float = 2.0

    def __post_init__(self):
        lo, hi = AMBIENT_KPA_RANGE
        if not (isinstance(self.ref_kpa, float | int) and lo <= self.ref_kpa <= hi):
            raise ValueError(f"ambient ref_kpa must be in {lo:g}..{hi:g} kPa, got {self.ref_kpa!r}")
        if not (isinstance(self.map_zero_kpa, float | int) and 0.0 <= self.map_zero_kpa < lo):
            raise ValueError(
                f"ambient map_zero_kpa must be in 0..{lo:g} kPa, got {self.map_zero_kpa!r}"
            )
        if not (isinstance(self.range_hold_s, float | int) and 0.0 <= self.range_hold_s <= 60.0):
            raise ValueError(f"ambient range_hold_s must be in 0..60 s, got {self.range_hold_s!r}")

    def map_kpa(self, map_kpa, ambient_kpa):
        """The manifold pressure (kPa, scalar or array) at ``ambient_kpa`` (kPa, scalar or
        array), referred to ``ref_kpa``; a non-finite ambient leaves it as it is."""
        amb = np.asarray(ambient_kpa, dtype=float)
        k = np.where(np.isfinite(amb), self.ref_kpa / np.where(np.isfinite(amb), amb, 1.0), 1.0)
        out = self.map_zero_kpa + (np.asarray(map_kpa, dtype=float) - self.map_zero_kpa) * k
        return float(out) if out.ndim == 0 else out

    def refer(self, map_kpa: float, ambient_kpa: float) -> float:
        """``map_kpa`` for one sample (the per-sample path: no numpy), as :meth:`map_kpa`."""
        p0 = self.map_zero_kpa
        return p0 + (map_kpa - p0) * self.gain(ambient_kpa)

    def gain(self, ambient_kpa: float) -> float:
        """ref_kpa / ambient_kpa for one ambient (1.0 when it is not a finite number)."""
        a = float(ambient_kpa)
        return self.ref_kpa / a if math.isfinite(a) and a > 0.0 else 1.0

    def to_dict(self) -> dict:
        return {
            "ref_kpa": float(self.ref_kpa),
            "map_zero_kpa": float(self.map_zero_kpa),
            "range_hold_s": float(self.range_hold_s),
        }

    @classmethod
    def from_dict(cls, d: dict) -> AmbientCompensation:
        return cls(float(d["ref_kpa"]), float(d["map_zero_kpa"]), float(d["range_hold_s"]))


# The range hold acts only this far from the training ambient (kPa; about 170 m): there the
# model is in its trained conditions, and an input below its range is as likely an air leak
# (less air, less feed-forward fuel) as driving the healthy data missed.
HOLD_OFF_REFERENCE_KPA = 2.0


def off_reference(comp: AmbientCompensation | None, ambient_kpa) -> np.ndarray | bool:
    """Whether ``ambient_kpa`` (kPa, scalar or array; None or NaN: not known) is more than
    HOLD_OFF_REFERENCE_KPA from the training ambient of ``comp``."""
    if comp is None or ambient_kpa is None:
        return False
    a = np.asarray(ambient_kpa, dtype=float)
    with np.errstate(invalid="ignore"):
        out = np.abs(a - comp.ref_kpa) > HOLD_OFF_REFERENCE_KPA
    return bool(out) if out.ndim == 0 else out


def out_of_range(us: np.ndarray) -> np.ndarray:
    """Rows of the scaled inputs ``us`` (N, 2; the trained range is 0..1) outside it."""
    with np.errstate(invalid="ignore"):
        return np.asarray(((us < 0.0) | (us > 1.0)).any(axis=1))


def input_guard(out: np.ndarray, hold: int, left: int = 0) -> tuple[np.ndarray, int]:
    """Which of a row of diagnosed samples are held, and the hold left after them.

    A sample with an input out of range (``out``) holds itself and the next ``hold - 1``;
    ``left``: samples still to hold from before. As ``Diagnoser.step`` counts: at each sample,
    ``left = hold`` if out; held if ``left > 0``, which then counts down by one.
    """
    n = len(out)
    pos = np.arange(n)
    last = np.maximum.accumulate(np.where(out, pos, -1)) if n else pos
    held = ((last >= 0) & (pos - last < hold)) | ((last < 0) & (pos < left))
    if n == 0:
        return held, left
    after = hold - n + int(last[-1]) if last[-1] >= 0 else left - n
    return held, max(after, 0)


def referred_map_kpa(
    comp: AmbientCompensation, arrays, map_kpa: np.ndarray, ambient_kpa: float | None = None
) -> np.ndarray:
    """``map_kpa`` (kPa, one per sample of ``arrays``) referred to ``comp.ref_kpa``: by the
    run's own ``ambient_kpa`` field (one per sample, or one for all) where it is a positive
    number, else by ``ambient_kpa`` (the run's fixed ambient, kPa), else left as it is."""
    return comp.map_kpa(map_kpa, ambient_per_sample(arrays, len(map_kpa), ambient_kpa))


def ambient_per_sample(arrays, n: int, ambient_kpa: float | None = None) -> np.ndarray:
    """The ambient (kPa) at each of the ``n`` samples of ``arrays``: its own ``ambient_kpa``
    field (one per sample, or one for all) where a positive number, else ``ambient_kpa``,
    else NaN."""
    if isinstance(arrays, dict):
        own = arrays.get("ambient_kpa")
    else:
        own = getattr(arrays, "ambient_kpa", None)
    amb = np.full(n, np.nan)
    if own is not None:
        try:
            amb[:] = np.broadcast_to(np.asarray(own, dtype=float), amb.shape)
        except ValueError:
            raise ValueError(f"ambient_kpa: {np.size(own)} values for {n} samples") from None
    with np.errstate(invalid="ignore"):
        amb[~(np.isfinite(amb) & (amb > 0.0))] = np.nan if ambient_kpa is None else ambient_kpa
    return amb


def zero_flow_pressure(
    map_kpa: np.ndarray, mat_degc: np.ndarray, speed_rpm: np.ndarray, fuel_gps: np.ndarray
) -> float:
    """p0, kPa: where the line fuel x T / n against the manifold pressure crosses zero.

    The commanded fuel follows the port air flow (the ECU meters it by speed density), and the
    port flow is (s p - y) n / T: a least-squares line through fuel T / n against p crosses zero
    at p0 = y / s. Samples with the engine below 500 rpm or no fuel are left out. Raises
    AmbientError when the healthy driving cannot give it (no fuel command, too little spread in
    pressure, or a line that does not cross zero between 0 and 50 kPa).
    """
    p = np.asarray(map_kpa, dtype=float)
    t = np.asarray(mat_degc, dtype=float) + 273.15
    n = np.asarray(speed_rpm, dtype=float)
    f = np.asarray(fuel_gps, dtype=float)
    ok = np.isfinite(p) & np.isfinite(t) & np.isfinite(n) & np.isfinite(f) & (n > 500.0) & (f > 0)
    if ok.sum() < 100:
        raise AmbientError(
            "the healthy driving has no fuel command (fuel_gps) above 500 rpm: without it "
            "neither the zero-flow pressure nor the speed at another altitude can be modelled"
        )
    if np.ptp(p[ok]) < 5.0:
        raise AmbientError(
            "the healthy driving spans too little manifold pressure (under 5 kPa) to tell "
            "how the port flow depends on it"
        )
    slope, icpt = np.polyfit(p[ok], f[ok] * t[ok] / n[ok], 1)
    p0 = -icpt / slope if slope > 0 else math.nan
    if not (0.0 <= p0 < AMBIENT_KPA_RANGE[0]):
        raise AmbientError(
            f"the fuel does not follow the manifold pressure as speed density meters it "
            f"(zero-flow pressure {p0:.1f} kPa, outside 0..50)"
        )
    return float(p0)
