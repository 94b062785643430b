"""candump ``-L`` text in blocks of whole lines, parsed with numpy where the lines allow.

Runs of lines with one layout (same length, punctuation, channel, decimal point) are parsed
byte class by byte class, accepting exactly what :data:`diagd.can.candump.FAST_RE` accepts
(proven equal to the line-by-line parser in the tests); every other line goes through the
careful per-line parser (:func:`diagd.can.candump.parse_record`), which names what is wrong.
A block gives its frames as :class:`diagd.can.arrays.FrameArrays` and its bad lines, in line
order (:class:`Block`).

Bounded on any input: :func:`byte_blocks` keeps at most ``MAX_LINE_BYTES`` (+1) bytes of a line
(the rest of a longer one is read and dropped, so a line without end costs no memory and no
re-scan), and a block keeps of each bad line only its place, code and reason (reasons shared);
the :class:`~diagd.can.logerrors.BadLine` is made when it is reported. Lines the careful
parser would call ``garbage`` (printable ASCII, no ``(`` first, no ``#``) are found in bulk.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator

import numpy as np

from diagd.can.arrays import FrameArrays
from diagd.can.candump import (
    FAST_RE,
    GARBAGE_REASON,
    MAX_LINE_BYTES,
    MAX_LINE_CHARS,
    CandumpRecord,
    LineProblem,
    parse_record,
)
from diagd.can.checks import FLAG_EXTENDED
from diagd.can.logerrors import SHOWN_CHARS, BadLine, shown_text

# Byte classes and hex values for the vectorized parser.
_HEX_VALUE = np.full(256, -1, dtype=np.int16)
for _k, _c in enumerate(b"0123456789abcdef"):
    _HEX_VALUE[_c] = _k
for _k, _c in enumerate(b"ABCDEF", 10):
    _HEX_VALUE[_c] = _k
_IS_RT = np.zeros(256, dtype=bool)
_IS_RT[np.frombuffer(b"RrTt", np.uint8)] = True
_MIN_GROUP = 16  # lines of one length below this go the per-line way
_MAX_TEMPLATES = 4  # layouts tried per line length
BLOCK_BYTES = 1 << 20
MAX_BLOCK_LINES = 1 << 15  # a block of real frames (~47 bytes a line) has ~22k lines


def _layout(template: re.Match) -> dict:
    """The columns of lines laid out like ``template`` (a ``FAST_RE`` match): which hold the
    timestamp's digits, the ID, the data and the R/T suffix; every other byte is fixed."""
    line = template.string.encode("ascii")
    L = len(line)
    t0, t1 = template.span(1)
    std = template.group(3) is not None
    i0, i1 = template.span(3 if std else 4)
    d0, d1 = template.span(5)
    rt = template.start(6) if template.group(6) is not None else -1
    ts_cols = np.array([c for c in range(t0, t1) if line[c] != 0x2E], dtype=np.int64)
    kinds = np.zeros(L, dtype=np.uint8)  # 0: a fixed byte
    kinds[ts_cols] = 1
    kinds[i0:i1] = 2
    kinds[d0:d1] = 3
    if rt >= 0:
        kinds[rt] = 4
    decimals = (t1 - 1 - line.index(b".", t0, t1)) if b"." in line[t0:t1] else 0
    return {"line": line, "L": L, "std": std, "i0": i0, "i1": i1, "d0": d0, "d1": d1, "rt": rt,
            "ts_cols": ts_cols, "kinds": kinds, "decimals": decimals}  # fmt: skip


