"""Bad frames in a healthy log, one kind at a time (bit flips, CRC errors, wrong DLCs, remote,
CAN FD and error frames with the engine's IDs, extended IDs, foreign IDs, garbage lines): each
counted under its reason, no engine DTC; a sprinkle (2 % of the frames) sets no U0401, a flood
sets U0401 and nothing else. Bulk and frame-by-frame replay alike (they agree on the counters
up to the unpaired frames they place differently: ``diagd.runtime.bulk_replay``)."""

from __future__ import annotations

import pytest

from tests.faults import logtools as lt

SAMPLES = 3000  # 60 s of the healthy run


@pytest.fixture(scope="module")
def healthy(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    frames = lt.read(lt.recorded(d / "healthy.log", seed=21))[: 2 * SAMPLES]
    return d, frames


def _line(f) -> str:
    t, ch, fid, data = f
    return f"({t:.6f}) {ch} {fid:03X}#{data.hex().upper()}"


def _flip_bit(f):
    t, ch, fid, data = f
    d = bytearray(data)
    d[5] ^= 0x04  # a payload bit: the CRC no longer matches
    return [_line((t, ch, fid, bytes(d)))]


def _bad_crc(f):
    t, ch, fid, data = f
    return [_line((t, ch, fid, bytes([data[0] ^ 0xFF]) + data[1:]))]


def _short(f):
    t, ch, fid, data = f
    return [_line((t, ch, fid, data[:6]))]


def _extra(fmt):
    """The frame, then one more 0.1 ms later: ``fmt(frame)`` after the time stamp and channel."""
    return lambda f: [_line(f), f"({f[0] + 1e-4:.6f}) {f[1]} {fmt(f)}"]


FAULTS = {
    # name: (what becomes of one frame in 50, the decoder reason it is counted under)
    "bit_flip": (_flip_bit, "crc"),
    "crc_error": (_bad_crc, "crc"),
    "dlc_short": (_short, "length"),
    "remote": (_extra(lambda f: f"{f[2]:03X}#R"), "kind"),
    "can_fd": (_extra(lambda f: f"{f[2]:03X}##1{f[3].hex()}"), "kind"),
    "error_frame": (_extra(lambda f: "20000080#0000000000000000"), "kind"),
    "extended_id": (_extra(lambda f: f"{f[2]:08X}#{f[3].hex()}"), "ignored"),
    "foreign_id": (_extra(lambda f: "3A5#0102030405060708"), "ignored"),
    "garbage_line": (lambda f: [_line(f), "garbage (here) 100#zz"], None),
}


def _log(d, name, frames, fault, every):
    lines = []
    for i, f in enumerate(frames):
        lines += fault(f) if i % every == every // 2 else [_line(f)]
    p = d / f"{name}.log"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize("name", FAULTS)
def test_a_sprinkle_of_bad_frames_is_counted_and_sets_no_dtc(healthy, name):
    d, frames = healthy
    fault, reason = FAULTS[name]
    res = lt.replay_both(_log(d, name, frames, fault, 50), d)
    for mode in ("bulk", "stream"):
        r = res[mode]
        dec = r["decoder"]
        n = dec["ignored"] if reason == "ignored" else dec["rejected_by_reason"].get(reason, 0)
        if reason is not None:
            assert n >= 2 * SAMPLES // 50 - 1, (mode, dec)
        else:
            assert r["bad_lines"] == 2 * SAMPLES // 50
        assert not any(st & 0x0C for st, _, _ in r["dtcs"].values()), (mode, r["dtcs"])
    assert res["bulk"]["dtcs"] == res["stream"]["dtcs"]


@pytest.mark.parametrize("name", ["crc_error", "remote", "error_frame", "can_fd"])
def test_a_flood_of_bad_frames_sets_u0401_only(healthy, name):
    d, frames = healthy
    fault, _ = FAULTS[name]
    flood = lambda f: [*fault(f), *fault(lt.shifted(f, 2e-4))[-1:]]  # noqa: E731
    res = lt.replay_both(_log(d, f"flood-{name}", frames, flood, 4), d)
    for r in (res["bulk"], res["stream"]):
        assert lt.confirmed(r, "U0401"), r["dtcs"]
        assert {c for c, (st, _, _) in r["dtcs"].items() if st & 0x0C} == {"U0401"}
