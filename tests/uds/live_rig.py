"""A real daemon behind its UDS server on python-can's virtual bus, for the UDS tests.

Virtual ECU frames (a simulated scenario, stamped in scenario time) are fed on demand into a
real `Daemon` (decoder, the shipped model, `DtcManager` on SQLite, DIAG frames out), whose
`UdsServer.for_daemon` answers a udsoncan `UdsTester` on a third bus object, as the live daemon
runs it. No part is a stand-in.
"""

from __future__ import annotations

import itertools
import threading
import time

import can

from diagd.can.dbc import DTC_ID, RESIDUALS_ID, STATUS_ID, load_database
from diagd.can.decoder import FrameDecoder
from diagd.can.txframes import TxEncoder
from diagd.diagnosis import modelfile
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.dtc.store import DtcStore
from diagd.runtime.daemon import Daemon
from diagd.runtime.session import DiagSession
from diagd.uds.config import UdsConfig
from diagd.uds.security import SecurityConfig
from diagd.uds.server import UdsServer
from diagd.uds.tester import UdsTester

SECRET = b"diagd-live-rig-secret"
# The tests' testers check what the server answers, not how fast: they wait up to 1 s for an
# answer instead of taking the server's P2 (150 ms) from a session change, so that a scheduling
# stall of the suite's process (a full-suite CI run missed one answer by it) fails no answer
# test. The timing itself is a test's that asks for it (test_uds.py's 0x78 test) and
# bench/bench_uds.py's.
TOLERANT_TIMING = {"use_server_timing": False, "p2_timeout": 1.0}
_channels = itertools.count()
_PARTS: dict = {}
_SIMS: dict = {}


def model_parts() -> dict:
    """The shipped model file's parts, loaded once (each rig builds its own Diagnoser)."""
    if not _PARTS:
        _PARTS.update(modelfile.load_parts())
    return _PARTS


def scenario_frames(name: str) -> list[can.Message]:
    """All frames of a simulated scenario (cached per name), two per sample."""
    if name not in _SIMS:
        from virtual_ecu.frames import messages
        from virtual_ecu.scenario import load_scenario
        from virtual_ecu.simulate import simulate

        _SIMS[name] = list(messages(simulate(load_scenario(name)), start_time=1.7e9))
    return _SIMS[name]


class FrameCounter(can.Listener):
    """Counts the daemon's DIAG frames as a tester on the bus sees them."""

    def __init__(self) -> None:
        self.counts = {DTC_ID: 0, RESIDUALS_ID: 0, STATUS_ID: 0}
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id in self.counts:
            with self.lock:
                self.counts[msg.arbitration_id] += 1

    @property
    def diag(self) -> int:
        with self.lock:
            return sum(self.counts.values())


class LiveRig:
    def __init__(
        self,
        tmp_path,
        *,
        scenario: str = "paper",
        config: UdsConfig | None = None,
        store_name: str = "dtc.sqlite3",
        **server_kwargs,
    ) -> None:
        channel = f"uds-live-{next(_channels)}-{time.monotonic_ns()}"
        self.bus_d = can.Bus(interface="virtual", channel=channel)
        self.bus_e = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.bus_t = can.Bus(interface="virtual", channel=channel)
        self.store = DtcStore(tmp_path / store_name, synchronous="NORMAL")
        self.dtc = DtcManager(self.store)
        self.dtc.start_operation_cycle(1.7e9)
        db = load_database()
        self.diagnoser = Diagnoser(**model_parts())
        self.session = DiagSession(
            decoder=FrameDecoder(db),
            diagnoser=self.diagnoser,
            dtc=self.dtc,
            tx=TxEncoder(db),
            send=self.bus_d.send,
        )
        self.config = config or UdsConfig(security=SecurityConfig(secret=SECRET, delay_s=10.0))
        # The session runs on frame time (scenario time): UDS frames, stamped with the wall
        # clock, are no inputs and must not tick it (as the live daemon's bus filters do).
        cfg = self.config
        uds_ids = {cfg.physical_rxid, cfg.physical_txid, cfg.functional_rxid}
        self.daemon = Daemon(self.bus_d, self.session, own_ids=frozenset(uds_ids))
        self.server = UdsServer.for_daemon(
            self.daemon, config=self.config, model_version="default", **server_kwargs
        ).start()
        self.frames_seen = FrameCounter()
        self.notifier_t = can.Notifier(self.bus_t, [self.frames_seen], timeout=0.05)
        self.tester = UdsTester(
            self.bus_t, self.notifier_t, config=self.config, secret=SECRET, **TOLERANT_TIMING
        )
        self.tester.open()
        self._frames = scenario_frames(scenario)
        self._next = 0

    @property
    def client(self):
        return self.tester.client

    @property
    def sent_samples(self) -> int:
        return self._next // 2

    def feed(self, n: int, timeout_s: float = 30.0) -> None:
        """Send the scenario's next ``n`` samples and wait until the daemon has taken them."""
        target = self.session.stats.samples + n
        frames = self._frames[self._next : self._next + 2 * n]
        assert len(frames) == 2 * n, "scenario exhausted"
        for i, msg in enumerate(frames):
            self.bus_e.send(msg)
            if i % 200 == 199:
                time.sleep(0.002)  # let the notifier thread keep up
        self._next += 2 * n
        deadline = time.monotonic() + timeout_s
        while self.session.stats.samples < target and time.monotonic() < deadline:
            time.sleep(0.005)
        assert self.session.stats.samples == target, (self.session.stats.samples, target)

    def close(self) -> None:
        self.tester.close()
        self.server.stop()
        self.daemon.stop()
        self.notifier_t.stop()
        for b in (self.bus_d, self.bus_e, self.bus_t):
            b.shutdown()
        self.store.close()

    def __enter__(self) -> LiveRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
