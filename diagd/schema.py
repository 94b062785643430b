"""Names shared across modules: fault kinds, residual channels and the physical sample fields.

Orders here are contracts: the classifier's five outputs follow FAULTS (the columns of the
paper's target matrix, Figure 10), residual vectors follow CHANNELS (the --trace columns).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

# Classifier output order = paper Figure 10 columns (speed, pressure, temperature, fuel, leak).
FAULTS: tuple[str, ...] = ("speed_sensor", "map_sensor", "mat_sensor", "injector", "air_leak")
NO_FAULT = "none"

# Residual channel order, as in the --trace CSV (res_speed, res_pressure, res_temperature).
CHANNELS: tuple[str, ...] = ("speed", "pressure", "temperature")

# Physical sample fields as they cross module boundaries (units in the names).
MEASURED_FIELDS: tuple[str, ...] = ("speed_rpm", "map_kpa", "mat_degc")  # CHANNELS order
INPUT_FIELDS: tuple[str, ...] = ("throttle_deg", "fuel_gps")

# DBC signal name for each field.
SIGNAL_OF_FIELD: dict[str, str] = {
    "map_kpa": "ManifoldPressure",
    "mat_degc": "ManifoldTemperature",
    "speed_rpm": "EngineSpeed",
    "throttle_deg": "ThrottleAngle",
    "fuel_gps": "FuelMassFlow",
}

TRUTH_COLUMNS: tuple[str, ...] = ("sample", "time_s", "fault", "magnitude")
TRACE_COLUMNS: tuple[str, ...] = (
    "sample",
    "time_s",
    "res_speed",
    "res_pressure",
    "res_temperature",
    "res_combined",
    "detected",
    "fault",
    "confidence",
)
# Columns after TRACE_COLUMNS (added later, so older readers that take the first nine still
# work): seconds since the log's first frame (the truth CSV's base) and the filtered residuals
# in physical units (rpm, kPa, K).
TRACE_EXTRA_COLUMNS: tuple[str, ...] = ("elapsed_s", "res_speed_rpm", "res_map_kpa", "res_mat_k")
TRACE_HEADER: tuple[str, ...] = TRACE_COLUMNS + TRACE_EXTRA_COLUMNS
# Physical unit of each residual channel (CHANNELS order): a temperature difference is in K.
RESIDUAL_UNITS: tuple[str, ...] = ("rpm", "kPa", "K")

SAMPLE_TIME_S = 0.02


@dataclass(frozen=True, slots=True)
class Sample:
    """One 20 ms sample as decoded from an ECM_AirPath + ECM_Actuation pair."""

    time_s: float  # timestamp of the sample's last frame, s
    counter: int  # E2E alive counter 0..15
    map_kpa: float
    mat_degc: float
    speed_rpm: float
    throttle_deg: float
    fuel_gps: float


@dataclass(frozen=True, slots=True)
class AmbientSample(Sample):
    """A Sample with the vehicle's ambient (barometric) pressure, kPa, and ambient temperature,
    degC: what a signal map's ``ambient_kpa`` and ``ambient_degc`` roles read (NaN: not read; a
    model trained with the ambient refers the manifold pressure and temperature to its
    training ambient by them)."""

    ambient_kpa: float = math.nan
    ambient_degc: float = math.nan


@dataclass(frozen=True, slots=True)
class Verdict:
    """What the diagnosis core says about one sample (online `step` and batch replay alike)."""

    sample: int  # 0-based sample index since the diagnoser started
    time_s: float
    residuals: tuple[float, float, float]  # filtered, scaled residuals, CHANNELS order
    combined: float  # combined residual (paper eq. 9) of the filtered residuals
    detected: bool  # a fault is detected at this sample
    fault: str  # isolated fault: a FAULTS member, or NO_FAULT
    confidence: float  # filtered classifier output of `fault`, 0..1 (0 when NO_FAULT)
    class_outputs: tuple[float, ...] = ()  # filtered classifier outputs, FAULTS order
    warming_up: bool = False  # model still settling after (re)start: no verdict is trusted


def slots_constructor(cls):
    """A constructor of the frozen, slotted dataclass ``cls`` taking its fields in order.

    The frozen ``__init__`` sets each slot through ``object.__setattr__``; setting them
    through the slot descriptors gives the same object (equal, same hash and repr, as frozen)
    in under half the time: a replay makes one Sample per 20 ms of log, the compiled step one
    Verdict per sample (1.7 -> 0.7 us). Generated the way dataclasses generate ``__init__``.
    Falls back to ``cls`` itself if a field is not a slot.
    """
    names = [f.name for f in fields(cls)]
    if not all(type(cls.__dict__.get(n)).__name__ == "member_descriptor" for n in names):
        return cls
    env = {f"_set{i}": cls.__dict__[n].__set__ for i, n in enumerate(names)}
    env.update(_new=object.__new__, _cls=cls)
    body = "".join(f"    _set{i}(o, {n})\n" for i, n in enumerate(names))
    exec(f"def make({', '.join(names)}):\n    o = _new(_cls)\n{body}    return o\n", env)
    make = env["make"]
    make.__doc__ = f"{cls.__name__}({', '.join(names)}), built through its slots."
    return make
