import pytest

from diagd.can.busconfig import BusOpenError, open_bus, resolve_bus_config


def test_default_is_socketcan_vcan0(monkeypatch, tmp_path):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    cfg = resolve_bus_config()
    assert cfg["interface"] == "socketcan" and cfg["channel"] == "vcan0"


def test_environment_wins_over_default(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench7")
    assert resolve_bus_config() == {"interface": "virtual", "channel": "bench7"}
    # command line wins over the environment
    assert resolve_bus_config(channel="x")["channel"] == "x"


def test_udp_multicast_gets_loopback_only_defaults():
    cfg = resolve_bus_config(interface="udp_multicast")
    assert cfg["channel"].startswith("ff11:")
    assert cfg["hop_limit"] == 0


def test_unknown_interface_is_a_clear_error():
    with pytest.raises(BusOpenError, match="valid interfaces"):
        resolve_bus_config(interface="nosuchbus")


def test_missing_socketcan_names_alternatives():
    import os

    if os.path.exists("/sys/class/net/vcan0"):
        pytest.skip("this machine has vcan0")
    with pytest.raises(BusOpenError, match="udp_multicast"):
        open_bus(resolve_bus_config(interface="socketcan", channel="vcan0"))
