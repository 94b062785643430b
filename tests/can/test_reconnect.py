"""ResilientBus on python-can's virtual bus, with a back end that really fails and comes back."""

import threading
import time

import can
from can.interfaces.virtual import VirtualBus

from diagd.can.reconnect import ResilientBus


class FlakyVirtualBus(VirtualBus):
    """A real virtual bus whose recv raises while `down` is set (an adapter unplugged)."""

    down = threading.Event()

    def _recv_internal(self, timeout):
        if FlakyVirtualBus.down.is_set():
            raise can.CanOperationError("adapter gone")
        return super()._recv_internal(timeout)


def test_recv_survives_errors_and_reconnects():
    FlakyVirtualBus.down.clear()
    opened = []
    errors = []
    reconnects = []

    def factory():
        if FlakyVirtualBus.down.is_set():
            raise can.CanInitializationError("still gone")
        b = FlakyVirtualBus(channel="rb-test")
        opened.append(b)
        return b

    bus = ResilientBus(
        factory, on_error=errors.append, on_reconnect=reconnects.append, backoff_start_s=0.01
    )
    peer = can.Bus(interface="virtual", channel="rb-test")
    try:
        peer.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert bus.recv(1.0).arbitration_id == 1
        FlakyVirtualBus.down.set()
        assert bus.recv(0.05) is None  # error swallowed, bus marked down
        assert errors and not bus.connected
        try:
            bus.send(can.Message(arbitration_id=2, is_extended_id=False))
            raise AssertionError("send on a down bus must raise CanOperationError")
        except can.CanOperationError:
            pass
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            assert bus.recv(0.01) is None  # reopen attempts fail quietly with backoff
        FlakyVirtualBus.down.clear()
        t_end = time.monotonic() + 3.0
        while not bus.connected and time.monotonic() < t_end:
            bus.recv(0.01)
        assert bus.connected and reconnects == [1]
        peer.send(can.Message(arbitration_id=3, data=b"\x03", is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 3
    finally:
        bus.shutdown()
        peer.shutdown()
