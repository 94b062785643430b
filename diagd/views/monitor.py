"""The `diagd monitor` view: a state object fed with CAN frames, rendered as text lines.

`BusMonitor.feed(msg, now_s)` decodes one frame (cantools, the shared DBC) into a
`MonitorState`: the ECM signals, the daemon's residuals against the model's thresholds, the DTC
table from DIAG_DTC and the daemon heartbeat from DIAG_Status. `render(state, now_s)` turns a
state into lines of text. Neither touches a terminal or a bus, so both are tested with real
frames and no terminal; `diagd.cli.monitor` owns the bus and the screen.

Frames are untrusted: a frame that fails its E2E CRC, has the wrong length or does not decode is
counted (with the last reason) and changes nothing else.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can

from diagd.can.dbc import (
    ACTUATION_ID,
    AIRPATH_ID,
    DTC_ID,
    RESIDUALS_ID,
    STATUS_ID,
    e2e_profiles,
)
from diagd.can.mapped import MappedDecoder
from diagd.can.signalmap import SignalMap
from diagd.can.sources import is_paired_layout
from diagd.can.txframes import own_messages, tx_ids
from diagd.dtc.status import Status
from diagd.dtc.table import DEFAULT_TABLE, decode_dtc
from diagd.schema import RESIDUAL_UNITS, SIGNAL_OF_FIELD
from diagd.views.status_text import status_short

RESIDUAL_NAMES = ("speed", "pressure", "temperature")
RESIDUAL_SIGNALS = ("ResSpeed", "ResPressure", "ResTemperature")
# ECM signals shown, in display order: (signal, label, unit, format).
SIGNAL_ROWS = (
    ("EngineSpeed", "engine speed", "rpm", "{:8.1f}"),
    ("ManifoldPressure", "manifold pressure", "kPa", "{:8.2f}"),
    ("ManifoldTemperature", "manifold temperature", "degC", "{:8.2f}"),
    ("ThrottleAngle", "throttle angle", "deg", "{:8.2f}"),
    ("FuelMassFlow", "fuel mass flow", "g/s", "{:8.4f}"),
)
DTC_MEANING = {d.code: d.description for d in DEFAULT_TABLE}
STALE_S = 1.0  # data older than this is marked stale
BAR_WIDTH = 23  # odd: the centre cell is zero


def status_bits(status: int) -> str:
    """``0x2F`` -> ``TF TFTOC PDTC CDTC TFSLC`` (``-`` when no bit is set)."""
    return status_short(status)


@dataclass(frozen=True)
class Thresholds:
    """Detection thresholds (scaled units): positive magnitudes per channel, and eq. 9's."""

    hi: tuple[float, ...]  # one per channel, CHANNELS order
    lo: tuple[float, ...]
    combined: float
    source: str = "model"
    spans: tuple[float, ...] | None = None  # rpm, kPa, K per scaled unit (the model's scaling)

    @classmethod
    def from_detector(cls, cfg, source: str = "model", spans=None) -> Thresholds:
        """From a ``diagd.diagnosis.detect.DetectorConfig`` (``Diagnoser.detector``) and the
        model's output spans (``model.scaling_.y_span``), for physical units."""
        sp = None if spans is None else tuple(float(v) for v in spans)
        return cls(tuple(cfg.hi), tuple(cfg.lo), float(cfg.combined), source, sp)


@dataclass
class DtcRow:
    """The latest DIAG_DTC report of one DTC."""

    code: str  # SAE J2012, e.g. "P0106"
    dtc: int  # 3-byte DTC number
    status: int  # ISO 14229-1 status byte
    fault_class: str  # DIAG_DTC.FaultClass value name
    confidence_pct: float
    occurrence: int
    fdc: int  # fault detection counter, -128..127
    first_seen_s: float
    last_seen_s: float
    reports: int = 1


