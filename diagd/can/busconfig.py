"""Bus settings the python-can way, shared by `diagd` and `virtual-ecu`.

Precedence is python-can's: command-line options, then ``CAN_INTERFACE``/``CAN_CHANNEL``/
``CAN_BITRATE``, then ``~/.canrc`` (or ``/etc/can.conf``). Nothing configured anywhere means
``socketcan`` on ``vcan0``.

For ``udp_multicast`` (several processes on one machine without SocketCAN) we apply
loopback-only defaults, as measured in the reference (can-ecosystem.md section 1): an
interface-local ``ff11::`` group, ``hop_limit=0`` and a 4 MiB receive buffer, so no frame
leaves the host and bursts are not dropped. python-can's own defaults would reach the LAN.
"""

from __future__ import annotations

import os
import socket
from typing import TYPE_CHECKING, Any

from diagd.errors import DiagdError

if TYPE_CHECKING:
    import can

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"
# Interface-local scope (ff11::/16): never routed off the host.
UDP_MULTICAST_DEFAULT_GROUP = "ff11::7079:6469:6167"
UDP_MULTICAST_DEFAULT_PORT = 43113
UDP_MULTICAST_RCVBUF = 4 << 20


class BusOpenError(DiagdError):
    """The bus could not be opened; the message says why and what to try instead."""


def _configured_interface() -> bool:
    """True when the environment or a python-can config file names an interface."""
    import can.util

    sources = [can.rc, can.util.load_environment_config()]
    try:
        sources.append(can.util.load_file_config())
    except Exception:  # an unreadable ~/.canrc is python-can's to report, not ours
        pass
    return any(src.get("interface") or src.get("bustype") for src in sources)


def resolve_bus_config(
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Merge command-line values with python-can's configuration sources and our defaults."""
    import can.util

    given: dict[str, Any] = {k: v for k, v in extra.items() if v is not None}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    if bitrate is not None:
        given["bitrate"] = bitrate
    if "interface" not in given and not _configured_interface():
        given["interface"] = DEFAULT_INTERFACE
    try:
        cfg = dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as exc:
        raise BusOpenError(
            f"{exc}; valid interfaces: {', '.join(sorted(can.VALID_INTERFACES))}"
        ) from None
    if cfg.get("channel") is None:
        if cfg["interface"] == "socketcan":
            cfg["channel"] = DEFAULT_CHANNEL
        elif cfg["interface"] == "udp_multicast":
            cfg["channel"] = UDP_MULTICAST_DEFAULT_GROUP
        elif cfg["interface"] == "virtual":
            cfg["channel"] = "diagd"
    if cfg["interface"] == "udp_multicast":
        cfg.setdefault("hop_limit", 0)
        cfg.setdefault("port", UDP_MULTICAST_DEFAULT_PORT)
        # Classic CAN only: our DBC has no FD frames, and FD-capable buses accept both.
        cfg.setdefault("fd", False)
    if cfg.get("bitrate") is None:
        cfg.pop("bitrate", None)
    return cfg


def describe(cfg: dict[str, Any]) -> str:
    """``interface udp_multicast, channel ff11::..., port 43113``: what a start-up line names."""
    text = f"interface {cfg.get('interface')}, channel {cfg.get('channel')}"
    if cfg.get("port") is not None:
        text += f", port {cfg['port']}"
    return text


def open_bus(cfg: dict[str, Any], **kwargs: Any) -> can.BusABC:
    """Open a bus from a resolved config; failures become BusOpenError with a helpful message."""
    import can

    params = {**cfg, **kwargs}
    try:
        bus = can.Bus(**params)
    except OSError as exc:
        if params.get("interface") == "socketcan":
            raise BusOpenError(
                f"cannot open SocketCAN channel {params.get('channel')!r}: {exc.strerror or exc}. "
                "This kernel may have no SocketCAN, or the interface does not exist "
                "(create it with: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
                "sudo ip link set up vcan0). Without SocketCAN use --interface udp_multicast "
                "(several processes on this machine) or --interface virtual (one process), "
                "or `diagd demo`."
            ) from None
        raise BusOpenError(f"cannot open bus {describe(params)}: {exc}") from None
    except (can.CanError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusOpenError(f"cannot open bus {describe(params)}: {exc}") from None
    if params.get("interface") == "udp_multicast":
        _tune_multicast(bus)
    return bus


IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)  # Linux, <linux/in6.h>
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)


def _tune_multicast(bus: can.BusABC) -> None:
    """A 4 MiB receive buffer (the default 208 KiB loses a third of a burst), and only the
    group this bus joined: python-can binds the port on every address, and Linux delivers
    to such a socket the datagrams of every group any socket on the host joined
    (``IPV6_MULTICAST_ALL`` is on by default), so two benches on one port but different
    groups would hear each other."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, OSError, ValueError):
        return
    try:
        # family and type come from the descriptor; the dup shares the bus's socket
        sock = socket.socket(fileno=os.dup(fd))
    except OSError:
        return
    with sock:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_MULTICAST_RCVBUF)
        except OSError:
            pass  # capped by net.core.rmem_max; the bus still works
        level, opt = (
            (socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL)
            if sock.family == socket.AF_INET6
            else (socket.IPPROTO_IP, IP_MULTICAST_ALL)
        )
        try:
            sock.setsockopt(level, opt, 0)
        except OSError:
            pass  # not Linux: the kernel separates groups already
