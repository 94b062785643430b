"""Scenarios: what the virtual ECU runs (excitation, noise, faults), read from TOML or built in.

The TOML schema is a contract others write files in; it is documented for them in
``docs/scenarios.md``. Every check raises :class:`ScenarioError` whose message names the offending
key in TOML terms (``excitation.hold_s``, ``fault[2].start``) and, when loading a file, the file.

A :class:`Scenario` validates itself on construction, so ``dataclasses.replace(sc, seed=7)`` and
``sc.with_seed(7)`` are checked too.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.errors import DiagdError
from diagd.schema import FAULTS, SAMPLE_TIME_S

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

FUEL_MODES = ("feedforward", "ras")
MAX_SAMPLES = 1_000_000  # 5.6 h at 20 ms; a run is held in memory (several hundred MB at the limit)
SENSOR_FAULTS = ("speed_sensor", "map_sensor", "mat_sensor")

# Allowed magnitudes per kind, (low, high) inclusive, 0 excluded: a sensor may over- or
# under-read; a leak removes a fraction of the throttle flow; an injector under- (m > 0) or
# over-delivers (m < 0) but cannot deliver a negative flow.
MAGNITUDE_RANGE: dict[str, tuple[float, float]] = {
    "speed_sensor": (-0.5, 1.0),
    "map_sensor": (-0.5, 1.0),
    "mat_sensor": (-0.5, 1.0),
    "air_leak": (0.0, 0.9),
    "injector": (-0.9, 1.0),
}


class ScenarioError(DiagdError, ValueError):
    """A scenario is invalid; the message names the key (and the file, when there is one)."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault: ``kind`` active for samples ``start <= k < stop`` (0-based) with magnitude m.

    Sensor faults read (1 + m) times the true absolute value (rpm, kPa absolute, kelvin);
    ``air_leak`` removes m of the throttle air flow from the manifold (paper eq. 7);
    ``injector`` makes the engine receive (1 - m) of the commanded fuel.
    """

    kind: str
    start: int
    stop: int
    magnitude: float


@dataclass(frozen=True)
class Scenario:
    """A run of the virtual ECU. Field names map to TOML keys as in ``docs/scenarios.md``."""

    name: str
    samples: int = 6000
    sample_time: float = SAMPLE_TIME_S  # s
    seed: int = 0
    # [excitation]
    throttle_deg: tuple[float, float] = (20.0, 60.0)  # RAS amplitude range, deg
    hold_s: tuple[float, float] = (0.2, 2.0)  # RAS hold-time range, s
    fuel: str = "feedforward"
    fuel_gps: tuple[float, float] = (0.5, 3.0)  # fuel RAS range, g/s (fuel = "ras")
    fuel_trim: float = 0.03  # feed-forward RAS trim half-range, relative (fuel = "feedforward")
    # [noise]
    sensor_rel_sd: float = 0.002  # relative standard deviation of the sensor noise
    # [sensor]
    mat_lag_s: float = 0.1  # manifold temperature sensor first-order time constant, s
    # [ambient]: (start, end) of a linear ramp over the run; None: the engine's own, constant
    ambient_kpa: tuple[float, float] | None = None  # ambient pressure, kPa
    ambient_degc: tuple[float, float] | None = None  # ambient temperature, degC
    # [[fault]]
    faults: tuple[FaultSpec, ...] = field(default_factory=tuple)
    description: str = ""

    def __post_init__(self) -> None:
        # lists are welcome from callers (replace(sc, faults=[...])); store tuples (hashable)
        for name in ("throttle_deg", "hold_s", "fuel_gps", "faults", "ambient_kpa", "ambient_degc"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        _validate(self)

    @property
    def duration_s(self) -> float:
        return self.samples * self.sample_time

    def with_seed(self, seed: int) -> Scenario:
        """The same scenario with another seed (another excitation and noise)."""
        return dataclasses.replace(self, seed=seed)

    def with_faults(self, faults: tuple[FaultSpec, ...] | list[FaultSpec]) -> Scenario:
        """The same scenario with other faults (validated: no overlap, inside the run)."""
        return dataclasses.replace(self, faults=tuple(faults))

    def to_toml(self) -> str:
        """This scenario as TOML text in the documented schema (``load_scenario`` reads it back)."""
        lines = [f"name = {_toml_str(self.name)}"]
        if self.description:
            lines.append(f"description = {_toml_str(self.description)}")
        lines += [
            f"samples = {self.samples}            # {self.sample_time * 1000:g} ms samples",
            f"sample_time = {self.sample_time!r}",
            f"seed = {self.seed}",
            "",
            "[excitation]",
            f"throttle_deg = [{self.throttle_deg[0]!r}, {self.throttle_deg[1]!r}]",
            f"hold_s = [{self.hold_s[0]!r}, {self.hold_s[1]!r}]",
            f'fuel = "{self.fuel}"      # or "{"ras" if self.fuel == "feedforward" else "feedforward"}"',
            f"fuel_gps = [{self.fuel_gps[0]!r}, {self.fuel_gps[1]!r}]",
            f"fuel_trim = {self.fuel_trim!r}",
            "",
            "[noise]",
            f"sensor_rel_sd = {self.sensor_rel_sd!r}",
            "",
            "[sensor]",
            f"mat_lag_s = {self.mat_lag_s!r}",
        ]
        amb = [(k, v) for k, v in (("pressure_kpa", self.ambient_kpa),
                                   ("temperature_degc", self.ambient_degc)) if v is not None]  # fmt: skip
        if amb:
            lines += ["", "[ambient]"] + [f"{k} = [{v[0]!r}, {v[1]!r}]" for k, v in amb]
        for f in self.faults:
            lines += [
                "",
                "[[fault]]",
                f'kind = "{f.kind}"',
                f"start = {f.start}",
                f"stop = {f.stop}",
                f"magnitude = {f.magnitude!r}",
            ]
        return "\n".join(lines) + "\n"


def _toml_str(s: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped, the rest as is."""
    out = []
    for ch in s:
        if ch == '"' or ch == "\\":
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _validate(sc: Scenario) -> None:
    if not isinstance(sc.name, str) or not sc.name:
        raise ScenarioError("key 'name': must be a non-empty string")
    if not isinstance(sc.description, str):
        raise ScenarioError("key 'description': must be a string")
    if not _is_int(sc.samples) or not 1 <= sc.samples <= MAX_SAMPLES:
        raise ScenarioError(
            f"key 'samples': must be an integer 1..{MAX_SAMPLES}, got {sc.samples!r} "
            "(for longer runs, loop or vary the seed)"
        )
    if not _is_num(sc.sample_time) or not 0.001 <= sc.sample_time <= 1.0:
        raise ScenarioError(
            f"key 'sample_time': must be a number of seconds in 0.001..1, got {sc.sample_time!r}"
        )
    if not _is_int(sc.seed) or sc.seed < 0:
        raise ScenarioError(f"key 'seed': must be a non-negative integer, got {sc.seed!r}")
    _check_range("excitation.throttle_deg", sc.throttle_deg, 0.0, 90.0)
    _check_range("excitation.hold_s", sc.hold_s, 1e-9, 3600.0)
    if sc.fuel not in FUEL_MODES:
        raise ScenarioError(
            f"key 'excitation.fuel': must be one of {', '.join(FUEL_MODES)}, got {sc.fuel!r}"
        )
    _check_range("excitation.fuel_gps", sc.fuel_gps, 0.01, 6.5)
    if not _is_num(sc.fuel_trim) or not 0.0 <= sc.fuel_trim <= 0.5:
        raise ScenarioError(
            f"key 'excitation.fuel_trim': must be a number in 0..0.5, got {sc.fuel_trim!r}"
        )
    if not _is_num(sc.sensor_rel_sd) or not 0.0 <= sc.sensor_rel_sd <= 0.2:
        raise ScenarioError(
            f"key 'noise.sensor_rel_sd': must be a number in 0..0.2, got {sc.sensor_rel_sd!r}"
        )
    if not _is_num(sc.mat_lag_s) or not 0.0 <= sc.mat_lag_s <= 100.0:
        raise ScenarioError(
            f"key 'sensor.mat_lag_s': must be a number of seconds in 0..100, got {sc.mat_lag_s!r}"
        )
    for key, v, lo, hi in (("ambient.pressure_kpa", sc.ambient_kpa, 50.0, 110.0),
                           ("ambient.temperature_degc", sc.ambient_degc, -40.0, 60.0)):  # fmt: skip
        if v is not None and not (
            isinstance(v, tuple) and len(v) == 2 and all(_is_num(x) and lo <= x <= hi for x in v)
        ):
            raise ScenarioError(
                f"key '{key}': must be [start, end] of a ramp, numbers in {lo:g}..{hi:g}, got {v!r}"
            )
    if not isinstance(sc.faults, tuple):
        raise ScenarioError("key 'fault': faults must be a tuple of FaultSpec")
    for i, f in enumerate(sc.faults, start=1):
        _check_fault(f"fault[{i}]", f, sc.samples)
    order = sorted(range(len(sc.faults)), key=lambda i: sc.faults[i].start)
    for a, b in zip(order, order[1:], strict=False):
        fa, fb = sc.faults[a], sc.faults[b]
        if fb.start < fa.stop:
            raise ScenarioError(
                f"key 'fault[{b + 1}].start': window {fb.start}..{fb.stop} overlaps "
                f"fault[{a + 1}] ({fa.kind} {fa.start}..{fa.stop}); one fault at a time"
            )


