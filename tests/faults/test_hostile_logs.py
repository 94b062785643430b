"""Hostile log input: bounded memory and time, one clear error or one bad line, nothing silent.

Overlong lines (with and without a newline), gzip bombs, floods of garbage lines; memory is
measured in a subprocess (``ru_maxrss``) where the point is that it does not grow.
"""

from __future__ import annotations

import gzip
import random
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from diagd.can.bulk import read_frames
from diagd.can.candump import MAX_LINE_BYTES, LineProblem, parse_record
from diagd.can.candump_blocks import BLOCK_BYTES, byte_blocks, parse_block
from diagd.can.logerrors import SHOWN_BAD_LINES, LogError, LogStats
from diagd.can.logs import iter_log_frames

GOOD = b"(1700000000.000000) vcan0 100#9D0035170D1D5145\n"


def _good(n: int, t0: float = 1.7e9) -> bytes:
    return b"".join(b"(%.6f) vcan0 100#9D0035170D1D5145\n" % (t0 + 0.01 * k) for k in range(n))


def _run_measured(code: str) -> tuple[str, int]:
    """Run ``code`` in a fresh interpreter after importing diagd's readers; its stdout and how
    much its peak RSS grew while it ran, in MiB."""
    prog = (
        "import resource, sys\n"
        "from diagd.can.bulk import read_frames\n"
        "from diagd.can.logs import iter_log_frames\n"
        "from diagd.can.logerrors import LogError, LogStats\n"
        "r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        + code
        + "\nprint('RSS', (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - r0) // 1024)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", prog], capture_output=True, text=True, timeout=120, check=True
    )
    *lines, rss = out.stdout.splitlines()
    return "\n".join(lines), int(rss.split()[1])


# --------------------------------------------------------------------------- overlong lines


def test_byte_blocks_keep_no_more_than_a_line_of_an_endless_line():
    chunks = [b"A" * BLOCK_BYTES] * 40 + [b"A\n" + GOOD]  # a 40 MiB line, then a frame
    it = iter(chunks)
    blocks = list(byte_blocks(lambda n: next(it, b"")))
    assert b"".join(blocks) == b"A" * (MAX_LINE_BYTES + 1) + b"\n" + GOOD
    # no newline at all until the end of input
    it = iter([b"B" * BLOCK_BYTES] * 5)
    assert list(byte_blocks(lambda n: next(it, b""))) == [b"B" * (MAX_LINE_BYTES + 1)]


def test_20_mb_line_without_newline_is_one_bad_line_in_bounded_memory(tmp_path):
    p = tmp_path / "long.log"
    with open(p, "wb") as f:
        f.write(_good(3))
        for _ in range(20):
            f.write(b"(1700000001.0) vcan0 100#" + b"00" * (1 << 19))  # 20 MiB, no newline
        f.write(b"\n" + _good(2, t0=1.7e9 + 5))
    t = time.perf_counter()
    frames, stats = read_frames(p)
    assert time.perf_counter() - t < 5.0
    assert len(frames) == 5 and frames.line_no.tolist() == [1, 2, 3, 5, 6]
    assert stats.bad_lines == 1 and stats.bad_by_reason == {"too_long": 1}
    (bad,) = stats.shown
    assert bad.line_no == 4 and "more than 4096 characters" in bad.reason
    assert len(bad.text) <= 123 and bad.text.startswith("(1700000001.0) vcan0 100#0000")
    msgs = list(iter_log_frames(p, stats=(s2 := LogStats())))
    assert len(msgs) == 5 and s2.bad_by_reason == {"too_long": 1}
    for code in (
        f"frames, stats = read_frames({str(p)!r})",
        f"stats = LogStats()\nlist(iter_log_frames({str(p)!r}, stats=stats))",
    ):
        out, grew = _run_measured(code + "\nprint(stats.bad_lines)")
        assert out == "1"
        assert grew < 30, f"{code}: peak RSS grew {grew} MiB reading a 20 MiB line"


def test_overlong_line_inside_a_block_is_cut_too(tmp_path):
    # a valid frame padded past MAX_LINE_BYTES with spaces is no frame: too long, whatever it holds
    p = tmp_path / "pad.log"
    p.write_bytes(_good(2) + GOOD.rstrip(b"\n") + b" " * 5000 + b"x\n" + _good(1))
    frames, stats = read_frames(p)
    assert len(frames) == 3 and stats.bad_by_reason == {"too_long": 1}
    assert stats.shown[0].line_no == 3 and "more than 4096" in stats.shown[0].reason
    with pytest.raises(LineProblem, match=r"line too long \(600 characters, at most 512\)"):
        parse_record("x" * 600)


# --------------------------------------------------------------------------- gzip


