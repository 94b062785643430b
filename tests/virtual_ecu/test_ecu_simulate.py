"""simulate(): excitation, sensors, determinism, and that each fault moves exactly what it should."""

import dataclasses

import numpy as np
import pytest

from virtual_ecu.scenario import FaultSpec, Scenario, load_scenario
from virtual_ecu.simulate import simulate

BROADCAST = ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
TRUE = (
    "true_map_kpa",
    "true_mat_degc",
    "true_speed_rpm",
    "true_lambda",
    "true_fuel_gps",
    "true_air_throttle_gps",
    "true_air_port_gps",
)
SAMPLES = 900
START, STOP = 400, 700


@pytest.fixture(scope="module")
def healthy():
    return simulate(Scenario(name="h", samples=SAMPLES, seed=5))


def faulted(kind, m):
    return simulate(
        Scenario(name="f", samples=SAMPLES, seed=5, faults=(FaultSpec(kind, START, STOP, m),))
    )


def test_arrays_lengths_and_types(healthy):
    for f in ("time_s", *BROADCAST, "magnitude", *TRUE):
        a = getattr(healthy, f)
        assert a.shape == (SAMPLES,) and a.dtype == np.float64 and np.all(np.isfinite(a)), f
    assert healthy.fault.shape == (SAMPLES,) and set(healthy.fault.tolist()) == {"none"}
    assert np.allclose(np.diff(healthy.time_s), 0.02) and healthy.time_s[0] == 0.0


def test_deterministic_and_seed_dependent(healthy):
    again = simulate(Scenario(name="h", samples=SAMPLES, seed=5))
    for f in (*BROADCAST, *TRUE):
        assert np.array_equal(getattr(again, f), getattr(healthy, f)), f
    other = simulate(Scenario(name="h", samples=SAMPLES, seed=6))
    assert not np.array_equal(other.throttle_deg, healthy.throttle_deg)


def test_throttle_ras_ranges_and_hold_times(healthy):
    thr = healthy.throttle_deg
    assert thr.min() >= 20.0 and thr.max() <= 60.0
    change = np.flatnonzero(np.diff(thr) != 0) + 1
    holds = np.diff(change)  # complete segments only
    assert len(holds) > 5
    assert holds.min() >= 10 and holds.max() <= 100  # 0.2 .. 2.0 s at 20 ms


def test_feedforward_fuel_near_stoichiometric(healthy):
    ratio = healthy.fuel_gps * 14.67 / healthy.true_air_port_gps
    assert ratio.min() >= 0.97 - 1e-9 and ratio.max() <= 1.03 + 1e-9  # RAS trim of +-3 %
    assert np.std(ratio) > 0.005  # the trim is really there
    assert 0.8 < np.median(healthy.true_lambda) < 1.1


def test_ras_fuel_mode():
    r = simulate(Scenario(name="ras", samples=600, seed=4, fuel="ras"))
    assert r.fuel_gps.min() >= 0.5 and r.fuel_gps.max() <= 3.0
    assert np.all(np.isfinite(r.speed_rpm)) and r.true_speed_rpm.min() > 500
    assert r.true_lambda.max() > 1.3 or r.true_lambda.min() < 0.8  # independent fuel: off-stoich


def test_noise_level_and_no_noise():
    sc = Scenario(name="n", samples=2000, seed=8, sensor_rel_sd=0.01)
    r = simulate(sc)
    for meas, true in (("speed_rpm", "true_speed_rpm"), ("map_kpa", "true_map_kpa")):
        rel = getattr(r, meas) / getattr(r, true) - 1
        assert np.std(rel) == pytest.approx(0.01, rel=0.1)
        assert abs(np.mean(rel)) < 0.002
    quiet = simulate(dataclasses.replace(sc, sensor_rel_sd=0.0))
    assert np.array_equal(quiet.speed_rpm, quiet.true_speed_rpm)
    assert np.array_equal(quiet.throttle_deg, r.throttle_deg)  # noise level leaves excitation alone