def _check_range(key: str, v: Any, lo: float, hi: float) -> None:
    if (
        not isinstance(v, (tuple, list))
        or len(v) != 2
        or not all(_is_num(x) for x in v)
        or not lo <= v[0] <= v[1] <= hi
    ):
        raise ScenarioError(
            f"key '{key}': must be [low, high] numbers with {lo:g} <= low <= high <= {hi:g}, "
            f"got {v!r}"
        )


def _check_fault(key: str, f: Any, samples: int) -> None:
    if not isinstance(f, FaultSpec):
        raise ScenarioError(f"key '{key}': must be a FaultSpec, got {type(f).__name__}")
    if f.kind not in FAULTS:
        raise ScenarioError(f"key '{key}.kind': must be one of {', '.join(FAULTS)}, got {f.kind!r}")
    if not _is_int(f.start) or f.start < 0:
        raise ScenarioError(f"key '{key}.start': must be a non-negative integer, got {f.start!r}")
    if not _is_int(f.stop) or f.stop <= f.start:
        raise ScenarioError(
            f"key '{key}.stop': must be an integer greater than start ({f.start}), got {f.stop!r}"
        )
    if f.stop > samples:
        raise ScenarioError(
            f"key '{key}.stop': {f.stop} is outside the run (samples = {samples}; "
            "stop is the first sample after the fault, at most samples)"
        )
    lo, hi = MAGNITUDE_RANGE[f.kind]
    if not _is_num(f.magnitude) or not lo <= f.magnitude <= hi or f.magnitude == 0:
        raise ScenarioError(
            f"key '{key}.magnitude': must be a non-zero number in {lo:g}..{hi:g} for {f.kind}, "
            f"got {f.magnitude!r}"
        )