@pytest.fixture(scope="module")
def zeros_gz() -> bytes:
    """200 MiB of zeros gzipped (~200 KB): a gzip stream can be concatenated after another."""
    z = zlib.compressobj(6, zlib.DEFLATED, 31)
    chunk = bytes(1 << 20)
    data = b"".join(z.compress(chunk) for _ in range(200)) + z.flush()
    assert len(data) < 400_000
    return data


@pytest.mark.parametrize("name", ["bomb.log.gz", "bomb.asc.gz", "bomb.csv.gz"])
def test_gzip_bomb_fails_fast_with_one_log_error(tmp_path, zeros_gz, name):
    p = tmp_path / name
    # after candump lines where the reader reads on past bad lines (python-can's CSV reader
    # stops at its first bad record, before the bomb)
    prefix = b"" if name.endswith(".csv.gz") else gzip.compress(_good(100))
    p.write_bytes(prefix + zeros_gz)
    for read in (lambda: read_frames(p), lambda: list(iter_log_frames(p))):
        t = time.perf_counter()
        with pytest.raises(LogError) as e:
            read()
        assert time.perf_counter() - t < 2.0
        msg = str(e.value)
        assert "\n" not in msg and str(p) in msg and "50:1" in msg, msg


def test_gzip_bomb_memory_stays_flat(tmp_path, zeros_gz):
    p = tmp_path / "bomb.log.gz"
    p.write_bytes(zeros_gz)
    out, grew = _run_measured(
        f"try:\n    read_frames({str(p)!r})\nexcept LogError as exc:\n    print('LogError')"
    )
    assert out == "LogError" and grew < 20


def test_gzip_of_a_real_but_very_repetitive_log_still_reads(tmp_path):
    # constant data at a steady rate: the most a real candump log compresses (~19:1)
    p = tmp_path / "steady.log.gz"
    raw = _good(100_000)
    p.write_bytes(gzip.compress(raw, 9))
    assert len(raw) / p.stat().st_size > 15
    frames, stats = read_frames(p)
    assert len(frames) == 100_000 and stats.bad_lines == 0


# --------------------------------------------------------------------------- garbage floods


def test_garbage_lines_counted_not_kept(tmp_path):
    p = tmp_path / "garbage.log"
    p.write_bytes(_good(5) + b"x\n" * 50_000 + _good(5, t0=1.7e9 + 1))
    seen = []
    frames, stats = read_frames(p, on_bad=lambda b: len(seen) < 3 and seen.append(b))
    assert len(frames) == 10 and stats.bad_lines == 50_000
    assert stats.bad_by_reason == {"garbage": 50_000}
    assert len(stats.shown) == SHOWN_BAD_LINES and stats.shown[0].line_no == 6
    assert [b.line_no for b in seen] == [6, 7, 8]
    assert frames.line_no.tolist()[5] == 50_006
    msgs = list(iter_log_frames(p, stats=(s2 := LogStats())))
    assert len(msgs) == 10 and s2.bad_lines == 50_000 and len(s2.shown) == SHOWN_BAD_LINES
    # 200k garbage lines: the peak memory does not grow with them (it grew 39 MiB before)
    p.write_bytes(_good(5) + b"x\n" * 200_000 + _good(5, t0=1.7e9 + 1))
    out, grew = _run_measured(
        f"frames, stats = read_frames({str(p)!r})\nprint(stats.bad_lines, len(stats.shown))"
    )
    assert out == f"200000 {SHOWN_BAD_LINES}" and grew < 25, grew


def _random_line(rng: random.Random) -> str:
    alphabet = "x (#)1.0 abc#R_\t" + "\x01\xe9"
    n = rng.choice([0, 1, 2, 5, 20, 60, 511, 512, 513, 700])
    line = "".join(rng.choice(alphabet) for _ in range(n))
    return rng.choice(["", " ", "  "]) + line + rng.choice(["", " ", "\r"])


@pytest.mark.parametrize("seed", range(6))
def test_bulk_garbage_route_says_what_the_line_parser_says(seed):
    rng = random.Random(seed)
    lines = [_random_line(rng) for _ in range(400)]
    lines += ["x y z", "abc", " q", "1.0 vcan0 100#00", "# comment", "(1.0) vcan0 1#"] * 10
    rng.shuffle(lines)
    buf = ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")
    block = parse_block(buf, 1, "replace", "t.log", 0)
    got = {b.line_no: (b.code, b.reason) for b in block.iter_bad()}
    for k, line in enumerate(lines, 1):
        text = line.encode().decode("utf-8", "replace")
        try:
            parse_record(text)
            want = None
        except LineProblem as exc:
            want = (exc.code, str(exc))
        assert got.get(k) == want, (k, line)
    assert np.all(np.diff(block.bad_line_no) > 0)
