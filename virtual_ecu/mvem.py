"""Hendricks mean value engine model (MVEM) of an SI engine: equations and parameter Set A.

Pure numerics, no I/O. Python-control style: ``derivatives(t, x, u, params)`` is a pure function,
the caller keeps the state (and the delay history). Equations and numbers follow
``docs/engine-model.md`` (cited below as "ref."), parameter Set A from its source S1

Units are Hendricks' (ref. section 1, suggested choice 8), used internally throughout:
pressure in bar, crank speed n in krpm, power in kW, mass flows in kg/s, temperatures in K,
H_u in kJ/kg, throttle angle in degrees. Conversions to kPa/rpm/degC/g/s happen at the edges
(``virtual_ecu.simulate``).

State ``x`` (a :class:`State`, any 5-sequence works):

==========  =====================================================  ======
index       quantity                                               unit
==========  =====================================================  ======
0  p_i      absolute manifold pressure                             bar
1  T_i      manifold air temperature (adiabatic manifold)          K
2  n        crankshaft speed                                       krpm
3  m_ff     fuel flow evaporating from the port-wall film           kg/s
4  lambda   in-cylinder air/fuel equivalence ratio, after its lag  -
==========  =====================================================  ======

Input ``u`` (an :class:`Inputs`, any 5-sequence works):

==========  ==========================================================  =====
0           throttle plate angle alpha                                  deg
1           injected fuel mass flow reaching the port, m_fi             kg/s
2           cylinder fuel flow one delay ago, m_f(t - dtau_d)           kg/s
3           port air flow one delay ago, m_ap(t - dtau_d)               kg/s
4           air leak as a fraction of the throttle air flow (eq. 7)     -
==========  ==========================================================  =====

The delayed inputs 2 and 3 come from the caller's history buffer (see :class:`DelayLine`):
the injection-to-torque delay is one crank revolution, ``dtau_d = 60/N`` s (ref. choice 4),
and lambda sees the same transport delay plus its first-order lag (ref. section 2.4).

Choices where the reference leaves one open (ref. section 5), each the suggested one:

* Set A throttle (S1), ``m_at = 7.32 p_a/sqrt(T_a) (1 - cos(alpha0 + 0.4087 alpha)) beta2``.
* Adiabatic manifold with T_i as a real state (SAE 960037 form), V_i = 0.83 L, which reproduces
  S1's lumped K_p = 1438 bar/kg with kappa R T_a / V_i. No EGR.
* Speed-density port flow with the *state* T_i (S1 hard-codes 308 K): at steady state the
  adiabatic manifold settles at T_i = T_a = 297 K, so the port flow is about 3.7 % higher than
  S1's at equal pressure; the steady states still match the reference table within 5 %.
* eta_itheta = 1 (spark at MBT, choice 6); L_th = 14.67 (the value the reference table uses).
* Fuel film regressions of S2, clipped as S2 does (X_f to [0, 0.9], tau_f to [0.05, 1.5] s).
  The film state is Hendricks' (paper eq. 4): the *flow* m_ff evaporating from the film,
  d(m_ff)/dt = (X_f m_fi - m_ff)/tau_f. The film-mass form (dM/dt = X_f m_fi - M/tau_f,
  evaporation M/tau_f; S2) is equal at constant tau_f, but with S2's tau_f(p_i, n) regression a
  tip-out halves tau_f within 50 ms and so doubles the evaporation at once: we measured lambda
  spikes to 0.36 with it, against about 0.8 with the flow form. (The film mass is m_ff * tau_f.)
* eta_ilambda is evaluated with lambda clipped to [0.6, 1.6]: outside that its quadratic fits turn
  negative or absurd, which the paper's independent fuel RAS can reach (0.5 g/s at full air).
* Numerical guards, not physics: the simulator keeps n in [n_min_krpm, n_max_krpm] (the model has
  no stall or cranking phase; a dead injector would otherwise drive n through zero), and the
  delayed air/fuel ratio fed to the lambda lag is clipped to [lam_raw_min, lam_raw_max].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np


class State(NamedTuple):
    """Engine state in Hendricks units (see module docstring)."""

    p_i_bar: float
    t_i_k: float
    n_krpm: float
    m_ff_kgps: float
    lam: float


class Inputs(NamedTuple):
    """Engine inputs, including the delayed flows the caller's history buffer supplies."""

    throttle_deg: float
    fuel_kgps: float
    fuel_cyl_delayed_kgps: float
    air_port_delayed_kgps: float
    leak_fraction: float = 0.0


