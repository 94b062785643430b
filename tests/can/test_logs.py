"""Log reading: candump -L parsed line by line, other formats via python-can, samples out."""

from __future__ import annotations

import contextlib
import gzip
import io
import random
import sys
import types

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diagd.can import candump_blocks
from diagd.can.arrays import SampleArrays
from diagd.can.bulk import iter_sample_arrays, read_frames, read_samples
from diagd.can.candump import parse_candump_line
from diagd.can.decoder import FrameDecoder
from diagd.can.logerrors import BadLine, LogFileError, LogFormatError, LogLineError, LogStats
from diagd.can.logs import SUPPORTED_EXTENSIONS, iter_log_frames, log_format
from tests.can.test_batch_decode import messy_stream
from tests.can.test_decoder import good_stream


def write_log(path, msgs):
    w = can.CanutilsLogWriter(path, channel="vcan0")
    for m in msgs:
        w.on_message_received(m)
    w.stop()


def candump_line(m: can.Message) -> str:
    """A line as candump -L (no R/T suffix) writes it."""
    fid = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
    return f"({m.timestamp:.6f}) vcan0 {fid}#{bytes(m.data).hex().upper()}"


def feed_samples(msgs):
    dec = FrameDecoder()
    return [s for s in (dec.feed(m) for m in msgs) if s is not None], dec.stats


# ----------------------------------------------------------------------------- good input


def test_python_can_writer_log_reads_back_to_the_same_samples(tmp_path):
    msgs = good_stream(200, t0=1436509052.25)
    path = tmp_path / "run.log"
    write_log(path, msgs)
    samples, stats = read_samples(path)
    want, _ = feed_samples(msgs)
    assert isinstance(samples, SampleArrays) and len(samples) == 200
    # timestamps go through the text at microsecond resolution
    got = samples.to_samples()
    assert [s.counter for s in got] == [s.counter for s in want]
    assert np.allclose(samples.time_s, [s.time_s for s in want], atol=1e-6, rtol=0)
    for f in ("map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps"):
        assert getattr(samples, f).tolist() == [getattr(s, f) for s in want]
    assert stats.log.lines == 400 and stats.log.frames == 400 and stats.log.bad_lines == 0
    assert stats.decoder.samples == 200 and stats.decoder.rejected == 0


def test_frames_match_python_can_reader_on_valid_lines(tmp_path):
    rng = random.Random(5)
    msgs = []
    for i in range(300):
        ext = rng.random() < 0.3
        fid = rng.randrange(0x1FFFFFFF if ext else 0x7FF)
        kind = rng.random()
        if kind < 0.1:
            m = can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=True)
        elif kind < 0.2:
            n = rng.choice([0, 8, 12, 64])
            m = can.Message(
                arbitration_id=fid,
                is_extended_id=ext,
                is_fd=True,
                bitrate_switch=rng.random() < 0.5,
                data=bytes(rng.randrange(256) for _ in range(n)),
            )
        else:
            n = rng.randrange(9)
            m = can.Message(
                arbitration_id=fid,
                is_extended_id=ext,
                data=bytes(rng.randrange(256) for _ in range(n)),
                is_rx=rng.random() < 0.5,
            )
        m.timestamp = 1000 + i * 0.001
        msgs.append(m)
    path = tmp_path / "mixed.log"
    write_log(path, msgs)
    ours = list(iter_log_frames(path))
    theirs = list(can.LogReader(path))
    assert len(ours) == len(theirs) == 300
    for a, b in zip(ours, theirs, strict=True):
        assert a.equals(b, timestamp_delta=1e-9), (a, b)


