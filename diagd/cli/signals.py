"""`diagd signals suggest|check`: a vehicle's signal map drafted from its DBC, and checked.

``suggest --dbc DBC`` prints (or ``--out`` writes) a draft map (:mod:`diagd.can.suggest`), every
line commented with why, ``??`` comment lines for what it could not tell, and a one-line summary
on stderr. ``check --signals FILE --dbc DBC [LOG ...]`` checks the map against the DBC (unknown
names with the nearest ones: exit 2; units the scale contradicts: a warning) and, given logs,
measures each mapped role in them: frames, period against the DBC's cycle time, value range
against the DBC's and the role's plausible one, and the share of diagnosis steps at which the
role's latest value is too old. A mapped message a log never carries, or a role always out of
range, is an error (exit 2). Schema and a step-by-step guide: docs/vehicles.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagd.cli.options import HelpFormatter, exit_codes
from diagd.errors import DbcError, DiagdError

SUGGEST_EPILOG = """\
examples:
  diagd signals suggest --dbc vehicle.dbc                     the draft on stdout
  diagd signals suggest --dbc vehicle.dbc --out vehicle.signals.toml

Every line says why it was guessed (unit and conversion, name and comment words matched) and
the alternatives; what could not be told is a `# ... ??` comment line to fill in. A summary of
the unresolved roles goes to stderr; the exit status is 0 all the same.

""" + exit_codes()

CHECK_EPILOG = """\
examples:
  diagd signals check --signals vehicle.signals.toml --dbc vehicle.dbc
  diagd signals check --signals vehicle.signals.toml --dbc vehicle.dbc drive.log --json

Given logs (candump -L .log, .asc, .blf, .trc, .csv, .mf4, .db, also .gz), per mapped role:
frames, median period against the DBC's GenMsgCycleTime, min/max of the role value (after
scale/offset), values outside the DBC's min/max and outside the role's plausible range, and the
share of missing samples: diagnosis steps (sample_time apart, from the first time every role
has a value to the last frame) at which the role's latest value is older than its message's
max_age_s (default: 3 periods). A mapped message a log never carries, a role never present or
always out of range, or a CRC that never matches is an error.

""" + exit_codes()


class SignalCheckError(DiagdError):
    """A log shows the signal map cannot work: a message never seen, a role always out of range."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "signals",
        help="draft (suggest) or check a vehicle's signal map against its DBC and logs",
        description="Signal maps: which of a vehicle's DBC signals are the model's outputs and "
        "inputs (docs/vehicles.md).",
        formatter_class=HelpFormatter,
    )
    actions = p.add_subparsers(dest="signals_action", metavar="ACTION", required=True)
    s = actions.add_parser(
        "suggest",
        help="draft a signal map from a DBC",
        description="Draft a signal map from a DBC by matching signal units, names and comments.",
        epilog=SUGGEST_EPILOG,
        formatter_class=HelpFormatter,
    )
    s.add_argument("--dbc", required=True, type=Path, metavar="DBC", help="the vehicle's DBC")
    s.add_argument("--out", type=Path, metavar="FILE", help="write the draft here (not stdout)")
    s.add_argument("--force", action="store_true", help="overwrite an existing --out FILE")
    s.set_defaults(func=run_suggest)
    c = actions.add_parser(
        "check",
        help="check a signal map against its DBC and against logs",
        description="Check a signal map against the DBC and, given logs, against what the "
        "vehicle sends.",
        epilog=CHECK_EPILOG,
        formatter_class=HelpFormatter,
    )
    c.add_argument("--signals", required=True, type=Path, metavar="FILE", help="the signal map")
    c.add_argument("--dbc", required=True, type=Path, metavar="DBC", help="the vehicle's DBC")
    c.add_argument("logs", nargs="*", metavar="LOG", help="logs of the vehicle to measure")
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    c.set_defaults(func=run_check)


# --------------------------------------------------------------------------- DBC


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def load_dbc(path: Path) -> tuple[Any, str | None]:
    """The cantools database of ``path`` as diagd loads every DBC (strict first, else
    ``strict=False``), and the warning naming the problem in the second case; DbcError when
    it cannot be loaded."""
    from diagd.can.dbc import load_database

    warnings: list[str] = []
    if path.is_dir():
        raise DbcError(f"DBC path is a directory, not a file: {path}")
    db = load_database(path, warn=warnings.append)
    return db, (" ".join(warnings[0].split()) if warnings else None)