@dataclass(frozen=True)
class Params:
    """Parameter Set A (ref. section 4), Hendricks units; every field name carries its unit.

    Sources: S1 (MATLAB dydt.m) for throttle, port flow, powers, inertia and lambda lag; S2 for
    the fuel film regressions and the eta_i fits (identical in S1); [D] = derived from S1.
    """

    # ambient and gas
    p_a_bar: float = 1.013  # ambient pressure [S1]
    t_a_k: float = 297.0  # ambient temperature [S1]
    r_j_per_kg_k: float = 287.0  # gas constant of air
    kappa: float = 1.4  # ratio of specific heats
    # geometry
    v_i_m3: float = 0.83e-3  # manifold + port volume, adiabatic choice (ref. choice 3) [D]
    v_d_m3: float = 1.275e-3  # displacement [D: reproduces S1's 0.012019775 at 308 K]
    # throttle, Set A [S1]
    m_at1_kg_sqrtk_per_s_bar: float = 7.32
    alpha0_deg: float = 5.4  # closed-throttle angle
    alpha_gain: float = 0.4087  # multiplies alpha inside the cosine (S1's form)
    # throttle law: "cosine" = 1 - cos(alpha0 + gain alpha) (S1, Set A); "power" =
    # ((alpha0 + gain alpha) / 90 deg) ** throttle_exponent, clipped to 0..1 (another plate/bore)
    throttle_law: str = "cosine"
    throttle_exponent: float = 1.0
    # pressure-ratio function beta2 [S1, S2]
    beta_p1: float = 0.4404
    beta_p2: float = 2.3143
    beta_pn: float = 0.7404
    beta_pc: float = 0.4125
    # speed-density port flow: e_v * p_i = s_i * p_i - y_i [S1]
    s_i: float = 0.952
    y_i_bar: float = 0.0793
    # friction power P_f = n (a0 + a1 n + a2 n^2) kW [S1]
    fric_a0_kw_per_krpm: float = 1.673
    fric_a1_kw_per_krpm2: float = 0.272
    fric_a2_kw_per_krpm3: float = 0.0135
    # pumping power P_p = n p_i (b0 + b1 n) kW [S1]
    pump_b0_kw_per_krpm_bar: float = -0.969
    pump_b1_kw_per_krpm2_bar: float = 0.206
    # load power P_b = k_b n^3 kW [S1]
    load_kb_kw_per_krpm3: float = 0.22
    # inertia of engine and load [D: I' = I (pi/30)^2 1000 = 5.26379]
    inertia_kg_m2: float = 0.48
    # fuel
    h_u_kj_per_kg: float = 43000.0  # lower heating value [S1, S2]
    l_th: float = 14.67  # stoichiometric air/fuel ratio (ref. table's value)
    tau_lambda_s: float = 0.01  # lambda first-order lag [S1]
    # fuel film clips [S2]
    x_f_min: float = 0.0
    x_f_max: float = 0.9
    tau_f_min_s: float = 0.05
    tau_f_max_s: float = 1.5
    # numerical guards (documented choices, not physics)
    lam_eta_min: float = 0.6
    lam_eta_max: float = 1.6
    n_min_krpm: float = 0.3  # floor of the speed state: the model has no stall or cranking
    n_max_krpm: float = 12.0  # ceiling of the speed state (the DBC ends at 10000 rpm)
    lam_raw_min: float = 0.2  # lambda input to its lag clipped here: no fuel means lambda = inf
    lam_raw_max: float = 5.0

    @property
    def inertia_scaled(self) -> float:
        """I' = I (pi/30)^2 1000, so that kW / (I' n[krpm]) is krpm/s (5.26379 for Set A)."""
        return self.inertia_kg_m2 * (math.pi / 30.0) ** 2 * 1000.0

    @property
    def k_p_bar_per_kg(self) -> float:
        """kappa R T_a / V_i in bar/kg: the adiabatic manifold's gain at ambient temperature."""
        return self.kappa * self.r_j_per_kg_k * self.t_a_k / self.v_i_m3 * 1e-5


