"""TOML text parsed through a cache of its content, kept by the SHA-256 of the text.

Importing tomllib costs each `diagd replay` about 3 ms (its regexes, ``string``), more than
parsing the shipped signal map it reads; after the first run the map's content comes from a
small JSON file instead, named by the SHA-256 of the TOML text:

- other text has another name, so it is never served another file's content;
- an entry records the cache format, the parser (the Python, or tomli on 3.10) and a digest of
  its own content; an entry that does not match them all, or does not parse, is ignored (and
  replaced), so a stale or corrupt file costs one parse, never wrong content;
- content that JSON does not carry unchanged (TOML's dates and times) is not stored;
- a cache that cannot be written (read-only home, full disk) is no error.

It sits in ``$XDG_CACHE_HOME/diagd/toml`` (``~/.cache/...``); ``DIAGD_NO_DBC_CACHE=1`` turns it
off with the DBC layout cache (:mod:`diagd.can.dbc_cache`, :mod:`diagd.can.cachefiles`).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

from diagd.can import cachefiles

FORMAT = 1
ENV_OFF = cachefiles.ENV_OFF  # DIAGD_NO_DBC_CACHE: one switch for both caches


def cache_dir() -> Path | None:
    """Where entries live (None: the cache is off)."""
    return cachefiles.cache_dir("toml")


def parser_id() -> str:
    """What parses TOML here: tomllib is part of Python 3.11+, tomli is a package on 3.10."""
    if sys.version_info >= (3, 11):
        return f"python-{sys.version_info[0]}.{sys.version_info[1]}.{sys.version_info[2]}"
    from importlib.metadata import version  # pragma: no cover

    return f"tomli-{version('tomli')}"  # pragma: no cover


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _parse(text: str) -> dict[str, Any]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    return tomllib.loads(text)


def loads(text: str, folder: Path | None = None) -> dict[str, Any]:
    """``tomllib.loads(text)``, from the cache when it holds this text's content.

    :raises ValueError: (tomllib's ``TOMLDecodeError``) the text is not valid TOML."""
    folder = folder if folder is not None else cache_dir()
    if folder is None:
        return _parse(text)
    sha = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()
    entry_path = folder / f"{sha}.json"
    try:
        entry = json.loads(entry_path.read_text(encoding="utf-8"))
        if (
            entry["format"] == FORMAT
            and entry["sha256"] == sha
            and entry["parser"] == parser_id()
            and isinstance(entry["data"], dict)
            and entry["digest"] == _digest(entry["data"])
        ):
            return entry["data"]
    except (OSError, ValueError, TypeError, KeyError):
        pass
    data = _parse(text)
    try:
        carried = json.loads(json.dumps(data)) == data
    except (TypeError, ValueError):  # dates and times: parsed each time
        carried = False
    if carried:
        entry = {"format": FORMAT, "sha256": sha, "parser": parser_id(), "data": data}
        cachefiles.write_json(entry_path, {**entry, "digest": _digest(data)})
    return data


__all__ = ["cache_dir", "loads"]
