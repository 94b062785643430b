"""The `diagd monitor` view: a state object fed with CAN frames, rendered as text lines.

`BusMonitor.feed(msg, now_s)` decodes one frame (cantools, the shared DBC) into a
`MonitorState`: the ECM signals, the daemon's residuals against the model's thresholds, the DTC
table from DIAG_DTC and the daemon heartbeat from DIAG_Status. `render(state, now_s)` turns a
state into lines of text. Neither touches a terminal or a bus, so both are tested with real
frames and no terminal; `diagd.commands.monitor` owns the bus and the screen.

Frames are untrusted: a frame that fails its E2E CRC, has the wrong length or does not decode is
counted (with the last reason) and changes nothing else.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import can

from diagd.commands.common import status_short
from diagd.dbc import (
    ACTUATION_ID,
    AIRPATH_ID,
    DTC_ID,
    RESIDUALS_ID,
    STATUS_ID,
    e2e_profiles,
)
from diagd.dtc import DEFAULT_TABLE, decode_dtc

# The status bits by their abbreviations (as `diagd replay` and `diagd demo`
# print them), spelled out in full.
STATUS_LEGEND = (
    "status bits: TF testFailed, TFTOC testFailedThisOperationCycle, PDTC pendingDTC, "
    "CDTC confirmedDTC, TNCSLC testNotCompletedSinceLastClear, TFSLC testFailedSinceLastClear, "
    "TNCTOC testNotCompletedThisOperationCycle, WIR warningIndicatorRequested"
)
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
BAR_WIDTH = 31  # odd: the centre cell is zero


def status_bits(status: int) -> str:
    """``0x2F`` -> ``TF TFTOC PDTC CDTC TFSLC`` (``-`` when no bit is set)."""
    return status_short(status)


@dataclass(frozen=True)
class Thresholds:
    """Detection thresholds (scaled units): positive magnitudes per channel, and eq. 9's."""

    hi: tuple[float, float, float]
    lo: tuple[float, float, float]
    combined: float
    source: str = "model"

    @classmethod
    def from_detector(cls, cfg, source: str = "model") -> Thresholds:
        """From a ``diagd.detect.DetectorConfig`` (``Diagnoser.detector``)."""
        return cls(tuple(cfg.hi), tuple(cfg.lo), float(cfg.combined), source)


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
    started_s: float = 0.0
    signals: dict[str, float] = field(default_factory=dict)
    signals_s: float | None = None
    counter: int | None = None  # last ECM_AirPath alive counter
    residuals: tuple[float, float, float] | None = None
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


