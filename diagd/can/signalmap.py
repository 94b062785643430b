"""The signal map: which of a vehicle's DBC signals are the model's outputs and inputs.

A signal map is a TOML file (schema in docs/vehicles.md) naming, for each role (``speed_rpm``,
``map_kpa``, ``mat_degc`` outputs; ``throttle_deg``, optional ``fuel_gps``, ``ambient_kpa``,
``ambient_degc`` inputs), a DBC message and signal, with ``scale``/``offset`` from the DBC's
physical value to the role's unit (physical = decoded x scale + offset). Per message it may name
an alive counter, a CRC or checksum and the age after which a value counts as missing; ``[tx]``
moves diagd's own frames and ``[uds]`` its diagnostic IDs off the vehicle's.

:class:`SignalMap` is plain data: :func:`parse_signal_map` builds it from a dict (TOML or a
model file's copy) and checks what can be checked without a DBC; :meth:`SignalMap.check_against`
checks it against a cantools database and names the nearest matches of anything unknown. The
shipped map ``dbc/engine.signals.toml`` describes ``engine.dbc`` and is the default.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from diagd.errors import DiagdError
from diagd.resources import default_dbc_path

OUTPUT_ROLES: tuple[str, ...] = ("speed_rpm", "map_kpa", "mat_degc")  # schema.MEASURED_FIELDS
INPUT_ROLES: tuple[str, ...] = ("throttle_deg", "fuel_gps", "ambient_kpa", "ambient_degc")
REQUIRED_ROLES: tuple[str, ...] = (*OUTPUT_ROLES, "throttle_deg")
CRC_KINDS: tuple[str, ...] = ("autosar-p2", "xor8")
SAMPLE_TIME_RANGE_S = (0.01, 0.1)
SIGNALS_NAME = "engine.signals.toml"

# diagd's defaults, used where neither the map nor the command line gives an ID
DEFAULT_TX = {"dtc_id": 0x6F0, "residuals_id": 0x6F1, "status_id": 0x6F2}
DEFAULT_UDS = {"physical_rx": 0x7E1, "physical_tx": 0x7E9, "functional_rx": 0x7DF}


# diagd's own messages as engine.dbc declares them, by [tx]/[uds] key: no collision
DIAGD_OWN: dict[str, str] = {
    "dtc_id": "DIAG_DTC",
    "residuals_id": "DIAG_Residuals",
    "status_id": "DIAG_Status",
    "physical_rx": "UDS_PhysicalRequest",
    "physical_tx": "UDS_Response",
    "functional_rx": "UDS_FunctionalRequest",
}


class SignalMapError(DiagdError):
    """A signal map that cannot be read or does not fit its DBC; the message names the key."""


class SignalRef(NamedTuple):
    """One mapped signal: physical value in the role's unit = DBC value x scale + offset."""

    message: str
    signal: str
    scale: float = 1.0
    offset: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"message": self.message, "signal": self.signal}
        if self.scale != 1.0:
            d["scale"] = self.scale
        if self.offset != 0.0:
            d["offset"] = self.offset
        return d


class CrcSpec(NamedTuple):
    """A message's protection: AUTOSAR E2E profile 2 (byte 0 CRC, counter in byte 1's low
    nibble; one data ID, or 16 chosen by the counter) or an XOR of all other bytes (``xor8``)."""

    kind: str
    data_id: tuple[int, ...] = ()  # autosar-p2: 1 or 16 data IDs
    signal: str | None = None  # xor8: the checksum signal (one whole byte)

    def data_id_for(self, counter: int) -> int:
        return self.data_id[0] if len(self.data_id) == 1 else self.data_id[counter & 0x0F]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "autosar-p2":
            d["data_id"] = self.data_id[0] if len(self.data_id) == 1 else list(self.data_id)
        if self.signal is not None:
            d["signal"] = self.signal
        return d


class MessageChecks(NamedTuple):
    """Optional per-message checks: alive counter, CRC/checksum, largest age of a value, s."""

    counter: str | None = None
    crc: CrcSpec | None = None
    max_age_s: float | None = None  # None: 3 message periods

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        if self.counter is not None:
            d["counter"] = self.counter
        if self.crc is not None:
            d["crc"] = self.crc.to_dict()
        if self.max_age_s is not None:
            d["max_age_s"] = self.max_age_s
        return d


