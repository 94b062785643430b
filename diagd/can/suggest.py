"""Guessing a signal map from a vehicle's DBC, and the units each role's signal may come in.

``diagd signals suggest`` drafts a signal map (schema in docs/vehicles.md) from any DBC: every
role is matched against every signal by its unit (which also gives the conversion to the role's
unit), its name and its comment, and the message's name; per mapped message an alive counter
and a checksum are guessed (AUTOSAR E2E attributes, or a comment saying XOR, name the kind;
otherwise the line stays a comment), and diagd's own ``[tx]``/``[uds]`` IDs move to free
neighbours of any the DBC uses. The result is TOML text with a comment on every line saying
why, and ``??`` comment lines where nothing matched. ``diagd signals check`` asks
:func:`unit_warnings` whether a mapped scale contradicts its signal's unit.

Pure: a cantools database in, text and data out; no I/O.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from diagd.can.signalmap import (
    DEFAULT_TX,
    DEFAULT_UDS,
    DIAGD_OWN,
    INPUT_ROLES,
    OUTPUT_ROLES,
    REQUIRED_ROLES,
    SAMPLE_TIME_RANGE_S,
    SignalMap,
)

ROLES: tuple[str, ...] = (*OUTPUT_ROLES, *INPUT_ROLES)
ROLE_UNIT = dict(zip(ROLES, ("rpm", "kPa", "degC", "deg", "g/s", "kPa", "degC"), strict=True))
ROLE_QUANTITY = dict(
    zip(ROLES, ("speed", "pressure", "temperature", "throttle", "fuel flow", "pressure",
                "temperature"), strict=True)
)  # fmt: skip
PER_STROKE = "per stroke: scale 1, the model scales its inputs"


def _units(*groups: tuple[str, tuple[float, float] | str]) -> dict[str, tuple[float, float] | str]:
    return {u: v for names, v in groups for u in names.split()}


# quantity -> normalised unit -> (scale, offset) to the role's unit, or a note for scale 1
UNITS: dict[str, dict[str, tuple[float, float] | str]] = {
    "speed": _units(("rpm 1/min min-1 min^-1 u/min r/min rev/min revs/min /min", (1.0, 0.0))),
    "pressure": _units(
        ("kpa", (1.0, 0.0)),
        ("bar bara", (100.0, 0.0)),
        ("hpa mbar", (0.1, 0.0)),
        ("psi psia", (6.894757, 0.0)),
        ("pa", (0.001, 0.0)),
    ),
    "temperature": _units(
        ("degc c cel celsius degreec", (1.0, 0.0)),
        ("k kelvin", (1.0, -273.15)),
        ("degf f fahrenheit", (5 / 9, -160 / 9)),
    ),
    "throttle": _units(("deg degree degrees", (1.0, 0.0)), ("% pct percent", (0.9, 0.0))),
    "fuel flow": _units(
        ("g/s", (1.0, 0.0)),
        ("mg/s", (0.001, 0.0)),
        ("kg/h", (1 / 3.6, 0.0)),
        ("g/min", (1 / 60, 0.0)),
        ("g/h", (1 / 3600, 0.0)),
        (
            "mg/stroke mg/str mg/stk mg/hub mg/cyc mg/cycle mg/inj mg/cyl mm3/stroke mm3/hub mm3 mg",
            PER_STROKE,
        ),
    ),  # fmt: skip
}
_UNIT_QUANTITY = {u: q for q, table in UNITS.items() for u in table}


def norm_unit(unit: str | None) -> str:
    """A DBC unit lower-cased, spaces and "(abs)" dropped, degree signs spelled ``deg``."""
    u = (unit or "").strip().lower().replace("℃", "degc").replace("℉", "degf")
    u = u.replace("°", "deg")
    u = re.sub(r"\(abs\)|\babs\b|\s+", "", u)
    return {"psig": "psi", "kpaa": "kpa"}.get(u, u)


@dataclass(frozen=True)
class Conversion:
    """From a signal's DBC unit to its role's: role value = DBC value x scale + offset."""

    unit: str  # as the DBC writes it ("" for none)
    scale: float = 1.0
    offset: float = 0.0
    note: str = ""  # for people: "unit bar -> kPa x100", "unit rpm", "no unit in the DBC: ..."


def conversion(role: str, unit: str | None) -> Conversion | None:
    """The conversion of ``unit`` to ``role``'s unit; None for a unit of another quantity, or
    one not known here (an input keeps an unknown unit at scale 1: the model scales inputs)."""
    u = norm_unit(unit)
    quantity = ROLE_QUANTITY[role]
    shown = (unit or "").strip()
    if not u:
        return Conversion("", note="no unit in the DBC: scale 1 assumed")
    got = UNITS[quantity].get(u)
    if isinstance(got, str):
        return Conversion(shown, note=f"unit {shown}: {got}")
    if got is not None:
        scale, offset = got
        how = f" -> {ROLE_UNIT[role]} x{_g(scale)}" + (f" {offset:+.6g}" if offset else "")
        return Conversion(
            shown, scale, offset, f"unit {shown}" + ("" if got == (1.0, 0.0) else how)
        )
    if role in INPUT_ROLES and u not in _UNIT_QUANTITY:
        return Conversion(shown, note=f"unit {shown} kept (scale 1): the model scales its inputs")
    return None


@dataclass(frozen=True)
class RoleSpec:
    """What a role's signal is called: key words (weight >= 3; one must match), helper words
    (1-2; negative: less likely, e.g. a throttle command), and words that rule a signal out
    when its name has them (and count against it in a comment or the message's name)."""

    what: str
    words: Mapping[str, int]
    exclude: list[str]
    unit_alone: bool = False  # the unit alone is enough (rpm is engine speed unless excluded)


def _split(text: str) -> list[str]:
    return text.split()


def _words(text: str) -> dict[str, int]:
    """``"rpm:4 n_eng:4"`` -> ``{"rpm": 4, "n eng": 4}`` (an underscore joins a phrase)."""
    return {w.replace("_", " "): int(n) for w, n in (p.split(":") for p in text.split())}


# no role's value: protection, status and flags
_NOT_A_VALUE = _split("crc chk checksum counter cnt aliv rolling sqc valid qualifier flag state "
                      "status err error fault mode")  # fmt: skip
_NOT_MEASURED = "target desired setpoint limit max min maximum minimum average avg trip req request"
_PRESSURE_ELSEWHERE = (
    "oil fuel coolant water brake tire tyre rail exhaust exh crankcase filter dp delta diff "
    "differential egr ac refrigerant cabin tank evap hydraulic clutch trans gear"
)
_TEMP_ELSEWHERE = (
    "coolant clt ect oil exhaust exh egt fuel catalyst cat water cabin interior inside trans turbine "
    "gearbox gear battery head egr ecu board module cylinder brake tire tyre"
)
ROLE_SPECS: dict[str, RoleSpec] = {
    "speed_rpm": RoleSpec(
        "engine speed",
        _words("rpm:4 speed:3 n_eng:4 nmot:4 drehzahl:4 revs:3 engine:1 eng:1 crank:1"),
        _split(
            f"wheel vehicle veh fan turbo turbine pump road idle input output trans gear load percent oil filter torque rated select "
            f"{_NOT_MEASURED}"
        ),
        unit_alone=True,
    ),
    "map_kpa": RoleSpec(
        "manifold pressure",
        _words(
            "map:4 manifold:4 imap:4 boost:3 intake:3 inlet:3 charge:3 press:1 prs:1 absolute:1"
        ),
        _split(f"baro ambient amb atmos atm {_PRESSURE_ELSEWHERE} {_NOT_MEASURED}"),
    ),
    "mat_degc": RoleSpec(
        "intake/manifold air temperature",
        _words("mat:4 iat:4 intake:3 manifold:3 inlet:3 charge:3 air:1 temp:1 tmp:1"),
        _split(f"ambient amb outside outdoor oat {_TEMP_ELSEWHERE} {_NOT_MEASURED}"),
    ),
    "throttle_deg": RoleSpec(
        "throttle",
        _words("throttle:4 tps:4 thr:3 thrtl:4 tpos:3 pos:1 angle:1 command:-2 cmd:-2 control:-2"),
        _split("pedal accel accelerator app aps cruise steer steering"),
    ),
    "fuel_gps": RoleSpec(
        "fuel flow",
        _words("fuel:4 inj:3 inject:3 flow:1 mass:1 rate:1 consumption:1"),
        _split(
            f"level tank press temp rail economy trim ratio lambda afr pump evap timing heater "
            f"aftertreatment doser dosing reductant urea valve "
            f"angle duration {_NOT_MEASURED}"
        ),
    ),
    "ambient_kpa": RoleSpec(
        "ambient (barometric) pressure",
        _words("baro:4 ambient:4 amb:3 atmos:4 atm:3 outside:3 environment:3 press:1 prs:1"),
        _split(f"manifold intake inlet boost map imap charge {_PRESSURE_ELSEWHERE}"),
    ),
    "ambient_degc": RoleSpec(
        "ambient temperature",
        _words("ambient:4 amb:3 outside:4 outdoor:4 oat:4 environment:3 exterior:3 air:1 temp:1"),
        _split(f"intake manifold iat mat charge inlet {_TEMP_ELSEWHERE}"),
    ),
}

# engine.dbc declares diagd's own frames; their IDs are no collision (as signalmap checks)


def tokens(text: str | None) -> list[str]:
    """Words of a name or comment, lower-case: ``IntakeAirTemp`` -> intake, air, temp."""
    return [t.lower() for t in re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", text or "")]


def _word(tok: str, w: str) -> bool:
    return tok == w or (len(w) >= 4 and tok.startswith(w)) or (len(w) >= 5 and w in tok)


def has(toks: list[str], phrase: str) -> bool:
    """True when the words of ``phrase`` come one after the other in ``toks`` (a word of 4+
    letters matches as a prefix, of 5+ also inside a run-together word: engspeed)."""
    p = phrase.split()
    return any(
        all(_word(toks[i + j], w) for j, w in enumerate(p)) for i in range(len(toks) - len(p) + 1)
    )


@dataclass(frozen=True)
class Candidate:
    """A signal that may carry a role, with its score and the reasons for it."""

    role: str
    message: str
    signal: str
    conversion: Conversion
    score: float
    why: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"{self.message}.{self.signal}"


def _own(msg) -> bool:
    return msg.name in DIAGD_OWN.values()


def candidates(db, role: str) -> list[Candidate]:
    """Every signal of ``db`` that may carry ``role``, best first."""
    spec = ROLE_SPECS[role]
    out = []
    for order, msg in enumerate(db.messages):
        if _own(msg):
            continue
        mtoks = tokens(msg.name)
        for sig in msg.signals:
            if sig.is_multiplexer or sig.length <= 2:
                continue
            ntoks, ctoks = tokens(sig.name), tokens(sig.comment)
            if any(has(ntoks, w) for w in (*spec.exclude, *_NOT_A_VALUE)):
                continue
            conv = conversion(role, sig.unit)
            if conv is None:
                continue
            name_hits = [w for w in spec.words if has(ntoks, w)]
            comm_hits = [w for w in spec.words if w not in name_hits and has(ctoks, w)]
            msg_hits = [w for w in spec.words if w not in name_hits and has(mtoks, w)]
            key = any(spec.words[w] >= 3 for w in name_hits + comm_hits)
            real_unit = bool(conv.unit) and ROLE_QUANTITY[role] in _quantities(conv.unit)
            if not key and not (spec.unit_alone and real_unit):
                continue
            if not conv.unit and not _says_quantity(role, ntoks):
                continue  # no unit: the name must say what it measures
            against = [w for w in spec.exclude if has(ctoks, w) or has(mtoks, w)]
            score = (3.0 if real_unit else 0.0) + sum(spec.words[w] for w in name_hits)
            score += 0.5 * sum(spec.words[w] for w in comm_hits + msg_hits) - 3.0 * len(against)
            score -= 0.5 * sum(t.isdigit() and t != "1" for t in ntoks)  # sensor 1 first
            why = [conv.note]
            if name_hits:
                why.append("name: " + ", ".join(name_hits))
            if comm_hits:
                why.append("comment: " + ", ".join(comm_hits))
            if against:
                why.append("but: " + ", ".join(against))
            if sig.multiplexer_ids is not None:
                score -= 1.0
                ids = "/".join(str(i) for i in sig.multiplexer_ids)
                why.append(f"only when {sig.multiplexer_signal} = {ids}")
            out.append(
                (score, -order, Candidate(role, msg.name, sig.name, conv, score, tuple(why)))
            )
    out.sort(key=lambda t: (-t[0], -t[1]))
    return [c for _, _, c in out]


# what a name must say when the DBC gives no unit, per quantity
_QUANTITY_WORDS = {"speed": "speed rpm revs nmot drehzahl", "pressure": "press prs map imap baro",
                   "temperature": "temp tmp iat mat oat", "throttle": "throttle tps thr tpos",
                   "fuel flow": "flow rate mass consumption quantity"}  # fmt: skip


def _says_quantity(role: str, toks: list[str]) -> bool:
    q = ROLE_QUANTITY[role]
    mine = any(has(toks, w) for w in _QUANTITY_WORDS[q].split())
    other = any(has(toks, w) for k, ws in _QUANTITY_WORDS.items() if k != q for w in ws.split()
                if k in ("speed", "pressure", "temperature"))  # fmt: skip
    return mine and not other


def _quantities(unit: str) -> set[str]:
    u = norm_unit(unit)
    return {q for q, table in UNITS.items() if u in table}


def choose(db) -> tuple[dict[str, Candidate], dict[str, list[Candidate]]]:
    """The best signal per role (each signal used once, best scores first) and every role's
    candidates."""
    every = {role: candidates(db, role) for role in ROLES}
    ranked = sorted(
        ((c.score, -ROLES.index(role), c) for role, cs in every.items() for c in cs),
        key=lambda t: (-t[0], -t[1]),
    )
    chosen: dict[str, Candidate] = {}
    used: set[str] = set()
    for _, _, c in ranked:
        if c.role not in chosen and c.name not in used:
            chosen[c.role] = c
            used.add(c.name)
    return {r: chosen[r] for r in ROLES if r in chosen}, every


# --------------------------------------------------------------------------- per message


def _whole_int(sig) -> bool:
    return not sig.is_float and sig.scale == 1 and sig.offset == 0


def guess_counter(msg):
    """The message's alive counter signal (name says counter/alive/cnt/rolling, integer,
    2..8 bits), or None."""
    for sig in msg.signals:
        low = sig.name.lower()
        named = any(w in low for w in ("counter", "aliv", "cnt", "rolling", "sqc"))
        if named and _whole_int(sig) and 2 <= sig.length <= 8 and not sig.is_multiplexer:
            return sig
    return None


def _e2e_attrs(msg) -> tuple[bool, int | None]:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    prof = attrs.get("E2E_Profile")
    value = re.sub(r"[^a-z0-9]", "", str(prof.value).lower()) if prof is not None else ""
    if not re.fullmatch(r"(e2e)?(p|profile)0?2", value):
        return False, None
    did = attrs.get("E2E_DataID")
    return True, (int(did.value) if did is not None else None)


def guess_checks(msg) -> list[tuple[str, str]]:
    """(TOML line, reason) for the message's counter and checksum. A line starting with ``#``
    is left for the user: the kind or the data ID is not known."""
    out: list[tuple[str, str]] = []
    counter = guess_counter(msg)
    crc = next((s for s in msg.signals if s.length == 8 and _whole_int(s)
                and any(w in s.name.lower() for w in ("crc", "chk", "checksum"))), None)  # fmt: skip
    if counter is not None:
        out.append((f"counter = {_q(counter.name)}", f"{counter.length}-bit integer, its name"))
    is_p2, data_id = _e2e_attrs(msg)
    comments = tokens(msg.comment) + (tokens(crc.comment) if crc is not None else [])
    says_p2 = any(has(comments, w) for w in ("profile 2", "p02", "profile02"))
    unknown = '# crc = { kind = "autosar-p2", data_id = ?? }'
    if is_p2 or says_p2:
        where = "E2E_Profile in the DBC" if is_p2 else "the comment says AUTOSAR E2E profile 2"
        fits = counter is not None and (counter.start, counter.length, counter.byte_order) == (
            8, 4, "little_endian") and (crc is None or (crc.start, crc.byte_order) == (
            0, "little_endian"))  # fmt: skip
        if counter is None:
            line, why = '# counter = "??"', f"{where}: name the 4-bit counter in bits 8..11"
        elif not fits:
            line, why = unknown, f"{where}, but profile 2 has the counter in bits 8..11, CRC byte 0"
        elif data_id is not None and 0 <= data_id <= 0xFF:
            line = f'crc = {{ kind = "autosar-p2", data_id = 0x{data_id:02X} }}'
            why = f"E2E_Profile {_q(_attr(msg, 'E2E_Profile'))}, E2E_DataID {data_id} in the DBC"
        else:
            told = "the DBC gives no data ID" if data_id is None else (
                f"E2E_DataID {data_id} is more than a byte")  # fmt: skip
            line = unknown
            why = f"{where}; {told}: one ID 0..255, or a list of 16 (one per counter value)"
        out.append((line, why))
    elif crc is not None:
        aligned = crc.start % 8 == (0 if crc.byte_order == "little_endian" else 7)
        if "xor" in comments and aligned:
            out.append((f'crc = {{ kind = "xor8", signal = {_q(crc.name)} }}',
                        "one whole byte, its name; a comment says XOR"))  # fmt: skip
        else:
            out.append((f'# crc = {{ kind = "??", signal = {_q(crc.name)} }}',
                        "8-bit checksum, its name; the DBC does not say which kind: autosar-p2 "
                        "(with data_id, counter) or xor8"))  # fmt: skip
    return out


def _attr(msg, name: str) -> str:
    return str(msg.dbc.attributes[name].value)


# --------------------------------------------------------------------------- [tx] / [uds]


def free_ids(db) -> tuple[dict[str, int], dict[str, int], dict[str, str]]:
    """diagd's [tx] and [uds] IDs off every standard ID the DBC uses (diagd's own frames of
    engine.dbc excepted): the defaults where free, else the nearest free neighbours (the tx
    IDs stay consecutive, the UDS pair 8 apart, 0x7E0 + n / 0x7E8 + n); why, per section."""
    owner = {m.frame_id: m.name for m in db.messages if not m.is_extended_frame}
    taken: set[int] = set()

    def free(i: int, key: str) -> bool:
        return 0 <= i <= 0x7FF and i not in taken and owner.get(i, DIAGD_OWN[key]) == DIAGD_OWN[key]

    keys = list(DEFAULT_TX)
    base = next(DEFAULT_TX[keys[0]] + d for d in _near(0x7FF)
                if all(free(DEFAULT_TX[keys[0]] + d + j, k) for j, k in enumerate(keys)))  # fmt: skip
    tx = {k: base + j for j, k in enumerate(keys)}
    taken |= set(tx.values())
    rx, rtx, fk = DEFAULT_UDS
    pairs = [0x7E0 + n for n in (1, 0, 2, 3, 4, 5, 6, 7)] + [0x7E1 + d for d in _near(0x7F7)]
    first = next(i for i in pairs if free(i, rx) and free(i + 8, rtx))
    taken |= {first, first + 8}
    func = next(DEFAULT_UDS[fk] + d for d in _near(0x7FF) if free(DEFAULT_UDS[fk] + d, fk))
    uds = {rx: first, rtx: first + 8, fk: func}
    why = {}
    for sect, table, defaults in (("tx", tx, DEFAULT_TX), ("uds", uds, DEFAULT_UDS)):
        hit = [f"0x{v:03X} is the vehicle's {owner[v]}" for k, v in defaults.items()
               if table[k] != v and v in owner]  # fmt: skip
        why[sect] = "; ".join(hit) + ": moved to free neighbours" if hit else ""
    return tx, uds, why


def _near(span: int) -> Iterable[int]:
    yield 0
    for d in range(1, span + 1):
        yield d
        yield -d


# --------------------------------------------------------------------------- the draft


@dataclass(frozen=True)
class Suggestion:
    """A drafted signal map: its TOML ``text``, the role -> signal found, the roles not."""

    text: str
    found: Mapping[str, Candidate]
    unresolved: tuple[str, ...]

    def summary(self) -> str:
        """One line for people: how many roles were found, which are left and whether that
        stops the map from loading."""
        n = len(ROLES)
        if not self.unresolved:
            return f"all {n} roles found"
        left = [f"{r} (required)" if r in REQUIRED_ROLES else r for r in self.unresolved]
        need = any(r in REQUIRED_ROLES for r in self.unresolved)
        end = ("; the map loads once the required ones are set" if need
               else "; the optional ones may stay commented out")  # fmt: skip
        return f"{n - len(self.unresolved)} of {n} roles found, {len(self.unresolved)} " \
            f"unresolved: {', '.join(left)}{end}"  # fmt: skip


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _g(v: float) -> str:
    return f"{v:.7g}"


def _ref(c: Candidate) -> str:
    parts = [f"message = {_q(c.message)}", f"signal = {_q(c.signal)}"]
    if c.conversion.scale != 1.0:
        parts.append(f"scale = {c.conversion.scale!r}")
    if c.conversion.offset != 0.0:
        parts.append(f"offset = {c.conversion.offset!r}")
    return "{ " + ", ".join(parts) + " }"


def _aligned(rows: list[tuple[str, str]]) -> list[str]:
    width = min(max((len(a) for a, _ in rows), default=0), 72)
    return [f"{a:<{width}}   # {b}" if b else a for a, b in rows]


def _sample_time(db, found: Mapping[str, Candidate]) -> tuple[float, str]:
    lo, hi = SAMPLE_TIME_RANGE_S
    cycles = {}
    for role in OUTPUT_ROLES:
        if role in found:
            msg = db.get_message_by_name(found[role].message)
            if msg.cycle_time:
                cycles[msg.name] = msg.cycle_time
    if not cycles:
        return 0.02, "diagnosis period, s (no cycle time declared for the outputs: default)"
    name = max(cycles, key=lambda k: cycles[k])
    ts = min(max(cycles[name] / 1000.0, lo), hi)
    return ts, f"diagnosis period, s: the slowest output message ({name}, {cycles[name]} ms)"


def suggest(db, source: str = "the DBC") -> Suggestion:
    """Draft the signal map of the cantools database ``db`` (``source`` names it in the text)."""
    found, every = choose(db)
    ts, ts_why = _sample_time(db, found)
    lines = [
        f"# Draft signal map of {source}, by `diagd signals suggest`. Check every line; the",
        "# `??` lines are what it could not tell. Then, with a log of the vehicle:",
        f"#   diagd signals check --signals THIS_FILE --dbc {source} LOG",
        "# Schema and guide: docs/vehicles.md.",
        *_aligned([(f"sample_time = {ts:g}", ts_why)]),
        "",
    ]
    unresolved = []
    for sect, roles in (("outputs", OUTPUT_ROLES), ("inputs", INPUT_ROLES)):
        lines.append(f"[{sect}]")
        rows = []
        for role in roles:
            c = found.get(role)
            others = [o.name for o in every[role] if c is None or o.name != c.name][:3]
            if c is None:
                unresolved.append(role)
                optional = "" if role in REQUIRED_ROLES else " (optional)"
                rows.append((f'# {role} = {{ message = "??", signal = "??" }}',
                             f"no {ROLE_SPECS[role].what} signal found{optional}"))  # fmt: skip
                continue
            also = "; alternatives: " + (", ".join(others) if others else "none")
            rows.append((f"{role} = {_ref(c)}", "; ".join(c.why) + also))
        lines += _aligned(rows) + [""]
    for name in dict.fromkeys(c.message for c in found.values()):
        msg = db.get_message_by_name(name)
        rows = guess_checks(msg)
        if not msg.cycle_time:
            rows.append(("# max_age_s = ??", f"the DBC gives {name} no cycle time: diagd measures "
                         "its period on the bus and allows 3; or set the age, s"))  # fmt: skip
        if rows:
            lines += [f"[messages.{name}]", *_aligned(rows), ""]
    tx, uds, moved = free_ids(db)
    for sect, table, defaults in (("tx", tx, DEFAULT_TX), ("uds", uds, DEFAULT_UDS)):
        rows = []
        for k, v in table.items():
            note = "diagd's default" if v == defaults[k] else f"moved from 0x{defaults[k]:03X}"
            if v == defaults[k] and _owner(db, v) == DIAGD_OWN[k]:
                note = f"diagd's default (the DBC's {DIAGD_OWN[k]}, diagd's own)"
            rows.append((f"{k} = 0x{v:03X}", note))
        if moved[sect]:
            rows[0] = (rows[0][0], moved[sect])
        lines += [f"[{sect}]", *_aligned(rows), ""]
    return Suggestion("\n".join(lines), found, tuple(unresolved))


def _owner(db, frame_id: int) -> str | None:
    return next((m.name for m in db.messages
                 if m.frame_id == frame_id and not m.is_extended_frame), None)  # fmt: skip


# --------------------------------------------------------------------------- for check


def unit_warnings(smap: SignalMap, db) -> list[str]:
    """Where a mapped signal's DBC unit contradicts its role after the map's scale/offset: an
    output whose conversion is not the unit's (map_kpa from "bar" at scale 1), or any role
    from a signal whose unit is another quantity's (fuel_gps from "degC")."""
    out = []
    for role, ref in smap.roles.items():
        sect = "outputs" if role in OUTPUT_ROLES else "inputs"
        sig = db.get_message_by_name(ref.message).get_signal_by_name(ref.signal)
        unit = (sig.unit or "").strip()
        if not unit:
            continue
        conv = conversion(role, unit)
        key = f"{sect}.{role}: {ref.message}.{ref.signal} is in {unit}"
        if conv is None:
            other = sorted(_quantities(unit))
            if other or role in OUTPUT_ROLES:
                what = f"a {other[0]}" if other else "a unit diagd does not know"
                out.append(f"{key}, {what}, not a {ROLE_QUANTITY[role]} ({ROLE_UNIT[role]})")
            continue
        if role in INPUT_ROLES:
            continue
        if not (_close(ref.scale, conv.scale) and _close(ref.offset, conv.offset, 1e-3)):
            want = f"scale = {_g(conv.scale)}" + (
                f", offset = {_g(conv.offset)}" if conv.offset else "")  # fmt: skip
            have = f"scale = {_g(ref.scale)}" + (
                f", offset = {_g(ref.offset)}" if ref.offset else ""
            )
            out.append(f"{key}: {unit} -> {ROLE_UNIT[role]} is {want}; the map has {have}")
    return out


def _close(a: float, b: float, atol: float = 0.0) -> bool:
    return abs(a - b) <= max(1e-4 * max(abs(a), abs(b)), atol)


__all__ = ["Candidate", "Conversion", "ROLES", "Suggestion", "candidates", "conversion",
           "free_ids", "guess_checks", "suggest", "unit_warnings"]  # fmt: skip