class BusMonitor:
    """Decodes frames into a `MonitorState` (river style: `feed` updates it in place)."""

    def __init__(self, db, thresholds: Thresholds | None = None, bus: str = "", now_s=0.0):
        self.db = db
        self._msgs = {}
        for fid in (AIRPATH_ID, ACTUATION_ID, DTC_ID, RESIDUALS_ID, STATUS_ID):
            try:
                self._msgs[fid] = db.get_message_by_frame_id(fid)
            except KeyError:
                pass  # an older DBC without the DIAG frames: those IDs count as other
        self._e2e = e2e_profiles(db)
        self.state = MonitorState(bus=bus, thresholds=thresholds, started_s=now_s)

    def _bad(self, fid: int, why: str) -> None:
        st = self.state
        st.bad_frames += 1
        st.last_bad = f"0x{fid:03X} {why}"

    def feed(self, msg: can.Message, now_s: float) -> None:
        """Take one received frame (receive time ``now_s``); never raises on frame content."""
        st = self.state
        st.total_frames += 1
        if msg.is_error_frame or msg.is_remote_frame:
            st.other_frames += 1
            return
        fid = msg.arbitration_id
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
        if fid in (AIRPATH_ID, ACTUATION_ID):
            for name, v in values.items():
                if name not in ("CRC", "AliveCounter"):
                    st.signals[name] = float(v)
            if fid == AIRPATH_ID:
                st.counter = int(values["AliveCounter"])
            st.signals_s = now_s
        elif fid == RESIDUALS_ID:
            self._residuals(values, now_s)
        elif fid == DTC_ID:
            self._dtc(values, now_s)
        elif fid == STATUS_ID:
            st.status = {k: (str(v) if k == "DaemonState" else int(v)) for k, v in values.items()}
            st.status_s = now_s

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
        fields = dict(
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

_RED, _YELLOW, _GREEN, _BOLD, _DIM, _RESET = (
    "\x1b[31m",
    "\x1b[33m",
    "\x1b[32m",
    "\x1b[1m",
    "\x1b[2m",
    "\x1b[0m",
)


def _c(text: str, code: str, color: bool) -> str:
    return f"{code}{text}{_RESET}" if color else text


def _age(now_s: float, t: float | None) -> str:
    if t is None:
        return "never"
    a = max(0.0, now_s - t)
    return f"{a:.1f} s ago" if a < 100 else f"{a:.0f} s ago"


def _section(title: str, width: int, color: bool) -> str:
    text = f"-- {title} "
    return _c(text + "-" * max(0, width - len(text)), _BOLD, color)


def residual_bar(value: float, lo: float | None, hi: float | None, scale: float) -> str:
    """A centred bar of ``value`` on [-scale, +scale], ``:`` at -lo and +hi, ``<``/``>`` when
    the value is off the scale. lo None: a one-sided bar on [0, scale] (the combined residual)."""
    n = BAR_WIDTH
    cells = [" "] * n
    if lo is None:
        # One-sided: cell k covers (k/n .. (k+1)/n) * scale.
        fill = 0 if not math.isfinite(value) else int(round(max(0.0, value) / scale * n))
        for k in range(min(fill, n)):
            cells[k] = "#"
        if hi is not None:
            m = min(n - 1, int(round(hi / scale * n)))
            cells[m] = "|" if fill > m else ":"
        if value > scale:
            cells[-1] = ">"
        return "[" + "".join(cells) + "]"
    mid = n // 2
    half = n // 2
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


def _render_signals(st: MonitorState, now_s: float, color: bool) -> list[str]:
    if st.signals_s is None:
        return ["  no ECM_AirPath/ECM_Actuation frames yet (is the ECU on this bus?)"]
    out = []
    for sig, label, unit, fmt in SIGNAL_ROWS:
        v = st.signals.get(sig)
        shown = fmt.format(v) if v is not None else "       -"
        out.append(f"  {label:<22}{shown} {unit}")
    age = now_s - st.signals_s
    line = f"  alive counter {st.counter if st.counter is not None else '-'}, updated {_age(now_s, st.signals_s)}"
    if age > STALE_S:
        line += "  " + _c("STALE: no ECM frames", _YELLOW, color)
    out.append(line)
    return out


def _render_residuals(st: MonitorState, now_s: float, color: bool) -> list[str]:
    if st.residuals_s is None:
        return ["  no DIAG_Residuals frames yet (is diagd running on this bus?)"]
    th = st.thresholds
    out = []
    rows = [
        (RESIDUAL_NAMES[i], st.residuals[i], th.lo[i] if th else None, th.hi[i] if th else None)
        for i in range(3)
    ]
    for i, (name, v, lo, hi) in enumerate(rows):
        scale = 2.0 * max(lo, hi) if th else 0.1
        over = th is not None and (v > hi or v < -lo)
        thr = f"-{lo:.3f}/+{hi:.3f}" if th else "       -      "
        mark = _c("ABOVE", _RED, color) if over else ("ok" if th else "")
        out.append(
            f"  {name:<12}{v:+7.3f} {residual_bar(v, lo, hi, scale)} {thr}  {mark:<5}"
            + (f"  over {st.above[i]}" if th else "")
        )
    c = st.combined
    ct = th.combined if th else None
    scale = 2.0 * ct if th else 0.2
    over = th is not None and c > ct
    mark = _c("ABOVE", _RED, color) if over else ("ok" if th else "")
    thr = f"      {ct:.3f}  " if th else "       -      "
    out.append(
        f"  {'combined':<12}{c:7.3f} {residual_bar(c, None, ct, scale)} {thr}  {mark:<5}"
        + (f"  over {st.above[3]}" if th else "")
    )
    note = f"  {st.residual_frames} frames, updated {_age(now_s, st.residuals_s)}"
    if th is not None:
        note += "; bars span 2x threshold, ':' marks it; over = frames above (since start)"
    if now_s - st.residuals_s > STALE_S:
        note += "  " + _c("STALE", _YELLOW, color)
    out.append(note)
    return out


def _render_dtcs(st: MonitorState, now_s: float, color: bool, width: int) -> list[str]:
    if not st.dtcs:
        return ["  no DIAG_DTC frames yet (diagd sends one per status change, 1/s while active)"]
    head = f"  {'DTC':<6} {'status':<6} {'bits':<30} {'class':<14} {'conf':>6} {'occ':>4} {'FDC':>5}  last seen"
    out = [head]
    for row in sorted(st.dtcs.values(), key=lambda r: r.code):
        bits = status_bits(row.status)
        line = (
            f"  {row.code:<6} 0x{row.status:02X}   {bits:<30} {row.fault_class:<14} "
            f"{row.confidence_pct:5.1f}% {row.occurrence:>4} {row.fdc:>5}  {_age(now_s, row.last_seen_s)}"
        )
        meaning = DTC_MEANING.get(row.code)
        if meaning and width >= len(line) + 4 + 20:
            line += "  " + meaning[: width - len(line) - 2]
        if row.status & 0x01:  # testFailed: the fault is present now
            line = _c(line, _RED, color)
        elif row.status & 0x0C:  # pending or confirmed, not failing now
            line = _c(line, _YELLOW, color)
        out.append(line)
    out.extend(_wrap(STATUS_LEGEND, width, "  "))
    return out


def _render_status(st: MonitorState, now_s: float, color: bool) -> list[str]:
    if st.status is None:
        return ["  no DIAG_Status frames yet (diagd sends one a second)"]
    s = st.status
    state = str(s.get("DaemonState"))
    shown = _c(state, _GREEN if state == "running" else _YELLOW, color)
    line = (
        f"  state {shown}, active DTCs {s.get('ActiveDTCs')}, frames accepted "
        f"{s.get('FramesAccepted')}, rejected {s.get('FramesRejected')}, samples "
        f"{s.get('Samples')}; updated {_age(now_s, st.status_s)}"
    )
    if now_s - st.status_s > 3.0:
        line += "  " + _c("STALE: no heartbeat", _YELLOW, color)
    return [line]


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
    """The whole view as lines (no trailing newlines). ``color`` adds ANSI colour codes."""
    st = state
    width = max(60, int(width))
    up = max(0.0, now_s - st.started_s)
    th = st.thresholds
    head = (
        f"diagd monitor  {st.bus}  up {up:.1f} s  frames {st.total_frames}"
        f" (shown {sum(st.frames.values())}, other {st.other_frames}, bad {st.bad_frames})"
    )
    lines = [_c(head, _BOLD, color)]
    if st.bad_frames:
        lines.append("  " + _c(f"last bad frame: {st.last_bad}", _YELLOW, color))
    lines.append(_section("signals (ECM_AirPath 0x100, ECM_Actuation 0x101)", width, color))
    lines += _render_signals(st, now_s, color)
    src = f"thresholds from {th.source}" if th else "no thresholds (no model)"
    lines.append(_section(f"residuals (DIAG_Residuals 0x6F1, scaled; {src})", width, color))
    lines += _render_residuals(st, now_s, color)
    lines.append(_section("DTCs (DIAG_DTC 0x6F0)", width, color))
    lines += _render_dtcs(st, now_s, color, width)
    lines.append(_section("daemon (DIAG_Status 0x6F2)", width, color))
    lines += _render_status(st, now_s, color)
    return lines