@dataclass(frozen=True)
class SignalMap:
    """A parsed signal map (see the module docstring); ``source`` names where it came from."""

    sample_time_s: float
    outputs: Mapping[str, SignalRef]
    inputs: Mapping[str, SignalRef]
    messages: Mapping[str, MessageChecks] = field(default_factory=dict)
    tx: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_TX))
    uds: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_UDS))
    source: str = "<dict>"

    @property
    def roles(self) -> dict[str, SignalRef]:
        """Every mapped role -> its signal, outputs first."""
        return {**self.outputs, **self.inputs}

    @property
    def message_names(self) -> tuple[str, ...]:
        """The messages the map reads, in order of first mention."""
        seen: dict[str, None] = {}
        for ref in self.roles.values():
            seen.setdefault(ref.message)
        return tuple(seen)

    def checks(self, message: str) -> MessageChecks:
        return self.messages.get(message, MessageChecks())

    def to_dict(self) -> dict[str, Any]:
        """The TOML's content as plain data (what a model file stores); round-trips."""
        return {
            "sample_time": self.sample_time_s,
            "outputs": {k: v.to_dict() for k, v in self.outputs.items()},
            "inputs": {k: v.to_dict() for k, v in self.inputs.items()},
            "messages": {k: v.to_dict() for k, v in self.messages.items() if v.to_dict()},
            "tx": dict(self.tx),
            "uds": dict(self.uds),
        }

    def check_against(self, db) -> None:
        """SignalMapError naming the first thing in the map the cantools ``db`` does not have.

        Unknown messages and signals come with their nearest matches; IDs of ``[tx]``/``[uds]``
        must not be the vehicle's own messages nor each other's."""
        check_against(self, db)


# --------------------------------------------------------------------------- parsing