SET_A = Params()


def delay_s(n_krpm: float) -> float:
    """Injection-to-torque delay: one crank revolution, 60/N s (ref. choice 4), in s."""
    return 0.06 / max(n_krpm, 0.3)


THROTTLE_LAWS = ("cosine", "power")


def throttle_opening(throttle_deg, params: Params = SET_A):
    """The throttle law's dimensionless opening (0..1) at the angle(s) ``throttle_deg`` (deg);
    numpy arrays welcome."""
    a_deg = params.alpha0_deg + params.alpha_gain * np.asarray(throttle_deg, dtype=float)
    if params.throttle_law == "power":
        return np.clip(a_deg / 90.0, 0.0, 1.0) ** params.throttle_exponent
    return 1.0 - np.cos(np.radians(a_deg))


def throttle_area_factor(throttle_deg: float, params: Params = SET_A) -> float:
    """Throttle flow at choked flow, m_at / beta2, in kg/s (depends on the angle only)."""
    if params.throttle_law == "cosine":  # scalar fast path (steady states call it often)
        opening = 1.0 - math.cos(math.radians(params.alpha0_deg + params.alpha_gain * throttle_deg))
    else:
        opening = float(throttle_opening(throttle_deg, params))
    return params.m_at1_kg_sqrtk_per_s_bar * params.p_a_bar / math.sqrt(params.t_a_k) * opening


def beta2(p_ratio: float, params: Params = SET_A) -> float:
    """Pressure-ratio function of the throttle (S1's branches): 1 below p_c, 0 at p_r >= 1."""
    if p_ratio < params.beta_pc:
        return 1.0
    if p_ratio >= 1.0:
        return 0.0
    d = p_ratio**params.beta_p1 - p_ratio**params.beta_p2
    return math.sqrt(d) / params.beta_pn if d > 0.0 else 0.0


def throttle_air_flow(throttle_deg: float, p_i_bar: float, params: Params = SET_A) -> float:
    """Air mass flow past the throttle plate m_at, kg/s."""
    return throttle_area_factor(throttle_deg, params) * beta2(p_i_bar / params.p_a_bar, params)


def port_air_flow(p_i_bar: float, t_i_k: float, n_krpm: float, params: Params = SET_A) -> float:
    """Speed-density air flow into the cylinders m_ap, kg/s (never negative)."""
    c = params.v_d_m3 * 1e8 / (120.0 * params.r_j_per_kg_k)
    return max(c * (params.s_i * p_i_bar - params.y_i_bar) * n_krpm / t_i_k, 0.0)


