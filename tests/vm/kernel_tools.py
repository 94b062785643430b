"""Stdlib-only helpers for prepare-kernel.sh: unpack a bzImage, order kernel modules.

python3 kernel_tools.py extract-vmlinux BZIMAGE OUT
    Write the uncompressed ELF kernel inside a bzImage to OUT. qemu boots it directly through
    the PVH entry point (Debian builds CONFIG_PVH=y), which skips the ~7 s of in-guest xz
    decompression that TCG emulation costs (measured in the reference: boot 10.3 s -> 3.6 s).

python3 kernel_tools.py module-order MODDIR NAME...
    Print, one per line, the .ko paths (relative to MODDIR) needed to load the named modules,
    dependencies first. busybox insmod resolves no dependencies (reference pitfall 2), and
    the .deb ships no modules.dep (depmod makes it at install time), so we read each module's
    own ``depends=`` line from its ELF ``.modinfo`` section.
"""

from __future__ import annotations

import gzip
import lzma
import struct
import sys
import zlib
from pathlib import Path

# Compressed-payload magics a bzImage may carry (Debian uses xz), with a decompressor each.
_PAYLOADS = (
    (b"\xfd7zXZ\x00", lambda: lzma.LZMADecompressor(format=lzma.FORMAT_XZ)),
    (b"\x1f\x8b\x08", lambda: zlib.decompressobj(16 + zlib.MAX_WBITS)),
)


def extract_vmlinux(bzimage: Path, out: Path) -> None:
    """Find the compressed payload in ``bzimage`` that decompresses to an ELF and write it."""
    blob = bzimage.read_bytes()
    for magic, make in _PAYLOADS:
        start = blob.find(magic)
        while start != -1:
            try:
                data = make().decompress(blob[start:])  # stops at the stream's end
            except (lzma.LZMAError, zlib.error, EOFError, gzip.BadGzipFile):
                data = b""
            if data[:4] == b"\x7fELF":
                out.write_bytes(data)
                return
            start = blob.find(magic, start + 1)
    sys.exit(f"kernel_tools: no xz/gzip payload decompressing to an ELF kernel in {bzimage}")


def _modinfo(ko: Path) -> dict[str, str]:
    """The key=value strings of an ELF64 little-endian module's .modinfo section."""
    elf = ko.read_bytes()
    if elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        sys.exit(f"kernel_tools: {ko} is not an ELF64 little-endian module (compressed .ko?)")
    shoff = struct.unpack_from("<Q", elf, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        name, _type, _flags, _addr, offset, size = struct.unpack_from(
            "<IIQQQQ", elf, shoff + i * shentsize
        )
        return name, offset, size

    _, str_off, _ = section(shstrndx)
    for i in range(shnum):
        name, offset, size = section(i)
        end = elf.index(b"\0", str_off + name)
        if elf[str_off + name : end] == b".modinfo":
            pairs = elf[offset : offset + size].split(b"\0")
            return dict(p.decode().split("=", 1) for p in pairs if b"=" in p)
    return {}


def module_order(moddir: Path, names: list[str]) -> list[str]:
    """Relative .ko paths for ``names`` and their dependencies, each after what it needs."""
    # The kernel treats '-' and '_' in module names as the same character.
    index = {ko.stem.replace("-", "_"): ko for ko in moddir.rglob("*.ko")}
    order: list[str] = []
    seen: set[str] = set()

    def visit(name: str, wanted_by: str) -> None:
        key = name.replace("-", "_")
        if key in seen:
            return
        seen.add(key)
        ko = index.get(key)
        if ko is None:
            sys.exit(f"kernel_tools: module {name!r} (needed by {wanted_by}) not in {moddir}")
        for dep in filter(None, _modinfo(ko).get("depends", "").split(",")):
            visit(dep, name)
        order.append(str(ko.relative_to(moddir)))

    for name in names:
        visit(name, "the command line")
    return order


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "extract-vmlinux":
        extract_vmlinux(Path(argv[1]), Path(argv[2]))
        return 0
    if len(argv) >= 3 and argv[0] == "module-order":
        print("\n".join(module_order(Path(argv[1]), argv[2:])))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
