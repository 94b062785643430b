"""Benches on one host: udp_multicast buses on different groups of one port do not hear each
other (IPV6_MULTICAST_ALL off), buses on one group do."""

from __future__ import annotations

import can
import pytest

from diagd.can.busconfig import describe, open_bus, resolve_bus_config

PORT = 43997


def _bus(group):
    return open_bus(resolve_bus_config(interface="udp_multicast", channel=group, port=PORT))


def test_groups_on_one_port_are_separate_benches():
    a_tx, a_rx, b_rx = _bus("ff11::2001"), _bus("ff11::2001"), _bus("ff11::7079:6469:6167")
    try:
        for i in range(5):
            a_tx.send(can.Message(arbitration_id=0x100, data=[i] * 8, is_extended_id=False))
        got_a = [a_rx.recv(1.0) for _ in range(5)]
        assert all(m is not None and m.arbitration_id == 0x100 for m in got_a)
        assert b_rx.recv(0.5) is None  # the other bench's group: nothing
    finally:
        for b in (a_tx, a_rx, b_rx):
            b.shutdown()


@pytest.mark.parametrize("port", [None, 45001])
def test_the_start_up_line_names_interface_channel_and_port(port):
    cfg = resolve_bus_config(interface="udp_multicast", port=port)
    text = describe(cfg)
    assert text.startswith("interface udp_multicast, channel ff11::")
    assert text.endswith(f"port {port or 43113}")
