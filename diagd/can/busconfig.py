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

import ctypes
import os
import socket
import struct
from collections.abc import Sequence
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
        _tune_multicast(bus, params.get("can_filters"))
    return bus


IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)  # Linux, <linux/in6.h>
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)


def _tune_multicast(bus: can.BusABC, can_filters: Sequence[dict[str, Any]] | None = None) -> None:
    """A 4 MiB receive buffer (the default 208 KiB loses a third of a burst), and only the
    group this bus joined: python-can binds the port on every address, and Linux delivers
    to such a socket the datagrams of every group any socket on the host joined
    (``IPV6_MULTICAST_ALL`` is on by default), so two benches on one port but different
    groups would hear each other. With ``can_filters``, the filters in the kernel too."""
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
        if can_filters:
            attach_kernel_filter(sock, can_filters)


# -- the kernel filter of a udp_multicast bus -----------------------------------------------------
SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)  # Linux, <asm-generic/socket.h>
_UDP_HEADER = 8  # a UDP socket's filter sees the UDP header first, then the payload
# python-can's pack_message: a map of 11 keys, "timestamp" a float64, then "arbitration_id"
_HEAD = b"\x8b\xa9timestamp\xcb"  # payload bytes 0..11
_ID_KEY = b"\xaearbitration_id"  # bytes 20..34, then the ID (msgpack uint), then:
_EXT_KEY = b"\xaeis_extended_id"  # then 0xc2 (false) or 0xc3 (true)
_MAX_PROGRAM = 256  # longer (hundreds of filters): python-can's filters alone
# classic BPF opcodes (<linux/filter.h>)
_LD_W, _LD_H, _LD_B = 0x20, 0x28, 0x30  # A = payload word/half/byte at k
_LDX_IMM, _LD_IMM = 0x01, 0x00
_LDB_IND, _LDW_IND = 0x50, 0x40  # A = byte/word at X + k
_ST, _LD_MEM, _AND = 0x02, 0x60, 0x54  # M[k] = A, A = M[k], A &= k
_LD_LEN = 0x80  # A = the datagram's length, UDP header included
_JA, _JEQ, _JGT, _JGE, _RET = 0x05, 0x15, 0x25, 0x35, 0x06
_MIN_PAYLOAD = 64  # the last byte read is at 55 at most (a packed frame has about 190)
_PASS, _DROP = 0x40000, 0  # bytes of the datagram kept (all of it) / none