@dataclass
class MonitorState:
    """Everything the view shows; times are the monitor's clock (s)."""

    bus: str = ""
    thresholds: Thresholds | None = None
    no_thresholds_why: str = ""  # why there are none (e.g. the model file does not load)
    started_s: float = 0.0
    signals: dict[str, float] = field(default_factory=dict)
    signals_s: float | None = None
    counter: int | None = None  # last ECM_AirPath alive counter
    residuals: tuple[float, ...] | None = None  # one per channel, CHANNELS order
    combined: float | None = None
    residuals_s: float | None = None
    residual_frames: int = 0
    above: list[int] = field(default_factory=lambda: [0, 0, 0, 0])  # frames over threshold
    dtcs: dict[int, DtcRow] = field(default_factory=dict)
    status: dict[str, object] | None = None
    status_s: float | None = None
    frames: Counter = field(default_factory=Counter)  # accepted frames per ID
    total_frames: int = 0
    other_frames: int = 0  # IDs the view does not show (UDS, other ECUs)
    bad_frames: int = 0
    last_bad: str = ""
    bus_errors: int = 0  # errors raised by the bus itself (interface down, ...)
    last_bus_error: str = ""
    last_bus_error_s: float | None = None


class BusMonitor:
    """Decodes frames into a `MonitorState` (river style: `feed` updates it in place)."""

    def __init__(
        self,
        db,
        thresholds: Thresholds | None = None,
        bus: str = "",
        now_s=0.0,
        signals: SignalMap | None = None,
    ):
        """``signals``: the model's signal map (None: engine.dbc's). A vehicle's map: its
        messages are checked and sampled as the daemon does (MappedDecoder), and diagd's
        frames are looked for on the map's [tx] IDs."""
        self.db = db
        self._msgs = {}
        self._mapped: MappedDecoder | None = None
        if signals is not None and not is_paired_layout(signals):
            self._mapped = MappedDecoder(db, signals)
        else:
            for fid in (AIRPATH_ID, ACTUATION_ID):
                try:
                    self._msgs[fid] = db.get_message_by_frame_id(fid)
                except KeyError:
                    pass  # a DBC without the ECM frames: those IDs count as other
        own = own_messages(db)
        ids = tx_ids(db, signals.tx if signals is not None else None)
        self._kind = {ids["dtc_id"]: DTC_ID, ids["residuals_id"]: RESIDUALS_ID}
        self._kind[ids["status_id"]] = STATUS_ID
        for key, fid in ids.items():
            self._msgs[fid] = own[key]
        self._e2e = e2e_profiles(db)
        self.state = MonitorState(bus=bus, thresholds=thresholds, started_s=now_s)

    def _bad(self, fid: int, why: str) -> None:
        st = self.state
        st.bad_frames += 1
        st.last_bad = f"0x{fid:03X} {why}"

    def bus_error(self, exc: BaseException, now_s: float) -> None:
        """Note an error the bus raised while receiving (the view keeps running)."""
        st = self.state
        st.bus_errors += 1
        st.last_bus_error = f"{type(exc).__name__}: {exc}"[:200]
        st.last_bus_error_s = now_s

    def feed(self, msg: can.Message, now_s: float) -> None:
        """Take one received frame (receive time ``now_s``); never raises on frame content."""
        st = self.state
        st.total_frames += 1
        if msg.is_error_frame or msg.is_remote_frame:
            st.other_frames += 1
            return
        fid = msg.arbitration_id
        if self._mapped is not None and self._mapped.consumes(fid, msg.is_extended_id):
            self._feed_mapped(msg, now_s)
            return
        m = None if msg.is_extended_id else self._msgs.get(fid)
        if m is None:
            st.other_frames += 1
            return
        data = bytes(msg.data)
        if len(data) != m.length:
            self._bad(fid, f"{m.name}: {len(data)} bytes, want {m.length}")
            return
        prof = self._e2e.get(fid)
        if prof is not None and not prof.check(data):
            self._bad(fid, f"{m.name}: E2E CRC mismatch")
            return
        try:
            values = m.decode(data, decode_choices=True, scaling=True)
        except Exception as exc:  # cantools raises several types on bad content
            self._bad(fid, f"{m.name}: cannot decode ({exc})")
            return
        st.frames[fid] += 1
        if self._mapped is None and fid in (AIRPATH_ID, ACTUATION_ID):
            for name, v in values.items():
                if name not in ("CRC", "AliveCounter"):
                    st.signals[name] = float(v)
            if fid == AIRPATH_ID:
                st.counter = int(values["AliveCounter"])
            st.signals_s = now_s
            return
        kind = self._kind.get(fid)
        if kind == RESIDUALS_ID:
            self._residuals(values, now_s)
        elif kind == DTC_ID:
            self._dtc(values, now_s)
        elif kind == STATUS_ID:
            st.status = {k: (str(v) if k == "DaemonState" else int(v)) for k, v in values.items()}
            st.status_s = now_s

    def _feed_mapped(self, msg: can.Message, now_s: float) -> None:
        dec = self._mapped
        assert dec is not None
        before = dec.stats_.rejected
        samples = dec.feed_all(msg)
        if dec.stats_.rejected > before and dec.last_rejection is not None:
            self._bad(msg.arbitration_id, dec.last_rejection.detail)
            return
        self.state.frames[msg.arbitration_id] += 1
        for s in samples:  # shown under engine.dbc's names, in the roles' units
            for fname, sig in SIGNAL_OF_FIELD.items():
                self.state.signals[sig] = float(getattr(s, fname))
            self.state.counter = s.counter
            self.state.signals_s = now_s

    def _residuals(self, values, now_s: float) -> None:
        st = self.state
        r = tuple(float(values[s]) for s in RESIDUAL_SIGNALS)
        c = float(values["ResCombined"])
        st.residuals, st.combined, st.residuals_s = r, c, now_s
        st.residual_frames += 1
        th = st.thresholds
        if th is not None:
            for i in range(3):
                if r[i] > th.hi[i] or r[i] < -th.lo[i]:
                    st.above[i] += 1
            if c > th.combined:
                st.above[3] += 1

    def _dtc(self, values, now_s: float) -> None:
        st = self.state
        number = int(values["DTC"])
        try:
            code, _ = decode_dtc(number)
        except ValueError:
            code = f"0x{number:06X}"
        row = st.dtcs.get(number)
        fields: dict[str, Any] = dict(  # DtcRow fields of the report (mixed types)
            status=int(values["DTCStatus"]),
            fault_class=str(values["FaultClass"]),
            confidence_pct=float(values["Confidence"]),
            occurrence=int(values["OccurrenceCounter"]),
            fdc=int(values["FaultDetectionCounter"]),
            last_seen_s=now_s,
        )
        if row is None:
            st.dtcs[number] = DtcRow(code=code, dtc=number, first_seen_s=now_s, **fields)
        else:
            for k, v in fields.items():
                setattr(row, k, v)
            row.reports += 1


