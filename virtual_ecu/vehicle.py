"""The simulated engine encoded into a vehicle's own DBC, as a signal map says (issue #12).

A signal map (:mod:`diagd.can.signalmap`) names, per role, the DBC message and signal carrying
it, with physical role value = DBC value x scale + offset. :class:`VehicleEncoder` turns the
engine's samples into those messages:

* Every message the map reads is sent at its own period: the DBC's ``GenMsgCycleTime``, else the
  map's ``sample_time``. The simulation runs at ``step_s``, the greatest common divisor of all
  periods and of ``sample_time`` (the example vehicle: 10 ms); a message of period P goes out at
  every (P / step)-th step, starting at step 0, with that step's values.
* A role's DBC value is ``(physical - offset) / scale``, clipped into the signal's DBC range
  (counted in :attr:`VehicleEncoder.clipped`). The ambient roles carry the engine's ambient
  (``Params.p_a_bar`` / ``t_a_k``; Set A: 101.3 kPa, 23.85 degC). Every other signal gets a
  constant: 0 clipped into its range.
* A multiplexed message cycles through its multiplexer values, one per frame: when exactly one
  value carries mapped signals it alternates with each of the others in turn (the example's
  EngineAir: AirMux 0, 1, 0, 1, ...), so every mapped signal is sent at least every other frame;
  when several carry mapped signals it cycles through those only. Nested multiplexing is not
  supported.
* Alive counters count +1 mod 2^bits per frame of their message. The protection is written last:
  AUTOSAR E2E profile 2 puts ``profile2_crc`` (data ID for the counter value) into byte 0; xor8
  puts the XOR of all other bytes into the checksum signal's byte.
* Frames of one step go out in the map's message order (:attr:`SignalMap.message_names`); the
  frame of message i is stamped ``start_time + step * j + i * spacing_s`` (300 us, as today's
  ECM_Actuation), so every message keeps its exact period.

With ``dbc/engine.dbc`` and ``dbc/engine.signals.toml`` this reproduces :mod:`virtual_ecu.frames`
byte for byte (tests/virtual_ecu/test_vehicle_frames.py). Plain numerics: loading files is
:func:`load_vehicle`'s only I/O; writing logs is ``virtual_ecu.record``'s.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import reduce
from operator import xor
from pathlib import Path

import can
import cantools

from diagd.can.dbc import load_database
from diagd.can.e2e import profile2_crc
from diagd.can.signalmap import SignalMap, load_signal_map
from diagd.errors import DiagdError
from virtual_ecu.engine import Engine
from virtual_ecu.frames import ACTUATION_OFFSET_S, DEFAULT_CHANNEL, DEFAULT_START_TIME
from virtual_ecu.mvem import SET_A, Params
from virtual_ecu.scenario import FaultSpec, Scenario
from virtual_ecu.simulate import KELVIN, SimResult, simulate

FRAME_SPACING_S = ACTUATION_OFFSET_S  # between the frames of one step (message slots)
MIN_STEP_S = 0.001  # the finest step a Scenario allows
SIM_ROLES = ("speed_rpm", "map_kpa", "mat_degc", "throttle_deg", "fuel_gps")  # SimResult fields


class VehicleError(DiagdError):
    """The vehicle's DBC and map cannot be encoded (e.g. periods needing a step under 1 ms)."""


def load_vehicle(
    signals_path: str | Path, dbc_path: str | Path
) -> tuple[SignalMap, cantools.database.can.Database]:
    """Read a signal map and its DBC and check that they fit; SignalMapError or DbcError."""
    smap = load_signal_map(signals_path)
    db = load_database(Path(dbc_path))  # a vehicle's DBC as it comes: lenient, with a warning
    smap.check_against(db)
    return smap, db


