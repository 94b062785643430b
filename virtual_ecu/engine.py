"""Engines for the virtual ECU: the MVEM's parameters and the ECU's sensors, read from TOML.

An engine file names only what differs from parameter Set A (docs/engine-model.md has the
schema and the shipped family); every key is checked, an unknown one is named with its nearest
match, every value must be a finite number in a plausible range. ``load_engine("set_a")`` (or
``None``) is Set A with the scenario's own sensors; the other shipped engines are in
``virtual_ecu/engines/``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diagd.errors import DiagdError
from virtual_ecu.mvem import SET_A, THROTTLE_LAWS, Params
from virtual_ecu.simulate import NO_EXTRA_SENSORS, Sensors

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ENGINE_DIR = Path(__file__).resolve().parent / "engines"


class EngineError(DiagdError):
    """An engine file is missing, unreadable or invalid; the message names the file and key."""


@dataclass(frozen=True)
class Engine:
    name: str
    params: Params = SET_A
    sensors: Sensors = NO_EXTRA_SENSORS
    description: str = ""
    path: str = ""


# group -> key -> (Params or Sensors field, low, high, factor from the file's unit)
_P = "params"
_S = "sensors"
SCHEMA: dict[str, dict[str, tuple[str, str, float, float, float]]] = {
    "ambient": {
        "pressure_bar": (_P, "p_a_bar", 0.5, 1.1, 1.0),
        "temperature_k": (_P, "t_a_k", 230.0, 330.0, 1.0),
    },
    "geometry": {
        "displacement_l": (_P, "v_d_m3", 0.3, 8.0, 1e-3),
        "manifold_volume_l": (_P, "v_i_m3", 0.1, 10.0, 1e-3),
    },
    "throttle": {
        "m_at1": (_P, "m_at1_kg_sqrtk_per_s_bar", 0.5, 60.0, 1.0),
        "alpha0_deg": (_P, "alpha0_deg", 0.0, 20.0, 1.0),
        "alpha_gain": (_P, "alpha_gain", 0.05, 2.0, 1.0),
        "exponent": (_P, "throttle_exponent", 0.2, 5.0, 1.0),
    },
    "inertia": {"inertia_kg_m2": (_P, "inertia_kg_m2", 0.01, 10.0, 1.0)},
    "friction": {
        "a0_kw_per_krpm": (_P, "fric_a0_kw_per_krpm", 0.0, 20.0, 1.0),
        "a1_kw_per_krpm2": (_P, "fric_a1_kw_per_krpm2", 0.0, 5.0, 1.0),
        "a2_kw_per_krpm3": (_P, "fric_a2_kw_per_krpm3", 0.0, 1.0, 1.0),
    },
    "pumping": {
        "b0_kw_per_krpm_bar": (_P, "pump_b0_kw_per_krpm_bar", -10.0, 0.0, 1.0),
        "b1_kw_per_krpm2_bar": (_P, "pump_b1_kw_per_krpm2_bar", 0.0, 5.0, 1.0),
    },
    "load": {"kb_kw_per_krpm3": (_P, "load_kb_kw_per_krpm3", 0.01, 5.0, 1.0)},
    "volumetric_efficiency": {
        "s_i": (_P, "s_i", 0.5, 1.3, 1.0),
        "y_i_bar": (_P, "y_i_bar", 0.0, 0.3, 1.0),
    },
    "sensors": {
        "mat_lag_s": (_S, "mat_lag_s", 0.0, 10.0, 1.0),
        "map_lag_s": (_S, "map_lag_s", 0.0, 1.0, 1.0),
        "speed_lag_s": (_S, "speed_lag_s", 0.0, 1.0, 1.0),
        "noise_rel_sd": (_S, "noise_rel_sd", 0.0, 0.05, 1.0),
        "map_quant_kpa": (_S, "map_quant_kpa", 0.0, 10.0, 1.0),
        "mat_quant_k": (_S, "mat_quant_k", 0.0, 5.0, 1.0),
        "speed_quant_rpm": (_S, "speed_quant_rpm", 0.0, 100.0, 1.0),
    },
}
TOP_KEYS = ("name", "description", *SCHEMA)


def shipped_engines() -> dict[str, Path]:
    """The engine files shipped with the virtual ECU, by name (file stem)."""
    return {p.stem: p for p in sorted(ENGINE_DIR.glob("*.toml"))}


def _nearest(word: str, choices) -> str:
    near = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {near[0]!r}?)" if near else ""


def load_engine(spec: str | Path | None) -> Engine:
    """Set A for None or ``"set_a"``, a shipped engine by name, or a TOML file.

    :raises EngineError: the file is missing or invalid (one line naming file and key)."""
    if spec is None or str(spec) == "set_a":
        return Engine("set_a", description="parameter Set A (Hendricks), the default")
    shipped = shipped_engines()
    path = shipped.get(str(spec), Path(spec))
    if not path.is_file():
        raise EngineError(
            f"engine {spec!r}: no such file or shipped engine (shipped: {', '.join(shipped)})"
        )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise EngineError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise EngineError(f"{path}: not valid TOML ({exc})") from None
    return engine_from_dict(data, where=str(path), default_name=path.stem)


def engine_from_dict(data: dict[str, Any], *, where: str, default_name: str = "engine") -> Engine:
    """An Engine from parsed TOML; every key and value checked (:raises EngineError:)."""
    params: dict[str, Any] = {}
    sensors: dict[str, Any] = {}
    for key, value in data.items():
        if key not in TOP_KEYS:
            raise EngineError(f"{where}: unknown key {key!r}{_nearest(key, TOP_KEYS)}")
        if key in ("name", "description"):
            if not isinstance(value, str):
                raise EngineError(f"{where}: {key} must be a string")
            continue
        if not isinstance(value, dict):
            raise EngineError(f"{where}: [{key}] must be a table")
        for sub, v in value.items():
            if key == "throttle" and sub == "law":
                if v not in THROTTLE_LAWS:
                    raise EngineError(
                        f"{where}: throttle.law must be one of {', '.join(THROTTLE_LAWS)}, "
                        f"not {v!r}"
                    )
                params["throttle_law"] = v
                continue
            if sub not in SCHEMA[key]:
                raise EngineError(f"{where}: unknown key {key}.{sub}{_nearest(sub, SCHEMA[key])}")
            target, field, lo, hi, factor = SCHEMA[key][sub]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise EngineError(f"{where}: {key}.{sub} must be a finite number, not {v!r}")
            if not lo <= v <= hi:
                raise EngineError(f"{where}: {key}.{sub} = {v} outside {lo:g}..{hi:g}")
            (params if target == _P else sensors)[field] = float(v) * factor
    return Engine(
        name=str(data.get("name", default_name)),
        params=dataclasses.replace(SET_A, **params),
        sensors=dataclasses.replace(NO_EXTRA_SENSORS, **sensors),
        description=str(data.get("description", "")),
        path=where,
    )


__all__ = ["Engine", "EngineError", "load_engine", "shipped_engines", "SCHEMA"]