def test_candump_forms_remote_extended_fd_error(tmp_path):
    text = "\n".join(
        [
            "(1436509052.250713) vcan0 100#0011223344556677",
            "(1436509052.250714) vcan0 123#R",
            "(1436509052.250715) vcan0 123#R5",
            "(1436509052.250716) vcan0 00000123#DEADBEEF",
            "(1436509052.250717) vcan0 123##10011",
            "(1436509052.250718) can1 20000080#0000000000000000",
            "(1436509052.250719) vcan0 20000004#0004000000000000",  # controller error class
            "(1436509052.250720) vcan0 101#0011223344556677_C",
            "(1436509052.250721) vcan0 101#0011223344556677 T",
        ]
    )
    path = tmp_path / "forms.log"
    path.write_text(text + "\n")
    bad: list[BadLine] = []
    m = list(iter_log_frames(path, on_bad=bad.append))
    assert bad == [] and len(m) == 9
    assert m[0].arbitration_id == 0x100 and m[0].data == bytes.fromhex("0011223344556677")
    assert m[0].timestamp == 1436509052.250713 and m[0].channel == "vcan0"
    assert m[1].is_remote_frame and m[1].dlc == 0
    assert m[2].is_remote_frame and m[2].dlc == 5
    assert m[3].is_extended_id and m[3].arbitration_id == 0x123 and m[3].dlc == 4
    assert m[4].is_fd and m[4].bitrate_switch and m[4].data == b"\x00\x11"
    assert m[5].is_error_frame and m[5].channel == "can1"
    assert m[6].is_error_frame  # python-can's reader makes this a data frame with ID 0x4
    assert m[7].data == bytes.fromhex("0011223344556677")
    assert m[8].is_rx is False


def test_blank_lines_and_comments_skipped_silently(tmp_path):
    msgs = good_stream(3)
    lines = ["# recorded by candump", "", candump_line(msgs[0]), "   ", candump_line(msgs[1])]
    lines += ["  # indented comment"] + [candump_line(m) for m in msgs[2:]]
    path = tmp_path / "c.log"
    path.write_text("\n".join(lines) + "\n")
    bad = []
    samples, stats = read_samples(path, on_bad=bad.append)
    assert len(samples) == 3 and bad == []
    assert stats.log.skipped == 4 and stats.log.bad_lines == 0


def test_crlf_line_endings(tmp_path):
    msgs = good_stream(4)
    path = tmp_path / "crlf.log"
    path.write_bytes(("\r\n".join(candump_line(m) for m in msgs) + "\r\n").encode())
    samples, stats = read_samples(path)
    assert len(samples) == 4 and stats.log.bad_lines == 0


# ----------------------------------------------------------------------------- bad lines

GOOD = "(1436509052.250713) vcan0 100#0011223344556677"

BAD_LINES = [
    ("garbage", "this is not a frame", "garbage"),
    ("garbage shaped like a frame", "hello vcan0 100#0011", "garbage"),
    ("odd hex", "(1436509052.250713) vcan0 100#ABC", "odd_hex"),
    ("missing parentheses", "1436509052.250713 vcan0 100#0011223344556677", "parentheses"),
    ("missing closing parenthesis", "(1436509052.250713 vcan0 100#00112233", "parentheses"),
    ("non-numeric timestamp", "(14365x9052.25) vcan0 100#0011223344556677", "timestamp"),
    ("nan timestamp", "(nan) vcan0 100#0011223344556677", "timestamp"),
    ("overlong classic frame", "(1.0) vcan0 100#001122334455667788", "length"),
    ("empty ID", "(1.0) vcan0 #0011223344556677", "id"),
    ("bad character in data", "(1.0) vcan0 100#00112233445566ZZ", "characters"),
    ("non-ASCII character", "(1.0) vcan0 100#00112233445566\u00e9", "characters"),
    ("control character", "(1.0) vcan0\x00 100#0011", "characters"),
    ("hex ID of 4 digits", "(1.0) vcan0 1000#0011", "id"),
    ("standard ID above 0x7FF", "(1.0) vcan0 800#0011", "id"),
    ("non-hex ID", "(1.0) vcan0 1G0#0011", "id"),
    ("no #", "(1.0) vcan0 1000011", "fields"),
    ("too many fields", "(1.0) vcan0 100#00 R extra", "fields"),
    ("bad trailing field", "(1.0) vcan0 100#00 X", "fields"),
    ("too few fields", "(1.0) 100#00", "fields"),
    ("CAN XL", "(1.0) vcan0 123###0011", "kind"),
    ("bad FD length", "(1.0) vcan0 123##0001122334455667788", "fd"),
    ("remote DLC 9", "(1.0) vcan0 123#R9", "dlc"),
    ("raw DLC on a short frame", "(1.0) vcan0 123#0011_C", "dlc"),
    ("very long line", "(1.0) vcan0 100#" + "00" * 400, "too_long"),
]


