"""The TOML content cache (diagd.can.tomlcache): a warm entry gives what tomllib gives, without
tomllib; other text, a stale, foreign or corrupt entry, content JSON cannot carry, a cache that
cannot be written all fall back to parsing, with the same content and the same errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from diagd.can import tomlcache
from diagd.can.signalmap import (
    SignalMapError,
    default_signal_map,
    default_signals_path,
    load_signal_map,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

TEXT = 'a = 1\nb = [1.5, "x"]\n[c]\nd = true\ne = { f = -2 }\n'


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache of this test's own."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(tomlcache.ENV_OFF, raising=False)
    return tmp_path / "xdg" / "diagd" / "toml"


def _entries(cache):
    return sorted(cache.glob("*.json")) if cache.is_dir() else []


def test_the_first_parse_stores_and_the_next_is_served_the_same_content(cache):
    assert tomlcache.loads(TEXT) == tomllib.loads(TEXT)
    (entry,) = _entries(cache)
    assert json.loads(entry.read_text())["data"] == tomllib.loads(TEXT)
    assert tomlcache.loads(TEXT) == tomllib.loads(TEXT)
    other = "g = 2\n" + TEXT
    assert tomlcache.loads(other) == tomllib.loads(other)  # other text: its own entry
    assert len(_entries(cache)) == 2


def test_a_warm_cache_reads_the_shipped_map_without_tomllib(cache):
    env = {**os.environ, "XDG_CACHE_HOME": str(cache.parent.parent)}
    probe = (
        "import sys\nfrom diagd.can.signalmap import default_signal_map\n"
        "m = default_signal_map()\nprint('tomllib' in sys.modules, m.sample_time_s)"
    )
    runs = [
        subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
        for _ in range(2)
    ]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr + runs[1].stderr
    assert runs[0].stdout.split()[0] == "True"  # cold: parsed, and stored
    assert runs[1].stdout.split()[0] == "False"  # warm: from the entry
    assert runs[1].stdout.split()[1] == runs[0].stdout.split()[1]
    assert load_signal_map(default_signals_path()) == default_signal_map()


@pytest.mark.parametrize(
    "spoil",
    [
        lambda e: e.update(data={"a": 2}),  # content changed, its digest not
        lambda e: e.update(format=0),
        lambda e: e.update(parser="python-0.0.0"),
        lambda e: e.update(sha256="0" * 64),
        lambda e: e.update(data=[1]),
        lambda e: e.pop("digest"),
    ],
    ids=["content", "format", "parser", "sha", "not-a-table", "no-digest"],
)
def test_an_entry_not_to_trust_is_parsed_again_and_replaced(cache, spoil):
    tomlcache.loads(TEXT)
    (path,) = _entries(cache)
    entry = json.loads(path.read_text())
    spoil(entry)
    path.write_text(json.dumps(entry))
    assert tomlcache.loads(TEXT) == tomllib.loads(TEXT)
    assert json.loads(path.read_text())["data"] == tomllib.loads(TEXT)  # replaced


@pytest.mark.parametrize("junk", [b"", b"{", b"\xff\xfe", b"[]", b'{"format": 1}'])
def test_a_corrupt_entry_is_parsed_again(cache, junk):
    tomlcache.loads(TEXT)
    (path,) = _entries(cache)
    path.write_bytes(junk)
    assert tomlcache.loads(TEXT) == tomllib.loads(TEXT)


def test_content_json_does_not_carry_is_not_stored(cache):
    text = "when = 1979-05-27T07:32:00Z\nnan = nan\n"
    first = tomlcache.loads(text)
    assert str(first["when"]) == "1979-05-27 07:32:00+00:00"
    assert _entries(cache) == []
    assert str(tomlcache.loads(text)["when"]) == str(first["when"])


def test_invalid_toml_raises_as_tomllib_does_and_stores_nothing(cache, tmp_path):
    with pytest.raises(ValueError, match="line 1"):
        tomlcache.loads("a = ]\n")
    assert _entries(cache) == []
    bad = tmp_path / "bad.signals.toml"
    bad.write_text("sample_time = [\n")
    with pytest.raises(SignalMapError, match="bad.signals.toml: not valid TOML"):
        load_signal_map(bad)


def test_a_cache_that_cannot_be_written_or_is_off_is_no_error(cache, monkeypatch):
    cache.parent.mkdir(parents=True)
    cache.write_text("a file where the folder would be")
    assert tomlcache.loads(TEXT) == tomllib.loads(TEXT)
    monkeypatch.setenv(tomlcache.ENV_OFF, "1")
    assert tomlcache.cache_dir() is None
    assert tomlcache.loads("z = 0\n" + TEXT)["z"] == 0