def test_mat_sensor_lags_the_manifold_temperature():
    thr = np.full(200, 30.0)
    thr[50:] = 50.0
    sc = Scenario(name="lag", samples=200, sensor_rel_sd=0.0, fuel_trim=0.0)
    r = simulate(sc, throttle_deg=thr)
    assert r.true_mat_degc[51] - r.true_mat_degc[49] > 5.0  # sharp adiabatic spike
    spike_true = r.true_mat_degc[50:].max() - r.true_mat_degc[49]
    spike_sensed = r.mat_degc[50:].max() - r.mat_degc[49]
    assert 0.1 * spike_true < spike_sensed < 0.8 * spike_true  # 0.1 s lag smooths it
    assert np.argmax(r.mat_degc) > np.argmax(r.true_mat_degc)


def test_fault_labels(healthy):
    r = faulted("air_leak", 0.2)
    assert r.fault[START - 1] == "none" and r.fault[START] == "air_leak"
    assert r.fault[STOP - 1] == "air_leak" and r.fault[STOP] == "none"
    assert np.all(r.magnitude[START:STOP] == 0.2) and r.magnitude[:START].max() == 0.0


@pytest.mark.parametrize(
    "kind, channel, kelvin",
    [
        ("speed_sensor", "speed_rpm", False),
        ("map_sensor", "map_kpa", False),
        ("mat_sensor", "mat_degc", True),
    ],
)
def test_sensor_fault_scales_its_sensor_only_and_leaves_the_engine_alone(
    healthy, kind, channel, kelvin
):
    m = 0.1
    r = faulted(kind, m)
    for f in TRUE:  # the true engine is untouched, exactly
        assert np.array_equal(getattr(r, f), getattr(healthy, f)), f
    for f in BROADCAST:
        if f != channel:
            assert np.array_equal(getattr(r, f), getattr(healthy, f)), f
    a, b = getattr(r, channel), getattr(healthy, channel)
    if kelvin:
        a, b = a + 273.15, b + 273.15
    assert np.allclose(a[START:STOP] / b[START:STOP], 1 + m, rtol=1e-12)
    assert np.array_equal(a[:START], b[:START]) and np.array_equal(a[STOP:], b[STOP:])


def test_air_leak_changes_the_true_engine(healthy):
    r = faulted("air_leak", 0.2)
    for f in (*BROADCAST, *TRUE):
        assert np.array_equal(getattr(r, f)[: START + 1], getattr(healthy, f)[: START + 1]), f
    assert np.array_equal(r.throttle_deg, healthy.throttle_deg)
    w = slice(START + 5, STOP)
    assert np.mean(r.true_map_kpa[w] / healthy.true_map_kpa[w]) < 0.95  # air leaves the manifold
    assert np.mean(r.true_speed_rpm[w] / healthy.true_speed_rpm[w]) < 0.98  # less air, less power
    assert np.mean(r.fuel_gps[w] / healthy.fuel_gps[w]) < 0.95  # feed-forward follows the port air
    assert np.mean(r.map_kpa[w] / healthy.map_kpa[w]) < 0.95  # and the sensor sees it
    # after the fault the engine recovers
    assert r.true_speed_rpm[-1] == pytest.approx(healthy.true_speed_rpm[-1], rel=0.005)


def test_injector_fault_starves_the_engine_but_not_the_broadcast_command(healthy):
    m = 0.2
    r = faulted("injector", m)
    for f in (*BROADCAST, *TRUE):  # sample START's state is before the fault acts
        n = START if f == "true_fuel_gps" else START + 1  # delivered over [t_START, t_START+1)
        assert np.array_equal(getattr(r, f)[:n], getattr(healthy, f)[:n]), f
    assert np.allclose(r.true_fuel_gps[START:STOP], (1 - m) * r.fuel_gps[START:STOP])
    assert np.allclose(r.true_fuel_gps[:START], r.fuel_gps[:START])
    w = slice(START + 60, STOP)  # after the film has settled
    assert np.median(r.true_lambda[w]) == pytest.approx(
        np.median(healthy.true_lambda[w]) / (1 - m), rel=0.05
    )
    assert np.mean(r.true_speed_rpm[w] / healthy.true_speed_rpm[w]) < 0.97
    # the broadcast command is the ECU's (from true air flow), not the delivered fuel
    ratio = r.fuel_gps[w] * 14.67 / r.true_air_port_gps[w]
    assert ratio.min() >= 0.97 - 1e-9 and ratio.max() <= 1.03 + 1e-9