@pytest.mark.parametrize("what, line, code", BAD_LINES, ids=[b[0] for b in BAD_LINES])
def test_each_bad_line_kind_reported_with_line_number(tmp_path, what, line, code):
    path = tmp_path / "bad.log"
    path.write_text(f"{GOOD}\n{line}\n{GOOD}\n")
    bad: list[BadLine] = []
    stats = LogStats()
    frames = list(iter_log_frames(path, on_bad=bad.append, stats=stats))
    assert len(frames) == 2
    assert len(bad) == 1, bad
    b = bad[0]
    assert (b.path, b.line_no, b.code) == (str(path), 2, code)
    assert b.reason and b.text.startswith(line[:20].rstrip("\x00"))
    assert f"{path}:2" in str(b)
    assert stats.bad_lines == 1 and stats.bad_by_reason == {code: 1}
    with pytest.raises(ValueError):
        parse_candump_line(line)
    # the array path reports the same
    bad2: list[BadLine] = []
    frames2, st2 = read_frames(path, on_bad=bad2.append)
    assert len(frames2) == 2 and bad2 == bad and st2.bad_lines == 1


def test_odd_hex_is_not_silently_misparsed_like_python_can(tmp_path):
    path = tmp_path / "odd.log"
    path.write_text("(1.0) vcan0 123#ABC\n")
    pc = list(can.LogReader(path))  # the reference: python-can makes up data ab0c
    assert pc[0].data == bytearray(b"\xab\x0c")
    bad = []
    assert list(iter_log_frames(path, on_bad=bad.append)) == []
    assert bad[0].code == "odd_hex"


def test_mixed_log_good_samples_all_through_bad_lines_located(tmp_path):
    msgs = good_stream(100)
    lines = [candump_line(m) for m in msgs]
    rng = random.Random(11)
    inserted = {}
    for _what, line, _code in rng.sample(BAD_LINES, 12):
        k = rng.randrange(len(lines) + 1)
        lines.insert(k, line)
    # line numbers of the bad lines after all insertions
    for no, line in enumerate(lines, 1):
        for _w, b, code in BAD_LINES:
            if line == b:
                inserted[no] = code
    path = tmp_path / "mixed.log"
    path.write_text("\n".join(lines) + "\n")
    bad: list[BadLine] = []
    samples, stats = read_samples(path, on_bad=bad.append)
    want, _ = feed_samples(msgs)
    assert len(samples) == 100
    assert samples.counter.tolist() == [s.counter for s in want]
    assert {b.line_no: b.code for b in bad} == inserted
    assert stats.log.bad_lines == 12 and stats.log.frames == 200
    assert stats.decoder.rejected == 0
    # the can.Message view agrees
    bad2 = []
    got2, _ = feed_samples(list(iter_log_frames(path, on_bad=bad2.append)))
    assert bad2 == bad and len(got2) == 100


def test_strict_stops_at_first_bad_line(tmp_path):
    path = tmp_path / "strict.log"
    path.write_text(f"{GOOD}\n{GOOD}\n(1.0) vcan0 100#ABC\ngarbage\n")
    with pytest.raises(LogLineError) as ei:
        read_samples(path, strict=True)
    assert ei.value.path == str(path) and ei.value.line_no == 3
    assert f"{path}:3" in str(ei.value) and "odd" in str(ei.value)
    with pytest.raises(LogLineError) as ei2:
        list(iter_log_frames(path, strict=True))
    assert ei2.value.line_no == 3