# -- rendering ----------------------------------------------------------------------------------
# Lines are built as plain text, cut to the width, and only then coloured, so a cut never
# leaves an escape sequence open and widths are counted in visible characters.

_RED, _YELLOW, _GREEN, _BOLD, _RESET = "\x1b[31m", "\x1b[33m", "\x1b[32m", "\x1b[1m", "\x1b[0m"
_TOKENS = (("ABOVE", _RED), ("STALE", _YELLOW), ("running", _GREEN))


def _age(now_s: float, t: float | None) -> str:
    if t is None:
        return "never"
    a = max(0.0, now_s - t)
    return f"{a:.1f}s ago" if a < 100 else f"{a:.0f}s ago"


def residual_bar(value: float, lo: float | None, hi: float | None, scale: float) -> str:
    """A centred bar of ``value`` on [-scale, +scale], ``:`` at -lo and +hi (``|`` where the bar
    crosses them), ``<``/``>`` when the value is off the scale. lo None: a one-sided bar on
    [0, scale] (the combined residual)."""
    n = BAR_WIDTH
    cells = [" "] * n
    if lo is None:
        fill = 0 if not math.isfinite(value) else int(round(max(0.0, value) / scale * n))
        for k in range(min(fill, n)):
            cells[k] = "#"
        if hi is not None:
            m = min(n - 1, int(round(hi / scale * n)))
            cells[m] = "|" if fill > m else ":"
        if value > scale:
            cells[-1] = ">"
        return "[" + "".join(cells) + "]"
    mid = half = n // 2
    pos = 0 if not math.isfinite(value) else int(round(value / scale * half))
    pos = max(-half, min(half, pos))
    a, b = sorted((mid, mid + pos))
    for k in range(a, b + 1):
        cells[k] = "#"
    cells[mid] = "#" if pos else "0"
    for t, sign in ((hi, 1), (lo, -1)):
        if t is not None:
            k = mid + sign * min(half, int(round(t / scale * half)))
            cells[k] = "|" if cells[k] == "#" else ":"
    if value > scale:
        cells[-1] = ">"
    elif value < -scale:
        cells[0] = "<"
    return "[" + "".join(cells) + "]"