# --- TOML -> Scenario ---------------------------------------------------------------------------

_TOP_KEYS = {"name", "description", "samples", "sample_time", "seed"}
_TABLES: dict[str, dict[str, str]] = {
    # TOML table -> {TOML key: Scenario field}
    "excitation": {
        "throttle_deg": "throttle_deg",
        "hold_s": "hold_s",
        "fuel": "fuel",
        "fuel_gps": "fuel_gps",
        "fuel_trim": "fuel_trim",
    },
    "noise": {"sensor_rel_sd": "sensor_rel_sd"},
    "sensor": {"mat_lag_s": "mat_lag_s"},
    "ambient": {"pressure_kpa": "ambient_kpa", "temperature_degc": "ambient_degc"},
}
_FAULT_KEYS = ("kind", "start", "stop", "magnitude")


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """Build a Scenario from parsed TOML (a dict), rejecting unknown keys and wrong types."""
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in _TOP_KEYS:
            if key == "sample_time" and _is_int(value):
                value = float(value)
            _expect_type(key, value, str if key in ("name", "description") else None)
            kwargs[key] = value
        elif key in _TABLES:
            if not isinstance(value, dict):
                raise ScenarioError(f"key '{key}': must be a table ([{key}])")
            for sub, v in value.items():
                if sub not in _TABLES[key]:
                    raise ScenarioError(
                        f"unknown key '{key}.{sub}' (known: {', '.join(_TABLES[key])})"
                    )
                if isinstance(v, list):
                    v = tuple(float(x) if _is_num(x) else x for x in v)
                elif _is_int(v) and sub != "fuel":
                    v = float(v)
                kwargs[_TABLES[key][sub]] = v
        elif key == "fault":
            if not isinstance(value, list):
                raise ScenarioError("key 'fault': must be an array of tables ([[fault]])")
            kwargs["faults"] = tuple(_fault_from_dict(i, f) for i, f in enumerate(value, 1))
        else:
            known = sorted(_TOP_KEYS | set(_TABLES) | {"fault"})
            raise ScenarioError(f"unknown key '{key}' (known: {', '.join(known)})")
    if "name" not in kwargs:
        raise ScenarioError("key 'name': missing (every scenario needs a name)")
    return Scenario(**kwargs)