def test_non_ascii_bytes_in_file_are_a_bad_line_not_a_crash(tmp_path):
    path = tmp_path / "bin.log"
    path.write_bytes(GOOD.encode() + b"\n\xff\xfe\x00garbage\n" + GOOD.encode() + b"\n")
    bad = []
    frames = list(iter_log_frames(path, on_bad=bad.append))
    assert len(frames) == 2 and [b.line_no for b in bad] == [2]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=80))
def test_random_lines_never_raise(line):
    line = line.replace("\n", " ").replace("\r", " ")
    bad = []
    stream = io.StringIO(line + "\n" + GOOD + "\n")
    frames = list(iter_log_frames(stream, on_bad=bad.append))
    assert 1 <= len(frames) <= 2 and len(frames) + len(bad) <= 2
    frames2, _ = read_frames(io.StringIO(line + "\n" + GOOD + "\n"), on_bad=lambda b: None)
    assert len(frames2) == len(frames)


# ----------------------------------------------------------------------------- sources


def test_stdin_and_open_stream(tmp_path, monkeypatch):
    msgs = good_stream(5)
    text = "\n".join(candump_line(m) for m in msgs) + "\n"
    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    samples, _ = read_samples("-")
    assert len(samples) == 5
    monkeypatch.setattr(sys, "stdin", io.StringIO("garbage\n" + text))
    bad = []
    assert len(list(iter_log_frames("-", on_bad=bad.append))) == 10
    assert bad[0].path == "<stdin>" and bad[0].line_no == 1
    samples2, _ = read_samples(io.StringIO(text))
    assert len(samples2) == 5


def test_several_logs_concatenate_in_order(tmp_path):
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    write_log(a, good_stream(10))
    write_log(b, good_stream(7, t0=100.0, c0=3))
    samples, stats = read_samples([a, b])
    assert len(samples) == 17 and stats.log.files == 2
    assert samples.frame_index.tolist()[-1] == 33
    frames, _ = read_frames([a, b])
    assert frames.source.tolist() == [0] * 20 + [1] * 14
    assert frames.line_no.tolist()[:3] == [1, 2, 3] and frames.line_no.tolist()[20] == 1


@pytest.mark.parametrize("ext", [".asc", ".blf", ".csv", ".trc", ".db", ".asc.gz", ".log.gz"])
def test_other_formats_via_python_can(tmp_path, ext):
    msgs = good_stream(30, t0=1700000000.0)
    msgs.insert(7, can.Message(arbitration_id=0x6F1, data=bytes(8), timestamp=1700000000.13))
    path = tmp_path / f"run{ext}"
    if ext == ".log.gz":
        with gzip.open(path, "wt") as f:
            f.write("\n".join(candump_line(m) for m in msgs) + "\n")
    else:
        with can.Logger(path) as logger:
            for m in msgs:
                logger.on_message_received(m)
    assert log_format(path) == "." + ext.split(".")[1]
    samples, stats = read_samples(path)
    want, _ = feed_samples(msgs)
    assert len(samples) == 30
    assert samples.counter.tolist() == [s.counter for s in want]
    # .trc/.asc keep less time resolution than floats; the values are exact
    assert np.allclose(samples.time_s, [s.time_s for s in want], atol=1e-3, rtol=0)
    assert samples.speed_rpm.tolist() == [s.speed_rpm for s in want]
    assert stats.decoder.ignored == 1 and stats.decoder.rejected == 0
    frames = list(iter_log_frames(path))
    assert len(frames) == 61


def test_unknown_extension_is_a_one_line_format_error(tmp_path):
    path = tmp_path / "run.xyz"
    path.write_text(GOOD)
    with pytest.raises(LogFormatError) as ei:
        read_samples(path)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg and ".xyz" in msg
    for ext in SUPPORTED_EXTENSIONS:
        assert ext in msg
    with pytest.raises(LogFormatError):
        list(iter_log_frames(tmp_path / "noext"))


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope.log"
    with pytest.raises(LogFileError, match="nope.log"):
        read_samples(path)
    with pytest.raises(LogFileError, match="nope.asc"):
        iter_log_frames(tmp_path / "nope.asc")  # at the call, before any iteration
    # a second missing file is found before the first is read
    good = tmp_path / "good.log"
    write_log(good, good_stream(2))
    with pytest.raises(LogFileError, match="nope.log"):
        read_samples([good, path])


