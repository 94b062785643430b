"""The engine model against the reference (mvem-parameters.md) and its own physics."""

import dataclasses
import math

import numpy as np
import pytest

from virtual_ecu import mvem
from virtual_ecu.mvem import (
    SET_A,
    DelayLine,
    Inputs,
    Params,
    State,
    beta2,
    derivatives,
    port_air_flow,
    rk4_step,
    steady_state,
    throttle_air_flow,
    throttle_area_factor,
)
from virtual_ecu.scenario import FaultSpec, Scenario
from virtual_ecu.simulate import simulate

# mvem-parameters.md section 6: alpha (deg) -> p_i (bar), N (rpm), m_at (g/s)
REFERENCE_TABLE = {
    20: (0.426, 3060, 12.0),
    25: (0.479, 3490, 15.8),
    30: (0.532, 3880, 19.9),
    40: (0.633, 4540, 28.5),
    50: (0.723, 5050, 36.9),
    60: (0.796, 5420, 44.3),
}


@pytest.mark.parametrize("alpha", sorted(REFERENCE_TABLE))
def test_steady_state_matches_reference_table_within_5_percent(alpha):
    p_ref, n_ref, mat_ref = REFERENCE_TABLE[alpha]
    x = steady_state(alpha)
    m_at = throttle_air_flow(alpha, x.p_i_bar) * 1e3
    assert x.p_i_bar == pytest.approx(p_ref, rel=0.05)
    assert x.n_krpm * 1000 == pytest.approx(n_ref, rel=0.05)
    assert m_at == pytest.approx(mat_ref, rel=0.05)
    assert x.t_i_k == SET_A.t_a_k  # adiabatic manifold settles at ambient temperature
    assert x.lam == 1.0


def test_isothermal_308k_pressure_balance_reproduces_reference_exactly():
    # The reference solved S1's isothermal model (port flow at 308 K). At its speeds, our throttle
    # and port-flow code must give its pressures and fuel flows to rounding: this checks the
    # sub-models themselves, apart from our adiabatic choice.
    for alpha, (p_ref, n_ref, _) in REFERENCE_TABLE.items():
        thr = throttle_area_factor(alpha)
        p = mvem._steady_pressure(thr, 308.0, n_ref / 1000, SET_A)
        assert p == pytest.approx(p_ref, abs=0.0015), alpha


def test_reference_detail_points():
    # section 6 "values at three points" (at the reference's own operating points)
    for _alpha, n, p, eta, x_f, tau_f in [
        (20, 3.06, 0.426, 0.395, 0.39, 0.45),
        (40, 4.54, 0.633, 0.417, 0.26, 0.37),
        (60, 5.42, 0.796, 0.423, 0.16, 0.38),
    ]:
        assert mvem.indicated_efficiency(p, n, 1.0) == pytest.approx(eta, abs=0.001)
        xf, tf = mvem.film_parameters(p, n)
        assert xf == pytest.approx(x_f, abs=0.006)
        assert tf == pytest.approx(tau_f, abs=0.006)
    assert SET_A.inertia_scaled == pytest.approx(5.26379, rel=1e-5)
    assert SET_A.k_p_bar_per_kg == pytest.approx(1438.27, rel=0.002)
    # S1's lumped port-flow constant at 308 K
    assert port_air_flow(1.0, 308.0, 1.0) == pytest.approx(0.012019775 * (0.952 - 0.0793), rel=1e-6)


def test_steady_state_is_an_equilibrium():
    for alpha in (20, 35, 60):
        x = steady_state(alpha)
        m_ap = port_air_flow(x.p_i_bar, x.t_i_k, x.n_krpm)
        u = Inputs(alpha, m_ap / SET_A.l_th, m_ap / SET_A.l_th, m_ap, 0.0)
        dx = derivatives(0.0, x, u)
        assert abs(dx.p_i_bar) < 1e-9 and abs(dx.t_i_k) < 1e-6
        assert abs(dx.n_krpm) < 1e-9 and abs(dx.m_ff_kgps) < 1e-12 and abs(dx.lam) < 1e-9


def test_steady_state_with_given_fuel():
    x_rich = steady_state(40, fuel_gps=2.4)
    x_lean = steady_state(40, fuel_gps=1.6)
    assert x_rich.lam < 1.0 < x_lean.lam
    assert x_rich.n_krpm > x_lean.n_krpm  # more fuel, more power, more speed at this load