def kernel_filter(can_filters: Sequence[dict[str, Any]]) -> list[tuple[int, int, int, int]] | None:
    """A classic BPF program (``(code, jt, jf, k)`` rows) that drops a udp_multicast datagram
    when it is a frame in python-can's layout, its ID in range, that ``can_filters`` refuse
    (the rules of ``BusABC._matches_filters``), as SocketCAN's kernel drops such a frame;
    anything else (garbage, a short datagram, an ID above 11 or 29 bits) is passed on, for
    python-can to refuse and diagd to count. None when it would be too long."""
    prog: list[tuple[Any, ...]] = []  # rows, jumps to labels resolved below
    labels: dict[str, int] = {}

    def op(code: int, k: int | str = 0, jt: int | str = 0, jf: int | str = 0) -> None:
        prog.append((code, jt, jf, k))

    def label(name: str) -> None:
        labels[name] = len(prog)

    def expect(code: int, at: int, want: bytes) -> None:  # A = bytes at `at`; else pass it on
        op(code, _UDP_HEADER + at)
        op(_JEQ, int.from_bytes(want, "big"), 0, "pass")

    u = _UDP_HEADER
    op(_LD_IMM, 0)  # the kernel's checker wants M[0] and M[1] written before any jump
    op(_ST, 0)
    op(_ST, 1)
    op(_LD_LEN)  # shorter than the bytes read below: not a frame (a read past the end drops)
    op(_JGE, u + _MIN_PAYLOAD, 0, "pass")
    expect(_LD_B, 0, _HEAD[:1])
    expect(_LD_W, 1, _HEAD[1:5])
    expect(_LD_W, 5, _HEAD[5:9])
    expect(_LD_H, 9, _HEAD[9:11])
    expect(_LD_B, 11, _HEAD[11:12])
    for at in (20, 24, 28, 31):  # the key, in words (the last one overlaps)
        expect(_LD_W, at, _ID_KEY[at - 20 : at - 16])
    # the ID: positive fixint, uint8, uint16 or uint32; M[0] = ID, X = where the next key is
    op(_LD_B, u + 35)
    op(_JGT, 0x7F, "not_fixint", 0)
    op(_ST, 0)
    op(_LDX_IMM, 36)
    op(_JA, "ext")
    label("not_fixint")
    for code, width, key in ((0xCC, _LD_B, 1), (0xCD, _LD_H, 2), (0xCE, _LD_W, 4)):
        op(_JEQ, code, 0, f"not_{code:x}")
        op(width, u + 36)
        op(_ST, 0)
        op(_LDX_IMM, 36 + key)
        op(_JA, "ext")
        label(f"not_{code:x}")
    op(_RET, _PASS)  # another msgpack type: let python-can judge it
    label("ext")
    op(_LDB_IND, u)
    op(_JEQ, _EXT_KEY[0], 0, "pass")
    op(_LDW_IND, u + 1)
    op(_JEQ, int.from_bytes(_EXT_KEY[1:5], "big"), 0, "pass")
    op(_LDB_IND, u + len(_EXT_KEY))
    op(_JEQ, 0xC3, "extended", 0)
    op(_JEQ, 0xC2, 0, "pass")
    op(_LD_IMM, 0)
    op(_JA, "ext_known")
    label("extended")
    op(_LD_IMM, 1)
    label("ext_known")
    op(_ST, 1)  # M[1] = is_extended_id
    # an ID out of range fails python-can's check (e.g. an error frame above 29 bits): pass on
    op(_JEQ, 1, "ext_range", 0)
    op(_LD_MEM, 0)
    op(_JGT, 0x7FF, "pass", "filters")
    label("ext_range")
    op(_LD_MEM, 0)
    op(_JGT, 0x1FFFFFFF, "pass", 0)
    label("filters")
    for i, f in enumerate(can_filters):
        mask = int(f["can_mask"]) & 0xFFFFFFFF
        op(_LD_MEM, 0)
        op(_AND, mask)
        op(_JEQ, int(f["can_id"]) & mask, 0, f"f{i + 1}")
        if "extended" in f:
            op(_LD_MEM, 1)
            op(_JEQ, int(bool(f["extended"])), 0, f"f{i + 1}")
        op(_RET, _PASS)
        label(f"f{i + 1}")
    op(_RET, _DROP)
    label("pass")
    op(_RET, _PASS)
    if len(prog) > _MAX_PROGRAM:
        return None
    out = []
    for pc, row in enumerate(prog):
        code, jt, jf, k = (labels[x] - pc - 1 if isinstance(x, str) else x for x in row)
        if not (0 <= jt <= 255 and 0 <= jf <= 255):
            return None
        out.append((code, jt, jf, k))  # a jump's offsets: rows to skip (ja: k)
    return out


def attach_kernel_filter(sock: socket.socket, can_filters: Sequence[dict[str, Any]]) -> bool:
    """Attach `kernel_filter` to a udp_multicast bus's socket; False where that cannot be done
    (not Linux, a filter the kernel refuses, too many filters): python-can's filters still
    apply, the kernel's only spare the wake-ups."""
    try:
        prog = kernel_filter(can_filters)
    except (KeyError, TypeError, ValueError):
        return False  # a filter python-can itself would refuse or read otherwise
    if prog is None:
        return False
    rows = b"".join(struct.pack("HBBI", *row) for row in prog)
    buf = ctypes.create_string_buffer(rows, len(rows))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))  # struct sock_fprog
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    return True