def test_mf4_without_asammdf_is_a_clear_error(tmp_path):
    try:
        import asammdf  # noqa: F401

        pytest.skip("asammdf installed")
    except ImportError:
        pass
    path = tmp_path / "run.mf4"
    path.write_bytes(b"\0" * 64)
    with pytest.raises(LogFormatError, match="mf4"):
        read_samples(path)


def test_truncated_binary_log_reported_not_raised(tmp_path):
    path = tmp_path / "cut.blf"
    with can.Logger(path) as logger:
        for m in good_stream(50):
            logger.on_message_received(m)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) * 2 // 3] + b"\x13" * 40)
    bad = []
    frames = list(iter_log_frames(path, on_bad=bad.append))
    assert len(frames) <= 100  # whatever python-can could read, nothing raised
    assert all(isinstance(b, BadLine) for b in bad)


# ----------------------------------------------------------------------------- decoding


def test_messy_log_same_as_feeding_frames(tmp_path):
    msgs = messy_stream(300, seed=9)
    path = tmp_path / "messy.log"
    write_log(path, msgs)
    samples, stats = read_samples(path)
    via_msgs = list(iter_log_frames(path))
    want, want_stats = feed_samples(via_msgs)
    assert samples.to_samples() == want
    assert stats.decoder == want_stats
    assert stats.decoder.rejected > 10


def test_chunked_equals_whole(tmp_path):
    path = tmp_path / "messy.log"
    write_log(path, messy_stream(300, seed=4))
    whole, st_whole = read_samples(path)
    dec = FrameDecoder()
    parts = list(iter_sample_arrays(path, decoder=dec, chunk_frames=37))
    joined = SampleArrays.concatenate(parts)
    assert joined.to_samples() == whole.to_samples()
    assert np.array_equal(joined.frame_index, whole.frame_index)
    assert dec.stats == st_whole.decoder


# ----------------------------------------------------------------------------- vectorized route
ROUTES = ["numpy", "compiled"]  # candump_blocks' fixed-layout route: numpy or llvmcandump


@contextlib.contextmanager
def fixed_layout_route(route: str):
    """Parse with the numpy route or the compiled one, whatever the block's size; yields a
    list that counts the compiled calls (so a test sees the route it asked for was taken)."""
    calls: list[int] = []
    if route == "numpy":
        kern = None
    else:
        from diagd.diagnosis import kernels

        kern = kernels.load()
        if kern is None:
            pytest.skip(f"compiled kernels unavailable: {kernels.failure()}")
        real = kern.candump_fixed

        def counted(*args):
            calls.append(len(args[1]))
            return real(*args)

        kern = types.SimpleNamespace(candump_fixed=counted)
    saved = candump_blocks._compiled
    candump_blocks._compiled = lambda: kern
    try:
        yield calls
    finally:
        candump_blocks._compiled = saved


