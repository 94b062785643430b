"""The DBC layout of the two ECM frames, compiled for the fast decoders.

For ``ECM_AirPath`` and ``ECM_Actuation``: each physical signal's scale, offset, effective
plausible range (DBC min/max intersected with the plausibility limits) and byte offset, as a
``struct`` unpacker for the streaming path and a numpy structured dtype for the batch path.
Only byte-aligned little-endian integer signals of 8/16/32 bits are handled (what engine.dbc
uses); anything else is a DbcError, not a silent mis-decode.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, require_messages
from diagd.errors import DbcError
from diagd.schema import SIGNAL_OF_FIELD

_SAMPLE_FIELDS_OF_FRAME: dict[str, tuple[str, ...]] = {
    "ECM_AirPath": ("map_kpa", "mat_degc", "speed_rpm"),
    "ECM_Actuation": ("throttle_deg", "fuel_gps"),
}


class Signal(NamedTuple):
    """One physical signal of a frame, as the fast decoders read it."""

    field: str  # Sample field name
    name: str  # DBC signal name
    unit: str
    scale: float
    offset: float
    low: float  # effective plausible range (DBC min/max ∩ plausibility limits)
    high: float
    byte_offset: int
    np_format: str  # numpy dtype string, little-endian


class FrameLayout(NamedTuple):
    """One frame's ID, length, E2E data ID and compiled signal readers."""

    frame_id: int
    name: str
    length: int
    data_id: int
    signals: tuple[Signal, ...]
    unpack: Any  # struct.Struct.unpack of the signals' raw values, in signals order
    np_dtype: np.dtype
    conv: tuple[tuple[float, float, float, float], ...]  # (scale, offset, low, high) per signal
    values: Any  # data -> physical values tuple, or None when one is implausible (hot path)


def frame_spec(db, name: str, data_id: int) -> dict[str, Any]:
    """What the fast decoders read of a message, as plain data (JSON-able: the DBC layout
    cache stores it, :mod:`diagd.can.dbc_cache`); DbcError if it can't be compiled.

    The fast decoders handle byte-aligned little-endian integer signals of 8/16/32 bits, which
    is what engine.dbc uses; anything else would need cantools' general decoder.
    """
    msg = db.get_message_by_name(name)
    sigs: list[dict[str, Any]] = []
    for fname in _SAMPLE_FIELDS_OF_FRAME[name]:
        sname = SIGNAL_OF_FIELD[fname]
        try:
            s = msg.get_signal_by_name(sname)
        except KeyError:
            raise DbcError(f"message {name} has no signal {sname}") from None
        if (
            s.byte_order != "little_endian"
            or s.start % 8
            or s.length not in (8, 16, 32)
            or s.is_float
            or s.start + s.length > 8 * msg.length
            or s.is_multiplexer
            or s.multiplexer_ids
        ):
            raise DbcError(
                f"signal {name}.{sname} is not a byte-aligned little-endian integer of 8/16/32 "
                "bits; the fast decoder cannot handle it"
            )
        kind = "i" if s.is_signed else "u"
        sigs.append(
            {
                "field": fname,
                "name": sname,
                "unit": s.unit or "",
                "scale": s.scale,  # int or float, as cantools gives it (kept by JSON)
                "offset": s.offset,
                "minimum": s.minimum,  # None: no DBC limit
                "maximum": s.maximum,
                "byte_offset": s.start // 8,
                "np_format": f"<{kind}{s.length // 8}",
            }
        )
    return {
        "frame_id": msg.frame_id,
        "name": name,
        "length": msg.length,
        "data_id": data_id,
        "signals": sigs,
    }


def layout_of(
    spec: Mapping[str, Any], limits: Mapping[str, tuple[float, float] | None]
) -> FrameLayout:
    """The compiled layout of a :func:`frame_spec`, its ranges narrowed by ``limits``."""
    name, length = spec["name"], spec["length"]
    sigs: list[Signal] = []
    for d in spec["signals"]:
        fname = d["field"]
        lo = -math.inf if d["minimum"] is None else float(d["minimum"])
        hi = math.inf if d["maximum"] is None else float(d["maximum"])
        lim = limits.get(fname)
        if lim is not None:
            lo, hi = max(lo, float(lim[0])), min(hi, float(lim[1]))
        sigs.append(
            Signal(
                field=fname,
                name=d["name"],
                unit=d["unit"],
                scale=d["scale"],
                offset=d["offset"],
                low=lo,
                high=hi,
                byte_offset=d["byte_offset"],
                np_format=d["np_format"],
            )
        )
    fmt = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h"}
    fmt.update({(32, False): "I", (32, True): "i"})
    # struct format with explicit pad bytes between signals, signals in byte order
    order = sorted(range(len(sigs)), key=lambda k: sigs[k].byte_offset)
    parts, pos = ["<"], 0
    for k in order:
        s = sigs[k]
        size = int(s.np_format[2:])
        if s.byte_offset < pos:
            raise DbcError(f"signals of {name} overlap")
        if s.byte_offset > pos:
            parts.append(f"{s.byte_offset - pos}x")
        parts.append(fmt[(size * 8, s.np_format[1] == "i")])
        pos = s.byte_offset + size
    if pos < length:
        parts.append(f"{length - pos}x")
    st = struct.Struct("".join(parts))
    if order != sorted(order):
        raise DbcError(f"signals of {name} are not in byte order in the DBC")
    dtype = np.dtype(
        {
            "names": [s.field for s in sigs],
            "formats": [s.np_format for s in sigs],
            "offsets": [s.byte_offset for s in sigs],
            "itemsize": length,
        }
    )
    return FrameLayout(
        frame_id=spec["frame_id"],
        name=name,
        length=length,
        data_id=spec["data_id"],
        signals=tuple(sigs),
        unpack=st.unpack,
        np_dtype=dtype,
        conv=tuple((s.scale, s.offset, s.low, s.high) for s in sigs),
        values=_values_function(st.unpack, tuple((s.scale, s.offset, s.low, s.high) for s in sigs)),
    )


