"""The settings of a model file's JSON description, checked key by key (no I/O).

``_check_meta`` raises ``_Bad`` naming the setting and what is wrong; ``diagd.diagnosis.modelfile``
turns that into a ModelFileError with the file's name. Array shapes and values are checked
there, against the specs these settings call for.
"""

from __future__ import annotations

import math
import re
from typing import Any

from diagd.diagnosis.ambient import AMBIENT_DEGC_RANGE, AMBIENT_KPA_RANGE
from diagd.diagnosis.calibration import RANGES
from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import MAX_CONFIRM_SAMPLES
from diagd.diagnosis.envelope import ThresholdEnvelope
from diagd.diagnosis.inputfilters import TAU_MAX_SAMPLES
from diagd.diagnosis.model import INPUTS, ModelConfig
from diagd.schema import CHANNELS

MAX_NODES = 4096  # Gaussian nodes per network (model and classifier)
MAX_LAG = 50  # samples (1 s at 50 Hz)
MAX_WARMUP = 100_000
MAX_ABS_SIGNAL = 1e9  # physical scaling bounds
MIN_SPAN = 1e-6

# Ranges (both ends included) of settings a tester may also change over UDS: the same table.
LIMITS: dict[str, tuple[float, float]] = {
    "filter_x": RANGES["detection.filter_x"],
    "combined": RANGES["detection.combined_threshold"],
    "channel_threshold": RANGES["detection.combined_threshold"],
    "isolation_threshold": RANGES["isolation.threshold"],
    "sample_time_s": (1e-4, 10.0),
}

_HEX64 = re.compile(r"[0-9a-f]{64}")
_TOP_KEYS = set(
    "format format_version diagd_version preset dbc_sha256 npz_sha256 scaling model detector "  # noqa: SIM905
    "classifier class_filter_x warmup_samples info signals ambient envelope".split()
)


class _Bad(Exception):
    """A setting or array that fails its check: ``key`` and what is wrong."""

    def __init__(self, key: str, msg: str) -> None:
        super().__init__(f"{key}: {msg}")


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _finite_everywhere(v: Any, key: str) -> None:
    """Every number in ``v`` finite (json.loads turns NaN, Infinity and 1e999 into floats)."""
    if isinstance(v, float):
        if not math.isfinite(v):
            raise _Bad(key, f"not a finite number ({v!r})")
    elif isinstance(v, dict):
        for k, x in v.items():
            _finite_everywhere(x, f"{key}.{k}" if key else str(k))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _finite_everywhere(x, f"{key}[{i}]")


def _number(d: dict, key: str, path: str, lo: float, hi: float, lo_open: bool = False) -> float:
    v = d[key]
    x = float(v) if type(v) in (int, float) else math.nan
    if not (math.isfinite(x) and (lo < x if lo_open else lo <= x) and x <= hi):
        what = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise _Bad(f"{path}{key}", f"must be {what}, got {_show(v)}")
    return x


def _integer(d: dict, key: str, path: str, lo: int, hi: int) -> int:
    v = d[key]
    if type(v) is not int or not lo <= v <= hi:
        raise _Bad(f"{path}{key}", f"must be an integer in {lo}..{hi}, got {_show(v)}")
    return v


def _choice(d: dict, key: str, path: str, choices: tuple) -> None:
    v = d[key]
    if type(v) not in {type(c) for c in choices} or v not in choices:
        raise _Bad(f"{path}{key}", f"must be one of {', '.join(map(str, choices))}, got {_show(v)}")


def _text(d: dict, key: str, path: str) -> None:
    if type(d[key]) is not str or len(d[key]) > 64:
        raise _Bad(f"{path}{key}", f"must be a string of <= 64 characters, got {_show(d[key])}")


def _numbers(d: dict, key: str, path: str, n: int, lo: float, hi: float, lo_open=False) -> list:
    v = d[key]
    if type(v) is not list or len(v) != n:
        raise _Bad(f"{path}{key}", f"must be a list of {n} numbers, got {_show(v)}")
    items = {f"{key}[{i}]": x for i, x in enumerate(v)}
    return [_number(items, k, path, lo, hi, lo_open) for k in items]


def _section(meta: dict, key: str, required: set, optional: set) -> dict:
    d = meta[key]
    if type(d) is not dict:
        raise _Bad(key, f"must be an object, got {_show(d)}")
    for k in sorted(required - d.keys()):
        raise _Bad(f"{key}.{k}", "missing")
    for k in sorted(d.keys() - required - optional):
        raise _Bad(f"{key}.{k}", "unknown setting")
    return d