class _Page:
    """Plain lines, each with an optional whole-line colour."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str | None]] = []

    def add(self, text: str, colour: str | None = None) -> None:
        self.lines.append((text, colour))

    def section(self, title: str, width: int) -> None:
        text = f"-- {title} "
        self.add(text + "-" * max(0, width - len(text)), _BOLD)

    def out(self, width: int, color: bool) -> list[str]:
        res = []
        for text, colour in self.lines:
            text = text[:width]
            if color:
                if colour is not None:
                    text = f"{colour}{text}{_RESET}"
                else:
                    for tok, code in _TOKENS:
                        text = text.replace(tok, f"{code}{tok}{_RESET}")
            res.append(text)
        return res


def _signals(p: _Page, st: MonitorState, now_s: float) -> None:
    if st.signals_s is None:
        p.add("  no ECM_AirPath/ECM_Actuation frames yet (is the ECU on this bus?)")
        return
    cells = []
    for sig, label, unit, fmt in SIGNAL_ROWS:
        v = st.signals.get(sig)
        shown = fmt.format(v) if v is not None else "       -"
        cells.append(f"{label:<21}{shown} {unit:<4}")
    ctr = st.counter if st.counter is not None else "-"
    stale = "  STALE: no ECM frames" if now_s - st.signals_s > STALE_S else ""
    cells.append(f"alive counter {ctr}, {_age(now_s, st.signals_s)}{stale}")
    for i in range(0, len(cells), 2):
        p.add("  " + "   ".join(cells[i : i + 2]))


def _residuals(p: _Page, st: MonitorState, now_s: float, width: int = 80) -> None:
    res, c = st.residuals, st.combined  # set together with residuals_s
    if st.residuals_s is None or res is None or c is None:
        p.add("  no DIAG_Residuals frames yet (is diagd running on this bus?)")
        return
    th = st.thresholds
    for i, name in enumerate(RESIDUAL_NAMES):
        v = res[i]
        if th:
            lo, hi = th.lo[i], th.hi[i]
            bar = residual_bar(v, lo, hi, 2.0 * max(lo, hi))
            mark = "ABOVE" if v > hi or v < -lo else "ok"
            tail = f" -{lo:.3f}/+{hi:.3f} {mark:<5} {st.above[i]:>5} over"
        else:
            bar, tail = residual_bar(v, None, None, 0.1), ""
        p.add(f"  {name:<11} {v:+7.3f} {bar}{tail}")
    if th:
        ct = th.combined
        bar = residual_bar(c, None, ct, 2.0 * ct)
        mark = "ABOVE" if c > ct else "ok"
        tail = f" {ct:13.3f} {mark:<5} {st.above[3]:>5} over"
    else:
        bar, tail = residual_bar(c, None, None, 0.2), ""
    p.add(f"  {'combined':<11} {c:7.3f} {bar}{tail}")
    if th is not None and th.spans is not None:
        cells = [
            f"{RESIDUAL_NAMES[i][:5]} {res[i] * k:+.3g} {u} "
            f"(-{th.lo[i] * k:.3g}/+{th.hi[i] * k:.3g})"
            for i, (k, u) in enumerate(zip(th.spans, RESIDUAL_UNITS, strict=True))
        ]
        for line in _wrap("in physical units: " + ", ".join(cells), width - 1, "  "):
            p.add(line)
    note = f"  {st.residual_frames} frames, {_age(now_s, st.residuals_s)}"
    if th is not None:
        note += "; bars span 2x threshold (':'); over = frames above it"
    if now_s - st.residuals_s > STALE_S:
        note += "  STALE"
    p.add(note)


def _dtcs(p: _Page, st: MonitorState, now_s: float, width: int) -> None:
    if not st.dtcs:
        p.add(
            "  no DIAG_DTC frames yet (diagd sends one per status change, and each stored DTC 1/s)"
        )
        return
    rows = sorted(st.dtcs.values(), key=lambda r: r.code)
    bw = max(4, *(len(status_bits(r.status)) for r in rows))
    cw = max(5, *(len(r.fault_class) for r in rows))

    def fmt(code, status, bits, cls, conf, occ, fdc, seen, with_class):
        mid = f" {cls:<{cw}}" if with_class else ""
        return f"  {code:<5} {status:<6} {bits:<{bw}}{mid} {conf:>6} {occ:>3} {fdc:>4}  {seen}"

    head = ("DTC", "status", "bits", "class", "conf", "occ", "FDC", "last seen")
    # Narrow terminals drop the class column first (the code already names the fault), then
    # the word "ago".
    with_class, ago = next(
        (
            (c, a)
            for c, a in ((True, True), (False, True))
            if len(fmt(*head[:7], "9.9s ago", c)) < width
        ),
        (False, False),
    )
    p.add(fmt(*head[:7], head[7] if ago else "seen", with_class))
    used = 0
    for r in rows:
        seen = _age(now_s, r.last_seen_s)
        line = fmt(
            r.code,
            f"0x{r.status:02X}",
            status_bits(r.status),
            r.fault_class,
            f"{r.confidence_pct:.1f}%",
            r.occurrence,
            r.fdc,
            seen if ago else seen.removesuffix(" ago"),
            with_class,
        )
        meaning = DTC_MEANING.get(r.code)
        if meaning and width - len(line) >= 24:
            line += "  " + meaning
        # testFailed: failing now (red); pending or confirmed but passing: yellow.
        failing = r.status & Status.TEST_FAILED
        remembered = r.status & (Status.PENDING_DTC | Status.CONFIRMED_DTC)
        p.add(line, _RED if failing else _YELLOW if remembered else None)
        used |= r.status
    legend = [f"{b.abbrev} {b.iso_name}" for b in Status if used & b]
    for line in _wrap("bits: " + ", ".join(legend), width - 1, "  "):
        p.add(line)


def _status_lines(st: MonitorState, now_s: float, width: int) -> list[str]:
    if st.status is None or st.status_s is None:  # set together
        return ["  daemon: no DIAG_Status frames yet (diagd sends one a second)"]
    s = st.status
    stale = "  STALE: no heartbeat" if now_s - st.status_s > 3.0 else ""
    text = (
        f"daemon {s.get('DaemonState')}, active DTCs {s.get('ActiveDTCs')}, frames accepted "
        f"{s.get('FramesAccepted')}, rejected {s.get('FramesRejected')}, samples "
        f"{s.get('Samples')}, {_age(now_s, st.status_s)}{stale}"
    )
    return _wrap(text, width, "  ")


def _wrap(text: str, width: int, indent: str) -> list[str]:
    """Greedy word wrap; every line starts with ``indent``."""
    lines, cur = [], ""
    for w in text.split():
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = ""
        cur = f"{cur} {w}" if cur else indent + w
    if cur:
        lines.append(cur)
    return lines


def render(
    state: MonitorState, now_s: float, *, width: int = 100, color: bool = False
) -> list[str]:
    """The whole view as lines of at most ``width`` visible characters (no newlines), most
    important first so that a short terminal loses the end. ``color`` adds ANSI colours."""
    st = state
    width = max(60, int(width))
    up = max(0.0, now_s - st.started_s)
    p = _Page()
    p.add(
        f"diagd monitor {st.bus}: {st.total_frames} frames, {st.bad_frames} bad, "
        f"{st.other_frames} other, up {up:.0f}s",
        _BOLD,
    )
    if st.bad_frames:
        p.add(f"  last bad frame: {st.last_bad}", _YELLOW)
    if st.bus_errors:
        p.add(
            f"  bus errors {st.bus_errors}, last {_age(now_s, st.last_bus_error_s)}: "
            f"{st.last_bus_error}",
            _RED,
        )
    for line in _status_lines(st, now_s, width - 1):
        p.add(line)
    p.section("signals (ECM_AirPath 0x100, ECM_Actuation 0x101)", width - 1)
    _signals(p, st, now_s)
    th = st.thresholds
    src = f"thresholds: {th.source}" if th else "no thresholds"
    p.section(f"residuals, scaled (DIAG_Residuals 0x6F1; {src})", width - 1)
    if th is None and st.no_thresholds_why:
        p.add(f"  no thresholds: {st.no_thresholds_why}", _YELLOW)
    _residuals(p, st, now_s, width)
    p.section("DTCs (DIAG_DTC 0x6F0)", width - 1)
    _dtcs(p, st, now_s, width)
    return p.out(width - 1, color)
