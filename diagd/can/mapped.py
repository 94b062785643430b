"""The decoder of a vehicle's own DBC: mapped signals sampled on a fixed grid (zero-order hold).

A :class:`~diagd.can.signalmap.SignalMap` names the message and signal of each role. Every
frame of a mapped message is checked, in order: kind (error, remote, CAN FD against what the
DBC declares), length (the DBC's), the configured CRC or checksum (``autosar-p2``: byte 0 over
bytes 1.. and the data ID of the counter value; ``xor8``: the checksum byte = XOR of the
others), decoding with cantools (multiplexed messages: a signal counts only when its
multiplexer value is present; big-endian, extended IDs as declared), the DBC min/max of each
mapped signal and the plausibility limits of the output roles (in the role's unit). The alive
counter, where the map names one, must step by 1 (mod 2^bits): a jump is an event
(``counter_jump``) and the frame is used; a repeated counter means the sender did not refresh
the data, so its values are not taken as new.

Samples lie on a grid of the map's ``sample_time`` in frame time, from the first moment every
role has a value: sample k at ``t0 + k * sample_time`` holds each role's latest value, and is
emitted when the first frame after it arrives. A role whose value is older than its
``max_age_s`` (default: 3 of its periods; the period is the DBC's ``GenMsgCycleTime`` for a
plain signal, otherwise measured on the bus) makes the sample missing: it is counted and not
emitted, and the diagnoser sees the time gap (bridge, hold or restart as for lost frames).
A sample's ``counter`` is k mod 16, so gaps read the same by time and by counter.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diagd.can.arrays import AMBIENT_FIELDS, SAMPLE_DTYPES, SampleArrays
from diagd.can.checks import (
    COUNTER_JUMP,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    OUTCOMES,
    DecoderStats,
    FrameIssue,
    fmt_value,
    merge_limits,
)
from diagd.can.e2e import profile2_crc
from diagd.can.signalmap import OUTPUT_ROLES, CrcSpec, SignalMap
from diagd.schema import AmbientSample, Sample

logger = logging.getLogger(__name__)

# Roles in Sample order, then the ambient roles, which go into an AmbientSample.
SAMPLE_ROLES: tuple[str, ...] = ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
ALL_ROLES: tuple[str, ...] = (*SAMPLE_ROLES, "ambient_kpa", "ambient_degc")
_AMBIENT = ALL_ROLES.index("ambient_kpa")
_AMBIENT_DEGC = ALL_ROLES.index("ambient_degc")
PERIOD_INTERVALS = 16  # refresh intervals measured before a role's period is fixed
PROVISIONAL_MAX_AGE_S = 1.0  # before a role's period is known
MAX_EMIT_PER_FRAME = 100_000
BACKWARD_RESET_S = 0.5  # frame time going back more than this: a new recording  # bound on the grid steps one frame can complete
_OUT = {name: i for i, name in enumerate(OUTCOMES)}


@dataclass(frozen=True)
class RoleRead:
    """One role read from one message: DBC range in DBC units, limits in the role's unit."""

    role: str
    index: int  # into ALL_ROLES
    signal: str
    scale: float
    offset: float
    dbc_low: float
    dbc_high: float
    low: float
    high: float
    unit: str
    multiplexed: bool


@dataclass(frozen=True)
class MessagePlan:
    """What the decoder does with one mapped message."""

    name: str
    frame_id: int
    extended: bool
    fd: bool
    length: int
    message: Any  # cantools Message
    reads: tuple[RoleRead, ...]
    counter: str | None
    counter_mod: int
    crc: CrcSpec | None
    xor_byte: int | None
    period_s: float | None  # the DBC's GenMsgCycleTime, s
    max_age_s: float | None  # the map's, s


@dataclass(slots=True)
class GridState:
    """What the mapped decoder carries from frame to frame."""

    values: list[float]
    times: list[float]  # frame time of each role's latest value, s (-inf: none yet)
    intervals: list[list[float]]  # first refresh intervals per role, s
    period: list[float | None]  # per role, s
    fixed: list[bool]  # the period is the DBC's (not measured)
    last_counter: dict[str, int] = field(default_factory=dict)
    t0: float | None = None  # grid origin, s
    k: int = 0  # next grid step to emit
    missing: int = 0
    missing_by_role: dict[str, int] = field(default_factory=dict)


