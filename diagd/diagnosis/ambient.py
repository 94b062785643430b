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

Ambient temperature (``ref_degc``, optional): the adiabatic manifold's temperature is
proportional to the ambient's, T_i = T_a x (a function of the flows), so the measured manifold
temperature is referred as T' = T x T_ref / T_a (kelvin). The throttle's air flow goes as
p_a / sqrt(T_a) and the manifold pressure's gain from it as T_a, so at a fixed throttle and
speed the pressure goes as p_a sqrt(T_a) where the throttle is choked, and less where the flow
falls with the pressure ratio: the pressure's referral uses the effective ambient
p_a (T_a / T_ref) ** x, x = MAP_TEMPERATURE_EXPONENT. The speed is not referred: its relation to the fuel shifts a little
with the temperature (the same fuel at another manifold pressure), which is what remains
(docs/method.md, "Ambient temperature").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A barometric pressure outside this band (kPa) is not an ambient on a road: sea level is
# 101.3, 5,000 m about 54, the deepest depression about 87 and the highest surface 108.
AMBIENT_KPA_RANGE = (50.0, 110.0)
# An ambient temperature outside this band (degC) is not one an engine is driven in.
AMBIENT_DEGC_RANGE = (-50.0, 60.0)
KELVIN = 273.15
# (T_ref / T_a) ** x in the pressure's referral: 0.5 where the throttle is choked; less at the
# larger openings, where the flow falls with the pressure ratio. The x that nulls the mean
# pressure residual of 20-minute healthy drives at 0 / 35 degC (bench/temperature_exponent.py):
# set_a 0.39 / 0.38 and large_3l0 0.38 / 0.35, where it was chosen; coarse_map_1l6 0.40 /
# 0.38, slow_mat_2l0 0.39 / 0.39 and small_1l2 0.43 / 0.50, where it was checked.
MAP_TEMPERATURE_EXPONENT = 0.4


class AmbientError(ValueError):
    """The healthy driving cannot give an ambient compensation (the message says why)."""


