"""The DBC layout cache: what the paired decoder reads of a DBC, kept by the file's SHA-256.

Parsing a DBC needs cantools, and importing cantools imports python-can: 0.15-0.2 s of each
`diagd replay`, more than a short log's whole diagnosis. The decoder of engine.dbc's two frames
reads only a few numbers of it (:func:`diagd.can.layout.frame_specs`), so after the first run
those are read from a small JSON file instead, named by the SHA-256 of the DBC's bytes:

- a DBC with other bytes has another name, so it is never served another file's layout;
- an entry records the cache format, the cantools release that parsed the DBC and a digest of
  its own content; an entry that does not match all of them, or does not parse, is ignored
  (and replaced), so a stale or corrupt file costs one parse, never a wrong layout;
- a cache that cannot be written (read-only home, full disk) is no error: cantools parses
  the DBC each time, as before.

Only what the paired layout reads is cached: anything else (another signal map's decoder, the
TX encoder, error messages naming messages) loads the DBC through cantools on first use
(:class:`CachedDatabase`). The cache sits in ``$XDG_CACHE_HOME/diagd/dbc`` (``~/.cache/...``);
``DIAGD_NO_DBC_CACHE=1`` turns it off.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from diagd.can import cachefiles
from diagd.can.dbc import _load_cached, default_dbc_path, load_database, logger
from diagd.errors import DbcError

FORMAT = 1  # bump when frame_specs' content or meaning changes
ENV_OFF = cachefiles.ENV_OFF  # DIAGD_NO_DBC_CACHE: one switch for both caches


def cache_dir() -> Path | None:
    """Where entries live (None: the cache is off)."""
    return cachefiles.cache_dir("dbc")


def parser_id() -> str:
    """The installed cantools, without importing it (that is what the cache saves): its
    distribution's name and version, else its package file's size and time."""
    spec = importlib.util.find_spec("cantools")
    if spec is None or not spec.origin:
        return "cantools-missing"
    pkg = Path(spec.origin).parent
    try:
        dists = sorted(p.name for p in pkg.parent.glob("cantools-*.dist-info"))
        if dists:
            return ",".join(dists)
        st = Path(spec.origin).stat()
    except OSError:
        return "cantools-unknown"
    return f"{spec.origin}:{st.st_size}:{st.st_mtime_ns}"


def _digest(frames: Any) -> str:
    return hashlib.sha256(json.dumps(frames, sort_keys=True).encode()).hexdigest()


def read_entry(sha: str, folder: Path | None = None) -> dict[str, Any] | None:
    """The entry for a DBC of SHA-256 ``sha``, or None (no entry, or one not to trust)."""
    folder = folder if folder is not None else cache_dir()
    if folder is None:
        return None
    try:
        entry = json.loads((folder / f"{sha}.json").read_text(encoding="utf-8"))
        ok = (
            entry["format"] == FORMAT
            and entry["dbc_sha256"] == sha
            and entry["parser"] == parser_id()
            and isinstance(entry["frames"], list)
            and entry["digest"] == _digest(entry["frames"])
            and (entry["problem"] is None or isinstance(entry["problem"], str))
        )
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return entry if ok else None


def write_entry(sha: str, frames: list, problem: str | None, folder: Path | None = None) -> bool:
    """Store an entry (atomically: a reader sees the old file or the new one); False when the
    cache is off or cannot be written, which is no error."""
    folder = folder if folder is not None else cache_dir()
    if folder is None:
        return False
    entry = {
        "format": FORMAT,
        "dbc_sha256": sha,
        "parser": parser_id(),
        "problem": problem,
        "frames": frames,
        "digest": _digest(frames),
    }
    return cachefiles.write_json(folder / f"{sha}.json", entry)


class CachedDatabase:
    """A DBC opened for the paired decoder: ``frame_specs()`` without cantools when the cache
    has them; any other attribute is the cantools database's, loaded on first use."""

    def __init__(self, path: Path, sha: str, entry: dict[str, Any] | None, db: Any = None):
        self.path = path
        self.sha256 = sha
        self._entry = entry
        self._db = db

    def database(self) -> Any:
        """The cantools database (parsed now if it was not)."""
        if self._db is None:
            try:
                self._db = _load_cached(str(self.path.resolve()))[0]
            except Exception as exc:  # as load_database words it (same bytes: not expected)
                raise DbcError(f"cannot parse DBC file {self.path}: {exc}") from exc
        return self._db

    def frame_specs(self) -> list:
        """:func:`diagd.can.layout.frame_specs`, from the cache, else derived and stored."""
        if self._entry is not None:
            return self._entry["frames"]
        from diagd.can.layout import frame_specs

        db = self.database()
        frames = frame_specs(db)  # DbcError for a DBC that does not fit: nothing stored
        problem = _load_cached(str(self.path.resolve()))[1]
        # through JSON, so that this run decodes with exactly what the next run will read
        frames = json.loads(json.dumps(frames))
        if self.sha256:
            write_entry(self.sha256, frames, problem)
        self._entry = {"frames": frames}
        return frames

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # copy/pickle probes, and our own before __init__
            raise AttributeError(name)
        return getattr(self.database(), name)


def open_database(
    path: str | Path | None = None, *, warn: Callable[[str], None] | None = None
) -> CachedDatabase:
    """:func:`diagd.can.dbc.load_database`, the same errors and warning, parsing the DBC only
    when the cache has no entry for its bytes."""
    p = Path(path) if path is not None else default_dbc_path()
    if not p.is_file():
        raise DbcError(f"DBC file not found: {p}")
    try:
        sha = hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:
        return CachedDatabase(p, "", None, load_database(p, warn=warn))
    entry = read_entry(sha)
    if entry is None:
        return CachedDatabase(p, sha, None, load_database(p, warn=warn))
    if entry["problem"] is not None:  # the warning load_database gives for it
        (warn or logger.warning)(f"{p}: loaded without cantools' strict checks: {entry['problem']}")
    return CachedDatabase(p, sha, entry)


__all__ = ["CachedDatabase", "cache_dir", "open_database", "read_entry", "write_entry"]