def _expect_type(key: str, value: Any, typ: type | None) -> None:
    if typ is str and not isinstance(value, str):
        raise ScenarioError(f"key '{key}': must be a string, got {value!r}")


def _fault_from_dict(i: int, f: Any) -> FaultSpec:
    key = f"fault[{i}]"
    if not isinstance(f, dict):
        raise ScenarioError(f"key '{key}': must be a table")
    for k in f:
        if k not in _FAULT_KEYS:
            raise ScenarioError(f"unknown key '{key}.{k}' (known: {', '.join(_FAULT_KEYS)})")
    for k in _FAULT_KEYS:
        if k not in f:
            raise ScenarioError(f"key '{key}.{k}': missing")
    mag = f["magnitude"]
    if _is_int(mag):
        mag = float(mag)
    return FaultSpec(kind=f["kind"], start=f["start"], stop=f["stop"], magnitude=mag)


# --- built-ins ----------------------------------------------------------------------------------

# The paper's Table 1 faults in its windows (1-based 3001-3300 etc. -> 0-based start=3000,
# stop=3300), magnitudes as its multiplying factors.
PAPER = Scenario(
    name="paper",
    description=(
        "The paper's fault test set: 6000 samples of throttle RAS 20..60 deg with the five "
        "Table 1 faults in their sample windows."
    ),
    samples=6000,
    sample_time=SAMPLE_TIME_S,
    seed=1,
    faults=(
        FaultSpec("speed_sensor", 3000, 3300, 0.10),
        FaultSpec("map_sensor", 3600, 3900, 0.20),
        FaultSpec("mat_sensor", 4200, 4500, 0.10),
        FaultSpec("injector", 4800, 5100, 0.20),
        FaultSpec("air_leak", 5400, 5700, 0.20),
    ),
)

# Fault-free training data; another seed than "paper" so training never sees the test excitation.
HEALTHY = Scenario(
    name="healthy",
    description="Fault-free run for training: same length and excitation ranges as paper, seed 2.",
    samples=6000,
    sample_time=SAMPLE_TIME_S,
    seed=2,
)

BUILTIN_SCENARIOS: dict[str, Scenario] = {"paper": PAPER, "healthy": HEALTHY}


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name ("paper", "healthy") or a TOML file by path."""
    key = str(name_or_path)
    if key in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[key]
    path = Path(key)
    if not path.is_file():
        if path.suffix != ".toml" and "/" not in key:
            raise ScenarioError(
                f"unknown scenario {key!r}: built-ins are {', '.join(BUILTIN_SCENARIOS)}, "
                "or give the path of a .toml file"
            )
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: {exc}") from None