def test_derivative_signs():
    x = steady_state(30)
    m_ap = port_air_flow(x.p_i_bar, x.t_i_k, x.n_krpm)
    mf = m_ap / SET_A.l_th
    base = Inputs(30.0, mf, mf, m_ap, 0.0)
    opened = derivatives(0.0, x, base._replace(throttle_deg=40.0))
    assert opened.p_i_bar > 0 and opened.t_i_k > 0  # filling compresses and heats the manifold
    more_fuel = derivatives(0.0, x, base._replace(fuel_cyl_delayed_kgps=1.1 * mf))
    assert more_fuel.n_krpm > 0 and more_fuel.lam < 0  # more power; the mixture goes rich
    leak = derivatives(0.0, x, base._replace(leak_fraction=0.2))
    assert leak.p_i_bar < 0
    lean = derivatives(0.0, x, base._replace(air_port_delayed_kgps=1.2 * m_ap))
    assert lean.lam > 0  # lambda follows the delayed air/fuel ratio


def test_derivatives_is_pure_and_params_frozen():
    x = steady_state(30)
    u = Inputs(35.0, 1e-3, 1e-3, 2e-2, 0.0)
    a = derivatives(0.0, x, u)
    b = derivatives(5.0, list(x), list(u))
    assert a == b
    with pytest.raises(dataclasses.FrozenInstanceError):
        SET_A.t_a_k = 300.0  # type: ignore[misc]


def test_beta2_continuous_and_zero_at_ambient():
    assert beta2(SET_A.beta_pc - 1e-9) == 1.0
    assert beta2(SET_A.beta_pc) == pytest.approx(1.0, abs=2e-3)
    assert beta2(1.0) == 0.0
    prs = np.linspace(0.42, 0.999, 50)
    vals = [beta2(p) for p in prs]
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))  # monotone falling


def test_rk4_step_converges_to_fourth_order_on_the_model():
    x = steady_state(30)
    m_ap = port_air_flow(x.p_i_bar, x.t_i_k, x.n_krpm)
    u = Inputs(45.0, m_ap / SET_A.l_th, m_ap / SET_A.l_th, m_ap, 0.0)

    def run(h):
        y, t = x, 0.0
        for _ in range(round(0.02 / h)):
            y = rk4_step(derivatives, t, y, u, h)
            t += h
        return y[0]

    ref = run(0.02 / 256)
    e1 = abs(run(0.02 / 4) - ref)
    e2 = abs(run(0.02 / 8) - ref)
    assert e1 / e2 > 10  # ~16 for a 4th-order method


def test_delay_line_interpolates():
    d = DelayLine(h=0.01, max_delay_s=0.1, initial=0.0)
    for k in range(1, 6):
        d.push(float(k))  # values 1..5 at t = 0..0.04; next push is t = 0.05
    assert d.read(0.01) == pytest.approx(5.0)
    assert d.read(0.025) == pytest.approx(3.5)
    assert d.read(0.0) == pytest.approx(5.0)  # at least one step back
    assert d.read(1.0) == pytest.approx(0.0)  # clamped to the oldest value


def _step_run(alpha0, alpha1, samples=300, at=50):
    sc = Scenario(name="step", samples=samples, sensor_rel_sd=0.0, fuel_trim=0.0)
    thr = np.full(samples, float(alpha0))
    thr[at:] = alpha1
    return simulate(sc, throttle_deg=thr)


def test_constant_throttle_stays_at_steady_state():
    r = _step_run(35, 35, samples=200)
    x = steady_state(35)
    assert np.allclose(r.true_map_kpa, x.p_i_bar * 100, rtol=1e-5)
    assert np.allclose(r.true_speed_rpm, x.n_krpm * 1000, rtol=1e-5)
    assert np.allclose(r.true_mat_degc, x.t_i_k - 273.15, atol=1e-4)


def test_throttle_step_up_pressure_within_50ms_speed_settles_in_1_to_3_s():
    r = _step_run(30, 40)
    p0, p_end = r.true_map_kpa[49], r.true_map_kpa[-1]
    assert p_end > p0
    # the fast (filling) mode heads for the pressure balance at the speed of the step; the slow
    # speed rise then pulls the pressure back down towards the new steady state
    n0 = r.true_speed_rpm[49] / 1000
    p_fast = 100 * mvem._steady_pressure(throttle_area_factor(40), SET_A.t_a_k, n0, SET_A)
    assert p_fast > p_end
    assert (r.true_map_kpa[51] - p0) / (p_fast - p0) > 0.6  # 20 ms after the step
    assert (r.true_map_kpa[52] - p0) / (p_fast - p0) > 0.9  # 40 ms (50 ms ~ 3 tau_p)
    n0, n_end = r.true_speed_rpm[49], r.true_speed_rpm[-1]
    assert n_end > n0
    frac = (r.true_speed_rpm[50:] - n0) / (n_end - n0)
    t63 = np.argmax(frac > 1 - math.exp(-1)) * 0.02
    assert 0.5 <= t63 <= 3.0, t63  # crank time constant ~1.4 s here
    # tip-in: adiabatic compression heats the manifold, the film makes the mixture lean
    assert r.true_mat_degc[50:55].max() > r.true_mat_degc[49] + 2.0
    assert r.true_lambda[50:60].max() > 1.03
    # steady state again at the end
    x = steady_state(40)
    assert r.true_speed_rpm[-1] == pytest.approx(x.n_krpm * 1000, rel=0.02)