@dataclass(frozen=True)
class AmbientCompensation:
    """How the manifold pressure and temperature are referred to the training ambient (module
    docstring).

    ref_kpa: the healthy training drive's ambient pressure, kPa; None: not known (a run's
        ambient pressure is then not used).
    map_zero_kpa: manifold pressure at which the port air flow extrapolates to zero, kPa.
    range_hold_s: away from the training ambient (:func:`off_reference`), the verdicts are
        held (not detected, flagged ``warming_up``) while an input (throttle, fuel) was outside
        its trained range within the last range_hold_s seconds, s; 0: never. At altitude the
        low-throttle driving needs less fuel than any at sea level, and the networks
        extrapolate there (:func:`out_of_range`, :func:`input_guard`).
    ref_degc: the healthy training drive's ambient temperature, degC; None: not known (a
        run's ambient temperature is then not used).
    map_temperature_exponent: the pressure's referral goes as (T_ref / T_a) to this power
        (module docstring: 0.5 at a fixed throttle and speed with the throttle choked, less
        where it is not; MAP_TEMPERATURE_EXPONENT by default).
    """

    ref_kpa: float | None
    map_zero_kpa: float
    range_hold_s: float = 2.0
    ref_degc: float | None = None
    map_temperature_exponent: float = MAP_TEMPERATURE_EXPONENT

    def __post_init__(self):
        lo, hi = AMBIENT_KPA_RANGE
        if self.ref_kpa is None and self.ref_degc is None:
            raise ValueError("an ambient compensation needs ref_kpa, ref_degc or both")
        if self.ref_kpa is not None and not (
            isinstance(self.ref_kpa, float | int) and lo <= self.ref_kpa <= hi
        ):
            raise ValueError(f"ambient ref_kpa must be in {lo:g}..{hi:g} kPa, got {self.ref_kpa!r}")
        if not (isinstance(self.map_zero_kpa, float | int) and 0.0 <= self.map_zero_kpa < lo):
            raise ValueError(
                f"ambient map_zero_kpa must be in 0..{lo:g} kPa, got {self.map_zero_kpa!r}"
            )
        if not (isinstance(self.range_hold_s, float | int) and 0.0 <= self.range_hold_s <= 60.0):
            raise ValueError(f"ambient range_hold_s must be in 0..60 s, got {self.range_hold_s!r}")
        x = self.map_temperature_exponent
        if not (isinstance(x, float | int) and 0.0 <= x <= 1.0):
            raise ValueError(f"ambient map_temperature_exponent must be in 0..1, got {x!r}")
        tlo, thi = AMBIENT_DEGC_RANGE
        if self.ref_degc is not None and not (
            isinstance(self.ref_degc, float | int) and tlo <= self.ref_degc <= thi
        ):
            raise ValueError(
                f"ambient ref_degc must be in {tlo:g}..{thi:g} degC, got {self.ref_degc!r}"
            )

    def _gains(self, ambient_kpa, ambient_degc):
        """(pressure gain, temperature ratio T_ref / T_a) per sample, numpy; 1.0 where the
        run's ambient, or the training one, is not known."""
        one = np.ones(np.broadcast(np.asarray(ambient_kpa), np.asarray(ambient_degc)).shape)
        kp = one
        if self.ref_kpa is not None:
            a = np.asarray(ambient_kpa, dtype=float)
            ok = np.isfinite(a) & (a > 0.0)
            kp = one * np.where(ok, self.ref_kpa / np.where(ok, a, 1.0), 1.0)
        kt = one
        if self.ref_degc is not None:
            tk = np.asarray(ambient_degc, dtype=float) + KELVIN
            ok = np.isfinite(tk) & (tk > 0.0)
            kt = one * np.where(ok, (self.ref_degc + KELVIN) / np.where(ok, tk, 1.0), 1.0)
        return kp * kt**self.map_temperature_exponent, kt

    def map_kpa(self, map_kpa, ambient_kpa, ambient_degc=math.nan):
        """The manifold pressure (kPa, scalar or array) at ``ambient_kpa`` (kPa) and
        ``ambient_degc`` (degC; scalars or arrays), referred to the training ambient; an
        ambient that is not a finite number leaves its part as it is."""
        k, _ = self._gains(ambient_kpa, ambient_degc)
        out = self.map_zero_kpa + (np.asarray(map_kpa, dtype=float) - self.map_zero_kpa) * k
        return float(out) if out.ndim == 0 else out

    def mat_degc(self, mat_degc, ambient_degc):
        """The manifold temperature (degC, scalar or array) at ``ambient_degc`` (degC, scalar
        or array), referred to ``ref_degc`` (in kelvin: T' = T T_ref / T_a); unchanged where
        either is not known."""
        _, kt = self._gains(math.nan, ambient_degc)
        out = (np.asarray(mat_degc, dtype=float) + KELVIN) * kt - KELVIN
        return float(out) if out.ndim == 0 else out

    def refer(self, map_kpa: float, ambient_kpa, ambient_degc=None) -> float:
        """``map_kpa`` for one sample (the per-sample path: no numpy), as :meth:`map_kpa`."""
        p0 = self.map_zero_kpa
        return p0 + (map_kpa - p0) * self.gain(ambient_kpa, ambient_degc)

    def refer_mat(self, mat_degc: float, ambient_degc) -> float:
        """``mat_degc`` for one sample (no numpy), as :meth:`mat_degc`."""
        return (mat_degc + KELVIN) * self.temperature_ratio(ambient_degc) - KELVIN

    def gain(self, ambient_kpa, ambient_degc=None) -> float:
        """The pressure's referral factor for one sample: ref_kpa / ambient_kpa times
        sqrt(T_ref / T_a), each part 1.0 when not known (None or not a finite number)."""
        g = 1.0
        if self.ref_kpa is not None and ambient_kpa is not None:
            a = float(ambient_kpa)
            if math.isfinite(a) and a > 0.0:
                g = self.ref_kpa / a
        kt = self.temperature_ratio(ambient_degc)
        return g if kt == 1.0 else g * kt**self.map_temperature_exponent

    def temperature_ratio(self, ambient_degc) -> float:
        """T_ref / T_a (kelvin) for one sample; 1.0 when either is not known."""
        if self.ref_degc is None or ambient_degc is None:
            return 1.0
        tk = float(ambient_degc) + KELVIN
        return (self.ref_degc + KELVIN) / tk if math.isfinite(tk) and tk > 0.0 else 1.0

    def to_dict(self) -> dict:
        d: dict = {}
        if self.ref_kpa is not None:  # files without a temperature stay as they were
            d["ref_kpa"] = float(self.ref_kpa)
        d["map_zero_kpa"] = float(self.map_zero_kpa)
        d["range_hold_s"] = float(self.range_hold_s)
        if self.ref_degc is not None:
            d["ref_degc"] = float(self.ref_degc)
            d["map_temperature_exponent"] = float(self.map_temperature_exponent)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> AmbientCompensation:
        ref_kpa, ref_degc = d.get("ref_kpa"), d.get("ref_degc")
        return cls(
            None if ref_kpa is None else float(ref_kpa),
            float(d["map_zero_kpa"]),
            float(d["range_hold_s"]),
            None if ref_degc is None else float(ref_degc),
            float(d.get("map_temperature_exponent", MAP_TEMPERATURE_EXPONENT)),
        )

    def describe(self) -> str:
        """The training ambient in words, e.g. "101.3 kPa, 23.9 degC"."""
        parts = [] if self.ref_kpa is None else [f"{self.ref_kpa:.1f} kPa"]
        if self.ref_degc is not None:
            parts.append(f"{self.ref_degc:.1f} degC")
        return ", ".join(parts)


# The range hold acts only this far from the training ambient (kPa; about 170 m, and kelvin):
# there the model is in its trained conditions, and an input below its range is as likely an
# air leak (less air, less feed-forward fuel) as driving the healthy data missed.
HOLD_OFF_REFERENCE_KPA = 2.0
HOLD_OFF_REFERENCE_K = 5.0


