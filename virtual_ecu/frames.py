"""Samples to CAN frames per dbc/engine.dbc: ECM_AirPath then ECM_Actuation, E2E profile 2.

The layout (byte-aligned little-endian unsigned 16-bit signals, scale, offset, range) is read from
the DBC with cantools and then encoded with ``struct``: 8 to 20x faster than
``cantools.Message.encode`` with the E2E CRC (bench/bench_record.py) and byte-identical to it plus
``cantools.autosar.end_to_end.compute_profile2_crc`` (tests/virtual_ecu/test_ecu_frames.py proves it). A DBC
whose signals are not byte-aligned little-endian 16-bit falls back to cantools encoding.

Values outside a signal's DBC range are clipped to the range (NaN to the minimum) and counted in
``FrameEncoder.clipped``: the bus carries what the sensor could represent, never an exception.

Timestamps, chosen so recorded logs are deterministic: sample k's ECM_AirPath is stamped
``start_time + k * sample_time`` and its ECM_Actuation ``ACTUATION_OFFSET_S`` (300 us, a little
more than one 8-byte frame at 500 kbit/s) later. ``DEFAULT_START_TIME`` is 1700000000.0 s
(2023-11-14 22:13:20 UTC), a fixed epoch rather than the wall clock.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import can
import cantools

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from diagd.can.e2e import profile2_crc
from diagd.schema import SIGNAL_OF_FIELD

DEFAULT_START_TIME = 1_700_000_000.0  # s since the epoch: fixed, so logs are reproducible
ACTUATION_OFFSET_S = 0.0003  # ECM_Actuation follows ECM_AirPath by 300 us
DEFAULT_CHANNEL = "vcan0"

AIRPATH_FIELDS = ("map_kpa", "mat_degc", "speed_rpm")
ACTUATION_FIELDS = ("throttle_deg", "fuel_gps")


@dataclass(frozen=True)
class _SignalCodec:
    name: str
    byte: int  # first byte of a little-endian 16-bit field
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    phys_min: float
    phys_max: float


def _codec(msg: cantools.database.can.Message, signal_name: str) -> _SignalCodec | None:
    s = msg.get_signal_by_name(signal_name)
    if s.length != 16 or s.start % 8 or s.byte_order != "little_endian" or s.is_signed:
        return None
    lo = s.minimum if s.minimum is not None else s.offset
    hi = s.maximum if s.maximum is not None else s.offset + 0xFFFF * s.scale
    raw_lo = max(0, math.ceil((lo - s.offset) / s.scale - 1e-9))
    raw_hi = min(0xFFFF, math.floor((hi - s.offset) / s.scale + 1e-9))
    return _SignalCodec(s.name, s.start // 8, s.scale, s.offset, raw_lo, raw_hi, lo, hi)


class FrameEncoder:
    """Encodes one sample into the two protected payloads (8 bytes each)."""

    def __init__(self, db: cantools.database.can.Database | None = None) -> None:
        self.db = db if db is not None else load_database()
        self.airpath = self.db.get_message_by_frame_id(AIRPATH_ID)
        self.actuation = self.db.get_message_by_frame_id(ACTUATION_ID)
        prof = e2e_profiles(self.db)
        self.airpath_data_id = prof[AIRPATH_ID].data_id
        self.actuation_data_id = prof[ACTUATION_ID].data_id
        self.clipped = 0  # values clipped into their DBC range
        ap = [_codec(self.airpath, SIGNAL_OF_FIELD[f]) for f in AIRPATH_FIELDS]
        ac = [_codec(self.actuation, SIGNAL_OF_FIELD[f]) for f in ACTUATION_FIELDS]
        # the fast path's codecs (it is taken only when every signal has one)
        self._ap = [c for c in ap if c is not None]
        self._ac = [c for c in ac if c is not None]
        self.fast = (
            len(self._ap) == len(ap)
            and len(self._ac) == len(ac)
            and [c.byte for c in self._ap] == [2, 4, 6]
            and [c.byte for c in self._ac] == [2, 4]
            and self.airpath.length == 8
            and self.actuation.length == 8
        )

    def _raw(self, c: _SignalCodec, value: float) -> int:
        # compare in physical units first: inf and NaN must not reach round()
        if not value >= c.phys_min:  # also NaN
            self.clipped += 1
            return c.raw_min
        if value > c.phys_max:
            self.clipped += 1
            return c.raw_max
        raw = round((value - c.offset) / c.scale)
        if raw < c.raw_min:
            self.clipped += 1
            return c.raw_min
        if raw > c.raw_max:
            self.clipped += 1
            return c.raw_max
        return raw

    def encode(
        self,
        counter: int,
        map_kpa: float,
        mat_degc: float,
        speed_rpm: float,
        throttle_deg: float,
        fuel_gps: float,
    ) -> tuple[bytes, bytes]:
        """(ECM_AirPath, ECM_Actuation) payloads for one sample; ``counter`` is taken mod 16."""
        ctr = counter & 0x0F
        if self.fast:
            m, t, s = self._ap
            ap = bytearray(
                struct.pack(
                    "<BBHHH",
                    0,
                    ctr,
                    self._raw(m, map_kpa),
                    self._raw(t, mat_degc),
                    self._raw(s, speed_rpm),
                )
            )
            a, f = self._ac
            ac = bytearray(
                struct.pack("<BBHHH", 0, ctr, self._raw(a, throttle_deg), self._raw(f, fuel_gps), 0)
            )
        else:  # a DBC of another layout: cantools encodes (tested by forcing this path)
            ap = bytearray(
                self._encode_cantools(
                    self.airpath, self._ap_values(ctr, map_kpa, mat_degc, speed_rpm)
                )
            )
            ac = bytearray(
                self._encode_cantools(self.actuation, self._ac_values(ctr, throttle_deg, fuel_gps))
            )
        ap[0] = profile2_crc(ap, self.airpath_data_id)
        ac[0] = profile2_crc(ac, self.actuation_data_id)
        return bytes(ap), bytes(ac)

    def _clip_phys(self, msg: cantools.database.can.Message, name: str, v: float) -> float:
        s = msg.get_signal_by_name(name)
        lo, hi = s.minimum, s.maximum
        if lo is None or hi is None:
            raise ValueError(f"{msg.name}.{name} has no minimum and maximum in the DBC to clip to")
        if v != v:
            self.clipped += 1
            return lo
        if v < lo or v > hi:
            self.clipped += 1
        return min(max(v, lo), hi)

    def _ap_values(self, ctr, map_kpa, mat_degc, speed_rpm):
        m = self.airpath
        return {
            "CRC": 0,
            "AliveCounter": ctr,
            "ManifoldPressure": self._clip_phys(m, "ManifoldPressure", map_kpa),
            "ManifoldTemperature": self._clip_phys(m, "ManifoldTemperature", mat_degc),
            "EngineSpeed": self._clip_phys(m, "EngineSpeed", speed_rpm),
        }

    def _ac_values(self, ctr, throttle_deg, fuel_gps):
        m = self.actuation
        return {
            "CRC": 0,
            "AliveCounter": ctr,
            "ThrottleAngle": self._clip_phys(m, "ThrottleAngle", throttle_deg),
            "FuelMassFlow": self._clip_phys(m, "FuelMassFlow", fuel_gps),
        }

    @staticmethod
    def _encode_cantools(msg, values):
        return msg.encode(values, strict=False, padding=False)


def iter_payloads(result, encoder: FrameEncoder | None = None, first_sample: int = 0):
    """Yield ``(k, airpath_payload, actuation_payload)`` for each sample of a SimResult.

    ``first_sample`` offsets the alive counter (a looping ECU keeps counting across runs).
    """
    enc = encoder if encoder is not None else FrameEncoder()
    cols = zip(
        result.map_kpa.tolist(),
        result.mat_degc.tolist(),
        result.speed_rpm.tolist(),
        result.throttle_deg.tolist(),
        result.fuel_gps.tolist(),
        strict=True,
    )
    encode = enc.encode
    for k, (m, t, s, a, f) in enumerate(cols):
        ap, ac = encode(first_sample + k, m, t, s, a, f)
        yield k, ap, ac


def messages(
    result,
    start_time: float = DEFAULT_START_TIME,
    channel: str | None = DEFAULT_CHANNEL,
    encoder: FrameEncoder | None = None,
) -> Iterator[can.Message]:
    """The run as ``can.Message``s: per sample ECM_AirPath then ECM_Actuation, stamped as documented."""
    ts = result.scenario.sample_time
    for k, ap, ac in iter_payloads(result, encoder):
        t = start_time + k * ts
        yield can.Message(
            timestamp=t, arbitration_id=AIRPATH_ID, is_extended_id=False, data=ap, channel=channel
        )
        yield can.Message(
            timestamp=t + ACTUATION_OFFSET_S,
            arbitration_id=ACTUATION_ID,
            is_extended_id=False,
            data=ac,
            channel=channel,
        )


def sample_messages(
    k: int,
    map_kpa: float,
    mat_degc: float,
    speed_rpm: float,
    throttle_deg: float,
    fuel_gps: float,
    encoder: FrameEncoder | None = None,
    timestamp: float = 0.0,
    channel: str | None = None,
) -> tuple[can.Message, can.Message]:
    """The two messages of one sample (alive counter ``k mod 16``)."""
    enc = encoder if encoder is not None else FrameEncoder()
    ap, ac = enc.encode(k, map_kpa, mat_degc, speed_rpm, throttle_deg, fuel_gps)
    return (
        can.Message(
            timestamp=timestamp,
            arbitration_id=AIRPATH_ID,
            is_extended_id=False,
            data=ap,
            channel=channel,
        ),
        can.Message(
            timestamp=timestamp + ACTUATION_OFFSET_S,
            arbitration_id=ACTUATION_ID,
            is_extended_id=False,
            data=ac,
            channel=channel,
        ),
    )