def test_throttle_step_down_signs_reverse():
    r = _step_run(40, 30)
    assert r.true_map_kpa[52] < r.true_map_kpa[49] - 5.0
    assert r.true_speed_rpm[-1] < r.true_speed_rpm[49]
    assert r.true_mat_degc[50:55].min() < r.true_mat_degc[49] - 1.0  # expansion cools
    assert r.true_lambda[50:60].min() < 0.97  # tip-out: film evaporation runs rich


def test_four_substeps_within_0_1_percent_of_fine_reference():
    sc = Scenario(name="acc", samples=1000, seed=3, sensor_rel_sd=0.0)
    fine = simulate(sc, substeps=40)
    used = simulate(sc)  # default substeps
    for f in ("map_kpa", "speed_rpm"):
        err = np.max(np.abs(getattr(used, f) / getattr(fine, f) - 1))
        assert err < 1e-3, (f, err)
    mat_err = np.max(np.abs((used.mat_degc + 273.15) / (fine.mat_degc + 273.15) - 1))
    assert mat_err < 1e-3
    # the check has teeth: fewer steps are measurably worse
    coarse = simulate(sc, substeps=2)
    assert np.max(np.abs(coarse.map_kpa / fine.map_kpa - 1)) > 2 * np.max(
        np.abs(used.map_kpa / fine.map_kpa - 1)
    )


def test_wide_open_throttle_is_refined_stable_and_accurate():
    # near ambient pressure the throttle flow's slope in p_i is unbounded: the simulator refines
    sc = Scenario(name="wot", samples=400, seed=3, sensor_rel_sd=0.0, throttle_deg=(60.0, 90.0))
    used = simulate(sc)
    fine = simulate(sc, substeps=64)
    assert used.refined_samples > 0
    for f in ("map_kpa", "speed_rpm"):
        assert np.max(np.abs(getattr(used, f) / getattr(fine, f) - 1)) < 1e-3
    assert used.true_map_kpa.max() <= SET_A.p_a_bar * 100 * 1.001


def test_params_are_configurable():
    heavy = Params(inertia_kg_m2=0.96)
    sc = Scenario(name="inertia", samples=200, sensor_rel_sd=0.0, fuel_trim=0.0)
    thr = np.full(200, 30.0)
    thr[20:] = 40.0
    a = simulate(sc, throttle_deg=thr)
    b = simulate(sc, params=heavy, throttle_deg=thr)
    # twice the inertia: same steady state, slower speed response
    assert a.true_speed_rpm[0] == pytest.approx(b.true_speed_rpm[0])
    assert b.true_speed_rpm[80] - b.true_speed_rpm[19] < a.true_speed_rpm[80] - a.true_speed_rpm[19]


def test_state_tuple_fields():
    x = steady_state(30)
    assert isinstance(x, State) and all(isinstance(v, float) for v in x)


def test_injection_to_torque_delay_is_one_revolution():
    # 1 ms samples resolve the delay: an injector fault at t = 0.5 s reaches lambda and the
    # torque (speed slope) one crank revolution, 60/N s, later - not before
    sc = Scenario(
        name="delay",
        samples=560,
        sample_time=0.001,
        sensor_rel_sd=0.0,
        fuel_trim=0.0,
        throttle_deg=(30.0, 30.0),
        faults=(FaultSpec("injector", 500, 560, 0.2),),
    )
    r = simulate(sc)
    delay_ms = 60.0 / r.true_speed_rpm[499] * 1000  # 15.4 ms at 3890 rpm
    first_lam = np.argmax(np.abs(r.true_lambda - r.true_lambda[499]) > 1e-6) - 500
    slope = np.diff(r.true_speed_rpm)
    first_torque = np.argmax(np.abs(slope - slope[495]) > 1e-4) + 1 - 500
    assert delay_ms - 1.5 <= first_lam <= delay_ms + 1.5
    assert delay_ms - 1.5 <= first_torque <= delay_ms + 1.5
    assert r.true_lambda[530] > r.true_lambda[499] + 0.05  # lean, as it should be