@lru_cache(maxsize=32)
def make_rhs(params: Params) -> Callable[..., tuple[float, ...]]:
    """The right-hand side as a fast closure over the constants of ``params``.

    ``rhs(p, T, n, M, lam, thr, m_fi, mf_del, map_del, leak)`` with ``thr`` =
    :func:`throttle_area_factor` returns ``(dp, dT, dn, dM, dlam, m_ap, m_f)``: the five
    derivatives plus the current port air flow and cylinder fuel flow (for the delay history).
    This is the single implementation of the equations; :func:`derivatives` and the simulator's
    hot loop both call it (scalar ``math``: far faster than numpy on 5-vectors).
    """
    p_a = params.p_a_bar
    t_a = params.t_a_k
    kappa = params.kappa
    k_dp = kappa * params.r_j_per_kg_k / params.v_i_m3 * 1e-5  # bar/(kg K)
    k_dt = params.r_j_per_kg_k / (params.v_i_m3 * 1e5)  # times T_i/p_i[bar]: 1/kg
    kappa_ta = kappa * t_a
    km1 = kappa - 1.0
    c_ap = params.v_d_m3 * 1e8 / (120.0 * params.r_j_per_kg_k)
    s_i, y_i = params.s_i, params.y_i_bar
    p1, p2, pn, pc = params.beta_p1, params.beta_p2, params.beta_pn, params.beta_pc
    inv_pn = 1.0 / pn
    a0, a1, a2 = (
        params.fric_a0_kw_per_krpm,
        params.fric_a1_kw_per_krpm2,
        params.fric_a2_kw_per_krpm3,
    )
    b0, b1 = params.pump_b0_kw_per_krpm_bar, params.pump_b1_kw_per_krpm2_bar
    kb = params.load_kb_kw_per_krpm3
    inv_ip = 1.0 / params.inertia_scaled
    h_u = params.h_u_kj_per_kg
    inv_lth = 1.0 / params.l_th
    inv_tau_lam = 1.0 / params.tau_lambda_s
    xf_lo, xf_hi = params.x_f_min, params.x_f_max
    tf_lo, tf_hi = params.tau_f_min_s, params.tau_f_max_s
    lam_lo, lam_hi = params.lam_eta_min, params.lam_eta_max
    n_min = params.n_min_krpm
    inv_pa = 1.0 / p_a
    lam_raw_min, lam_raw_max = params.lam_raw_min, params.lam_raw_max
    lam_raw_inv_max = 1.0 / lam_raw_max

    def rhs(p, T, n, M, lam, thr, m_fi, mf_del, map_del, leak):
        # throttle: beta2 of the pressure ratio
        pr = p * inv_pa
        if pr < pc:
            m_at = thr
        elif pr >= 1.0:
            m_at = 0.0
        else:
            d = pr**p1 - pr**p2
            m_at = thr * math.sqrt(d) * inv_pn if d > 0.0 else 0.0
        m_ap = c_ap * (s_i * p - y_i) * n / T
        if m_ap < 0.0:
            m_ap = 0.0
        m_out = m_ap + leak * m_at  # eq. 7: the leak leaves at manifold temperature
        dp = k_dp * (m_at * t_a - m_out * T)
        dT = k_dt * T / p * (m_at * (kappa_ta - T) - m_out * km1 * T)
        # fuel film (S2 regressions, clipped)
        x_f = -0.277 * p - 0.055 * n + 0.68
        if x_f < xf_lo:
            x_f = xf_lo
        elif x_f > xf_hi:
            x_f = xf_hi
        pd = p - 0.825
        tau_f = 1.35 * (-0.672 * n + 1.68) * pd * pd + (-0.06 * n + 0.15) + 0.56
        if tau_f < tf_lo:
            tau_f = tf_lo
        elif tau_f > tf_hi:
            tau_f = tf_hi
        dM = (x_f * m_fi - M) / tau_f  # M is the film's evaporation flow (Hendricks' state)
        m_f = (1.0 - x_f) * m_fi + M
        # lambda: delayed air over delayed fuel, first-order lag
        # (clipped: without fuel lambda is infinite; a wide-band sensor saturates too)
        lam_raw = (
            map_del * inv_lth / mf_del
            if mf_del > map_del * inv_lth * lam_raw_inv_max
            else lam_raw_max
        )
        if lam_raw < lam_raw_min:
            lam_raw = lam_raw_min
        dlam = (lam_raw - lam) * inv_tau_lam
        # indicated efficiency eta_in * eta_ip * eta_ilambda (eta_itheta = 1)
        ne = n if n > n_min else n_min
        eta_n = 0.558 * (1.0 - 0.392 * ne**-0.36)
        eta_p = 0.9301 + 0.2154 * p - 0.1657 * p * p
        lc = lam if lam > lam_lo else lam_lo
        if lc > lam_hi:
            lc = lam_hi
        if lc <= 1.0:
            eta_l = -1.299 + 3.599 * lc - 1.332 * lc * lc
        else:
            eta_l = -0.0205 + 1.741 * lc - 0.745 * lc * lc
        p_ind = h_u * eta_n * eta_p * eta_l * mf_del
        p_loss = n * (a0 + a1 * n + a2 * n * n) + n * p * (b0 + b1 * n) + kb * n * n * n
        dn = (p_ind - p_loss) * inv_ip / ne
        return dp, dT, dn, dM, dlam, m_ap, m_f

    return rhs


