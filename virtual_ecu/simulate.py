"""Run a scenario through the engine model: excitation, faults, sensors; the samples the ECU sends.

Sample k is taken at ``t_k = k * sample_time``. Its measured channels are the sensors' readings of
the state at ``t_k``; its throttle angle and fuel command are what the ECU applies over
``[t_k, t_k+1)`` (the feed-forward fuel is computed at ``t_k`` from the *true* engine state, so a
sensor fault leaves the true engine alone). A run starts at the steady state of its first
throttle value with the first sample's fuel.

Integration: classical RK4 with ``substeps`` equal steps per sample (default: steps of at most
5 ms, i.e. 4 per 20 ms sample, against pressure time constants of 11 to 20 ms from the port flow alone, about
5 ms with the throttle's slope at 60 deg). A sample whose estimated fastest manifold pole p makes
``h * |p|`` exceed ``STEP_POLE_LIMIT`` (2.0; RK4 is stable to 2.79) is split into up to 16x finer
steps: near wide-open throttle the throttle flow's slope in p_i grows without bound as p_i nears
ambient. The paper's 20..60 deg never needs it. The delayed cylinder fuel and port air flows are
read at each step's midpoint from a history on the base grid, by linear interpolation. The MAT
sensor lag is integrated on the same steps (exact exponential for the step's mean temperature).

Guards (the model has no stall, cranking or throttle backflow): n is kept in
[n_min_krpm, n_max_krpm] and p_i at or below ambient.

Sensors: speed (rpm), MAP (kPa absolute) and MAT (kelvin, after the sensor lag) are multiplied by
(1 + m) during their sensor fault and by (1 + sd * N(0, 1)) noise (seeded). Throttle angle and
fuel command are the ECU's own commands and carry no noise.

Random streams: one ``numpy.random.SeedSequence(seed)`` spawns independent streams for throttle,
fuel and noise, so changing the noise level does not change the excitation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from diagd.schema import NO_FAULT
from virtual_ecu.mvem import SET_A, Params, delay_s, make_rhs, steady_state, throttle_opening
from virtual_ecu.scenario import Scenario

KELVIN = 273.15
BASE_STEP_S = 0.005  # default RK4 step: 4 per 20 ms sample
STEP_POLE_LIMIT = 2.0  # refine a sample's steps while h * |fastest pole| exceeds this (RK4: 2.79)
MAX_REFINE = 16  # at most 16x the base steps (64 per 20 ms sample by default)
_DBETA_CAP = 50.0  # |d beta2/d p_r| used for the estimate at and above ambient pressure


@dataclass(frozen=True)
class SimResult:
    """One simulated run; every array has ``scenario.samples`` entries.

    Broadcast channels (exactly what goes on the bus, before DBC quantisation):
    ``time_s`` (s since start), ``map_kpa``, ``mat_degc``, ``speed_rpm``, ``throttle_deg``,
    ``fuel_gps`` (the commanded fuel). Ground truth: ``fault`` (kind or "none"), ``magnitude``.
    True engine (noise- and fault-free sensors): ``true_map_kpa``, ``true_mat_degc`` (manifold air,
    no sensor lag), ``true_speed_rpm``, ``true_lambda``, ``true_fuel_gps`` (what the injectors
    deliver), ``true_air_throttle_gps``, ``true_air_port_gps``. ``refined_samples`` counts samples
    that needed finer integration steps.
    """

    scenario: Scenario
    time_s: np.ndarray
    map_kpa: np.ndarray
    mat_degc: np.ndarray
    speed_rpm: np.ndarray
    throttle_deg: np.ndarray
    fuel_gps: np.ndarray
    fault: np.ndarray
    magnitude: np.ndarray
    true_map_kpa: np.ndarray
    true_mat_degc: np.ndarray
    true_speed_rpm: np.ndarray
    true_lambda: np.ndarray
    true_fuel_gps: np.ndarray
    true_air_throttle_gps: np.ndarray
    true_air_port_gps: np.ndarray
    refined_samples: int = 0  # samples integrated with finer steps (stiff, near wide-open throttle)
    ambient_kpa: np.ndarray | None = None  # ambient pressure per sample, kPa
    ambient_degc: np.ndarray | None = None  # ambient temperature per sample, degC

    def __len__(self) -> int:
        return len(self.time_s)


def ras(
    rng: np.random.Generator, samples: int, lo: float, hi: float, hold_samples: tuple[int, int]
):
    """Random amplitude signal: uniform levels in [lo, hi] held for uniform random sample counts."""
    h_lo, h_hi = hold_samples
    n_seg = samples // h_lo + 1
    holds = rng.integers(h_lo, h_hi + 1, size=n_seg)
    levels = rng.uniform(lo, hi, size=n_seg)
    return np.repeat(levels, holds)[:samples]


def _hold_samples(sc: Scenario) -> tuple[int, int]:
    lo = max(1, round(sc.hold_s[0] / sc.sample_time))
    hi = max(lo, round(sc.hold_s[1] / sc.sample_time))
    return lo, hi


def fault_arrays(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample fault kind (str, "none" when healthy) and magnitude (0 when healthy)."""
    kind = np.full(sc.samples, NO_FAULT, dtype="<U12")
    mag = np.zeros(sc.samples)
    for f in sc.faults:
        kind[f.start : f.stop] = f.kind
        mag[f.start : f.stop] = f.magnitude
    return kind, mag