def _lags(d: dict, key: str, lo: int) -> list[list[int]]:
    v = d[key]
    if type(v) is not list or len(v) != len(CHANNELS):
        raise _Bad(f"model.{key}", f"must be {len(CHANNELS)} lists of lags, got {_show(v)}")
    for c, lags in enumerate(v):
        if (
            type(lags) is not list
            or len(lags) > MAX_LAG + 1
            or len(set(map(repr, lags))) < len(lags)
        ):
            raise _Bad(f"model.{key}[{c}]", f"must be distinct lags, at most {MAX_LAG + 1}")
        items = {f"[{i}]": lag for i, lag in enumerate(lags)}
        for k in items:
            _integer(items, k, f"model.{key}[{c}]", lo, MAX_LAG)
    return v


_BOOL = (_choice, (False, True))
_POS = (_number, 0.0, 1e6, True)
# Settings shared by the engine model's and the classifier's networks, then each one's own.
_NET_RULES = {
    "n_centres": (_integer, 1, MAX_NODES),
    "p": (_integer, 1, MAX_NODES),
    "width_scale": _POS,
    "mu": (_number, 0.0, 1.0, True),
    "delta": (_number, 0.0, 1e300, True),
    "w0": (_number, -1e12, 1e12),
    "solver": (_choice, ("rls", "batch")),
    "seed": (_integer, 0, 2**63 - 1),
    "bias": _BOOL,
}
_MODEL_RULES = {
    **_NET_RULES,
    "form": (_choice, ("absolute", "incremental")),
    "shared": _BOOL,
    "linear": _BOOL,
}
_CLASSIFIER_RULES = {
    **_NET_RULES,
    "threshold": (_number, *LIMITS["isolation_threshold"]),
    "inputs": (_choice, ("residuals", "direction")),
    "min_norm": (_number, 0.0, 1e6),
    "min_width": (_number, 0.0, 1e6),
}


def _apply(d: dict, path: str, rules: dict) -> None:
    for key, (check, *args) in rules.items():
        check(d, key, path, *args)


def _reads(d: dict, key: str, n: int) -> list[list[int]] | None:
    """model.u_inputs / y_channels: per channel, distinct indices into INPUTS / CHANNELS."""
    v = d.get(key)
    if v is None:
        return None
    if type(v) is not list or len(v) != len(CHANNELS):
        raise _Bad(f"model.{key}", f"must be {len(CHANNELS)} lists of indices, got {_show(v)}")
    for c, idx in enumerate(v):
        if type(idx) is not list or len(set(map(repr, idx))) < len(idx):
            raise _Bad(f"model.{key}[{c}]", f"must be distinct indices in 0..{n - 1}")
        items = {f"[{i}]": j for i, j in enumerate(idx)}
        for k in items:
            _integer(items, k, f"model.{key}[{c}]", 0, n - 1)
    return v


def _filters(d: dict) -> int:
    """model.u_filters: [input index, time constant in samples] pairs; how many."""
    v = d.get("u_filters", [])
    if type(v) is not list or len(v) > 8:
        raise _Bad("model.u_filters", f"must be up to 8 [input, tau] pairs, got {_show(v)}")
    for i, pair in enumerate(v):
        where = f"model.u_filters[{i}]"
        if type(pair) is not list or len(pair) != 2:
            raise _Bad(where, f"must be [input index, tau in samples], got {_show(pair)}")
        _integer({"[0]": pair[0]}, "[0]", where, 0, len(INPUTS) - 1)
        _number({"[1]": pair[1]}, "[1]", where, 0.0, TAU_MAX_SAMPLES, lo_open=True)
    return len(v)


def _check_model(meta: dict) -> None:
    defaults = ModelConfig().to_dict()
    optional = set(defaults) | {"u_inputs", "y_channels", "u_filters"}
    d = {**defaults, **_section(meta, "model", {"u_lags", "y_lags"}, optional)}
    _apply(d, "model.", _MODEL_RULES)
    if type(d["extra"]) is not dict:
        raise _Bad("model.extra", f"must be an object, got {_show(d['extra'])}")
    u, y = _lags(d, "u_lags", 0), _lags(d, "y_lags", 1)
    n_in = len(INPUTS) + _filters(d)
    u_in = _reads(d, "u_inputs", n_in) or [list(range(n_in))] * len(CHANNELS)
    y_in = _reads(d, "y_channels", len(CHANNELS)) or [list(range(len(CHANNELS)))] * len(CHANNELS)
    if not any(y[c] and y_in[c] for c in range(len(CHANNELS))):
        raise _Bad("model.y_lags", "needs at least one output lag")
    for c in range(len(CHANNELS)):
        if not (u[c] and u_in[c]) and not (y[c] and y_in[c]):
            raise _Bad(f"model.u_lags[{c}]", "channel has neither input nor output lags")
    if d["shared"] and (
        len({tuple(sorted(r)) for r in u_in}) != 1 or len({tuple(sorted(r)) for r in y_in}) != 1
    ):
        raise _Bad("model.shared", "a shared network needs the same inputs for every channel")
    if (
        d["shared"]
        and len({(tuple(sorted(a)), tuple(sorted(b))) for a, b in zip(u, y, strict=True)}) != 1
    ):
        raise _Bad("model.shared", "a shared network needs the same lags for every channel")