def derivatives(t: float, x: Sequence[float], u: Sequence[float], params: Params = SET_A) -> State:
    """dx/dt of the MVEM (pure; ``t`` unused, the model is time-invariant).

    ``x`` is a :class:`State` (bar, K, krpm, kg, -), ``u`` an :class:`Inputs` (deg, kg/s, kg/s,
    kg/s, -). Returns the derivatives in bar/s, K/s, krpm/s, kg/s and 1/s.
    """
    rhs = make_rhs(params)
    thr = throttle_area_factor(u[0], params)
    leak = u[4] if len(u) > 4 else 0.0
    r = rhs(x[0], x[1], x[2], x[3], x[4], thr, u[1], u[2], u[3], leak)
    return State(*r[:5])


def rk4_step(
    f: Callable[[float, Sequence[float], Sequence[float], Params], Sequence[float]],
    t: float,
    x: Sequence[float],
    u: Sequence[float],
    h: float,
    params: Params = SET_A,
) -> tuple[float, ...]:
    """One classical Runge-Kutta step of size ``h`` s with ``u`` held over the step."""
    k1 = f(t, x, u, params)
    x2 = [xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=True)]
    k2 = f(t + 0.5 * h, x2, u, params)
    x3 = [xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=True)]
    k3 = f(t + 0.5 * h, x3, u, params)
    x4 = [xi + h * ki for xi, ki in zip(x, k3, strict=True)]
    k4 = f(t + h, x4, u, params)
    return tuple(
        xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    )


class DelayLine:
    """History of one scalar on a uniform grid of step ``h`` s, read back with linear interpolation.

    The caller pushes one value per integration step (the value at the step's start) and asks for
    the value ``delay`` seconds before the *next* push; delays shorter than one step are read as
    one step (the newest value), longer than the buffer as the oldest one.
    """

    __slots__ = ("_buf", "_size", "_i", "_h")

    def __init__(self, h: float, max_delay_s: float, initial: float) -> None:
        self._size = int(math.ceil(max_delay_s / h)) + 3
        self._buf = [initial] * self._size
        self._i = 0  # index of the next write
        self._h = h

    def push(self, value: float) -> None:
        self._buf[self._i] = value
        self._i = (self._i + 1) % self._size

    def read(self, delay: float) -> float:
        """Value ``delay`` s before the time of the next push (i.e. the current step's start)."""
        s = delay / self._h
        if s < 1.0:
            s = 1.0
        elif s > self._size - 2:
            s = self._size - 2.0
        k = int(s)
        frac = s - k
        newer = self._buf[(self._i - k) % self._size]
        older = self._buf[(self._i - k - 1) % self._size]
        return newer + frac * (older - newer)


def _bracket_root(g: Callable[[float], float], lo: float, hi: float, tol: float = 1e-12) -> float:
    """Root of ``g`` in [lo, hi] (sign change required) by the Illinois regula falsi.

    Pure Python: importing scipy.optimize would cost the command line ~0.4 s for two roots.
    """
    g_lo, g_hi = g(lo), g(hi)
    if g_lo == 0.0:
        return lo
    if g_hi == 0.0:
        return hi
    if (g_lo > 0) == (g_hi > 0):
        raise ValueError(f"no sign change in [{lo}, {hi}]")
    side = 0
    for _ in range(200):
        x = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        gx = g(x)
        if gx == 0.0 or hi - lo < tol:
            return x
        if (gx > 0) == (g_hi > 0):
            hi, g_hi = x, gx
            if side == -1:
                g_lo *= 0.5
            side = -1
        else:
            lo, g_lo = x, gx
            if side == 1:
                g_hi *= 0.5
            side = 1
        if abs(hi - lo) < tol * max(1.0, abs(x)):
            return x
    return x