@dataclass(frozen=True)
class Sensors:
    """The ECU's sensors beyond the scenario's: time constants (s; 0 = none) of the MAP and
    speed sensors, quantisation steps (0 = none) in the broadcast units, and, when given,
    values that replace the scenario's MAT lag and relative noise."""

    map_lag_s: float = 0.0
    speed_lag_s: float = 0.0
    mat_lag_s: float | None = None  # None: the scenario's [sensor] mat_lag_s
    noise_rel_sd: float | None = None  # None: the scenario's [noise] sensor_rel_sd
    map_quant_kpa: float = 0.0
    mat_quant_k: float = 0.0
    speed_quant_rpm: float = 0.0


NO_EXTRA_SENSORS = Sensors()


def _lag(x: np.ndarray, tau_s: float, ts: float) -> np.ndarray:
    """First-order sensor lag sampled every ``ts`` (exact for a signal held over a sample)."""
    if tau_s <= 0.0:
        return x
    a = 1.0 - math.exp(-ts / tau_s)
    y = np.empty_like(x)
    acc = float(x[0])
    for k, v in enumerate(x.tolist()):
        acc += a * (v - acc)
        y[k] = acc
    return y


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return x if step <= 0.0 else np.round(x / step) * step


def simulate(
    scenario: Scenario,
    params: Params = SET_A,
    substeps: int | None = None,
    throttle_deg: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
    sensors: Sensors = NO_EXTRA_SENSORS,
) -> SimResult:
    """Simulate ``scenario``: returns the broadcast samples, the ground truth and the true engine.

    ``progress`` (optional) is called with the sample index every 4096 samples (long runs).

    ``throttle_deg`` (deg, one value per sample) replaces the throttle RAS, e.g. for step tests
    or constant-throttle runs; everything else (fuel, noise, faults) still follows the scenario.
    ``substeps`` RK4 steps per sample; by default as many as make steps of at most
    ``BASE_STEP_S`` (5 ms: 4 per 20 ms sample), which keeps the broadcast channels within 0.1 %
    of a 40-substep reference (tests/virtual_ecu/test_mvem.py). Fewer are faster but not accurate.
    """
    sc = scenario
    n_samp = sc.samples
    ts = sc.sample_time
    if substeps is None:
        substeps = max(1, math.ceil(ts / BASE_STEP_S - 1e-9))
    if not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    s_thr, s_fuel, s_noise = np.random.SeedSequence(sc.seed).spawn(3)
    holds = _hold_samples(sc)
    throttle = ras(np.random.default_rng(s_thr), n_samp, *sc.throttle_deg, holds)
    if throttle_deg is not None:
        given = np.asarray(throttle_deg, dtype=float)
        if given.shape != (n_samp,) or not np.all(np.isfinite(given)):
            raise ValueError(
                f"throttle_deg must be {n_samp} finite values, got shape {given.shape}"
            )
        if given.min() < 0.0 or given.max() > 90.0:
            raise ValueError("throttle_deg must lie in 0..90 deg")
        throttle = given
    rng_fuel = np.random.default_rng(s_fuel)
    if sc.fuel == "ras":
        fuel_ras_kgps = ras(rng_fuel, n_samp, *sc.fuel_gps, holds) * 1e-3
        trim = np.zeros(n_samp)
    else:
        fuel_ras_kgps = None
        trim = ras(rng_fuel, n_samp, -sc.fuel_trim, sc.fuel_trim, holds)
    kind, mag = fault_arrays(sc)
    speed_gain = np.where(kind == "speed_sensor", 1.0 + mag, 1.0)
    map_gain = np.where(kind == "map_sensor", 1.0 + mag, 1.0)
    mat_gain = np.where(kind == "mat_sensor", 1.0 + mag, 1.0)
    leak = np.where(kind == "air_leak", mag, 0.0)
    inj_gain = np.where(kind == "injector", 1.0 - mag, 1.0)

    # ambient per sample: the scenario's ramp, else the engine's constant
    pa_bar = np.full(n_samp, params.p_a_bar)
    ta_k = np.full(n_samp, params.t_a_k)
    if sc.ambient_kpa is not None:
        pa_bar = np.linspace(*sc.ambient_kpa, n_samp) / 100.0
    if sc.ambient_degc is not None:
        ta_k = np.linspace(*sc.ambient_degc, n_samp) + KELVIN
    ramp = sc.ambient_kpa is not None or sc.ambient_degc is not None
    params = dataclasses.replace(params, p_a_bar=float(pa_bar[0]), t_a_k=float(ta_k[0]))
    # throttle flow at choked flow per sample (the angle is held over a sample)
    thr_factor = (params.m_at1_kg_sqrtk_per_s_bar * pa_bar / np.sqrt(ta_k)) * throttle_opening(
        throttle, params
    )

    first_fuel_gps = None if fuel_ras_kgps is None else float(fuel_ras_kgps[0]) * 1e3
    try:
        x0 = steady_state(float(throttle[0]), params, fuel_gps=first_fuel_gps)
    except ValueError:
        # this much fuel cannot hold any speed at this throttle (e.g. 0.01 g/s at 90 deg): start
        # at the stoichiometric equilibrium instead and let the engine go where the fuel takes it
        x0 = steady_state(float(throttle[0]), params)
    if fuel_ras_kgps is None and trim[0] != 0.0:
        # start at the equilibrium of the first sample's trimmed fuel, so a run opens quietly
        m_ap0 = _port(x0, params)
        try:
            x0 = steady_state(
                float(throttle[0]), params, fuel_gps=m_ap0 / params.l_th * (1 + trim[0]) * 1e3
            )
        except ValueError:
            pass  # keep the stoichiometric start

    out = _integrate(
        x0,
        params,
        substeps,
        ts,
        sc.mat_lag_s if sensors.mat_lag_s is None else sensors.mat_lag_s,
        thr_factor.tolist(),
        None if fuel_ras_kgps is None else fuel_ras_kgps.tolist(),
        trim.tolist(),
        inj_gain.tolist(),
        leak.tolist(),
        progress,
        list(zip(pa_bar.tolist(), ta_k.tolist(), strict=True)) if ramp else None,
    )
    *arrays, refined = out
    p_bar, t_k, n_krpm, lam, t_sens, fuel_cmd, fuel_eng, m_at, m_ap = (
        np.asarray(v) for v in arrays
    )

    sd = sc.sensor_rel_sd if sensors.noise_rel_sd is None else sensors.noise_rel_sd
    z = np.random.default_rng(s_noise).standard_normal((3, n_samp)) * sd
    speed_true = _lag(n_krpm * 1000.0, sensors.speed_lag_s, ts)
    map_true = _lag(p_bar * 100.0, sensors.map_lag_s, ts)
    speed_rpm = _quantise(speed_true * speed_gain * (1.0 + z[0]), sensors.speed_quant_rpm)
    map_kpa = _quantise(map_true * map_gain * (1.0 + z[1]), sensors.map_quant_kpa)
    mat_degc = _quantise(t_sens * mat_gain * (1.0 + z[2]), sensors.mat_quant_k) - KELVIN
    return SimResult(
        scenario=sc,
        time_s=np.arange(n_samp) * ts,
        map_kpa=map_kpa,
        mat_degc=mat_degc,
        speed_rpm=speed_rpm,
        throttle_deg=throttle,
        fuel_gps=fuel_cmd * 1e3,
        fault=kind,
        magnitude=mag,
        true_map_kpa=p_bar * 100.0,
        true_mat_degc=t_k - KELVIN,
        true_speed_rpm=n_krpm * 1000.0,
        true_lambda=lam,
        true_fuel_gps=fuel_eng * 1e3,
        true_air_throttle_gps=m_at * 1e3,
        true_air_port_gps=m_ap * 1e3,
        refined_samples=refined,
        ambient_kpa=pa_bar * 100.0,
        ambient_degc=ta_k - KELVIN,
    )


