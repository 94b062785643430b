"""The scenario's ambient ramp: a drive from sea level to 1,500 m (84.5 kPa) and warmer air."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from diagd.can.signalmap import load_signal_map, parse_signal_map
from virtual_ecu.scenario import ScenarioError, load_scenario, scenario_from_dict
from virtual_ecu.simulate import simulate

VEH = Path(__file__).resolve().parents[2] / "docs" / "examples" / "vehicle"


def test_a_ramp_from_sea_level_to_1500_m_lowers_the_manifold_pressure_with_it():
    sc = scenario_from_dict(
        {"name": "climb", "samples": 3000, "seed": 5,
         "excitation": {"throttle_deg": [30, 30]},
         "ambient": {"pressure_kpa": [101.3, 84.5], "temperature_degc": [20, 10]}}
    )  # fmt: skip
    r = simulate(sc, throttle_deg=np.full(3000, 30.0))
    flat = simulate(dataclasses.replace(sc, ambient_kpa=None, ambient_degc=None),
                    throttle_deg=np.full(3000, 30.0))  # fmt: skip
    assert r.ambient_kpa[0] == pytest.approx(101.3) and r.ambient_kpa[-1] == pytest.approx(84.5)
    assert r.ambient_degc[-1] == pytest.approx(10.0)
    # same throttle: the manifold pressure falls with the ambient (about 17 % here)
    ratio = r.true_map_kpa[-200:].mean() / flat.true_map_kpa[-200:].mean()
    assert 0.78 < ratio < 0.9
    assert flat.ambient_kpa[0] == flat.ambient_kpa[-1]  # no ramp: the engine's own, constant


def test_the_ramp_round_trips_through_toml_and_is_checked():
    sc = scenario_from_dict({"name": "c", "ambient": {"pressure_kpa": [101.3, 84.5]}})
    text = sc.to_toml()
    assert "[ambient]" in text and "pressure_kpa = [101.3, 84.5]" in text
    import tomllib

    assert scenario_from_dict(tomllib.loads(text)) == sc
    assert "[ambient]" not in load_scenario("paper").to_toml()  # unchanged without a ramp
    with pytest.raises(ScenarioError, match="ambient.pressure_kpa"):
        scenario_from_dict({"name": "c", "ambient": {"pressure_kpa": [101.3, 30]}})


def test_a_vehicle_map_with_ambient_pressure_carries_the_ramp():
    from virtual_ecu.vehicle import VehicleEncoder, load_vehicle, vehicle_messages

    smap, db = load_vehicle(VEH / "vehicle.signals.toml", VEH / "vehicle.dbc")
    data = smap.to_dict()
    data["inputs"]["ambient_kpa"] = {"message": "Ambient", "signal": "BaroPress"}
    enc = VehicleEncoder(parse_signal_map(data), db)
    sc = scenario_from_dict({"name": "c", "samples": 500, "ambient": {"pressure_kpa": [100, 90]}})
    run = enc.simulate(sc)
    baro = [db.decode_message(m.arbitration_id, m.data)["BaroPress"]
            for m in vehicle_messages(run, enc, 0.0, "vcan0") if m.arbitration_id == 0x3F0]  # fmt: skip
    assert len(baro) == 100 and baro[0] == pytest.approx(100, abs=0.01)
    assert baro[-1] == pytest.approx(90, abs=0.15) and np.all(np.diff(baro) <= 0)
    assert load_signal_map(VEH / "vehicle.signals.toml")  # the shipped example is unchanged