def _steady_pressure(thr: float, t_i: float, n: float, params: Params) -> float:
    """Manifold pressure (bar) where throttle and port flows balance at speed ``n``."""
    lo = params.y_i_bar / params.s_i + 1e-9

    def g(p: float) -> float:
        return thr * beta2(p / params.p_a_bar, params) - port_air_flow(p, t_i, n, params)

    return _bracket_root(g, lo, params.p_a_bar)


def steady_state(
    throttle_deg: float, params: Params = SET_A, fuel_gps: float | None = None
) -> State:
    """Equilibrium of the engine at a fixed throttle angle (deg), no faults.

    Fuel is stoichiometric (lambda = 1, the reference table's condition) unless ``fuel_gps`` (g/s,
    the paper's independent fuel) is given. The adiabatic manifold settles at T_i = T_a. Solved by
    nested bracketing (pressure balance inside, power balance outside), so it cannot wander off.
    """
    rhs = make_rhs(params)
    thr = throttle_area_factor(throttle_deg, params)
    t_i = params.t_a_k

    def balance(n: float) -> tuple[float, State]:
        p = _steady_pressure(thr, t_i, n, params)
        m_ap = port_air_flow(p, t_i, n, params)
        m_f = m_ap / params.l_th if fuel_gps is None else fuel_gps * 1e-3
        if fuel_gps is None:
            lam = 1.0  # exactly: eta_ilambda jumps at 1 (0.968 rich fit, 0.9755 lean fit)
        else:
            lam = m_ap / (params.l_th * m_f) if m_f > 0 else params.lam_eta_max
        x_f, tau_f = film_parameters(p, n, params)
        x = State(p, t_i, n, x_f * m_f, lam)
        dn = rhs(p, t_i, n, x.m_ff_kgps, lam, thr, m_f, m_f, m_ap, 0.0)[2]
        return dn, x

    n = _bracket_root(lambda n: balance(n)[0], 0.5, 12.0)
    return State(*(float(v) for v in balance(float(n))[1]))  # plain floats: numpy scalars are slow


def film_parameters(p_i_bar: float, n_krpm: float, params: Params = SET_A) -> tuple[float, float]:
    """Fuel film fraction X_f (-) and evaporation time constant tau_f (s), clipped as S2."""
    x_f = min(max(-0.277 * p_i_bar - 0.055 * n_krpm + 0.68, params.x_f_min), params.x_f_max)
    tau_f = (
        1.35 * (-0.672 * n_krpm + 1.68) * (p_i_bar - 0.825) ** 2 + (-0.06 * n_krpm + 0.15) + 0.56
    )
    return x_f, min(max(tau_f, params.tau_f_min_s), params.tau_f_max_s)


def indicated_efficiency(
    p_i_bar: float, n_krpm: float, lam: float, params: Params = SET_A
) -> float:
    """eta_i = eta_in(n) eta_ip(p_i) eta_ilambda(lambda) with eta_itheta = 1 (-)."""
    n = max(n_krpm, params.n_min_krpm)
    lc = min(max(lam, params.lam_eta_min), params.lam_eta_max)
    eta_l = (
        -1.299 + 3.599 * lc - 1.332 * lc * lc
        if lc <= 1.0
        else -0.0205 + 1.741 * lc - 0.745 * lc * lc
    )
    return (
        0.558 * (1.0 - 0.392 * n**-0.36) * (0.9301 + 0.2154 * p_i_bar - 0.1657 * p_i_bar**2) * eta_l
    )