def _warn(text: str) -> None:
    print(f"diagd: warning: {text}", file=sys.stderr)


# --------------------------------------------------------------------------- suggest


def run_suggest(args: argparse.Namespace) -> int:
    from diagd.can.suggest import suggest

    db, warning = load_dbc(args.dbc)
    if warning:
        _warn(warning)
    draft = suggest(db, source=str(args.dbc))
    if args.out is None:
        sys.stdout.write(draft.text)
        sys.stdout.flush()
        print(f"diagd signals suggest: {draft.summary()}", file=sys.stderr)
        return 0
    if args.out.exists() and not args.force:
        raise DiagdError(f"{args.out} exists: pass --force to overwrite it")
    args.out.write_text(draft.text, encoding="utf-8")
    print(f"diagd signals suggest: wrote {args.out}: {draft.summary()}", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- check


def run_check(args: argparse.Namespace) -> int:
    from diagd.can.logs import check_source
    from diagd.can.signalmap import load_signal_map
    from diagd.can.suggest import unit_warnings

    smap = load_signal_map(args.signals)
    db, warning = load_dbc(args.dbc)
    smap.check_against(db)
    for path in args.logs:  # a mistyped last log fails before the first is read
        check_source(path)
    warnings = ([warning] if warning else []) + unit_warnings(smap, db)
    warnings += _range_warnings(smap, db, {w.split(":")[0] for w in warnings})
    head = (
        f"{args.signals} fits {args.dbc}: {len(smap.roles)} roles in "
        f"{len(smap.message_names)} messages, sample_time {smap.sample_time_s:g} s\n"
        f"  tx {_ids(smap.tx)}\n  uds {_ids(smap.uds)}"
    )
    for w in warnings:
        _warn(w)
    reports = [LogCheck(path, smap, db).run() for path in args.logs]
    for r in reports:
        for w in r.warnings:
            _warn(w)
    if args.json:
        out = {
            "signals": str(args.signals),
            "dbc": str(args.dbc),
            "sample_time_s": smap.sample_time_s,
            "warnings": warnings,
            "logs": [r.as_dict() for r in reports],
        }
        print(json.dumps(out, indent=2))
    else:
        print(head)
        for r in reports:
            print()
            print(r.text())
    problems = [p for r in reports for p in r.problems]
    if problems:
        more = f" (and {len(problems) - 1} more, listed above)" if len(problems) > 1 else ""
        raise SignalCheckError(problems[0] + more)
    return 0


def _ids(table) -> str:
    return ", ".join(f"{k} 0x{v:03X}" for k, v in table.items())


def _range_warnings(smap, db, warned: set[str]) -> list[str]:
    """Outputs whose DBC min..max, after scale/offset, misses the role's plausible range."""
    from diagd.can.checks import DEFAULT_LIMITS

    out = []
    for role, ref in smap.outputs.items():
        key = f"outputs.{role}"
        sig = db.get_message_by_name(ref.message).get_signal_by_name(ref.signal)
        if key in warned or sig.minimum is None or sig.maximum is None:
            continue
        ends = sorted((sig.minimum * ref.scale + ref.offset, sig.maximum * ref.scale + ref.offset))
        lo, hi = DEFAULT_LIMITS[role]
        if ends[1] < lo or ends[0] > hi:
            out.append(
                f"{key}: {ref.message}.{ref.signal}'s DBC range {sig.minimum:g}..{sig.maximum:g}"
                f" is {ends[0]:g}..{ends[1]:g} after scale/offset, outside the plausible "
                f"{lo:g}..{hi:g}: check scale/offset"
            )
    return out


@dataclass
class _Role:
    """What a log showed of one role."""

    times: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)  # role value (after scale/offset)
    out_dbc: int = 0


@dataclass
class _Message:
    """What a log showed of one mapped message."""

    times: list[float] = field(default_factory=list)
    decode_errors: int = 0
    first_error: str = ""
    counter_jumps: int = 0
    last_counter: int | None = None
    crc_bad: int = 0