@dataclass(frozen=True)
class _Codec:
    """Physical DBC value -> raw value of one signal, clipped into its range."""

    is_float: bool
    scale: float
    offset: float
    phys_lo: float
    phys_hi: float
    raw_lo: int | float
    raw_hi: int | float

    def raw(self, value: float) -> tuple[int | float, bool]:
        """(raw value, whether it was clipped); NaN gives the minimum."""
        if not value >= self.phys_lo:  # also NaN
            return self.raw_lo, True
        if value > self.phys_hi:
            return self.raw_hi, True
        r = (value - self.offset) / self.scale
        if self.is_float:
            return r, False
        r = round(r)
        if r < self.raw_lo:
            return self.raw_lo, True
        if r > self.raw_hi:
            return self.raw_hi, True
        return r, False


def _codec(sig) -> _Codec:
    if sig.is_float:
        lo_b, hi_b = -math.inf, math.inf
    elif sig.is_signed:
        lo_b, hi_b = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo_b, hi_b = 0, (1 << sig.length) - 1
    ends = sorted((lo_b * sig.scale + sig.offset, hi_b * sig.scale + sig.offset))
    lo = ends[0] if sig.minimum is None else max(sig.minimum, ends[0])
    hi = ends[1] if sig.maximum is None else min(sig.maximum, ends[1])
    if sig.is_float:
        return _Codec(True, sig.scale, sig.offset, lo, hi, -math.inf, math.inf)
    a = (lo - sig.offset) / sig.scale
    b = (hi - sig.offset) / sig.scale
    a, b = min(a, b), max(a, b)
    raw_lo = max(lo_b, math.ceil(a - 1e-9))
    raw_hi = min(hi_b, math.floor(b + 1e-9))
    return _Codec(False, sig.scale, sig.offset, lo, hi, raw_lo, raw_hi)


@dataclass(frozen=True)
class TxMessage:
    """One message the vehicle sends: its frame, period and place among a step's frames."""

    name: str
    frame_id: int
    is_extended: bool
    is_fd: bool
    length: int
    period_s: float
    every: int  # sent at steps j with j % every == 0
    slot: int  # index in the map's message order: the frame's order and time offset in a step
    mux_schedule: tuple[int, ...] = ()  # multiplexer value of frame n: [n % len]; () unmuxed

    def is_due(self, step: int) -> bool:
        return step % self.every == 0


@dataclass
class _Plan:
    """What the encoder needs for one message (mutable: the frame count)."""

    tx: TxMessage
    msg: cantools.database.can.Message
    mux: str | None  # the multiplexer signal's name
    # per multiplexer value (None: unmultiplexed) the signals in the frame:
    # (name, kind, codec, role or constant): kind "role", "const", "counter", "zero", "mux"
    fields: dict[int | None, list[tuple[str, str, _Codec | None, object]]]
    counter_mod: int = 0
    crc_kind: str | None = None
    crc_spec: object = None
    checksum_byte: int = -1
    frames: int = 0