def load_signal_map(path: str | Path) -> SignalMap:
    """Read and parse a signal map TOML file; SignalMapError naming the file and the key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SignalMapError(f"signal map not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SignalMapError(f"cannot read signal map {p}: {exc}") from None
    from diagd.can import tomlcache  # only here: a model's own map (the usual case) is not TOML

    try:
        data = tomlcache.loads(text)
    except ValueError as exc:  # tomllib.TOMLDecodeError
        raise SignalMapError(f"{p}: not valid TOML: {exc}") from None
    return parse_signal_map(data, source=str(p))


def default_signals_path() -> Path:
    """The shipped map describing engine.dbc (beside it: the checkout's dbc/ or package data)."""
    return default_dbc_path().with_name(SIGNALS_NAME)


def default_signal_map() -> SignalMap:
    """The shipped signal map of ``engine.dbc`` (what every model without a map uses).

    Parsed once while the file is unchanged (its size and mtime): a start-up asks for it twice."""
    p = default_signals_path()
    try:
        st = p.stat()
        key = (str(p), st.st_size, st.st_mtime_ns)
    except OSError:
        return load_signal_map(p)  # its error names the file
    if _default_map[0] != key:
        _default_map[:] = [key, load_signal_map(p)]
    return _default_map[1]


_default_map: list[Any] = [None, None]  # [(path, size, mtime_ns), SignalMap] (frozen: shared)


_TOP_KEYS = {"sample_time", "outputs", "inputs", "messages", "tx", "uds"}


def parse_signal_map(data: Mapping[str, Any], source: str = "<dict>") -> SignalMap:
    """A :class:`SignalMap` from the TOML's content; SignalMapError naming the bad key."""

    def fail(msg: str) -> SignalMapError:
        return SignalMapError(f"{source}: {msg}")

    if not isinstance(data, Mapping):
        raise fail("a signal map is a table of keys")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise fail(f"unknown key(s) {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    ts = _number(data.get("sample_time", 0.02), "sample_time", fail)
    lo, hi = SAMPLE_TIME_RANGE_S
    if not lo <= ts <= hi:
        raise fail(f"sample_time = {ts:g} s is outside {lo:g} to {hi:g} s")
    outputs = _refs(data.get("outputs"), "outputs", OUTPUT_ROLES, fail)
    inputs = _refs(data.get("inputs"), "inputs", INPUT_ROLES, fail)
    for role in REQUIRED_ROLES:
        if role not in outputs and role not in inputs:
            where = "outputs" if role in OUTPUT_ROLES else "inputs"
            raise fail(f"[{where}] has no {role} (required)")
    msgs_raw = data.get("messages", {})
    if not isinstance(msgs_raw, Mapping):
        raise fail("[messages] must be a table of message tables")
    messages = {str(k): _checks(v, f"messages.{k}", fail) for k, v in msgs_raw.items()}
    tx = _ids(data.get("tx", {}), "tx", DEFAULT_TX, fail)
    uds = _ids(data.get("uds", {}), "uds", DEFAULT_UDS, fail)
    ids: dict[int, str] = {}
    for sect, table in (("tx", tx), ("uds", uds)):
        for k, v in table.items():
            if v in ids:
                raise fail(f"{sect}.{k} = 0x{v:X} is also {ids[v]}")
            ids[v] = f"{sect}.{k}"
    return SignalMap(ts, outputs, inputs, messages, tx, uds, source)


def _number(v: Any, key: str, fail) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise fail(f"{key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise fail(f"{key} must be finite, got {v!r}")
    return v


def _refs(raw: Any, sect: str, roles: tuple[str, ...], fail) -> dict[str, SignalRef]:
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise fail(f"[{sect}] must be a table")
    out = {}
    for role, spec in raw.items():
        if role not in roles:
            near = _close_matches(role, roles, n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            raise fail(f"[{sect}] has unknown role {role!r}{hint}; roles: {', '.join(roles)}")
        key = f"{sect}.{role}"
        if not isinstance(spec, Mapping):
            raise fail(f"{key} must be {{ message = ..., signal = ... }}")
        extra = set(spec) - {"message", "signal", "scale", "offset"}
        if extra:
            raise fail(f"{key} has unknown key(s) {sorted(extra)}")
        for k in ("message", "signal"):
            if not isinstance(spec.get(k), str) or not spec[k]:
                raise fail(f"{key}.{k} must be a name")
        scale = _number(spec.get("scale", 1.0), f"{key}.scale", fail)
        if scale == 0.0:
            raise fail(f"{key}.scale is 0: every value would read 0")
        offset = _number(spec.get("offset", 0.0), f"{key}.offset", fail)
        out[role] = SignalRef(spec["message"], spec["signal"], scale, offset)
    return out


def _checks(raw: Any, key: str, fail) -> MessageChecks:
    if not isinstance(raw, Mapping):
        raise fail(f"[{key}] must be a table")
    extra = set(raw) - {"counter", "crc", "max_age_s"}
    if extra:
        raise fail(f"[{key}] has unknown key(s) {sorted(extra)}; known: counter, crc, max_age_s")
    counter = raw.get("counter")
    if counter is not None and (not isinstance(counter, str) or not counter):
        raise fail(f"{key}.counter must be a signal name")
    max_age = raw.get("max_age_s")
    if max_age is not None:
        max_age = _number(max_age, f"{key}.max_age_s", fail)
        if max_age <= 0:
            raise fail(f"{key}.max_age_s must be > 0, got {max_age:g}")
    crc = None
    if "crc" in raw:
        crc = _crc(raw["crc"], f"{key}.crc", counter, fail)
    return MessageChecks(counter, crc, max_age)


def _crc(raw: Any, key: str, counter: str | None, fail) -> CrcSpec:
    if not isinstance(raw, Mapping) or raw.get("kind") not in CRC_KINDS:
        raise fail(f'{key} must be {{ kind = "autosar-p2", data_id = ... }} or '
                   f'{{ kind = "xor8", signal = ... }}')  # fmt: skip
    kind = raw["kind"]
    extra = set(raw) - {"kind", "data_id", "signal"}
    if extra:
        raise fail(f"{key} has unknown key(s) {sorted(extra)}")
    if kind == "xor8":
        sig = raw.get("signal")
        if not isinstance(sig, str) or not sig:
            raise fail(f'{key}: kind "xor8" needs signal = the checksum signal')
        return CrcSpec(kind, (), sig)
    did = raw.get("data_id")
    ids = did if isinstance(did, list) else [did]
    if len(ids) not in (1, 16) or not all(
        isinstance(i, int) and not isinstance(i, bool) and 0 <= i <= 0xFF for i in ids
    ):
        raise fail(f"{key}.data_id must be one ID 0..255 or a list of 16 (one per counter value)")
    if counter is None:
        raise fail(f'{key}: kind "autosar-p2" needs the message\'s counter = ... too')
    return CrcSpec(kind, tuple(i for i in ids if isinstance(i, int)), raw.get("signal"))


def _ids(raw: Any, sect: str, defaults: Mapping[str, int], fail) -> dict[str, int]:
    if not isinstance(raw, Mapping):
        raise fail(f"[{sect}] must be a table")
    extra = set(raw) - set(defaults)
    if extra:
        raise fail(f"[{sect}] has unknown key(s) {sorted(extra)}; known: {', '.join(defaults)}")
    out = dict(defaults)
    for k, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 0x7FF:
            raise fail(f"{sect}.{k} must be a standard (11-bit) CAN ID 0..0x7FF, got {v!r}")
        out[k] = v
    return out


# --------------------------------------------------------------------------- against a DBC


def _nearest(name: str, choices, what: str) -> str:
    near = _close_matches(name, list(choices), n=3, cutoff=0.5)
    if not near:
        lower = {c.lower(): c for c in choices}
        near = [lower[c] for c in _close_matches(name.lower(), list(lower), n=3)]
    return f"; nearest {what}: {', '.join(near)}" if near else ""


def check_against(smap: SignalMap, db) -> None:
    """See :meth:`SignalMap.check_against`."""
    src = smap.source
    names = {m.name: m for m in db.messages}

    def message(name: str, key: str):
        if name not in names:
            raise SignalMapError(
                f"{src}: {key}: the DBC has no message {name!r}{_nearest(name, names, 'messages')}"
            )
        return names[name]

    def signal(msg, name: str, key: str):
        sigs = {s.name: s for s in msg.signals}
        if name not in sigs:
            raise SignalMapError(
                f"{src}: {key}: message {msg.name} has no signal {name!r}"
                f"{_nearest(name, sigs, 'signals')}"
            )
        return sigs[name]

    for role, ref in smap.roles.items():
        sect = "outputs" if role in OUTPUT_ROLES else "inputs"
        msg = message(ref.message, f"{sect}.{role}")
        sig = signal(msg, ref.signal, f"{sect}.{role}")
        if sig.is_multiplexer:
            raise SignalMapError(
                f"{src}: {sect}.{role}: {msg.name}.{sig.name} is the multiplexer, not a value"
            )
    for name, chk in smap.messages.items():
        msg = message(name, f"messages.{name}")
        if chk.counter is not None:
            sig = signal(msg, chk.counter, f"messages.{name}.counter")
            if sig.is_float or sig.length > 16 or sig.scale != 1 or sig.offset != 0:
                raise SignalMapError(
                    f"{src}: messages.{name}.counter: {sig.name} is not a raw integer counter"
                )
        if chk.crc is not None and chk.crc.kind == "xor8":
            sig = signal(msg, chk.crc.signal or "", f"messages.{name}.crc.signal")
            aligned = sig.start % 8 == (0 if sig.byte_order == "little_endian" else 7)
            if sig.length != 8 or not aligned:
                raise SignalMapError(
                    f"{src}: messages.{name}.crc: checksum {sig.name} is not one whole byte"
                )
        if chk.crc is not None and chk.crc.kind == "autosar-p2":
            sig = signal(msg, chk.counter or "", f"messages.{name}.counter")
            if (sig.start, sig.length, sig.byte_order) != (8, 4, "little_endian"):
                raise SignalMapError(
                    f"{src}: messages.{name}.crc: AUTOSAR profile 2 has the counter in bits "
                    f"8..11 and the CRC in byte 0; {sig.name} is at bit {sig.start}, "
                    f"{sig.length} bits"
                )
    ids = {m.frame_id: m.name for m in db.messages if not m.is_extended_frame}
    for sect, table in (("tx", smap.tx), ("uds", smap.uds)):
        for k, v in table.items():
            if v in ids and ids[v] != DIAGD_OWN.get(k):
                raise SignalMapError(
                    f"{src}: {sect}.{k} = 0x{v:03X} is the vehicle's message {ids[v]}: "
                    f"move it in [{sect}] {k} = ..."
                )


def to_toml(smap: SignalMap) -> str:
    """The map as TOML text (IDs in hex), the shape ``diagd signals suggest`` prints."""
    d = smap.to_dict()
    lines = [f"sample_time = {d['sample_time']:g}", ""]
    for sect in ("outputs", "inputs"):
        lines.append(f"[{sect}]")
        for role, ref in d[sect].items():
            lines.append(f"{role} = {_inline(ref)}")
        lines.append("")
    for name, chk in d["messages"].items():
        lines.append(f"[messages.{name}]")
        for k, v in chk.items():
            lines.append(f"{k} = {_inline(v) if isinstance(v, dict) else _value(v)}")
        lines.append("")
    for sect in ("tx", "uds"):
        lines.append(f"[{sect}]")
        lines += [f"{k} = 0x{v:03X}" for k, v in d[sect].items()]
        lines.append("")
    return "\n".join(lines)


def _value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(f"0x{i:02X}" for i in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _inline(d: Mapping[str, Any]) -> str:
    parts = []
    for k, v in d.items():
        if k == "data_id" and isinstance(v, int):
            parts.append(f"{k} = 0x{v:02X}")
        else:
            parts.append(f"{k} = {_value(v)}")
    return "{ " + ", ".join(parts) + " }"


__all__ = [
    "CrcSpec",
    "DIAGD_OWN",
    "INPUT_ROLES",
    "MessageChecks",
    "OUTPUT_ROLES",
    "SignalMap",
    "SignalMapError",
    "SignalRef",
    "check_against",
    "default_signal_map",
    "default_signals_path",
    "load_signal_map",
    "parse_signal_map",
    "to_toml",
]


def _close_matches(word: str, choices: Sequence[str], **kw: Any) -> list[str]:
    """difflib's close matches, imported only for an error message that suggests one."""
    import difflib

    return difflib.get_close_matches(word, choices, **kw)