def off_reference(
    comp: AmbientCompensation | None, ambient_kpa, ambient_degc=None
) -> np.ndarray | bool:
    """Whether ``ambient_kpa`` (kPa) is more than HOLD_OFF_REFERENCE_KPA, or ``ambient_degc``
    (degC) more than HOLD_OFF_REFERENCE_K, from the training ambient of ``comp`` (scalars or
    arrays; None or NaN: not known)."""
    if comp is None:
        return False
    out = np.asarray(False)
    with np.errstate(invalid="ignore"):
        if comp.ref_kpa is not None and ambient_kpa is not None:
            a = np.asarray(ambient_kpa, dtype=float)
            out = out | (np.abs(a - comp.ref_kpa) > HOLD_OFF_REFERENCE_KPA)
        if comp.ref_degc is not None and ambient_degc is not None:
            a = np.asarray(ambient_degc, dtype=float)
            out = out | (np.abs(a - comp.ref_degc) > HOLD_OFF_REFERENCE_K)
    return bool(out) if out.ndim == 0 else out


def out_of_range(us: np.ndarray) -> np.ndarray:
    """Rows of the scaled inputs ``us`` (N, 2; the trained range is 0..1) outside it."""
    with np.errstate(invalid="ignore"):
        return np.asarray(((us < 0.0) | (us > 1.0)).any(axis=1))


def guarded_rows(us: np.ndarray, above: bool, comp, ambient_kpa, ambient_degc) -> np.ndarray:
    """Rows of the scaled inputs ``us`` (N, 2) that start a range hold: above the trained
    range when ``above`` (``ThresholdEnvelope.hold_above_s``), outside it away from the
    training ambient of ``comp`` (:func:`off_reference`; per row or scalars)."""
    out = out_of_range(us) & off_reference(comp, ambient_kpa, ambient_degc)
    if above:
        with np.errstate(invalid="ignore"):
            out = out | (us > 1.0).any(axis=1)
    return np.asarray(out)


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


def refer_outputs(
    comp: AmbientCompensation, y: np.ndarray, ambient_kpa: np.ndarray, ambient_degc: np.ndarray
) -> None:
    """Refer, in place, the manifold pressure (kPa) and temperature (degC) columns 1 and 2 of
    ``y`` (N, 3) by the ambient at each sample (kPa, degC; NaN: not known)."""
    y[:, 1] = comp.map_kpa(y[:, 1], ambient_kpa, ambient_degc)
    if comp.ref_degc is not None:
        y[:, 2] = comp.mat_degc(y[:, 2], ambient_degc)


def ambients(
    arrays, n: int, ambient_kpa: float | None = None, ambient_degc: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The ambient pressure (kPa) and temperature (degC) at each of the ``n`` samples of
    ``arrays``: as :func:`ambient_per_sample` and :func:`ambient_degc_per_sample`."""
    return (
        ambient_per_sample(arrays, n, ambient_kpa),
        ambient_degc_per_sample(arrays, n, ambient_degc),
    )


def plausible(value, bounds: tuple[float, float]) -> bool:
    """Whether one sample's ambient (None, or anything float() takes) is a number within
    ``bounds`` (AMBIENT_KPA_RANGE, AMBIENT_DEGC_RANGE): a decoded 0, a "not available" raw
    value or a wrong scaling is no ambient, and must not refer the measurements."""
    try:
        v = float(value)
    except (TypeError, ValueError):  # None, or not a number at all
        return False
    return bounds[0] <= v <= bounds[1]  # False for NaN


def ambient_per_sample(arrays, n: int, ambient_kpa: float | None = None) -> np.ndarray:
    """The ambient (kPa) at each of the ``n`` samples of ``arrays``: its own ``ambient_kpa``
    field (one per sample, or one for all) where within AMBIENT_KPA_RANGE, else
    ``ambient_kpa``, else NaN."""
    return _per_sample(arrays, n, "ambient_kpa", ambient_kpa, AMBIENT_KPA_RANGE)


def ambient_degc_per_sample(arrays, n: int, ambient_degc: float | None = None) -> np.ndarray:
    """The ambient temperature (degC) at each of the ``n`` samples of ``arrays``: its own
    ``ambient_degc`` field where within AMBIENT_DEGC_RANGE, else ``ambient_degc``, else NaN."""
    return _per_sample(arrays, n, "ambient_degc", ambient_degc, AMBIENT_DEGC_RANGE)


def _per_sample(
    arrays, n: int, name: str, fixed: float | None, bounds: tuple[float, float]
) -> np.ndarray:
    if isinstance(arrays, dict):
        own = arrays.get(name)
    else:
        own = getattr(arrays, name, None)
    amb = np.full(n, np.nan)
    if own is not None:
        try:
            amb[:] = np.broadcast_to(np.asarray(own, dtype=float), amb.shape)
        except ValueError:
            raise ValueError(f"{name}: {np.size(own)} values for {n} samples") from None
    with np.errstate(invalid="ignore"):
        amb[~((amb >= bounds[0]) & (amb <= bounds[1]))] = np.nan if fixed is None else fixed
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
    t = np.asarray(mat_degc, dtype=float) + KELVIN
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
