"""Fleet fixtures: a handful of short logs of three vehicles, and one LocalCluster of 2 worker
processes shared by the module's tests (starting one takes seconds)."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")
pytest.importorskip("fsspec")

SCENARIO = """
name = "fleet-short"
description = "30 s of the paper's excitation with one fault"
samples = 1500
sample_time = 0.02
seed = {seed}

[excitation]
throttle_deg = [20.0, 60.0]
hold_s = [0.2, 2.0]
fuel = "feedforward"
fuel_gps = [0.5, 3.0]
fuel_trim = 0.03

[noise]
sensor_rel_sd = 0.002

[sensor]
mat_lag_s = 0.1
"""
FAULT = """
[[fault]]
kind = "{kind}"
start = 600
stop = 900
magnitude = {magnitude}
"""

# MF4 where python-can's MF4 support (asammdf) is installed, else BLF: the test extra leaves
# asammdf out, since python-can imports it with `import can` (about 1.5 s for every command).
BINARY = ".mf4" if importlib.util.find_spec("asammdf") else ".blf"

# vehicle/date.suffix: (seed, fault kind or None)
LOGS = {
    "veh01/2024-03-01.log": (11, "map_sensor"),
    "veh01/2024-03-02.log": (12, None),
    "veh02/2024-03-01.log": (13, None),
    f"veh02/2024-03-02{BINARY}": (14, "speed_sensor"),
    "veh03/2024-03-01.log.gz": (15, "air_leak"),
}


def record(path: Path, seed: int, kind: str | None) -> Path:
    from virtual_ecu.cli import main as vecu

    toml = path.parent / f".{path.name}.toml"
    text = SCENARIO.format(seed=seed)
    if kind:
        text += FAULT.format(kind=kind, magnitude=0.1 if kind == "speed_sensor" else 0.2)
    path.parent.mkdir(parents=True, exist_ok=True)
    toml.write_text(text)
    assert vecu(["record", "-s", str(toml), "--out", str(path)]) == 0
    toml.unlink()
    return path


@pytest.fixture(scope="session")
def fleet_logs(tmp_path_factory) -> Path:
    """A folder vehicle/date.log of five short logs (candump, MF4, gzipped candump)."""
    root = tmp_path_factory.mktemp("fleet-logs")
    for rel, (seed, kind) in LOGS.items():
        record(root / rel, seed, kind)
    return root


@pytest.fixture()
def logs_copy(fleet_logs, tmp_path) -> Path:
    """The logs in a folder of this test's own (tests add files to it)."""
    dst = tmp_path / "logs"
    shutil.copytree(fleet_logs, dst)
    return dst


@pytest.fixture(scope="session")
def cluster():
    """(client, scheduler address) of a LocalCluster of 2 single-threaded worker processes, as
    `diagd fleet --workers 2` starts it."""
    from diagd.fleet.runner import close, connect

    client, lc = connect(workers=2)
    yield client, lc.scheduler_address
    close(client, lc)