class MappedDecoder:
    """Checks a vehicle's frames and samples the mapped signals on the map's grid.

    The same interface as :class:`diagd.can.decoder.FrameDecoder` (``feed``, ``stats``,
    ``reset``, ``last_rejection``, ``decode_arrays``), plus :meth:`feed_all` (one frame can
    complete several grid steps) and ``missing`` counters. Never raises on an input frame.
    """

    bulk_replay = False  # grid samples are made frame by frame: replay streams

    def __init__(
        self,
        db,
        signal_map: SignalMap,
        *,
        limits: Mapping[str, tuple[float, float] | None] | None = None,
    ) -> None:
        signal_map.check_against(db)
        self.db = db
        self.signal_map = signal_map
        self.sample_time_s = float(signal_map.sample_time_s)
        self.limits = merge_limits(limits)
        self.plans: dict[tuple[int, bool], MessagePlan] = {}
        for name in signal_map.message_names:
            plan = self._plan(name)
            self.plans[(plan.frame_id, plan.extended)] = plan
        self.mapped = tuple(r for r in ALL_ROLES if r in signal_map.roles)
        self.has_fuel = "fuel_gps" in signal_map.roles
        self.has_ambient = "ambient_kpa" in signal_map.roles or "ambient_degc" in signal_map.roles
        # which ambient values a sample carries (NaN: the map does not read it)
        self._ambient_read = tuple(r in signal_map.roles for r in ("ambient_kpa", "ambient_degc"))
        self.role_max_age: list[float | None] = [None] * len(ALL_ROLES)
        for plan in self.plans.values():
            for rd in plan.reads:
                self.role_max_age[rd.index] = plan.max_age_s
        self.stats_ = DecoderStats()
        self.last_rejection: FrameIssue | None = None
        self.last_counter_jump: FrameIssue | None = None
        self._ready: deque[tuple[Sample, int]] = deque()
        self.seen = dict.fromkeys((p.name for p in self.plans.values()), 0)  # frames per message
        self.used = dict(self.seen)  # frames that passed every check
        self._last_t = -math.inf
        self.state = self._new_state()

    # ------------------------------------------------------------------ set-up

    def _plan(self, name: str) -> MessagePlan:
        smap = self.signal_map
        msg = self.db.get_message_by_name(name)
        mux_names = {s.name for s in msg.signals if s.multiplexer_ids}
        reads = []
        for role, ref in smap.roles.items():
            if ref.message != name:
                continue
            sig = msg.get_signal_by_name(ref.signal)
            dlo = -math.inf if sig.minimum is None else float(sig.minimum)
            dhi = math.inf if sig.maximum is None else float(sig.maximum)
            a, b = ref.scale * dlo + ref.offset, ref.scale * dhi + ref.offset
            lo, hi = min(a, b), max(a, b)
            lim = self.limits.get(role) if role in OUTPUT_ROLES else None
            if lim is not None:
                lo, hi = max(lo, float(lim[0])), min(hi, float(lim[1]))
            reads.append(
                RoleRead(
                    role,
                    ALL_ROLES.index(role),
                    ref.signal,
                    ref.scale,
                    ref.offset,
                    dlo,
                    dhi,
                    lo,
                    hi,
                    sig.unit or "",
                    ref.signal in mux_names,
                )  # fmt: skip
            )
        chk = smap.checks(name)
        counter_mod = 16
        if chk.counter is not None:
            counter_mod = 1 << msg.get_signal_by_name(chk.counter).length
        xor_byte = None
        if chk.crc is not None and chk.crc.kind == "xor8":
            s = msg.get_signal_by_name(chk.crc.signal)
            xor_byte = s.start // 8
        return MessagePlan(
            name=name,
            frame_id=msg.frame_id,
            extended=bool(msg.is_extended_frame),
            fd=bool(msg.is_fd),
            length=int(msg.length),
            message=msg,
            reads=tuple(reads),
            counter=chk.counter,
            counter_mod=counter_mod,
            crc=chk.crc,
            xor_byte=xor_byte,
            period_s=msg.cycle_time / 1000.0 if msg.cycle_time else None,
            max_age_s=chk.max_age_s,
        )

    def _new_state(self) -> GridState:
        n = len(ALL_ROLES)
        period: list[float | None] = [None] * n
        for plan in self.plans.values():
            for rd in plan.reads:
                if plan.period_s is not None and not rd.multiplexed:
                    period[rd.index] = plan.period_s
        return GridState(
            values=[0.0] * n,
            times=[-math.inf] * n,
            intervals=[[] for _ in range(n)],
            period=period,
            fixed=[p is not None for p in period],
            missing_by_role=dict.fromkeys(self.mapped, 0),
        )

    # ------------------------------------------------------------------ public state

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters (``pending`` is always 0: nothing waits for a partner)."""
        return self.stats_.snapshot()

    @property
    def missing_samples(self) -> int:
        """Grid steps not emitted because a role's value was too old."""
        return self.state.missing

    @property
    def missing_by_role(self) -> dict[str, int]:
        """Per role, the missing grid steps at which its value was too old."""
        return dict(self.state.missing_by_role)

    def max_age_s(self, role: str) -> float:
        """The age (s) after which ``role``'s value is missing: the map's, else 3 periods."""
        i = ALL_ROLES.index(role)
        explicit = self.role_max_age[i]
        if explicit is not None:
            return explicit
        p = self.state.period[i]
        return PROVISIONAL_MAX_AGE_S if p is None else 3.0 * p

    def period_s(self, role: str) -> float | None:
        """``role``'s refresh period, s: the DBC's, or as measured so far (None: unknown)."""
        return self.state.period[ALL_ROLES.index(role)]

    def consumes(self, frame_id: int, is_extended: bool = False) -> bool:
        return (int(frame_id), bool(is_extended)) in self.plans

    def frame_filters(self) -> list[dict]:
        """python-can ``can_filters`` passing exactly the mapped messages."""
        return [
            {"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
            for fid, ext in self.plans
        ]

    def reset(self) -> None:
        """Forget the values, counters' continuity and the grid (the counters are kept)."""
        self._ready.clear()
        self._last_t = -math.inf
        self.state = self._new_state()

    def why_no_samples(self) -> str | None:
        """Why no sample was made (one line naming the message), or None when samples were."""
        if self.stats_.samples:
            return None
        for plan in self.plans.values():
            if not self.seen[plan.name]:
                return f"message {plan.name} (0x{plan.frame_id:03X}) never appears"
        for plan in self.plans.values():
            if not self.used[plan.name]:
                last = self.last_rejection
                detail = f"; last: {last.detail}" if last is not None else ""
                return (
                    f"none of the {self.seen[plan.name]} frames of {plan.name} "
                    f"(0x{plan.frame_id:03X}) passed its checks{detail}"
                )
        for role in self.mapped:
            if self.state.times[ALL_ROLES.index(role)] == -math.inf:
                ref = self.signal_map.roles[role]
                return f"{ref.message}.{ref.signal} ({role}) never had a value"
        return "the log ends before one sample period"

    # ------------------------------------------------------------------ frames

    def feed(self, msg) -> Sample | None:
        """Check one ``can.Message``; the first grid sample it completes, else None (further
        ones wait for :meth:`feed_all` or the next call)."""
        self._feed_msg(msg)
        return self._ready.popleft()[0] if self._ready else None

    def feed_all(self, msg) -> list[Sample]:
        """Check one ``can.Message``; every grid sample it completes, in time order."""
        self._feed_msg(msg)
        out = [s for s, _ in self._ready]
        self._ready.clear()
        return out

    def _feed_msg(self, msg) -> None:
        self.stats_.frames += 1
        try:
            self._feed(
                msg.arbitration_id, bytes(msg.data), float(msg.timestamp), msg.dlc,
                msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd, -1,
            )  # fmt: skip
        except Exception as exc:  # untrusted input must never stop the daemon
            self._count("decode", -1, math.nan, f"cannot decode: {exc!r}"[:200])

    def _count(self, reason: str, fid: int, t: float, detail: str) -> str:
        self.stats_.rejected_by_reason[reason] += 1
        self.last_rejection = FrameIssue(reason, int(fid), t, detail)
        return reason

    def _feed(self, fid, data, t, dlc, is_ext, is_remote, is_error, is_fd, index) -> str:
        """One frame; returns its outcome (an OUTCOMES name)."""
        stats = self.stats_
        if is_error:
            return self._count("kind", fid, t, "error frame")
        plan = self.plans.get((fid, bool(is_ext)))
        if plan is None:
            stats.ignored += 1
            return "ignored"
        if not math.isfinite(t):
            return self._count("decode", fid, t, f"{plan.name} has no valid time stamp")
        self.seen[plan.name] += 1
        if t < self._last_t - BACKWARD_RESET_S:  # another recording: the grid starts afresh
            self.reset()
        self._last_t = t
        self._advance(t, index)
        if is_remote or bool(is_fd) != plan.fd:
            kind = "remote" if is_remote else ("CAN FD" if is_fd else "classic CAN")
            return self._count("kind", fid, t, f"{kind} {plan.name} frame")
        n = len(data)
        if n != plan.length or (not is_fd and dlc != n):
            return self._count(
                "length", fid, t,
                f"{plan.name} has {n} data bytes (dlc {dlc}), the DBC says {plan.length}",
            )  # fmt: skip
        problem = checksum_problem(plan, data)
        if problem is not None:
            return self._count("crc", fid, t, problem)
        try:
            decoded = plan.message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:
            return self._count("decode", fid, t, f"{plan.name}: {exc}"[:200])
        got = []
        for rd in plan.reads:
            v = decoded.get(rd.signal)
            if v is None:
                continue  # another multiplexer value
            v = float(v)
            phys = v * rd.scale + rd.offset
            if not (rd.dbc_low <= v <= rd.dbc_high and rd.low <= phys <= rd.high):
                return self._count(
                    "range", fid, t,
                    f"{plan.name}.{rd.signal} = {fmt_value(v)} {rd.unit} ({rd.role} "
                    f"{fmt_value(phys)}) outside {fmt_value(rd.low)}..{fmt_value(rd.high)}",
                )  # fmt: skip
            got.append((rd.index, phys))
        st = self.state
        fresh = True
        if plan.counter is not None:
            c = int(decoded[plan.counter])
            last = st.last_counter.get(plan.name)
            if last is not None and c != (last + 1) % plan.counter_mod:
                stats.rejected_by_reason[COUNTER_JUMP] += 1
                fresh = c != last
                lost = (c - last - 1) % plan.counter_mod
                what = f"{lost} frame(s) lost" if fresh else "repeated: data not refreshed"
                self.last_counter_jump = FrameIssue(
                    COUNTER_JUMP, fid, t, f"{plan.name} counter {last} -> {c} ({what})"
                )
            st.last_counter[plan.name] = c
        stats.accepted += 1
        self.used[plan.name] += 1
        if fresh:
            for i, phys in got:
                prev = st.times[i]
                if not st.fixed[i] and len(st.intervals[i]) < PERIOD_INTERVALS and t > prev:
                    st.intervals[i].append(t - prev)  # measured until the median is settled
                    st.period[i] = float(np.median(st.intervals[i]))
                st.values[i] = phys
                st.times[i] = t
            if st.t0 is None and all(st.times[ALL_ROLES.index(r)] > -math.inf for r in self.mapped):
                st.t0, st.k = t, 0
        return "sample"

    def _advance(self, t: float, index: int) -> None:
        """Emit (or count missing) every grid step before frame time ``t``."""
        st = self.state
        if st.t0 is None:
            return
        ts = self.sample_time_s
        due = math.ceil((t - st.t0) / ts - 1e-9)  # steps k with t_k < t
        if due <= st.k:
            return
        ages = [self.max_age_s(r) for r in self.mapped]
        idx = [ALL_ROLES.index(r) for r in self.mapped]
        fresh_until = min(st.times[i] + a for i, a in zip(idx, ages, strict=True))
        last_ok = math.floor((fresh_until - st.t0) / ts + 1e-9)  # last step all fresh
        stop = min(due, max(st.k, last_ok + 1), st.k + MAX_EMIT_PER_FRAME)
        v = st.values
        for k in range(st.k, stop):
            tk = st.t0 + k * ts
            fuel = v[4] if self.has_fuel else 0.0
            sample: Sample
            if self.has_ambient:
                pa = v[_AMBIENT] if self._ambient_read[0] else math.nan
                ta = v[_AMBIENT_DEGC] if self._ambient_read[1] else math.nan
                sample = AmbientSample(tk, k & 0x0F, v[0], v[1], v[2], v[3], fuel, pa, ta)
            else:
                sample = Sample(tk, k & 0x0F, v[0], v[1], v[2], v[3], fuel)
            self._ready.append((sample, index))
            self.stats_.samples += 1
        if due > stop:
            skipped = due - stop
            st.missing += skipped
            t_first = st.t0 + stop * ts
            for r, i, a in zip(self.mapped, idx, ages, strict=True):
                if t_first - st.times[i] > a:
                    st.missing_by_role[r] += skipped
        st.k = due

    # ------------------------------------------------------------------ batch

    def decode_arrays(
        self, ids, data, timestamps, *, lengths=None, flags=None,
        first_index: int | None = None, outcome: np.ndarray | None = None,
    ) -> tuple[SampleArrays, DecoderStats]:  # fmt: skip
        """A batch of frames through the same checks, frame by frame (8 data bytes at most:
        CAN FD maps are replayed by streaming)."""
        n = len(ids)
        lengths = np.full(n, 8) if lengths is None else lengths
        flags = np.zeros(n, dtype=np.int64) if flags is None else flags
        base = self.stats_.frames if first_index is None else first_index
        samples: list[tuple[Sample, int]] = []
        ids_l, ts_l, len_l, fl_l = (
            ids.tolist(),
            timestamps.tolist(),
            lengths.tolist(),
            flags.tolist(),
        )
        for i in range(n):
            self.stats_.frames += 1
            f = fl_l[i]
            try:
                m = min(len_l[i], 8)
                out = self._feed(
                    ids_l[i], bytes(data[i, :m]), float(ts_l[i]), len_l[i],
                    bool(f & FLAG_EXTENDED), bool(f & FLAG_REMOTE), bool(f & FLAG_ERROR),
                    bool(f & FLAG_FD), base + i,
                )  # fmt: skip
            except Exception as exc:
                out = self._count("decode", ids_l[i], math.nan, f"cannot decode: {exc!r}"[:200])
            if outcome is not None:
                outcome[i] = _OUT[out]
            samples.extend(self._ready)
            self._ready.clear()
        return _arrays(samples), self.stats


def checksum_problem(plan: MessagePlan, data: bytes) -> str | None:
    """What is wrong with a frame's CRC or checksum (one line), or None when it checks out (or
    the map configures none)."""
    crc = plan.crc
    if crc is None:
        return None
    if crc.kind == "xor8":
        pos = plan.xor_byte
        assert pos is not None
        x = 0
        for j, b in enumerate(data):
            if j != pos:
                x ^= b
        if x != data[pos]:
            return f"{plan.name} XOR checksum 0x{data[pos]:02X}, expected 0x{x:02X}"
        return None
    did = crc.data_id_for(data[1] & 0x0F)
    want = profile2_crc(data, did)
    if want != data[0]:
        return f"{plan.name} E2E CRC 0x{data[0]:02X}, expected 0x{want:02X} (data ID 0x{did:02X})"
    return None


def _arrays(samples: list[tuple[Sample, int]]) -> SampleArrays:
    n = len(samples)
    cols = {name: np.empty(n, dtype=dt) for name, dt in SAMPLE_DTYPES.items()}
    for j, (s, idx) in enumerate(samples):
        for name in ("time_s", "counter", *SAMPLE_ROLES):
            cols[name][j] = getattr(s, name)
        cols["frame_index"][j] = idx
    cols["counter_jump"][:] = False
    if samples and isinstance(samples[0][0], AmbientSample):
        for name in AMBIENT_FIELDS:
            amb = [getattr(s, name) if isinstance(s, AmbientSample) else np.nan for s, _ in samples]
            cols[name] = np.array(amb, dtype=np.float64)
    return SampleArrays(**cols)


__all__ = [
    "ALL_ROLES", "MappedDecoder", "MessagePlan", "RoleRead", "SAMPLE_ROLES", "checksum_problem",
]  # fmt: skip
