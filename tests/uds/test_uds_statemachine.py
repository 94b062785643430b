"""A hypothesis state machine over random sequences of session changes, SecurityAccess steps,
writes, ECU resets, DTC-setting changes and fault samples, against the real server of a real
daemon (`live_rig`) over ISO-TP. A model predicts every answer; after each step:

- one answer per request: exactly one final answer on the bus (none only where the request
  suppressed it or the standard silences a functional NRC), nothing left over;
- no write without unlock: a write is answered positively, and the setting in the store
  changes, only while SecurityAccess is unlocked;
- DTC memory never lost: what the SQLite store holds equals the memory; occurrence counters,
  testFailedSinceLastClear, confirmed bits and freeze frames never go away (nothing clears
  here), and nothing changes at all while ControlDTCSetting is off.
"""

from __future__ import annotations

import itertools

from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from diagd.schema import NO_FAULT
from diagd.uds.config import UdsConfig
from diagd.uds.constants import (
    FUNCTIONAL_SUPPRESSED_NRCS,
    NRC_RESPONSE_PENDING,
    SUBFUNCTION_SERVICES,
)
from diagd.uds.security import SecurityConfig, compute_key
from tests.uds.live_rig import SECRET, LiveRig
from tests.uds.test_uds import paper_like_memory, verdict

MARKER = bytes.fromhex("22f197")  # physical, multi-frame answer: 62 F1 97 "diagd air-path"
MAX_ATTEMPTS = 3
_samples = itertools.count(50_000)


class UdsMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        import tempfile
        from pathlib import Path

        self._tmp = tempfile.TemporaryDirectory()
        cfg = UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=600.0))
        self.rig = LiveRig(Path(self._tmp.name), config=cfg)
        paper_like_memory(self.rig.dtc)
        # the model
        self.session = 0x01
        self.unlocked = False
        self.seed: bytes | None = None
        self.attempts = 0
        self.locked_out = False
        self.dtc_setting = True
        self.written = self.rig.store.get_setting("detection.threshold_scale")
        self.memory = self._memory()

    def teardown(self) -> None:
        self.rig.close()
        self._tmp.cleanup()

    # -- the wire ----------------------------------------------------------------------------
    def exchange(self, req: bytes, *, functional: bool = False) -> bytes | None:
        """Send ``req`` then the physical marker; the one final answer to ``req`` (or None)."""
        t = self.rig.tester
        t.connection.empty_rxqueue()
        (t.functional_connection if functional else t.connection).send(req)
        t.connection.send(MARKER)  # one receive path: it is served after req, always
        answers = []
        while True:
            frame = t.connection.wait_frame(timeout=5.0, exception=True)
            if frame[:3] == b"\x62\xf1\x97":
                break
            if not (len(frame) == 3 and frame[0] == 0x7F and frame[2] == NRC_RESPONSE_PENDING):
                answers.append(frame)
        assert len(answers) <= 1, [a.hex() for a in answers]  # one answer per request
        return answers[0] if answers else None

    def expect(self, req: bytes, want: bytes | int | None, *, functional: bool = False):
        """``want``: the positive answer (bytes), an NRC (int), or None (suppressed)."""
        got = self.exchange(req, functional=functional)
        if isinstance(want, int):
            want = (
                None
                if functional and want in FUNCTIONAL_SUPPRESSED_NRCS
                else (bytes([0x7F, req[0], want]))
            )
        sub = req[0] in SUBFUNCTION_SERVICES and len(req) > 1
        if sub and req[1] & 0x80 and want is not None and want[0] != 0x7F:
            want = None  # suppressPosRspMsgIndicationBit
        assert got == want, (req.hex(), got, want)
        return got

    # -- model helpers ----------------------------------------------------------------------
    def _enter(self, session: int) -> None:
        if not (self.session == 0x01 and session == 0x01):
            self.unlocked, self.seed = False, None
        if session == 0x01:
            self.dtc_setting = True
        self.session = session

    def _memory(self) -> dict[int, tuple]:
        return {
            r.dtc: (r.status, r.occurrence, r.snapshot is not None, r.fdc)
            for r in self.rig.dtc.records()
        }

    # -- rules -------------------------------------------------------------------------------
    @rule(sub=st.sampled_from([0x01, 0x02, 0x03, 0x03, 0x04]), spr=st.booleans(), fn=st.booleans())
    def session_control(self, sub, spr, fn):
        req = bytes([0x10, sub | (0x80 if spr else 0)])
        if sub == 0x04:
            want = 0x12
        elif (sub == 0x02 and self.session == 0x01) or (sub == 0x03 and self.session == 0x02):
            want = 0x7E
        else:
            want = bytes([0x50, sub, 0x00, 0x96, 0x01, 0xF4])
        self.expect(req, want, functional=fn)
        if not isinstance(want, int):
            self._enter(sub)

    @rule()
    def request_seed(self):
        if self.session == 0x01:
            self.expect(b"\x27\x01", 0x7F)
            return
        if self.locked_out:
            self.expect(b"\x27\x01", 0x37)
            return
        got = self.exchange(b"\x27\x01")
        assert got[:2] == b"\x67\x01" and len(got) == 18, got
        if self.unlocked:
            assert got[2:] == bytes(16)
            self.seed = None
        else:
            assert any(got[2:])
            self.seed = got[2:]

    @rule(right=st.booleans())
    def send_key(self, right):
        key = compute_key(SECRET, self.seed or bytes(16))
        if not right:
            key = bytes(b ^ 0xA5 for b in key)
        req = b"\x27\x02" + key
        if self.session == 0x01:
            self.expect(req, 0x7F)
            return
        if self.seed is None:
            self.expect(req, 0x24)
            return
        self.seed = None
        if right:
            self.expect(req, b"\x67\x02")
            self.unlocked, self.attempts = True, 0
            return
        self.attempts += 1
        if self.attempts >= MAX_ATTEMPTS:
            self.locked_out = True  # 600 s: for the rest of the example
            event("locked out")
            self.expect(req, 0x36)
            return
        self.expect(req, 0x35)

    @rule(right=st.sampled_from([True, False, False]))
    def seed_and_key(self, right):
        """What a tester does: extended session, requestSeed, sendKey (each step checked)."""
        if self.session != 0x03:
            self.session_control(0x03, False, False)
        self.request_seed()
        self.send_key(right)

    @rule(scale=st.sampled_from([0.5, 1.25, 2.0, 20.0]))
    def write(self, scale):
        raw = round(scale * 1000)
        req = b"\x2e\xfd\x80" + raw.to_bytes(2, "big")
        if self.session != 0x03:
            want = 0x7F
        elif not self.unlocked:
            want = 0x33
        elif scale > 10:
            want = 0x31
        else:
            want = b"\x6e\xfd\x80"
        self.expect(req, want)
        event(f"write -> {want.hex() if isinstance(want, bytes) else hex(want)}")
        if want == b"\x6e\xfd\x80":
            assert self.rig.server.handler.security.is_unlocked()
            self.written = scale
        assert self.rig.store.get_setting("detection.threshold_scale") == self.written

    @rule(sub=st.sampled_from([0x01, 0x03]), spr=st.booleans(), fn=st.booleans())
    def ecu_reset(self, sub, spr, fn):
        n = self.rig.server.handler.stats.resets
        self.expect(bytes([0x11, sub | (0x80 if spr else 0)]), bytes([0x51, sub]), functional=fn)
        assert self.rig.server.handler.stats.resets == n + 1  # done before the marker's answer
        self.session, self.unlocked, self.seed, self.dtc_setting = 0x01, False, None, True

    @rule(on=st.booleans(), spr=st.booleans(), group=st.booleans())
    def dtc_setting_control(self, on, spr, group):
        req = bytes([0x85, (0x01 if on else 0x02) | (0x80 if spr else 0)])
        req += b"\xff\xff\xff" if group else b""
        if self.session == 0x01:
            self.expect(req, 0x7F)
            return
        self.expect(req, bytes([0xC5, req[1] & 0x7F]))
        self.dtc_setting = on

    @rule(spr=st.booleans(), fn=st.booleans())
    def tester_present(self, spr, fn):
        self.expect(b"\x3e\x80" if spr else b"\x3e\x00", b"\x7e\x00", functional=fn)

    @rule(fault=st.sampled_from(["map_sensor", "air_leak", "injector", NO_FAULT]),
          n=st.sampled_from([3, 40]))  # fmt: skip
    def samples(self, fault, n):
        before = self._memory()
        for _ in range(n):
            k = next(_samples)
            self.rig.dtc.update(verdict(k, fault), {"map_kpa": 70.0})
        if not self.dtc_setting:
            event("samples with DTC setting off")
            assert self._memory() == before  # DTC setting off: nothing changes

    # -- invariants -------------------------------------------------------------------------
    @invariant()
    def server_state_is_the_models(self):
        h = self.rig.server.handler
        assert h.session == self.session
        assert h.security.is_unlocked() == self.unlocked
        assert h.dtc_setting_on == self.dtc_setting == self.rig.dtc.status_updates
        assert h.stats.internal_errors == 0, h.stats.last_error

    @invariant()
    def dtc_memory_never_lost(self):
        now = self._memory()
        stored = self.rig.store.load_dtcs()
        # The store holds every status, counter and freeze frame (the FDC alone is not saved
        # on each step: the manager writes on status and counter changes).
        assert {k: (s.status, s.occurrence, s.snapshot is not None) for k, s in stored.items()} == {
            k: v[:3] for k, v in now.items()
        }
        for dtc, (status, occ, snap, _) in self.memory.items():
            s2, occ2, snap2, _ = now[dtc]
            assert occ2 >= occ and (snap2 or not snap), hex(dtc)
            assert s2 & status & 0x28 == status & 0x28, hex(dtc)  # TFSLC, confirmed kept
        self.memory = now


TestUdsStateMachine = UdsMachine.TestCase
TestUdsStateMachine.settings = settings(
    max_examples=25,
    stateful_step_count=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