class LogCheck:
    """One log measured against a signal map (``run`` reads it; then ``as_dict``/``text``)."""

    def __init__(self, path: str, smap, db) -> None:
        self.path, self.smap, self.db = path, smap, db
        self.msgs = {n: db.get_message_by_name(n) for n in smap.message_names}
        self.sigs = {r: self.msgs[ref.message].get_signal_by_name(ref.signal)
                     for r, ref in smap.roles.items()}  # fmt: skip
        self.roles = {r: _Role() for r in smap.roles}
        self.seen = {n: _Message() for n in self.msgs}
        self.frames = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.warnings: list[str] = []
        self.problems: list[str] = []
        self.rows: list[dict[str, Any]] = []
        self.grid: tuple[float | None, int] = (None, 0)  # (start time, steps)
        self.decoder: Any = None  # diagd's own decoder of this map, fed the same frames

    def run(self) -> LogCheck:
        from diagd.can.logerrors import LogStats
        from diagd.can.logs import iter_log_frames
        from diagd.can.sources import decoder_for

        by_key = {(m.frame_id, m.is_extended_frame): n for n, m in self.msgs.items()}
        roles_of = {n: [(r, ref) for r, ref in self.smap.roles.items() if ref.message == n]
                    for n in self.msgs}  # fmt: skip
        self.decoder = decoder_for(self.db, self.smap)  # what train, replay and diagd make
        feed = getattr(self.decoder, "feed_all", self.decoder.feed)
        stats = LogStats()
        for frame in iter_log_frames(self.path, stats=stats):
            feed(frame)
            if frame.is_error_frame or frame.is_remote_frame:
                continue
            t = float(frame.timestamp)
            self.frames += 1
            self.first_t = t if self.first_t is None else min(self.first_t, t)
            self.last_t = t if self.last_t is None else max(self.last_t, t)
            name = by_key.get((frame.arbitration_id, bool(frame.is_extended_id)))
            if name is None:
                continue
            seen = self.seen[name]
            seen.times.append(t)
            data = bytes(frame.data)
            try:
                decoded = self.msgs[name].decode(data, decode_choices=False)
            except Exception as exc:  # cantools: DecodeError, ValueError on short frames
                seen.decode_errors += 1
                seen.first_error = seen.first_error or _one_line(exc)
                continue
            self._message_checks(name, data, decoded)
            for role, ref in roles_of[name]:
                if ref.signal in decoded:
                    phys = float(decoded[ref.signal])
                    r = self.roles[role]
                    r.times.append(t)
                    r.values.append(phys * ref.scale + ref.offset)
                    r.out_dbc += _outside_dbc(self.sigs[role], phys)
        if stats.bad_lines:
            first = f" (first: {stats.shown[0]})" if stats.shown else ""
            self.warnings.append(f"{self.path}: {stats.bad_lines} bad line(s) skipped{first}")
        self._summarise()
        return self

    def _message_checks(self, name: str, data: bytes, decoded) -> None:
        from diagd.can.e2e import profile2_crc

        chk, seen = self.smap.checks(name), self.seen[name]
        if chk.counter is not None and chk.counter in decoded:
            c = int(decoded[chk.counter])
            bits = self.msgs[name].get_signal_by_name(chk.counter).length
            if seen.last_counter is not None and (c - seen.last_counter) % (1 << bits) != 1:
                seen.counter_jumps += 1
            seen.last_counter = c
        if chk.crc is not None:
            if chk.crc.kind == "autosar-p2":
                ok = len(data) >= 2 and data[0] == profile2_crc(
                    data, chk.crc.data_id_for(data[1] & 0x0F)
                )
            else:
                at = self.msgs[name].get_signal_by_name(chk.crc.signal).start // 8
                x = 0
                for i, b in enumerate(data):
                    x ^= b if i != at else 0
                ok = at < len(data) and data[at] == x
            seen.crc_bad += not ok

    def _summarise(self) -> None:
        import numpy as np

        from diagd.can.checks import DEFAULT_LIMITS
        from diagd.can.signalmap import OUTPUT_ROLES
        from diagd.can.suggest import ROLE_UNIT

        for name, seen in self.seen.items():
            msg = self.msgs[name]
            ident = _id(msg)
            ok = len(seen.times) - seen.decode_errors
            if not seen.times:
                self.problems.append(f"message {name} ({ident}) never appears in {self.path}")
            elif ok == 0:
                self.problems.append(
                    f"every {name} frame ({ident}) in {self.path} fails to decode: "
                    f"{seen.first_error}"
                )
            elif seen.decode_errors:
                self.warnings.append(
                    f"{self.path}: {seen.decode_errors} of {len(seen.times)} {name} frames fail "
                    f"to decode: {seen.first_error}"
                )
            crc = self.smap.checks(name).crc
            if crc is not None and ok and seen.crc_bad == ok:
                self.problems.append(
                    f"every {name} frame in {self.path} fails its {crc.kind} check: "
                    f"check [messages.{name}] crc (kind, data_id)"
                )
            elif crc is not None and seen.crc_bad:
                self.warnings.append(
                    f"{self.path}: {seen.crc_bad} of {ok} {name} frames fail their {crc.kind} "
                    "check (diagd drops them)"
                )
        ts = self.smap.sample_time_s
        starts = [r.times[0] for r in self.roles.values() if r.times]
        t0 = max(starts) if len(starts) == len(self.roles) else None
        steps = 0
        if t0 is not None and self.last_t is not None:
            steps = int(np.floor((self.last_t - t0) / ts + 1e-9)) + 1
        grid = t0 + ts * np.arange(steps) if t0 is not None else np.zeros(0)
        self.grid = (t0, steps)
        for role, ref in self.smap.roles.items():
            r, msg, sig = self.roles[role], self.msgs[ref.message], self.sigs[role]
            seen = self.seen[ref.message]
            period = float(np.median(np.diff(seen.times))) if len(seen.times) >= 2 else None
            # as the decoder: the DBC's cycle for a plain signal, else the role's own refresh
            refresh = float(np.median(np.diff(r.times))) if len(r.times) >= 2 else None
            plain = msg.cycle_time and sig.multiplexer_ids is None
            base = msg.cycle_time / 1000.0 if plain else refresh
            max_age = self.smap.checks(ref.message).max_age_s
            max_age = max_age if max_age is not None else (3 * base if base else None)
            limits = DEFAULT_LIMITS[role] if role in OUTPUT_ROLES else None
            vals = np.asarray(r.values)
            out_pl = None
            if limits and len(vals):
                out_pl = int(np.sum((vals < limits[0]) | (vals > limits[1])))
            missing = None
            if steps and max_age is not None:
                times = np.sort(np.asarray(r.times))
                last = times[np.searchsorted(times, grid, side="right") - 1]
                missing = float(np.mean(grid - last > max_age + 1e-9))
            row = {
                "role": role,
                "message": ref.message,
                "signal": ref.signal,
                "id": _id(msg),
                "frames": len(seen.times),
                "values": len(r.values),
                "period_ms": None if period is None else round(period * 1000, 3),
                "dbc_cycle_ms": msg.cycle_time or None,
                "min": float(vals.min()) if len(vals) else None,
                "max": float(vals.max()) if len(vals) else None,
                "out_dbc": r.out_dbc,
                "out_plausible": out_pl,
                "plausible": list(limits) if limits else None,
                "max_age_s": max_age,
                "missing_share": missing,
            }
            self.rows.append(row)
            where = f"{ref.message}.{ref.signal} ({role})"
            if seen.times and not r.values and len(seen.times) > seen.decode_errors:
                mux = f": its {sig.multiplexer_signal} = " + "/".join(
                    str(i) for i in sig.multiplexer_ids or ()
                ) + " never comes" if sig.multiplexer_ids else ""  # fmt: skip
                self.problems.append(
                    f"{where} is in none of the {len(seen.times)} {ref.message} frames of "
                    f"{self.path}{mux}"
                )
            elif limits and len(vals) and out_pl == len(vals):
                self.problems.append(
                    f"every value of {where} in {self.path} is outside the plausible "
                    f"{limits[0]:g}..{limits[1]:g} {ROLE_UNIT[role]} (seen {row['min']:.6g}..{row['max']:.6g}): "
                    "check scale/offset"
                )
            elif len(vals) and r.out_dbc == len(vals) and sig.minimum is not None:
                self.problems.append(
                    f"every value of {where} in {self.path} is outside the DBC's "
                    f"{sig.minimum:g}..{sig.maximum:g}: check the DBC or the log"
                )

    def as_dict(self) -> dict[str, Any]:
        from diagd.can.checks import DROP_REASONS

        t0, steps = self.grid
        span = None if self.first_t is None else self.last_t - self.first_t  # type: ignore[operator]
        msgs = []
        for name, seen in self.seen.items():
            chk = self.smap.checks(name)
            msgs.append({
                "message": name,
                "counter": chk.counter,
                "counter_jumps": seen.counter_jumps if chk.counter else None,
                "crc": chk.crc.kind if chk.crc else None,
                "crc_bad": seen.crc_bad if chk.crc else None,
                "decode_errors": seen.decode_errors,
            })  # fmt: skip
        dec = self.decoder.stats
        decoder = {
            "samples": dec.samples,
            "missing": getattr(self.decoder, "missing_samples", 0),
            "missing_by_role": getattr(self.decoder, "missing_by_role", {}),
            "rejected_by_reason": {r: n for r in DROP_REASONS if (n := dec.rejected_by_reason[r])},
            "counter_jumps": dec.counter_jumps,
        }
        return {
            "log": str(self.path),
            "frames": self.frames,
            "duration_s": None if span is None else round(span, 6),
            "grid_start_s": t0,
            "grid_steps": steps,
            "roles": self.rows,
            "messages": msgs,
            "decoder": decoder,
            "warnings": self.warnings,
            "problems": self.problems,
        }

    def text(self) -> str:
        d = self.as_dict()
        span = f"{d['duration_s']:.1f} s" if d["duration_s"] is not None else "no frames"
        ts_ms = self.smap.sample_time_s * 1000
        lines = [f"{self.path}: {self.frames} frames, {span}; {d['grid_steps']} diagnosis steps "
                 f"of {ts_ms:g} ms"]  # fmt: skip
        head = ("role", "message", "ID", "frames", "values", "period ms", "DBC ms", "min", "max",
                "out DBC", "out plausible", "missing")  # fmt: skip
        table: list[tuple[str, ...]] = [head]
        for r in self.rows:
            table.append((
                r["role"], f"{r['message']}.{r['signal']}", r["id"], str(r["frames"]),
                str(r["values"]), _num(r["period_ms"], ".1f"), _num(r["dbc_cycle_ms"], "g"),
                _num(r["min"], ".6g"), _num(r["max"], ".6g"), str(r["out_dbc"]),
                _num(r["out_plausible"], "d"), _num(r["missing_share"], ".1%"),
            ))  # fmt: skip
        lines += _aligned(table, right_from=3)
        checks = []
        for m in d["messages"]:
            parts = []
            if m["counter"]:
                parts.append(f"counter {m['counter']}: {m['counter_jumps']} jumps")
            if m["crc"]:
                parts.append(f"{m['crc']}: {m['crc_bad']} bad")
            if parts:
                checks.append(f"{m['message']} " + ", ".join(parts))
        if checks:
            lines.append("checks: " + "; ".join(checks))
        dec = d["decoder"]
        steps = dec["samples"] + dec["missing"]
        share = f" ({dec['missing'] / steps:.1%})" if steps else ""
        why = ", ".join(f"{k} {v}" for k, v in dec["rejected_by_reason"].items())
        lines.append(
            f"diagd's decoder: {dec['samples']} samples, {dec['missing']} missing{share}; "
            f"frames rejected: {why or 'none'}; counter jumps: {dec['counter_jumps']}"
        )
        lines += [f"problem: {p}" for p in self.problems]
        return "\n".join(lines)


def _outside_dbc(sig, phys: float) -> int:
    lo, hi = sig.minimum, sig.maximum
    if lo is None or hi is None or lo >= hi:
        return 0
    tol = abs(sig.scale) / 2
    return int(phys < lo - tol or phys > hi + tol)


def _id(msg) -> str:
    return f"0x{msg.frame_id:08X}" if msg.is_extended_frame else f"0x{msg.frame_id:03X}"


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _aligned(rows: list[tuple[str, ...]], right_from: int) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(c.rjust(w) if i >= right_from else c.ljust(w)
                  for i, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip()
        for r in rows
    ]  # fmt: skip