def _random_lines(rng: random.Random, n: int) -> list[str]:
    """candump lines of many layouts, runs long enough for the vectorized route, some bad."""
    lines = []
    t = 9.9  # crosses 9.99 -> 10.00: the timestamp gets wider
    while len(lines) < n:
        layout = (
            rng.choice(["vcan0", "can1", "0"]),
            rng.random() < 0.3,  # extended
            rng.randrange(9),  # data length
            rng.choice(["", " R", " T", " r"]),
            rng.choice([6, 3, 0]),  # decimals
            rng.random() < 0.1,  # CRLF
        )
        ch, ext, nb, suffix, dec, crlf = layout
        for _ in range(rng.randrange(1, 60)):
            t += rng.uniform(0, 0.3)
            fid = rng.randrange(0x20000000 if ext else 0x800)
            fid_s = f"{fid:08X}" if ext else f"{fid:03x}"
            data = bytes(rng.randrange(256) for _ in range(nb)).hex()
            data = data.upper() if rng.random() < 0.5 else data
            ts = f"{t:.{dec}f}" if dec else f"{int(t)}"
            line = f"({ts}) {ch} {fid_s}#{data}{suffix}"
            r = rng.random()
            if r < 0.03:  # damage one character
                k = rng.randrange(len(line))
                line = line[:k] + rng.choice("xG#(). 9\u00e9\t") + line[k + 1 :]
            elif r < 0.04:
                line = ""
            lines.append(line + ("\r" if crlf else ""))
    return lines


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_vectorized_route_equals_line_by_line(tmp_path, seed, route):
    rng = random.Random(seed)
    path = tmp_path / "many.log"
    path.write_text("\n".join(_random_lines(rng, 3000)) + "\n", newline="")
    bad_lines: list[BadLine] = []
    msgs = list(iter_log_frames(path, on_bad=bad_lines.append))
    bad_arrays: list[BadLine] = []
    with fixed_layout_route(route) as compiled_calls:
        frames, stats = read_frames(path, on_bad=bad_arrays.append)
    assert stats.vectorized > 1500  # most lines took the fast route
    assert bool(compiled_calls) == (route == "compiled")
    assert bad_arrays == bad_lines and len(bad_lines) > 20
    assert len(frames) == len(msgs)
    assert frames.frame_id.tolist() == [m.arbitration_id for m in msgs]
    assert frames.time_s.tolist() == [m.timestamp for m in msgs]  # bit-exact
    assert frames.length.tolist() == [len(m.data) for m in msgs]
    assert [bytes(r[:n]) for r, n in zip(frames.data, frames.length, strict=True)] == [
        bytes(m.data) for m in msgs
    ]
    assert ((frames.flags & 8) != 0).tolist() == [m.is_extended_id for m in msgs]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pos=st.integers(0, 60),
    char=st.characters(codec="utf-8", exclude_characters="\n\r"),
    copies=st.integers(17, 40),
    which=st.integers(0, 39),
    base=st.sampled_from(
        [
            "(1436509052.250713) vcan0 100#0011223344556677 R",
            "(1436509052.250713) vcan0 1FFFFFFF#00112233",
            "(12.5) can0 7FF#",
            "(1436509052) vcan0 123#ab T",
        ]
    ),
)
@pytest.mark.parametrize("route", ROUTES)
def test_vectorized_route_accepts_exactly_what_the_line_parser_accepts(
    pos, char, copies, which, base, route
):
    lines = [base] * copies
    k = which % copies
    p = pos % len(base)
    lines[k] = base[:p] + char + base[p + 1 :]
    text = "\n".join(lines) + "\n"
    bad_a: list[BadLine] = []
    with fixed_layout_route(route):
        frames, stats = read_frames(io.StringIO(text), on_bad=bad_a.append)
    bad_b: list[BadLine] = []
    msgs = list(iter_log_frames(io.StringIO(text), on_bad=bad_b.append))
    assert stats.vectorized >= copies - 1
    assert bad_a == bad_b
    assert frames.frame_id.tolist() == [m.arbitration_id for m in msgs]
    assert frames.time_s.tolist() == [m.timestamp for m in msgs]
    assert [bytes(r[:n]) for r, n in zip(frames.data, frames.length, strict=True)] == [
        bytes(m.data) for m in msgs
    ]


def test_stdin_pipe_frames_arrive_before_the_writer_closes(monkeypatch):
    """`candump -L vcan0 | diagd replay -`: a frame comes out as soon as its line is in."""
    import os
    import threading

    r, w = os.pipe()
    reader = io.TextIOWrapper(os.fdopen(r, "rb"), encoding="utf-8")
    monkeypatch.setattr(sys, "stdin", reader)
    got: list[can.Message] = []
    it = iter_log_frames("-")
    t = threading.Thread(target=lambda: got.append(next(it)), daemon=True)
    os.write(w, (GOOD + "\n").encode())
    t.start()
    t.join(timeout=5.0)
    try:
        assert got and got[0].arbitration_id == 0x100  # while the pipe is still open
    finally:
        os.close(w)
        t.join(timeout=5.0)
        reader.close()
