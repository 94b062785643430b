"""The DBC layout cache (diagd.can.dbc_cache): a warm cache serves the paired decoder's layout
without cantools, and never a wrong one: another DBC's bytes, a stale or corrupt entry, a cache
that cannot be written all fall back to parsing the DBC, with the same layouts and results."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from diagd.can import dbc_cache
from diagd.can.dbc import default_dbc_path, load_database
from diagd.can.decoder import FrameDecoder
from diagd.errors import DbcError
from diagd.resources import dbc_sha256

DBC = default_dbc_path()


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache of this test's own."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(dbc_cache.ENV_OFF, raising=False)
    return tmp_path / "xdg" / "diagd" / "dbc"


def _entry_path(cache, dbc=DBC):
    return cache / f"{dbc_sha256(dbc)}.json"


def _layout_view(decoder):
    return {
        fid: (lay.name, lay.length, lay.data_id, lay.signals, lay.conv, lay.np_dtype)
        for fid, lay in decoder.layouts.items()
    }


def _reference(dbc=DBC):
    return _layout_view(FrameDecoder(load_database(dbc)))


def test_first_open_parses_and_stores_then_the_cache_serves_the_same_layout(cache):
    cold = dbc_cache.open_database(DBC)
    assert cold._db is not None  # parsed: nothing cached yet
    assert _layout_view(FrameDecoder(cold)) == _reference()
    assert _entry_path(cache).is_file()
    warm = dbc_cache.open_database(DBC)
    dec = FrameDecoder(warm)
    assert warm._db is None  # the layout came from the cache, cantools not asked
    assert _layout_view(dec) == _reference()
    # anything beyond the layout is the cantools database's, loaded on first use
    assert warm.get_message_by_name("ECM_AirPath").frame_id == 0x100
    assert warm._db is not None


def test_cached_layout_decodes_as_cantools(cache):
    dbc_cache.open_database(DBC)
    FrameDecoder(dbc_cache.open_database(DBC))  # stores
    dec = FrameDecoder(dbc_cache.open_database(DBC))
    db = load_database()
    rng = np.random.default_rng(3)
    for fid, lay in dec.layouts.items():
        msg = db.get_message_by_frame_id(fid)
        for _ in range(50):
            data = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
            want = msg.decode(data, decode_choices=False, scaling=True)
            raw = lay.unpack(data)
            for sig, r in zip(lay.signals, raw, strict=True):
                assert r * sig.scale + sig.offset == pytest.approx(want[sig.name], abs=1e-12)


def _variant(tmp_path, old, new, name="variant.dbc"):
    text = DBC.read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new))
    return p


def test_another_dbc_is_never_served_the_cached_layout(cache, tmp_path):
    FrameDecoder(dbc_cache.open_database(DBC))  # engine.dbc's entry
    other = _variant(
        tmp_path,
        ' SG_ ManifoldPressure : 16|16@1+ (0.01,0) [0|250] "kPa" DIAGD',
        ' SG_ ManifoldPressure : 16|16@1+ (0.02,0) [0|250] "kPa" DIAGD',
    )
    for _ in range(2):  # cold, then from its own entry
        dec = FrameDecoder(dbc_cache.open_database(other))
        assert _layout_view(dec) == _reference(other) != _reference()
        assert dec.airpath.signals[0].scale == 0.02
    assert len(list(cache.glob("*.json"))) == 2
    # an entry copied under another DBC's name is refused: it names its own DBC
    ours = json.loads(_entry_path(cache).read_text())
    _entry_path(cache, other).write_text(json.dumps(ours))
    db = dbc_cache.open_database(other)
    assert db._db is not None and _layout_view(FrameDecoder(db)) == _reference(other)


@pytest.mark.parametrize(
    "damage",
    [
        lambda t: "",
        lambda t: t[: len(t) // 2],  # cut short
        lambda t: "not json {",
        lambda t: json.dumps([1, 2, 3]),
        lambda t: t.replace('"scale": 0.01', '"scale": 0.5', 1),  # edited: digest differs
        lambda t: t.replace('"format": 1', '"format": 999'),  # another cache format
        lambda t: t.replace('"problem": null', '"problem": 7'),
    ],
)
def test_a_corrupt_or_stale_entry_is_ignored_and_replaced(cache, damage):
    FrameDecoder(dbc_cache.open_database(DBC))
    path = _entry_path(cache)
    good = path.read_text()
    path.write_text(damage(good))
    db = dbc_cache.open_database(DBC)
    assert db._db is not None  # parsed again
    assert _layout_view(FrameDecoder(db)) == _reference()
    assert dbc_cache.read_entry(dbc_sha256(DBC)) is not None  # rewritten, valid
    assert json.loads(path.read_text())["frames"] == json.loads(good)["frames"]


def test_an_entry_of_another_cantools_is_not_used(cache, monkeypatch):
    FrameDecoder(dbc_cache.open_database(DBC))
    monkeypatch.setattr(dbc_cache, "parser_id", lambda: "cantools-0.0.1.dist-info")
    assert dbc_cache.read_entry(dbc_sha256(DBC)) is None
    assert dbc_cache.open_database(DBC)._db is not None


def test_a_cache_that_cannot_be_written_falls_back_to_cantools(tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")  # the cache would be below a file: mkdir fails, even as root
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    for _ in range(2):
        db = dbc_cache.open_database(DBC)
        assert db._db is not None
        assert _layout_view(FrameDecoder(db)) == _reference()
    assert not dbc_cache.write_entry("ab" * 32, [], None)


def test_the_cache_can_be_turned_off(cache, monkeypatch):
    monkeypatch.setenv(dbc_cache.ENV_OFF, "1")
    FrameDecoder(dbc_cache.open_database(DBC))
    assert not cache.exists()


def test_the_same_errors_and_warning_as_load_database(cache, tmp_path):
    with pytest.raises(DbcError, match="DBC file not found"):
        dbc_cache.open_database(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC\n")
    with pytest.raises(DbcError) as got:
        dbc_cache.open_database(bad)
    with pytest.raises(DbcError) as want:
        load_database(bad)
    assert str(got.value) == str(want.value)
    # a DBC without the paired frames: the decoder's DbcError, each time, nothing stored
    nope = _variant(tmp_path, "BO_ 256 ECM_AirPath: 8 ECM", "BO_ 256 ECM_Other: 8 ECM")
    for _ in range(2):
        with pytest.raises(DbcError, match="ECM_AirPath"):
            FrameDecoder(dbc_cache.open_database(nope))
    assert not _entry_path(cache, nope).exists()
    # a DBC cantools loads only leniently warns the same, cold and warm
    lenient = _variant(
        tmp_path,
        ' SG_ DaemonState : 0|4@1+ (1,0) [0|15] "" TESTER',
        ' SG_ DaemonState : 0|4@1+ (1,0) [0|15] "" TESTER\n'
        ' SG_ StateOverlap : 0|8@1+ (1,0) [0|255] "" TESTER',
        name="lenient.dbc",
    )
    said_ref: list[str] = []
    load_database(lenient, warn=said_ref.append)
    assert len(said_ref) == 1 and "strict" in said_ref[0]
    for _ in range(2):
        said: list[str] = []
        db = dbc_cache.open_database(lenient, warn=said.append)
        assert said == said_ref
        FrameDecoder(db)
    assert dbc_cache.open_database(lenient, warn=said.append)._db is None  # served warm


PROBE = """
import json, sys
from diagd.cli import main
rc = main({argv!r})
print(json.dumps([rc, sorted({{m.split(".")[0] for m in sys.modules}})]), file=sys.stderr)
"""


def _replay(tmp_path, env, tag, log):
    out = tmp_path / tag
    out.mkdir()
    argv = ["replay", str(log), "--trace", str(out / "t.csv"), "--events", str(out / "e.jsonl")]
    r = subprocess.run(
        [sys.executable, "-c", PROBE.format(argv=argv + ["-q"])],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rc, mods = json.loads(r.stderr.strip().splitlines()[-1])
    return rc, set(mods), (out / "t.csv").read_bytes(), (out / "e.jsonl").read_bytes()


def test_replay_with_a_warm_cache_imports_neither_cantools_nor_python_can(tmp_path):
    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    log = tmp_path / "run.log"
    record(load_scenario("paper"), log)
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    env.pop(dbc_cache.ENV_OFF, None)
    cold = _replay(tmp_path, env, "cold", log)
    warm = _replay(tmp_path, env, "warm", log)
    off = _replay(tmp_path, dict(env, **{dbc_cache.ENV_OFF: "1"}), "off", log)
    assert {"can", "cantools"} <= cold[1]
    assert not {"can", "cantools"} & warm[1], sorted(warm[1])
    assert cold[0] == warm[0] == off[0] == 0
    assert cold[2] == warm[2] == off[2]  # the trace, byte for byte
    assert cold[3] == warm[3] == off[3]  # the events