def compile_layout(
    db, name: str, data_id: int, limits: Mapping[str, tuple[float, float] | None]
) -> FrameLayout:
    """Struct/numpy layout of a message's physical signals; DbcError if it can't be compiled."""
    return layout_of(frame_spec(db, name, data_id), limits)


def _values_function(unpack, conv):
    """data -> scaled values, or None if any is outside its range; unrolled for 2 and 3 signals."""
    if len(conv) == 3:
        (a0, b0, lo0, hi0), (a1, b1, lo1, hi1), (a2, b2, lo2, hi2) = conv

        def values3(data):
            r0, r1, r2 = unpack(data)
            v0, v1, v2 = r0 * a0 + b0, r1 * a1 + b1, r2 * a2 + b2
            if lo0 <= v0 <= hi0 and lo1 <= v1 <= hi1 and lo2 <= v2 <= hi2:
                return v0, v1, v2
            return None

        return values3
    if len(conv) == 2:
        (a0, b0, lo0, hi0), (a1, b1, lo1, hi1) = conv

        def values2(data):
            r0, r1 = unpack(data)
            v0, v1 = r0 * a0 + b0, r1 * a1 + b1
            if lo0 <= v0 <= hi0 and lo1 <= v1 <= hi1:
                return v0, v1
            return None

        return values2

    def values_n(data):
        out = []
        for (a, b, lo, hi), r in zip(conv, unpack(data), strict=True):
            v = r * a + b
            if not lo <= v <= hi:
                return None
            out.append(v)
        return tuple(out)


def frame_specs(db) -> list[dict[str, Any]]:
    """The :func:`frame_spec` of ECM_AirPath and ECM_Actuation, checked as
    :func:`compile_layouts` checks them (the same DbcError, in the same order)."""
    require_messages(db, ("ECM_AirPath", "ECM_Actuation"))
    profiles = e2e_profiles(db)
    specs = []
    for fid, name in ((AIRPATH_ID, "ECM_AirPath"), (ACTUATION_ID, "ECM_Actuation")):
        if fid not in profiles:
            raise DbcError(f"message {name} (0x{fid:03X}) has no E2E profile P02 in the DBC")
        if not 0 <= profiles[fid].data_id <= 0xFF:
            raise DbcError(f"E2E_DataID of {name} must be 0..255 for profile 2")
        spec = frame_spec(db, name, profiles[fid].data_id)
        layout_of(spec, {})  # its own checks (overlap, order) before the ID's, as ever
        if spec["frame_id"] != fid:
            raise DbcError(f"message {name} has ID 0x{spec['frame_id']:X}, not 0x{fid:X}")
        specs.append(spec)
    return specs


def layouts_from_specs(
    specs: list[dict[str, Any]], limits: Mapping[str, tuple[float, float] | None]
) -> dict[int, FrameLayout]:
    """Frame ID -> layout, from :func:`frame_specs` (or the DBC layout cache's copy of them)."""
    return {spec["frame_id"]: layout_of(spec, limits) for spec in specs}


def compile_layouts(db, limits: Mapping[str, tuple[float, float] | None]) -> dict[int, FrameLayout]:
    """Frame ID -> layout of ECM_AirPath and ECM_Actuation; DbcError when the DBC does not fit.

    ``db`` may be a :class:`diagd.can.dbc_cache.CachedDatabase`: its ``frame_specs`` come from
    the cache without parsing the DBC (or are derived once and stored)."""
    own = getattr(type(db), "frame_specs", None)
    specs = own(db) if own is not None else frame_specs(db)
    return layouts_from_specs(specs, limits)


__all__ = [
    "FrameLayout",
    "Signal",
    "compile_layout",
    "compile_layouts",
    "frame_spec",
    "frame_specs",
    "layout_of",
    "layouts_from_specs",
]
