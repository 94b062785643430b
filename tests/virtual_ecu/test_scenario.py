"""Scenario files: the schema of issue 2, built-ins, and errors that name the key and the file."""

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diagd.schema import FAULTS
from virtual_ecu.scenario import (
    BUILTIN_SCENARIOS,
    FaultSpec,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_from_dict,
)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ISSUE_EXAMPLE = """\
name = "paper"
samples = 6000            # 20 ms samples
sample_time = 0.02
seed = 1
[excitation]
throttle_deg = [20.0, 60.0]
hold_s = [0.2, 2.0]
fuel = "feedforward"      # or "ras"
[noise]
sensor_rel_sd = 0.002
[[fault]]
kind = "speed_sensor"     # speed_sensor | map_sensor | mat_sensor | air_leak | injector
start = 3000              # first faulty sample, 0-based
stop = 3300               # first sample after the fault
magnitude = 0.10
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_issue_example_loads(tmp_path):
    sc = load_scenario(write(tmp_path, ISSUE_EXAMPLE))
    assert sc.name == "paper" and sc.samples == 6000 and sc.sample_time == 0.02 and sc.seed == 1
    assert sc.throttle_deg == (20.0, 60.0) and sc.hold_s == (0.2, 2.0)
    assert sc.fuel == "feedforward" and sc.sensor_rel_sd == 0.002
    assert sc.faults == (FaultSpec("speed_sensor", 3000, 3300, 0.10),)


def test_paper_builtin_is_table_1_in_its_windows():
    sc = load_scenario("paper")
    assert sc.samples == 6000 and sc.sample_time == 0.02
    got = {f.kind: (f.start, f.stop, f.magnitude) for f in sc.faults}
    # paper: 1-based 3001-3300, 3601-3900, 4201-4500, 4801-5100, 5401-5700
    assert got == {
        "speed_sensor": (3000, 3300, 0.10),
        "map_sensor": (3600, 3900, 0.20),
        "mat_sensor": (4200, 4500, 0.10),
        "injector": (4800, 5100, 0.20),
        "air_leak": (5400, 5700, 0.20),
    }
    assert set(got) == set(FAULTS)


def test_healthy_builtin_has_no_faults_and_another_seed():
    h, p = load_scenario("healthy"), load_scenario("paper")
    assert h.faults == () and h.samples == p.samples and h.seed != p.seed
    assert set(BUILTIN_SCENARIOS) >= {"paper", "healthy"}


def test_to_toml_round_trip(tmp_path):
    for sc in BUILTIN_SCENARIOS.values():
        again = load_scenario(write(tmp_path, sc.to_toml(), f"{sc.name}.toml"))
        assert again == sc


def test_defaults_for_omitted_keys(tmp_path):
    sc = load_scenario(write(tmp_path, 'name = "tiny"\nsamples = 10\n'))
    assert sc.sample_time == 0.02 and sc.fuel == "feedforward" and sc.faults == ()


def test_with_seed_and_replace_are_validated():
    sc = load_scenario("paper")
    assert sc.with_seed(9).seed == 9 and sc.with_seed(9).faults == sc.faults
    assert dataclasses.replace(sc, faults=()).faults == ()
    with pytest.raises(ScenarioError, match="seed"):
        sc.with_seed(-1)
    with pytest.raises(ScenarioError, match=r"fault\[1\]\.stop"):
        dataclasses.replace(sc, samples=1000)  # paper's windows fall outside a shorter run
    with pytest.raises(ScenarioError, match="overlaps"):
        sc.with_faults(list(sc.faults) + [FaultSpec("air_leak", 3100, 3200, 0.1)])


@pytest.mark.parametrize(
    "text, key",
    [
        ('name = "x"\nsampels = 10\n', "sampels"),
        ('name = "x"\n[excitation]\nthrotle_deg = [20.0, 60.0]\n', "excitation.throtle_deg"),
        ('name = "x"\n[noise]\nsd = 0.1\n', "noise.sd"),
        (
            'name = "x"\n[[fault]]\nkind = "injector"\nstart = 1\nstop = 2\nmagnitude = 0.1\nend = 3\n',
            r"fault\[1\]\.end",
        ),
        ('name = "x"\nsamples = "6000"\n', "samples"),
        ('name = "x"\nsamples = 60.5\n', "samples"),
        ('name = "x"\nseed = 1.5\n', "seed"),
        ("name = 3\n", "name"),
        ("samples = 10\n", "name"),
        ('name = "x"\n[excitation]\nthrottle_deg = [20.0]\n', "excitation.throttle_deg"),
        ('name = "x"\n[excitation]\nthrottle_deg = [60.0, 20.0]\n', "excitation.throttle_deg"),
        ('name = "x"\n[excitation]\nthrottle_deg = ["a", "b"]\n', "excitation.throttle_deg"),
        ('name = "x"\n[excitation]\nhold_s = [0.0, 1.0]\n', "excitation.hold_s"),
        ('name = "x"\n[excitation]\nfuel = "magic"\n', "excitation.fuel"),
        ('name = "x"\n[noise]\nsensor_rel_sd = -0.1\n', "noise.sensor_rel_sd"),
        ('name = "x"\nnoise = 3\n', "noise"),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "leak"\nstart = 1\nstop = 2\nmagnitude = 0.1\n',
            r"fault\[1\]\.kind",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = 10\nstop = 101\nmagnitude = 0.1\n',
            r"fault\[1\]\.stop",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = 10\nstop = 10\nmagnitude = 0.1\n',
            r"fault\[1\]\.stop",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = -1\nstop = 10\nmagnitude = 0.1\n',
            r"fault\[1\]\.start",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = 1\nstop = 10\nmagnitude = 1.5\n',
            r"fault\[1\]\.magnitude",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = 1\nstop = 10\n',
            r"fault\[1\]\.magnitude",
        ),
        (
            'name = "x"\nsamples = 100\n[[fault]]\nkind = "air_leak"\nstart = 1\nstop = 10\nmagnitude = 0.1\n'
            '[[fault]]\nkind = "injector"\nstart = 9\nstop = 20\nmagnitude = 0.1\n',
            r"fault\[2\]\.start.*overlaps fault\[1\]",
        ),
    ],
)
def test_errors_name_the_key_and_the_file(tmp_path, text, key):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError, match=key) as exc:
        load_scenario(p)
    assert str(p) in str(exc.value)
    assert "\n" not in str(exc.value)


def test_adjacent_fault_windows_do_not_overlap():
    sc = Scenario(
        name="adj",
        samples=100,
        faults=(FaultSpec("air_leak", 10, 20, 0.1), FaultSpec("injector", 20, 30, 0.1)),
    )
    assert len(sc.faults) == 2


def test_file_problems(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="unknown scenario 'papr'.*paper, healthy"):
        load_scenario("papr")
    bad = write(tmp_path, 'name = "x"\nsamples = = 3\n')
    with pytest.raises(ScenarioError, match="not valid TOML") as exc:
        load_scenario(bad)
    assert str(bad) in str(exc.value)


@settings(max_examples=100, deadline=None)
@given(
    name=st.text(min_size=1, max_size=20),
    description=st.text(max_size=40),
    seed=st.integers(0, 2**40),
    sd=st.floats(0, 0.2),
    lo=st.floats(0, 90),
    mag=st.floats(0.001, 0.9),
)
def test_to_toml_round_trip_any_values(name, description, seed, sd, lo, mag):
    sc = Scenario(
        name=name,
        description=description,
        samples=500,
        seed=seed,
        sensor_rel_sd=sd,
        throttle_deg=(lo, 90.0),
        faults=(FaultSpec("air_leak", 10, 20, mag), FaultSpec("mat_sensor", 20, 30, -mag / 2)),
    )
    assert scenario_from_dict(tomllib.loads(sc.to_toml())) == sc