def _fields(ok: np.ndarray, lay: dict, ts_scaled, ids, data, rx) -> dict[str, np.ndarray]:
    """The accepted rows' fields (``ok`` is their mask), as both routes give them."""
    k = int(np.count_nonzero(ok))
    return {
        "rx": rx if lay["rt"] >= 0 else np.ones(k, dtype=bool),
        "ts": ts_scaled.astype(np.float64) / 10.0 ** lay["decimals"],
        "ids": ids,
        "flags": np.full(k, 0 if lay["std"] else FLAG_EXTENDED, dtype=np.int64),
        "lengths": np.full(k, (lay["d1"] - lay["d0"]) // 2, dtype=np.int64),
        "data": data,
    }


def _parse_fixed_compiled(kern, a: np.ndarray, starts: np.ndarray, template: re.Match):
    """:func:`_parse_fixed` of the rows of ``a`` at ``starts`` by the compiled loop
    (``diagd.diagnosis.llvmcandump``): the same rows accepted, the same fields."""
    lay = _layout(template)
    ok, scaled, ids, data, rx = kern.candump_fixed(
        a, np.ascontiguousarray(starts, dtype=np.int64), np.frombuffer(lay["line"], np.uint8),
        np.flatnonzero(lay["kinds"] == 0).astype(np.int64), lay["ts_cols"],
        (lay["i0"], lay["i1"], lay["d0"], lay["d1"]), lay["rt"], _HEX_VALUE,
        0x37 if lay["std"] else 0x31,
    )  # fmt: skip
    return ok, _fields(ok, lay, scaled[ok], ids[ok], data[ok], rx[ok])


def _parse_fixed(rows: np.ndarray, template: re.Match) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Parse same-length lines laid out exactly like ``template`` (a ``FAST_RE`` match).

    ``rows`` is a (k, L) uint8 array of the lines. Returns which rows follow the template
    byte for byte (same punctuation, channel and timestamp decimal point; digits where it has
    digits, hex where it has hex) and their fields. The rest go the per-line way, so this is
    only ever a faster route to what ``FAST_RE`` would accept. The numpy reference of
    :func:`_parse_fixed_compiled`.
    """
    lay = _layout(template)
    line, std, rt, ts_cols = lay["line"], lay["std"], lay["rt"], lay["ts_cols"]
    i0, i1, d0, d1 = lay["i0"], lay["i1"], lay["d0"], lay["d1"]
    variable = lay["kinds"] != 0
    fixed = np.flatnonzero(~variable)
    ok = (rows[:, fixed] == np.frombuffer(line, np.uint8)[fixed]).all(axis=1)
    digits = rows[:, ts_cols] - np.uint8(0x30)  # bytes below '0' wrap above 9
    ok &= digits.max(axis=1) <= 9
    # timestamp: all digits as one integer, then / 10**decimals; both exact below 2**53, so the
    # quotient is the correctly rounded value, the same double as float(text)
    weights = 10 ** np.arange(len(ts_cols) - 1, -1, -1, dtype=np.int64)
    scaled = digits.astype(np.int64) @ weights
    ok &= scaled < 2**53
    id_hex = np.take(_HEX_VALUE, rows[:, i0:i1])
    ok &= id_hex.min(axis=1) >= 0
    ok &= (rows[:, i0] <= 0x37) if std else (rows[:, i0] <= 0x31)  # '7' / '1', as FAST_RE
    nbytes = (d1 - d0) // 2
    if nbytes:
        data_hex = np.take(_HEX_VALUE, rows[:, d0:d1])
        ok &= data_hex.min(axis=1) >= 0
    if rt >= 0:
        ok &= _IS_RT[rows[:, rt]]
    k = int(np.count_nonzero(ok))
    ids = id_hex[ok] @ (16 ** np.arange(i1 - i0 - 1, -1, -1, dtype=np.int64))
    data = np.zeros((k, 8), dtype=np.uint8)
    if nbytes:
        dv = data_hex[ok].reshape(k, nbytes, 2)
        data[:, :nbytes] = dv[:, :, 0] * 16 + dv[:, :, 1]
    rx = (rows[ok, rt] | 0x20) == 0x72 if rt >= 0 else None  # r/R
    return ok, _fields(ok, lay, scaled[ok], ids, data, rx)


def _compiled():
    """The compiled kernels if they are loaded (bulk replay loads them before its first round
    for a long log; a parse alone, or streaming, never loads them: LLVM's 80 MB); None: the
    numpy route."""
    from diagd.diagnosis import kernels

    kern = kernels.loaded()
    return kern if kern is not None and hasattr(kern, "candump_fixed") else None


def _ts_digits_ok(template: re.Match) -> bool:
    # digits must fit an int64 (and the value 2**53, checked per row)
    return len(template.group(1).replace(".", "")) <= 18


class Block:
    """What one block of lines holds, in line order."""

    __slots__ = (
        "frames", "kept", "parsed", "channel_rows", "rx_rows", "lines", "skipped", "vectorized",
        "bad_line_no", "bad_span", "bad_code", "bad_reason", "buf", "name", "errors",
    )  # fmt: skip

    def __init__(
        self,
        *,
        frames: FrameArrays,
        kept: np.ndarray,
        parsed: dict[int, CandumpRecord],
        channel_rows: list[tuple[np.ndarray, str]],
        rx_rows: np.ndarray,
        bad_line_no: np.ndarray,
        bad_span: np.ndarray,
        bad_code: list[str],
        bad_reason: list[str],
        buf: bytes = b"",
        name: str = "",
        errors: str = "replace",
    ) -> None:
        self.frames = frames
        # For the can.Message view (``records``, ``channels``, ``rx``), made only when it is
        # asked for: bulk replay reads the arrays alone, and a Python object a frame cost about
        # as much as the vectorized parsing. Rows are line indices in the block.
        self.kept = kept  # the frames' rows
        self.parsed = parsed  # row -> the careful parser's record
        self.channel_rows = channel_rows  # rows the vectorized route parsed, channel
        self.rx_rows = rx_rows  # per row: received (the R/T suffix; True without one)
        self.lines = self.skipped = self.vectorized = 0
        # bad lines, in line order: line numbers (int64 (n,)), byte spans in ``buf`` (int64
        # (n, 2)), codes and reasons
        self.bad_line_no, self.bad_span = bad_line_no, bad_span
        self.bad_code, self.bad_reason = bad_code, bad_reason
        self.buf, self.name, self.errors = buf, name, errors

    @property
    def records(self) -> list[CandumpRecord | None]:
        """Per frame, the careful parser's record (None where the vectorized route parsed it)."""
        parsed = self.parsed
        return [parsed.get(i) for i in self.kept.tolist()] if parsed else [None] * len(self.kept)

    @property
    def channels(self) -> list[str]:
        """Per frame, its channel where the vectorized route parsed it (else '')."""
        chan = np.full(len(self.rx_rows), "", dtype=object)
        for rows, name in self.channel_rows:
            chan[rows] = name
        return chan[self.kept].tolist()

    @property
    def rx(self) -> list[bool]:
        return self.rx_rows[self.kept].tolist()

    @property
    def n_bad(self) -> int:
        return len(self.bad_code)

    def iter_bad(self, start: int = 0) -> Iterator[BadLine]:
        """The bad lines from the ``start``-th on, in line order, each BadLine made as it is
        taken (the block keeps none)."""
        for c0 in range(start, self.n_bad, 4096):
            c1 = min(c0 + 4096, self.n_bad)
            nos = self.bad_line_no[c0:c1].tolist()
            spans = self.bad_span[c0:c1].tolist()
            for j, no, (s, e) in zip(range(c0, c1), nos, spans, strict=True):
                raw = self.buf[s : min(e, s + 4 * (SHOWN_CHARS + 1))]  # enough for the text shown
                try:
                    line = raw.decode("utf-8", self.errors)
                except UnicodeDecodeError:  # cut inside a character
                    line = raw.decode("utf-8", "replace")
                yield BadLine(self.name, no, shown_text(line), self.bad_reason[j], self.bad_code[j])

    @property
    def bad(self) -> list[BadLine]:
        """All bad lines as BadLine objects (for tests and small blocks)."""
        return list(self.iter_bad())


def line_groups(buf: bytes, max_lines: int = MAX_BLOCK_LINES) -> Iterator[bytes]:
    """``buf`` (whole lines) in pieces of at most ``max_lines`` lines: a block's per-line
    arrays then take as much memory on short garbage lines as on real frames."""
    if len(buf) <= max_lines:
        yield buf
        return
    nl = np.flatnonzero(np.frombuffer(buf, dtype=np.uint8) == 0x0A)
    if len(nl) <= max_lines:
        yield buf
        return
    prev = 0
    for cut in (nl[max_lines - 1 :: max_lines] + 1).tolist():
        yield buf[prev:cut]
        prev = cut
    if prev < len(buf):
        yield buf[prev:]


def _garbage_rows(a: np.ndarray, starts: np.ndarray, stops: np.ndarray, rows: np.ndarray):
    """Which of ``rows`` the careful parser calls ``garbage``, decided in bulk.

    Exactly its rule for such lines: not longer than MAX_LINE_CHARS, printable ASCII only (so
    ``strip`` takes spaces only and the character check passes), not blank, the first non-space
    character neither ``(`` nor ``#`` (comment), and no ``#`` anywhere (no ``id#data`` field,
    so not the "timestamp not in parentheses" case).
    """
    s, e = starts[rows], stops[rows]
    odd = np.concatenate(([0], np.cumsum((a < 0x20) | (a > 0x7E))))
    hashes = np.concatenate(([0], np.cumsum(a == 0x23)))
    ok = (e - s <= MAX_LINE_CHARS) & (odd[e] == odd[s]) & (hashes[e] == hashes[s])
    nonspace = np.flatnonzero(a != 0x20)
    at = np.searchsorted(nonspace, s)
    first = nonspace[np.minimum(at, max(len(nonspace) - 1, 0))] if len(nonspace) else s
    ok &= (at < len(nonspace)) & (first < e)
    ok &= (a[np.minimum(first, max(len(a) - 1, 0))] != 0x28) if len(a) else False
    return ok


def parse_block(buf: bytes, line_no0: int, errors: str, name: str, source_index: int) -> Block:
    """All frames and bad lines of a block of whole lines (``line_no0``: its first line)."""
    a = np.frombuffer(buf, dtype=np.uint8)
    ends = np.flatnonzero(a == 0x0A)
    if a.shape[0] and a[-1] != 0x0A:
        ends = np.append(ends, a.shape[0])
    n = ends.shape[0]
    starts = np.empty(n, dtype=np.int64)
    if n:
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
    cr = np.zeros(n, dtype=bool)
    nonempty = ends > starts
    cr[nonempty] = a[ends[nonempty] - 1] == 0x0D
    stops = ends - cr
    lens = stops - starts
    done = np.zeros(n, dtype=bool)
    ts = np.zeros(n, dtype=np.float64)
    ids = np.zeros(n, dtype=np.int64)
    flags = np.zeros(n, dtype=np.int64)
    lengths = np.zeros(n, dtype=np.int64)
    data = np.zeros((n, 8), dtype=np.uint8)
    channel_rows: list[tuple[np.ndarray, str]] = []  # vectorized rows and their channel
    rx = np.ones(n, dtype=bool)
    vectorized = 0
    fast = FAST_RE.fullmatch
    values, counts = np.unique(lens, return_counts=True)
    kern = _compiled()
    for L in values[(counts >= _MIN_GROUP) & (values >= 10)].tolist():
        rows_idx = np.flatnonzero(lens == L)
        # numpy: the rows gathered through a sliding window (one L-byte copy per line, no index
        # matrix); the compiled loop reads them in place
        rows = None if kern else np.lib.stride_tricks.sliding_window_view(a, L)[starts[rows_idx]]
        for _ in range(_MAX_TEMPLATES):
            if rows_idx.shape[0] < _MIN_GROUP:
                break
            template = None
            for j in range(min(8, rows_idx.shape[0])):
                st = int(starts[rows_idx[j]])
                m = fast(buf[st : st + L].decode("ascii", "replace"))
                if m is not None and _ts_digits_ok(m):
                    template = m
                    break
            if template is None:
                break
            if rows is None:
                ok, f = _parse_fixed_compiled(kern, a, starts[rows_idx], template)
            else:
                ok, f = _parse_fixed(rows, template)
            hit = rows_idx[ok]
            vectorized += hit.shape[0]
            done[hit] = True
            channel_rows.append((hit, template.group(2)))
            if template.group(6) is not None:
                rx[hit] = f["rx"]
            ts[hit] = f["ts"]
            ids[hit] = f["ids"]
            flags[hit] = f["flags"]
            lengths[hit] = f["lengths"]
            data[hit] = f["data"]
            if ok.all():
                break
            rest = ~ok
            rest[: j + 1] = False  # rows up to the template: failed FAST_RE, or the template
            # row itself, parsed or left to the per-line parser (so each round makes progress)
            rows_idx = rows_idx[rest]
            rows = None if rows is None else rows[rest]
    keep = done.copy()
    skipped = 0
    bad_rows: list[int] = []
    bad_codes: list[str] = []
    bad_reasons: list[str] = []
    shared: dict[str, str] = {}  # one object per distinct reason
    recs: dict[int, CandumpRecord] = {}
    todo = np.flatnonzero(~done)
    # decided in bulk: lines too long to keep (whatever they hold) and plain garbage
    long_rows = todo[lens[todo] > MAX_LINE_BYTES]
    todo = todo[lens[todo] <= MAX_LINE_BYTES]
    garbage = todo[_garbage_rows(a, starts, stops, todo)] if len(todo) >= _MIN_GROUP else todo[:0]
    if len(garbage):
        todo = todo[~np.isin(todo, garbage, assume_unique=True)]
    for i in todo.tolist():
        line = buf[starts[i] : stops[i]].decode("utf-8", errors)
        try:
            rec = parse_record(line)
        except LineProblem as exc:
            bad_rows.append(i)
            bad_codes.append(exc.code)
            reason = str(exc)
            bad_reasons.append(shared.setdefault(reason, reason))
            continue
        if rec is None:
            skipped += 1
            continue
        keep[i] = True
        recs[i] = rec
        ts[i] = rec.timestamp
        ids[i] = rec.frame_id
        flags[i] = rec.flags
        lengths[i] = len(rec.data)
        d = rec.data[:8]
        data[i, : len(d)] = np.frombuffer(d, dtype=np.uint8)
    rows_bad = np.asarray(bad_rows, dtype=np.int64)
    if len(garbage) or len(long_rows):
        too_long = (
            f"line too long (more than {MAX_LINE_BYTES} characters, at most {MAX_LINE_CHARS})"
        )
        rows_bad = np.concatenate((rows_bad, garbage, long_rows))
        bad_codes += ["garbage"] * len(garbage) + ["too_long"] * len(long_rows)
        bad_reasons += [GARBAGE_REASON] * len(garbage) + [too_long] * len(long_rows)
        order = np.argsort(rows_bad, kind="stable")
        rows_bad = rows_bad[order]
        bad_codes = [bad_codes[k] for k in order.tolist()]
        bad_reasons = [bad_reasons[k] for k in order.tolist()]
    idx = np.flatnonzero(keep)
    frames = FrameArrays(
        frame_id=ids[idx],
        data=data[idx],
        length=lengths[idx],
        flags=flags[idx],
        time_s=ts[idx],
        line_no=idx + line_no0,
        source=np.full(idx.shape[0], source_index, dtype=np.int64),
    )
    block = Block(
        frames=frames,
        kept=idx,
        parsed=recs,
        channel_rows=channel_rows,
        rx_rows=rx,
        bad_line_no=rows_bad + line_no0,
        bad_span=np.stack((starts[rows_bad], stops[rows_bad]), axis=1),
        bad_code=bad_codes,
        bad_reason=bad_reasons,
        buf=buf if len(rows_bad) else b"",
        name=name,
        errors=errors,
    )
    block.lines, block.skipped, block.vectorized = n, skipped, vectorized
    return block


def byte_blocks(read: Callable[[int], bytes], max_line: int = MAX_LINE_BYTES) -> Iterator[bytes]:
    """Whole-line blocks from ``read(n)`` until it gives nothing (the last may lack a newline).

    Of a line still unfinished at the end of a read, at most ``max_line + 1`` bytes are kept:
    a longer one is cut there (the parser then calls it too long) and the rest of it is read
    and dropped up to its newline, so memory and time stay linear whatever the line.
    """
    rest = b""  # the unfinished last line so far, at most max_line + 1 bytes
    dropping = False  # inside a line cut at max_line + 1 bytes: skip to its newline
    while True:
        chunk = read(BLOCK_BYTES)
        if not chunk:
            if rest:
                yield rest
            return
        if dropping:
            nl = chunk.find(b"\n")
            if nl < 0:
                continue
            chunk, dropping = chunk[nl:], False  # its newline ends the cut line in ``rest``
        cut = chunk.rfind(b"\n") + 1
        block, tail = (rest + chunk[:cut], chunk[cut:]) if cut else (b"", rest + chunk)
        if len(tail) > max_line:
            tail, dropping = tail[: max_line + 1], True
        rest = tail
        if block:
            yield block


__all__ = ["BLOCK_BYTES", "MAX_BLOCK_LINES", "Block", "byte_blocks", "line_groups", "parse_block"]