class VehicleEncoder:
    """Encodes the engine's per-step values into a vehicle's messages (module docstring).

    ``params``: the engine whose ambient the ambient roles carry. Stateful: each message's
    frame count (alive counter, multiplexer) runs on across calls; :meth:`reset` restarts it.
    """

    def __init__(
        self,
        smap: SignalMap,
        db: cantools.database.can.Database,
        params: Params = SET_A,
        spacing_s: float = FRAME_SPACING_S,
    ) -> None:
        smap.check_against(db)
        self.smap = smap
        self.db = db
        self._roles = smap.roles
        self.ambient_kpa = params.p_a_bar * 100.0
        self.ambient_degc = params.t_a_k - KELVIN
        self.clipped = 0
        names = smap.message_names
        msgs = [db.get_message_by_name(n) for n in names]
        ts_us = round(smap.sample_time_s * 1e6)
        periods = [round(m.cycle_time * 1000) if m.cycle_time else ts_us for m in msgs]
        step_us = reduce(math.gcd, periods, ts_us)
        if step_us < round(MIN_STEP_S * 1e6):
            raise VehicleError(
                f"the periods of {', '.join(names)} ({', '.join(f'{p / 1000:g}' for p in periods)}"
                f" ms) and sample_time {ts_us / 1000:g} ms need a {step_us / 1000:g} ms step; "
                f"the simulator's finest is {MIN_STEP_S * 1000:g} ms"
            )
        self.step_s = step_us / 1e6
        self.sample_time_s = smap.sample_time_s
        self.steps_per_sample = ts_us // step_us
        self.spacing_s = min(spacing_s, self.step_s / (len(names) + 1))
        self._plans = [
            self._plan(i, m, p / 1e6, p // step_us)
            for i, (m, p) in enumerate(zip(msgs, periods, strict=True))
        ]
        self.messages: tuple[TxMessage, ...] = tuple(p.tx for p in self._plans)

    # ------------------------------------------------------------------ set-up

    def _plan(self, slot: int, msg, period_s: float, every: int) -> _Plan:
        chk = self.smap.checks(msg.name)
        mapped = {
            ref.signal: role for role, ref in self.smap.roles.items() if ref.message == msg.name
        }
        muxes = [s for s in msg.signals if s.is_multiplexer]
        if len(muxes) > 1 or any(s.is_multiplexer and s.multiplexer_ids for s in msg.signals):
            raise VehicleError(f"{msg.name}: nested multiplexing is not supported")
        mux = muxes[0] if muxes else None
        crc = chk.crc
        zero = set()
        if crc is not None and crc.kind == "xor8":
            zero.add(crc.signal)
        if crc is not None and crc.kind == "autosar-p2" and crc.signal:
            zero.add(crc.signal)

        def entry(sig):
            if mux is not None and sig.name == mux.name:
                return (sig.name, "mux", None, None)
            if sig.name == chk.counter:
                return (sig.name, "counter", None, None)
            if sig.name in zero:
                return (sig.name, "zero", None, None)
            c = _codec(sig)
            if sig.name in mapped:
                return (sig.name, "role", c, mapped[sig.name])
            return (sig.name, "const", None, c.raw(0.0)[0])

        common = [entry(s) for s in msg.signals if not s.multiplexer_ids]
        fields: dict[int | None, list] = {}
        schedule: tuple[int, ...] = ()
        if mux is None:
            fields[None] = common
        else:
            values = sorted({v for s in msg.signals for v in (s.multiplexer_ids or ())})
            if not values:
                values = [int(_codec(mux).raw(0.0)[0])]
            special = set(mapped) | {chk.counter} | zero
            carry = [
                v
                for v in values
                if any(s.name in special and v in (s.multiplexer_ids or ()) for s in msg.signals)
            ]
            others = [v for v in values if v not in carry]
            if len(carry) == 1 and others:
                schedule = tuple(x for o in others for x in (carry[0], o))
            else:
                schedule = tuple(carry or values)
            for v in values:
                own = [entry(s) for s in msg.signals if v in (s.multiplexer_ids or ())]
                fields[v] = common + own
        counter_mod = 0
        if chk.counter is not None:
            counter_mod = 1 << msg.get_signal_by_name(chk.counter).length
        checksum_byte = -1
        if crc is not None and crc.kind == "xor8":
            checksum_byte = msg.get_signal_by_name(crc.signal).start // 8
        tx = TxMessage(
            msg.name, msg.frame_id, bool(msg.is_extended_frame), bool(msg.is_fd), msg.length,
            period_s, every, slot, schedule,
        )  # fmt: skip
        return _Plan(
            tx, msg, mux.name if mux else None, fields, counter_mod,
            crc.kind if crc else None, crc, checksum_byte,
        )  # fmt: skip

    # ------------------------------------------------------------------ encoding

    def reset(self) -> None:
        """Restart every message's frame count (alive counters, multiplexer cycle)."""
        for p in self._plans:
            p.frames = 0

    def role_values(self, result: SimResult, k: int) -> dict[str, float]:
        """Every role's physical value at step ``k`` of a run on this encoder's step."""
        v = {r: float(getattr(result, r)[k]) for r in SIM_ROLES}
        for r in ("ambient_kpa", "ambient_degc"):  # the run's (a ramp), else the engine's
            col = getattr(result, r, None)
            v[r] = float(col[k]) if col is not None else getattr(self, r)
        return v

    def encode_frame(self, slot: int, values: Mapping[str, float]) -> bytes:
        """The next frame of message ``slot`` with the roles' physical ``values``."""
        p = self._plans[slot]
        n = p.frames
        p.frames += 1
        key = p.tx.mux_schedule[n % len(p.tx.mux_schedule)] if p.tx.mux_schedule else None
        ctr = n % p.counter_mod if p.counter_mod else 0
        raw: dict[str, int | float] = {}
        roles = self._roles
        for name, kind, codec, extra in p.fields[key]:
            if kind == "role":
                ref = roles[extra]  # type: ignore[index]
                r, clipped = codec.raw((values[extra] - ref.offset) / ref.scale)  # type: ignore[union-attr,index]
                self.clipped += clipped
                raw[name] = r
            elif kind == "const":
                raw[name] = extra  # type: ignore[assignment]
            elif kind == "counter":
                raw[name] = ctr
            elif kind == "mux":
                raw[name] = key  # type: ignore[assignment]
            else:
                raw[name] = 0
        data = bytearray(p.msg.encode(raw, scaling=False, padding=False, strict=False))
        if p.crc_kind == "autosar-p2":
            data[0] = profile2_crc(data, p.crc_spec.data_id_for(ctr))  # type: ignore[attr-defined]
        elif p.crc_kind == "xor8":
            data[p.checksum_byte] = 0
            data[p.checksum_byte] = reduce(xor, data, 0)
        return bytes(data)

    def encode_step(self, step: int, values: Mapping[str, float]) -> list[tuple[TxMessage, bytes]]:
        """The frames due at ``step`` (in slot order) with the roles' physical ``values``."""
        return [
            (p.tx, self.encode_frame(p.tx.slot, values)) for p in self._plans if p.tx.is_due(step)
        ]

    # ------------------------------------------------------------------ scenario

    def fine_scenario(self, scenario: Scenario) -> Scenario:
        """``scenario`` on this encoder's step: same duration, fault windows at the same times."""
        if scenario.sample_time == self.step_s:
            return scenario
        f = scenario.sample_time / self.step_s
        n = max(1, round(scenario.samples * f))

        def at(k: int) -> int:
            return min(n, round(k * f))

        faults = tuple(
            FaultSpec(x.kind, at(x.start), max(at(x.stop), at(x.start) + 1), x.magnitude)
            for x in scenario.faults
        )
        return dataclasses.replace(scenario, samples=n, sample_time=self.step_s, faults=faults)

    def simulate(
        self, scenario: Scenario, engine: Engine | None = None, progress=None
    ) -> SimResult:
        """Simulate ``scenario`` on this encoder's step (``progress`` gets scenario samples)."""
        fine = self.fine_scenario(scenario)
        prog = progress
        if progress is not None and fine.samples != scenario.samples:
            r = scenario.samples / fine.samples

            def prog(k: int) -> None:
                progress(int(k * r))

        if engine is None:
            return simulate(fine, progress=prog)
        return simulate(fine, engine.params, progress=prog, sensors=engine.sensors)

    def diagnosis_samples(self, result: SimResult) -> range:
        """The step indices of the diagnosis periods (one per ``sample_time``), from step 0."""
        return range(0, len(result), self.steps_per_sample)


def iter_steps(
    result: SimResult, encoder: VehicleEncoder, first_step: int = 0
) -> Iterator[tuple[int, list[tuple[TxMessage, bytes]]]]:
    """``(step, [(message, payload), ...])`` for every step of a run on ``encoder.step_s``,
    also the steps that send nothing; a step's frames are encoded when it is reached.

    ``first_step`` offsets the schedule (a looping ECU keeps its periods across runs)."""
    if abs(result.scenario.sample_time - encoder.step_s) > 1e-12:
        raise ValueError(
            f"the run's sample_time {result.scenario.sample_time:g} s is not the encoder's step "
            f"{encoder.step_s:g} s: simulate with encoder.simulate()"
        )
    cols = [getattr(result, r).tolist() for r in SIM_ROLES]
    amb_cols = {
        r: (col.tolist() if (col := getattr(result, r, None)) is not None else None)
        for r in ("ambient_kpa", "ambient_degc")
    }
    amb = {"ambient_kpa": encoder.ambient_kpa, "ambient_degc": encoder.ambient_degc}
    plans = encoder.messages
    encode = encoder.encode_frame
    for k in range(len(result)):
        j = first_step + k
        due = [m for m in plans if j % m.every == 0]
        if not due:
            yield j, []
            continue
        values = {r: c[k] for r, c in zip(SIM_ROLES, cols, strict=True)}
        values.update(amb)
        values.update({r: c[k] for r, c in amb_cols.items() if c is not None})  # a ramp
        yield j, [(m, encode(m.slot, values)) for m in due]


def iter_frames(
    result: SimResult, encoder: VehicleEncoder, first_step: int = 0
) -> Iterator[tuple[int, TxMessage, bytes]]:
    """``(step, message, payload)`` of every frame of a run on ``encoder.step_s``, in order."""
    for j, frames in iter_steps(result, encoder, first_step):
        for m, data in frames:
            yield j, m, data


def to_message(
    m: TxMessage, data: bytes, timestamp: float = 0.0, channel: str | None = None
) -> can.Message:
    """A ``can.Message`` of one frame (extended ID and CAN FD as the DBC declares)."""
    return can.Message(
        timestamp=timestamp, arbitration_id=m.frame_id, is_extended_id=m.is_extended,
        is_fd=m.is_fd, bitrate_switch=m.is_fd, data=data, channel=channel,
    )  # fmt: skip


def frame_time(encoder: VehicleEncoder, step: int, m: TxMessage, start_time: float) -> float:
    """The timestamp of message ``m``'s frame at ``step``."""
    return start_time + step * encoder.step_s + m.slot * encoder.spacing_s


def vehicle_messages(
    result: SimResult,
    encoder: VehicleEncoder,
    start_time: float = DEFAULT_START_TIME,
    channel: str | None = DEFAULT_CHANNEL,
) -> Iterator[can.Message]:
    """A run (from :meth:`VehicleEncoder.simulate`) as timestamped ``can.Message``s."""
    for j, m, data in iter_frames(result, encoder):
        yield to_message(m, data, frame_time(encoder, j, m, start_time), channel)


def scenario_messages(
    scenario: Scenario,
    smap: SignalMap,
    db: cantools.database.can.Database,
    *,
    engine: Engine | None = None,
    start_time: float = DEFAULT_START_TIME,
    channel: str | None = DEFAULT_CHANNEL,
) -> tuple[SimResult, Iterator[can.Message]]:
    """Simulate ``scenario`` for the vehicle of ``smap``/``db``: (the run, its messages).

    The run is on the encoder's step; its diagnosis periods are every
    ``round(smap.sample_time_s / run.scenario.sample_time)``-th sample."""
    enc = VehicleEncoder(smap, db, engine.params if engine else SET_A)
    res = enc.simulate(scenario, engine)
    return res, vehicle_messages(res, enc, start_time, channel)


__all__ = [
    "FRAME_SPACING_S",
    "TxMessage",
    "VehicleEncoder",
    "VehicleError",
    "frame_time",
    "iter_frames",
    "iter_steps",
    "load_vehicle",
    "scenario_messages",
    "to_message",
    "vehicle_messages",
]