def _port(x, params: Params) -> float:
    c = params.v_d_m3 * 1e8 / (120.0 * params.r_j_per_kg_k)
    return max(c * (params.s_i * x[0] - params.y_i_bar) * x[2] / x[1], 0.0)


def _integrate(
    x0, params, substeps, ts, mat_lag_s, thr_l, fuel_l, trim_l, inj_l, leak_l, progress=None,
    ambient_l=None,
):  # fmt: skip
    """The hot loop: scalar math only, everything local. Returns per-sample lists.

    Each sample takes ``substeps`` RK4 steps, or ``substeps * r`` when an estimate of the fastest
    manifold pole says the step would be too long for RK4 (h * |pole| <= STEP_POLE_LIMIT): this
    happens only near wide-open throttle, where the throttle flow's slope in p_i grows without
    bound as p_i nears ambient. The delay history stays on the base grid (``ts / substeps``).
    """
    rhs = make_rhs(params)
    h0 = ts / substeps
    a_sens0 = 1.0 - math.exp(-h0 / mat_lag_s) if mat_lag_s > 0 else 1.0
    # sensor input over a step: the mean of its end points, or the end point without a lag
    b_sens = 0.5 if mat_lag_s > 0 else 1.0
    inv_lth = 1.0 / params.l_th
    c_ap = params.v_d_m3 * 1e8 / (120.0 * params.r_j_per_kg_k)
    s_i, y_i = params.s_i, params.y_i_bar
    pc, p1, p2, inv_pn, inv_pa = (
        params.beta_pc,
        params.beta_p1,
        params.beta_p2,
        1.0 / params.beta_pn,
        1.0 / params.p_a_bar,
    )
    n_min = params.n_min_krpm
    n_max = params.n_max_krpm
    t_a = params.t_a_k
    p_a = params.p_a_bar
    kappa = params.kappa
    k_dp = kappa * params.r_j_per_kg_k / params.v_i_m3 * 1e-5
    k_dt = params.r_j_per_kg_k / (params.v_i_m3 * 1e5)
    limit = STEP_POLE_LIMIT

    p, T, n, M, lam = (float(v) for v in x0)  # numpy scalars would make the loop 2x slower
    t_s = T
    m_ap0 = _port(x0, params)
    mf0 = m_ap0 * inv_lth if fuel_l is None else fuel_l[0]
    if fuel_l is None:
        mf0 *= 1.0 + trim_l[0]
    # delay histories on the base grid, as ring buffers (sized for the slowest allowed speed)
    size = int(math.ceil(delay_s(n_min) / h0)) + 3
    hist_f = [mf0] * size
    hist_a = [m_ap0] * size
    w = 0  # next write index

    N = len(thr_l)
    o_p = [0.0] * N
    o_t = [0.0] * N
    o_n = [0.0] * N
    o_l = [0.0] * N
    o_s = [0.0] * N
    o_cmd = [0.0] * N
    o_eng = [0.0] * N
    o_at = [0.0] * N
    o_ap = [0.0] * N
    refined = 0
    for k in range(N):
        if progress is not None and not k & 4095:
            progress(k)
        if ambient_l is not None and ambient_l[k] != (p_a, t_a):  # a ramp: this sample's ambient
            p_a, t_a = ambient_l[k]
            inv_pa = 1.0 / p_a
            rhs = make_rhs(dataclasses.replace(params, p_a_bar=p_a, t_a_k=t_a))
        thr = thr_l[k]
        m_ap = c_ap * (s_i * p - y_i) * n / T
        if m_ap < 0.0:
            m_ap = 0.0
        if fuel_l is None:
            cmd = m_ap * inv_lth * (1.0 + trim_l[k])
        else:
            cmd = fuel_l[k]
        m_fi = cmd * inj_l[k]
        leak = leak_l[k]
        pr = p * inv_pa
        dbeta = 0.0  # |d beta2 / d p_r|, for the step-size estimate
        if pr < pc:
            m_at = thr
        elif pr >= 1.0:
            m_at = 0.0
            dbeta = _DBETA_CAP
        else:
            d = pr**p1 - pr**p2
            sq = math.sqrt(d) if d > 0.0 else 0.0
            m_at = thr * sq * inv_pn
            if sq > 1e-3:
                dbeta = abs(p1 * pr ** (p1 - 1.0) - p2 * pr ** (p2 - 1.0)) * 0.5 * inv_pn / sq
                if dbeta > _DBETA_CAP:
                    dbeta = _DBETA_CAP
            else:
                dbeta = _DBETA_CAP
        o_p[k] = p
        o_t[k] = T
        o_n[k] = n
        o_l[k] = lam
        o_s[k] = t_s
        o_cmd[k] = cmd
        o_eng[k] = m_fi
        o_at[k] = m_at
        o_ap[k] = m_ap
        # fastest manifold poles: pressure (throttle slope + port flow), temperature (filling)
        m_out = m_ap + leak * m_at
        pole = k_dp * (t_a * thr * dbeta * inv_pa + c_ap * s_i * n) + k_dt * T / (
            p if p > 0.05 else 0.05
        ) * kappa * (m_at + m_out)
        r = 1
        if pole * h0 > limit:
            r = min(int(pole * h0 / limit) + 1, MAX_REFINE)
            refined += 1
        h = h0 / r
        hh = 0.5 * h
        h6 = h / 6.0
        a_sens = a_sens0 if r == 1 else 1.0 - math.exp(-h / mat_lag_s) if mat_lag_s > 0 else 1.0
        for i in range(substeps * r):
            q = i % r  # step within the base interval
            # delayed flows one crank revolution before this step's midpoint (second order in
            # h), read from the base-grid history by linear interpolation; `pos` counts base
            # steps back from the next write slot, at least one (only pushed history)
            pos = (0.06 / (n if n > n_min else n_min) - (q + 0.5) * h) / h0
            if q:
                pos += 1.0  # this interval's start is already pushed
            if pos < 1.0:
                pos = 1.0
            j = int(pos)
            fr = pos - j
            i1 = (w - j) % size
            i2 = (i1 - 1) % size
            f1 = hist_f[i1]
            mf_del = f1 + fr * (hist_f[i2] - f1)
            a1 = hist_a[i1]
            map_del = a1 + fr * (hist_a[i2] - a1)

            dp1, dT1, dn1, dM1, dl1, ap_now, mf_now = rhs(
                p, T, n, M, lam, thr, m_fi, mf_del, map_del, leak
            )
            if not q:  # on the base grid: record the flows for the delay
                hist_f[w] = mf_now
                hist_a[w] = ap_now
                w += 1
                if w == size:
                    w = 0
            dp2, dT2, dn2, dM2, dl2, _, _ = rhs(
                p + hh * dp1,
                T + hh * dT1,
                n + hh * dn1,
                M + hh * dM1,
                lam + hh * dl1,
                thr,
                m_fi,
                mf_del,
                map_del,
                leak,
            )
            dp3, dT3, dn3, dM3, dl3, _, _ = rhs(
                p + hh * dp2,
                T + hh * dT2,
                n + hh * dn2,
                M + hh * dM2,
                lam + hh * dl2,
                thr,
                m_fi,
                mf_del,
                map_del,
                leak,
            )
            dp4, dT4, dn4, dM4, dl4, _, _ = rhs(
                p + h * dp3,
                T + h * dT3,
                n + h * dn3,
                M + h * dM3,
                lam + h * dl3,
                thr,
                m_fi,
                mf_del,
                map_del,
                leak,
            )
            p += h6 * (dp1 + 2.0 * (dp2 + dp3) + dp4)
            if p > p_a:  # beta2 has no backflow branch: an overshoot past ambient equalises
                p = p_a
            t_old = T
            T += h6 * (dT1 + 2.0 * (dT2 + dT3) + dT4)
            n += h6 * (dn1 + 2.0 * (dn2 + dn3) + dn4)
            if n < n_min:  # no stall model: a starved engine idles at the floor
                n = n_min
            elif n > n_max:
                n = n_max
            M += h6 * (dM1 + 2.0 * (dM2 + dM3) + dM4)
            lam += h6 * (dl1 + 2.0 * (dl2 + dl3) + dl4)
            t_s += a_sens * (b_sens * T + (1.0 - b_sens) * t_old - t_s)  # exact lag, mean input
    return o_p, o_t, o_n, o_l, o_s, o_cmd, o_eng, o_at, o_ap, refined
