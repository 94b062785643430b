"""The CAN database both sides share: where it is, its hash, and its AUTOSAR E2E protection.

The DBC file is the single source of truth for frame IDs, signal layout and the E2E data IDs
(message attributes ``E2E_Profile`` = ``"P02"`` and ``E2E_DataID``). In a checkout it is
``dbc/engine.dbc``; after ``pip install .`` it is installed as package data of
``diagd.dbc_files``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from diagd.can.e2e import profile2_crc
from diagd.errors import DbcError
from diagd.lazylog import LazyLogger
from diagd.resources import DBC_NAME, dbc_sha256, default_dbc_path

__all__ = ["DBC_NAME", "DbcError", "dbc_sha256", "default_dbc_path"]  # re-exported

if TYPE_CHECKING:
    import cantools

logger = LazyLogger(__name__)


AIRPATH_ID = 0x100
ACTUATION_ID = 0x101
DTC_ID = 0x6F0
RESIDUALS_ID = 0x6F1
STATUS_ID = 0x6F2


@lru_cache(maxsize=8)
def _load_cached(path: str) -> tuple[cantools.database.can.Database, str | None]:
    """(database, None), or (database, why strict loading failed) for a DBC that cantools
    loads only with ``strict=False`` (overlapping or out-of-range signals: vehicle DBCs as
    they come)."""
    import cantools  # here, not at the top: replay with a cached layout never parses a DBC

    problem = None
    try:
        db = cantools.database.load_file(path, strict=True)
    except Exception as exc:
        try:
            db = cantools.database.load_file(path, strict=False)
        except Exception:
            raise exc from None
        problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if not isinstance(db, cantools.database.can.Database):  # e.g. a .cdd diagnostics file
        raise ValueError(f"not a CAN database but a {type(db).__module__}.{type(db).__name__}")
    return db, problem


def load_database(
    path: str | Path | None = None, *, warn: Callable[[str], None] | None = None
) -> cantools.database.can.Database:
    """Load a DBC (default: the shipped one) with cantools, raising DbcError with the path on failure.

    A DBC that loads only without cantools' strict checks is used, and ``warn`` (default: the
    module logger) gets one line naming the problem."""
    p = Path(path) if path is not None else default_dbc_path()
    if not p.is_file():
        raise DbcError(f"DBC file not found: {p}")
    try:
        db, problem = _load_cached(str(p.resolve()))
    except Exception as exc:  # cantools raises several parser exception types
        raise DbcError(f"cannot parse DBC file {p}: {exc}") from exc
    if problem is not None:
        (warn or logger.warning)(f"{p}: loaded without cantools' strict checks: {problem}")
    return db


def require_messages(db, names, path: str | Path | None = None) -> None:
    """DbcError unless ``db`` has every message of ``names`` (what the paired decoder reads)."""
    for name in names:
        try:
            db.get_message_by_name(name)
        except KeyError:
            where = f" {path}" if path is not None else ""
            raise DbcError(f"DBC file{where} has no message {name}") from None


class E2EProfile2(NamedTuple):
    """AUTOSAR E2E profile 2 as used here: byte 0 CRC, low nibble of byte 1 the alive counter."""

    data_id: int

    def protect(self, payload: bytes | bytearray, counter: int) -> bytes:
        """Return the payload with the alive counter (0..15) and the CRC written in."""
        buf = bytearray(payload)
        buf[1] = (buf[1] & 0xF0) | (counter & 0x0F)
        buf[0] = profile2_crc(buf, self.data_id)
        return bytes(buf)

    def check(self, payload: bytes | bytearray) -> bool:
        """True when byte 0 is the correct CRC of the rest of the payload."""
        if len(payload) < 2:
            return False
        return profile2_crc(payload, self.data_id) == payload[0]

    @staticmethod
    def counter(payload: bytes | bytearray) -> int:
        return payload[1] & 0x0F


def e2e_profiles(db: cantools.database.can.Database) -> dict[int, E2EProfile2]:
    """Frame ID -> E2E profile 2 settings, read from the DBC's E2E_Profile/E2E_DataID attributes."""
    out: dict[int, E2EProfile2] = {}
    for msg in db.messages:
        attrs = msg.dbc.attributes if msg.dbc is not None else {}
        prof = attrs.get("E2E_Profile")
        if prof is not None and prof.value == "P02":
            out[msg.frame_id] = E2EProfile2(int(attrs["E2E_DataID"].value))
    return out


def frame_table_markdown(db: cantools.database.can.Database | None = None) -> str:
    """The frame table of docs/frames.md, generated from the DBC (``python -m diagd.can.dbc``)."""
    db = db if db is not None else load_database()
    prof = e2e_profiles(db)
    out = [
        "| ID | message | length | sender | cycle | E2E | signal | bits | scale, offset | range | unit | comment |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        cycle = f"{msg.cycle_time} ms" if msg.cycle_time else "event"
        e2e = (
            f"profile 2, data ID 0x{prof[msg.frame_id].data_id:02X}" if msg.frame_id in prof else ""
        )
        first = True
        for sig in msg.signals:
            order = "LE" if sig.byte_order == "little_endian" else "BE"
            kind = "signed" if sig.is_signed else "unsigned"
            lo, hi = sig.minimum, sig.maximum
            rng = f"{_g(lo)} .. {_g(hi)}" if lo is not None and hi is not None else ""
            comment = (sig.comment or "").replace("|", "/")
            if sig.choices:
                comment = (
                    comment + " " + ", ".join(f"{k} {v}" for k, v in sig.choices.items())
                ).strip()
            head = (
                f"| 0x{msg.frame_id:03X} | {msg.name} | {msg.length} | {', '.join(msg.senders)} "
                f"| {cycle} | {e2e} "
                if first
                else "| | | | | | "
            )
            out.append(
                head + f"| {sig.name} | {sig.start}\\|{sig.length} {order} {kind} "
                f"| {_g(sig.scale)}, {_g(sig.offset)} | {rng} | {sig.unit or ''} | {comment} |"
            )
            first = False
    return "\n".join(out) + "\n"


def _g(v: float) -> str:
    return f"{v:.10g}"


if __name__ == "__main__":
    print(frame_table_markdown(), end="")