def _check_classifier(meta: dict) -> None:
    if meta.get("classifier") is None:
        return
    defaults = FaultClassifier().settings()
    d = {**defaults, **_section(meta, "classifier", set(), set(defaults))}
    _apply(d, "classifier.", _CLASSIFIER_RULES)
    if d["input_scale"] is not None:
        _numbers(d, "input_scale", "classifier.", len(CHANNELS), *_POS[1:])


def _check_meta(meta: dict) -> None:
    """Every setting of a parsed model description: type, range, finiteness (raises _Bad)."""
    _finite_everywhere(meta, "")
    required = _TOP_KEYS - {"classifier", "info", "signals", "ambient", "envelope"}
    if meta.get("signals") is not None and type(meta["signals"]) is not dict:
        raise _Bad("signals", "must be the signal map (a table) or null (engine.dbc's)")
    if meta["format_version"] >= 2:
        required = required | {"json_sha256"}
    for k in sorted(required - meta.keys()):
        raise _Bad(k, "missing")
    for k in sorted(meta.keys() - _TOP_KEYS - required):
        raise _Bad(k, "unknown key")
    for k in ("dbc_sha256", "npz_sha256") + (("json_sha256",) if "json_sha256" in meta else ()):
        if type(meta[k]) is not str or not _HEX64.fullmatch(meta[k]):
            raise _Bad(k, f"must be 64 lowercase hex digits, got {_show(meta[k])}")
    _text(meta, "preset", "")
    _text(meta, "diagd_version", "")
    _integer(meta, "warmup_samples", "", 0, MAX_WARMUP)
    _number(meta, "class_filter_x", "", *LIMITS["filter_x"])
    s = _section(meta, "scaling", {"u_lo", "u_hi", "y_lo", "y_hi"}, set())
    for lo_k, hi_k, n in (("u_lo", "u_hi", 2), ("y_lo", "y_hi", len(CHANNELS))):
        lo = _numbers(s, lo_k, "scaling.", n, -MAX_ABS_SIGNAL, MAX_ABS_SIGNAL)
        hi = _numbers(s, hi_k, "scaling.", n, -MAX_ABS_SIGNAL, MAX_ABS_SIGNAL)
        for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
            if not b - a >= MIN_SPAN:
                raise _Bad(f"scaling.{hi_k}[{i}]", f"must exceed {lo_k}[{i}] by {MIN_SPAN:g}")
    d = _section(meta, "detector", {"filter_x", "hi", "lo", "combined"}, {"confirm_samples"})
    _number(d, "filter_x", "detector.", *LIMITS["filter_x"])
    if "confirm_samples" in d:
        _integer(d, "confirm_samples", "detector.", 1, MAX_CONFIRM_SAMPLES)
    _numbers(d, "hi", "detector.", len(CHANNELS), *LIMITS["channel_threshold"])
    _numbers(d, "lo", "detector.", len(CHANNELS), *LIMITS["channel_threshold"])
    _number(d, "combined", "detector.", *LIMITS["combined"])
    _check_model(meta)
    _check_classifier(meta)
    if meta.get("ambient") is not None:
        a = _section(
            meta,
            "ambient",
            {"map_zero_kpa", "range_hold_s"},
            {"ref_kpa", "ref_degc", "map_temperature_exponent"},
        )
        if "ref_kpa" not in a and "ref_degc" not in a:
            raise _Bad("ambient", "needs ref_kpa, ref_degc or both")
        if "ref_kpa" in a:
            _number(a, "ref_kpa", "ambient.", *AMBIENT_KPA_RANGE)
        if "ref_degc" in a:
            _number(a, "ref_degc", "ambient.", *AMBIENT_DEGC_RANGE)
        if "map_temperature_exponent" in a:
            _number(a, "map_temperature_exponent", "ambient.", 0.0, 1.0)
        _number(a, "map_zero_kpa", "ambient.", 0.0, AMBIENT_KPA_RANGE[0] - 1e-9)
        _number(a, "range_hold_s", "ambient.", 0.0, 60.0)
    if meta.get("envelope") is not None:
        env = _section(meta, "envelope", {"bins", "factors"}, {"descriptor", "hold_above_s"})
        _integer(env, "bins", "envelope.", 1, 20)
        if "hold_above_s" in env:
            _number(env, "hold_above_s", "envelope.", 0.0, 60.0)
        try:
            ThresholdEnvelope.from_dict(env)
        except (ValueError, TypeError) as exc:
            raise _Bad("envelope", str(exc)) from None
    info = meta.get("info")
    if info is not None:
        if type(info) is not dict:
            raise _Bad("info", f"must be an object, got {_show(info)}")
        if info.get("sample_time_s") is not None:
            _number(info, "sample_time_s", "info.", *LIMITS["sample_time_s"])