def test_paper_scenario_runs_with_all_faults():
    r = simulate(load_scenario("paper"))
    assert len(r) == 6000
    kinds = {k: int(np.sum(r.fault == k)) for k in set(r.fault.tolist())}
    assert kinds == {
        "none": 4500,
        "speed_sensor": 300,
        "map_sensor": 300,
        "mat_sensor": 300,
        "injector": 300,
        "air_leak": 300,
    }
    assert r.throttle_deg.min() >= 20 and r.throttle_deg.max() <= 60


def test_throttle_override_checked():
    sc = Scenario(name="o", samples=10)
    with pytest.raises(ValueError, match="throttle_deg"):
        simulate(sc, throttle_deg=np.full(9, 30.0))
    with pytest.raises(ValueError, match="0..90"):
        simulate(sc, throttle_deg=np.full(10, 95.0))
    with pytest.raises(ValueError, match="substeps"):
        simulate(sc, substeps=0)


@pytest.mark.parametrize("throttle", [(0.0, 0.0), (90.0, 90.0), (0.0, 90.0)])
@pytest.mark.parametrize(
    "fuel, fuel_gps", [("ras", (0.01, 0.01)), ("ras", (6.5, 6.5)), ("feedforward", (0.5, 3.0))]
)
def test_extreme_settings_stay_finite_and_physical(throttle, fuel, fuel_gps):
    sc = Scenario(
        name="extreme",
        samples=300,
        throttle_deg=throttle,
        fuel=fuel,
        fuel_gps=fuel_gps,
        hold_s=(0.02, 0.1),
        faults=(
            FaultSpec("air_leak", 50, 100, 0.9),
            FaultSpec("injector", 100, 200, 1.0),  # no fuel at all
            FaultSpec("speed_sensor", 200, 250, 1.0),
        ),
    )
    r = simulate(sc)
    for f in (*BROADCAST, *TRUE):
        assert np.all(np.isfinite(getattr(r, f))), f
    assert r.true_speed_rpm.min() >= 300.0 - 1e-9 and r.true_speed_rpm.max() <= 12_000.0
    assert r.true_map_kpa.max() <= 101.3 + 1e-9 and r.true_map_kpa.min() > 0


@pytest.mark.parametrize("ts", [0.005, 0.05, 0.5])
def test_other_sample_times_keep_the_step_and_the_physics(ts):
    n = int(10 / ts)
    sc = Scenario(
        name="ts", samples=n, sample_time=ts, seed=3, sensor_rel_sd=0.0, hold_s=(0.5, 2.0)
    )
    r = simulate(sc)
    ref = simulate(
        Scenario(
            name="ts", samples=n, sample_time=ts, seed=3, sensor_rel_sd=0.0, hold_s=(0.5, 2.0)
        ),
        substeps=max(1, int(ts / 0.0005)),
    )
    assert np.all(np.isfinite(r.map_kpa)) and np.allclose(np.diff(r.time_s), ts)
    assert np.max(np.abs(r.map_kpa / ref.map_kpa - 1)) < 2e-3


def test_mat_without_lag_reads_the_manifold():
    r = simulate(Scenario(name="lag0", samples=200, mat_lag_s=0.0, sensor_rel_sd=0.0, seed=2))
    assert np.allclose(r.mat_degc, r.true_mat_degc, atol=1e-9)
