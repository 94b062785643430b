"""The generated parts of docs/uds.md: the DID table as Markdown, from `diagd.uds.codecs.DIDS`,
and the services x sessions x security table, from `diagd.uds.access`.

``python -m diagd.uds.docs`` prints the DID table (``--access``: the other one); the tests
check docs/uds.md holds both.
"""

from __future__ import annotations

from udsoncan import DidCodec

from diagd.uds.access import access_table_markdown
from diagd.uds.codecs import DIDS, EnumCodec, HexCodec, ScaledCodec, TextCodec, VectorCodec

__all__ = ["access_table_markdown", "did_table_markdown"]


def _codec_text(c: DidCodec) -> str:
    if isinstance(c, ScaledCodec):
        kind = {"B": "uint8", "H": "uint16", "h": "sint16", "I": "uint32", "Q": "uint64"}[c.fmt[-1]]
        res = "" if c.integer else f" x {c.scale:g}"
        return f"{kind}{res}" + (f" {c.unit}" if c.unit else "")
    if isinstance(c, VectorCodec):
        return f"{len(c.codecs)} x " + _codec_text(c.codecs[0])
    if isinstance(c, TextCodec):
        return f"ASCII[{c.length}]"
    if isinstance(c, HexCodec):
        return f"bytes[{c.length}]"
    if isinstance(c, EnumCodec):
        return "uint8 enum"
    return type(c).__name__


def did_table_markdown() -> str:
    """The DID table as Markdown (the generated part of docs/uds.md)."""
    lines = [
        "| DID | name | bytes | encoding | access | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for d in DIDS:
        access = "read" if not d.writable else f"read, write `{d.source}` ({d.lo:g}..{d.hi:g})"
        lines.append(
            f"| `0x{d.did:04X}` | {d.name} | {len(d.codec)} | {_codec_text(d.codec)} | "
            f"{access} | {d.doc} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m diagd.uds.docs [--access]: print a generated table
    import sys

    print(access_table_markdown() if "--access" in sys.argv else did_table_markdown(), end="")
