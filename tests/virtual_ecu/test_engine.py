"""The engine family: shipped engines differ from Set A in every group, run inside the DBC's
ranges, their sensors lag and quantise as declared, and bad engine files are one clear line."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from virtual_ecu.engine import SCHEMA, EngineError, load_engine, shipped_engines
from virtual_ecu.mvem import SET_A
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import NO_EXTRA_SENSORS, simulate

BIN = Path(sys.executable).parent
ENGINES = sorted(shipped_engines())
SHORT = dataclasses.replace(load_scenario("paper"), samples=1500, faults=())
GROUPS = [g for g in SCHEMA if g != "ambient"]  # ambient is the day's weather, not the engine


def test_at_least_four_engines_are_shipped():
    assert len(ENGINES) >= 4


@pytest.mark.parametrize("name", ENGINES)
def test_each_engine_differs_from_set_a_in_every_group(name):
    e = load_engine(name)
    for group in GROUPS:
        changed = [
            key
            for key, (target, field, *_r) in SCHEMA[group].items()
            if getattr(e.params if target == "params" else e.sensors, field)
            != getattr(SET_A if target == "params" else NO_EXTRA_SENSORS, field)
        ]
        if group == "throttle" and e.params.throttle_law != SET_A.throttle_law:
            changed.append("law")
        assert changed, f"{name}: group [{group}] is Set A's"


@pytest.mark.parametrize("name", ENGINES)
def test_each_engine_runs_inside_the_dbc_ranges(name):
    e = load_engine(name)
    r = simulate(SHORT, e.params, sensors=e.sensors)
    assert r.speed_rpm.min() > 500 and r.speed_rpm.max() < 9000
    assert r.map_kpa.min() > 15 and r.map_kpa.max() < 110
    assert r.fuel_gps.max() < 6.5  # DBC FuelMassFlow maximum
    assert r.mat_degc.min() > -20 and r.mat_degc.max() < 120


def test_quantised_map_and_slow_mat_sensor_are_what_the_files_say():
    coarse = load_engine("coarse_map_1l6")
    r = simulate(SHORT, coarse.params, sensors=coarse.sensors)
    assert np.allclose(r.map_kpa, np.round(r.map_kpa))  # 1 kPa steps
    slow = load_engine("slow_mat_2l0")
    quiet = dataclasses.replace(slow.sensors, noise_rel_sd=0.0, map_quant_kpa=0.0)
    fast = dataclasses.replace(quiet, mat_lag_s=0.1)
    a = simulate(SHORT, slow.params, sensors=quiet)
    b = simulate(SHORT, slow.params, sensors=fast)
    # a 2 s sensor smooths the manifold temperature: less sample-to-sample movement
    assert np.std(np.diff(a.mat_degc)) < 0.5 * np.std(np.diff(b.mat_degc))


def test_set_a_is_the_default_bit_for_bit():
    base = simulate(SHORT)
    again = simulate(SHORT, load_engine(None).params, sensors=load_engine("set_a").sensors)
    assert np.array_equal(base.speed_rpm, again.speed_rpm)
    assert np.array_equal(base.map_kpa, again.map_kpa)


@pytest.mark.parametrize(
    "text, says",
    [
        ("[geometry]\ndisplacment_l = 2\n", "did you mean 'displacement_l'"),
        ("[geomtry]\ndisplacement_l = 2\n", "did you mean 'geometry'"),
        ("[geometry]\ndisplacement_l = 80\n", "outside"),
        ("[throttle]\nlaw = 'linear'\n", "throttle.law must be one of"),
        ("[inertia]\ninertia_kg_m2 = 'heavy'\n", "must be a finite number"),
        ("[inertia\n", "not valid TOML"),
    ],
)
def test_bad_engine_files_get_one_line(tmp_path, text, says):
    p = tmp_path / "e.toml"
    p.write_text(text)
    with pytest.raises(EngineError, match=".*"):
        load_engine(p)
    r = subprocess.run(
        [BIN / "virtual-ecu", "record", "--engine", p, "--out", tmp_path / "x.log"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.startswith("virtual-ecu: error:") and says in r.stderr
    assert r.stderr.count("\n") == 1 and not (tmp_path / "x.log").exists()


def test_record_with_an_engine_writes_that_engine(tmp_path):
    for name in ("set_a", "large_3l0"):
        r = subprocess.run(
            [BIN / "virtual-ecu", "record", "-e", name, "-s", "healthy", "--out",
             tmp_path / f"{name}.log"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert f"engine {name}" in r.stderr and "clipped" not in r.stderr
    assert (tmp_path / "set_a.log").read_text() != (tmp_path / "large_3l0.log").read_text()
