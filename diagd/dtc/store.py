"""Persistent DTC memory: one SQLite file (stdlib ``sqlite3``, WAL journal).

What is stored:

- ``meta``: schema version and application marker (``PRAGMA application_id`` is set too, so a
  foreign SQLite file is recognised before any table is read);
- ``dtc``: one row per DTC (status byte, fault detection counter, occurrence and aging counters,
  confirmation-cycle counter, max FDC, confidence, freeze frame as JSON);
- ``state``: internal counters (the operation cycle number and whether a cycle is open);
- ``settings``: user-facing key -> JSON value (thresholds and filter constant written by the UDS
  WriteDataByIdentifier service).

Durability: every ``save`` is one transaction (``BEGIN IMMEDIATE`` ... ``COMMIT``), so a reader
only ever sees all rows of a save or none of them. WAL mode makes a commit an append to the
``-wal`` file; a process killed with SIGKILL mid-write leaves at most an uncommitted tail that
SQLite discards on the next open, and every commit that returned is kept, because its pages are
in the OS page cache, which outlives the process. That is why ``synchronous=NORMAL`` (the
default) is enough against ``kill -9``: FULL adds an fsync per commit, which only matters for an
OS crash or power cut (with NORMAL the last commits may then roll back, still consistently), and
that fsync sits in the diagnosis thread: measured 0.7-5 ms per status change on this shared disk
(40 ms worst) against 0.3 ms. ``synchronous="FULL"`` is there for deployments that want it;
`close` checkpoints the WAL into the main file, so a clean stop is durable either way.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from diagd.dtc.records import StoredDtc
from diagd.errors import DiagdError

SCHEMA_VERSION = 2
APPLICATION_ID = 0x44544344  # "DTCD": marks the file as a diagd DTC store
APPLICATION_NAME = "diagd-dtc-store"
STORE_FILENAME = "dtc.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS dtc (
    dtc INTEGER PRIMARY KEY,
    status INTEGER NOT NULL,
    fdc INTEGER NOT NULL,
    occurrence INTEGER NOT NULL,
    aging INTEGER NOT NULL,
    failed_cycles INTEGER NOT NULL,
    max_fdc_cycle INTEGER NOT NULL,
    max_fdc_since_clear INTEGER NOT NULL,
    confidence REAL NOT NULL,
    snapshot TEXT,
    updated_unix_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS security_access (key TEXT PRIMARY KEY,
    failed_attempts INTEGER NOT NULL, delay_until_unix_s REAL, updated_unix_s REAL NOT NULL);
"""
_TABLES = {"meta", "dtc", "state", "settings"}  # what every version has
# Upgrades, applied in order in one transaction when a file of an older version opens: version
# k's statements take it to k + 1. Nothing is dropped or rewritten, so no DTC is lost.
MIGRATIONS: dict[int, tuple[str, ...]] = {
    1: (
        "CREATE TABLE IF NOT EXISTS security_access (key TEXT PRIMARY KEY, "
        "failed_attempts INTEGER NOT NULL, delay_until_unix_s REAL, updated_unix_s REAL NOT NULL)",
    ),
}


class StoreError(DiagdError):
    """The DTC store cannot be used; the message names the file and what is wrong."""


class StoreCorruptError(StoreError):
    """The file is not a readable SQLite database, or fails its integrity check."""


class StoreForeignError(StoreError):
    """The file is a SQLite database, but not a diagd DTC store (or a newer schema)."""


def default_store_path() -> Path:
    """``$XDG_STATE_HOME/diagd/dtc.sqlite3``, else ``~/.local/state/diagd/dtc.sqlite3``."""
    base = os.environ.get("XDG_STATE_HOME", "")
    # The XDG spec says relative values are invalid and must be ignored.
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "state"
    return root / "diagd" / STORE_FILENAME


def move_aside(path: str | Path) -> Path:
    """Rename a bad store (and its ``-wal``/``-shm`` files) to ``<path>.corrupt-<timestamp>``.

    Returns the new path of the main file. The daemon calls this when it chooses to start with an
    empty DTC memory instead of refusing to run.
    """
    p = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    target = p.with_name(f"{p.name}.corrupt-{stamp}")
    n = 1
    while target.exists():  # two recoveries within one second
        target = p.with_name(f"{p.name}.corrupt-{stamp}-{n}")
        n += 1
    for suffix in ("-wal", "-shm"):
        side = p.with_name(p.name + suffix)
        if side.exists():
            side.rename(target.with_name(target.name + suffix))
    if p.exists():
        p.rename(target)
    return target


def _json_safe(value: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN) inside dicts/lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


class DtcStore:
    """DTC memory in one SQLite file. Thread-safe (one connection behind a lock).

    Raises `StoreCorruptError` for a file that is not SQLite or fails ``PRAGMA quick_check``,
    `StoreForeignError` for another application's database or a newer schema. Rows that are
    present but out of range are skipped by `load_dtcs` and described in `load_problems`.
    """

    def __init__(self, path: str | Path | None = None, *, synchronous: str = "NORMAL") -> None:
        if synchronous.upper() not in ("NORMAL", "FULL", "EXTRA"):
            raise ValueError(f"synchronous must be NORMAL, FULL or EXTRA, not {synchronous!r}")
        self.path = Path(path) if path is not None else default_store_path()
        self.synchronous = synchronous.upper()
        self.load_problems: list[str] = []
        self.migrated_from: int | None = None  # the schema version an upgrade started from
        self._lock = threading.RLock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(
                f"DTC store {self.path}: cannot create its folder: {exc.strerror or exc}"
            ) from None
        try:
            self._conn = sqlite3.connect(
                self.path, timeout=5.0, isolation_level=None, check_same_thread=False
            )
        except sqlite3.Error as exc:
            raise StoreError(f"DTC store {self.path}: cannot open: {exc}") from exc
        try:
            self._setup()
        except sqlite3.Error as exc:
            self._conn.close()
            raise _open_error(self.path, exc) from exc
        except BaseException:
            self._conn.close()
            raise

    # -- opening -------------------------------------------------------------------------------
    def _setup(self) -> None:
        c = self._conn
        where = f"DTC store {self.path}"
        app_id = c.execute("PRAGMA application_id").fetchone()[0]
        tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if app_id not in (0, APPLICATION_ID) or (app_id == 0 and tables):
            raise StoreForeignError(
                f"{where}: a SQLite database of another application "
                f"(application_id {app_id:#x}, tables {sorted(tables)})"
            )
        mode = c.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        c.execute(f"PRAGMA synchronous={self.synchronous}")
        check = [r[0] for r in c.execute("PRAGMA quick_check")]
        if check != ["ok"]:
            raise StoreCorruptError(f"{where}: integrity check failed: {'; '.join(check[:3])}")
        if mode.lower() != "wal":
            raise StoreError(f"{where}: cannot use WAL journal mode (got {mode!r})")
        if app_id == 0:  # a new, empty file: create the schema in one transaction
            with self._transaction():
                for stmt in _SCHEMA.strip().split(";"):
                    if stmt.strip():
                        c.execute(stmt)
                c.execute(
                    "INSERT INTO meta(key, value) VALUES ('schema_version', ?), ('application', ?)",
                    (str(SCHEMA_VERSION), APPLICATION_NAME),
                )
                c.execute(f"PRAGMA application_id={APPLICATION_ID}")
            return
        if not tables >= _TABLES:
            raise StoreForeignError(f"{where}: missing tables {sorted(_TABLES - tables)}")
        meta = dict(c.execute("SELECT key, value FROM meta"))
        if meta.get("application") != APPLICATION_NAME:
            raise StoreForeignError(f"{where}: meta.application is {meta.get('application')!r}")
        try:
            version = int(meta.get("schema_version", ""))
        except ValueError:
            raise StoreForeignError(
                f"{where}: bad schema_version {meta.get('schema_version')!r}"
            ) from None
        if version > SCHEMA_VERSION or version < 1:
            raise StoreForeignError(
                f"{where}: schema version {version}, this diagd reads versions 1 to "
                f"{SCHEMA_VERSION} (a newer diagd wrote it?)"
            )
        self._probe_writable(where)
        if version < SCHEMA_VERSION:
            with self._transaction():
                for v in range(version, SCHEMA_VERSION):
                    for stmt in MIGRATIONS[v]:
                        c.execute(stmt)
                c.execute(
                    "UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),)
                )
            self.migrated_from = version

    def _probe_writable(self, where: str) -> None:
        """One real write at open: a store that cannot be written (read-only file or mount, a
        full disk, another user's file) is an error now, not a silent loss of every DTC later."""
        try:
            with self._transaction() as c:
                c.execute(
                    "INSERT OR REPLACE INTO meta(key, value) VALUES ('last_opened_unix_s', ?)",
                    (repr(time.time()),),
                )
        except sqlite3.Error as exc:
            raise StoreError(
                f"{where}: cannot be written ({exc}); diagd would lose every DTC: fix its "
                "permissions or free space, or give another --store"
            ) from None

    @classmethod
    def open_or_recover(
        cls, path: str | Path | None = None, **kwargs: Any
    ) -> tuple[DtcStore, Path | None]:
        """Open the store; if it is corrupt or foreign, move it aside and start an empty one.

        Returns ``(store, moved_to)``; ``moved_to`` is None when the file was fine.
        """
        try:
            return cls(path, **kwargs), None
        except (StoreCorruptError, StoreForeignError):
            p = Path(path) if path is not None else default_store_path()
            moved = move_aside(p)
            return cls(p, **kwargs), moved

    class _Tx:
        def __init__(self, store: DtcStore) -> None:
            self.store = store

        def __enter__(self) -> sqlite3.Connection:
            self.store._lock.acquire()
            try:
                self.store._conn.execute("BEGIN IMMEDIATE")
            except BaseException:
                self.store._lock.release()
                raise
            return self.store._conn

        def __exit__(self, exc_type, exc, tb) -> None:
            try:
                self.store._conn.execute("ROLLBACK" if exc_type else "COMMIT")
            finally:
                self.store._lock.release()

    def _transaction(self) -> DtcStore._Tx:
        return DtcStore._Tx(self)

    # -- DTC rows ------------------------------------------------------------------------------
    def load_dtcs(self) -> dict[int, StoredDtc]:
        """All valid DTC rows by DTC number; invalid rows are skipped and noted in load_problems."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT dtc, status, fdc, occurrence, aging, failed_cycles, max_fdc_cycle, "
                "max_fdc_since_clear, confidence, snapshot FROM dtc"
            ).fetchall()
        out: dict[int, StoredDtc] = {}
        for row in rows:
            try:
                rec = _row_to_stored(row)
            except (TypeError, ValueError) as exc:
                self.note_problem(f"dtc row {row[0]!r}: {exc}")
                continue
            out[rec.dtc] = rec
        return out

    def save(self, dtcs: Iterable[StoredDtc] = (), state: Mapping[str, Any] | None = None) -> None:
        """Write DTC rows and internal state keys in ONE transaction (all or nothing)."""
        now = time.time()
        rows = [
            (
                d.dtc,
                d.status,
                d.fdc,
                d.occurrence,
                d.aging,
                d.failed_cycles,
                d.max_fdc_cycle,
                d.max_fdc_since_clear,
                float(d.confidence) if math.isfinite(d.confidence) else 0.0,
                None if d.snapshot is None else json.dumps(_json_safe(d.snapshot)),
                now,
            )
            for d in dtcs
        ]
        states = [(k, json.dumps(_json_safe(v))) for k, v in (state or {}).items()]
        with self._transaction() as c:
            c.executemany("INSERT OR REPLACE INTO dtc VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows)
            c.executemany("INSERT OR REPLACE INTO state(key, value) VALUES (?, ?)", states)

    # -- internal state and user settings ------------------------------------------------------
    def load_state(self) -> dict[str, Any]:
        """Internal counters saved with `save` (e.g. ``operation_cycle``, ``cycle_open``)."""
        return self._load_kv("state")

    def get_setting(self, key: str, default: Any = None) -> Any:
        """A user setting (JSON value) by key, or ``default``."""
        with self._lock:
            row = self._conn.execute("SELECT value FROM settings WHERE key = ?", (key,)).fetchone()
        if row is None:
            return default
        try:
            return json.loads(row[0])
        except ValueError:
            self.note_problem(f"setting {key!r} is not JSON")
            return default

    def set_setting(self, key: str, value: Any) -> None:
        """Persist a user setting (any JSON-serialisable value) in its own transaction."""
        if not isinstance(key, str) or not key:
            raise ValueError(f"setting key must be a non-empty string, not {key!r}")
        text = json.dumps(_json_safe(value), allow_nan=False)
        with self._transaction() as c:
            c.execute("INSERT OR REPLACE INTO settings(key, value) VALUES (?, ?)", (key, text))

    def settings(self) -> dict[str, Any]:
        """All user settings."""
        return self._load_kv("settings")

    def clear_settings(self, keys: Iterable[str] | None = None) -> list[str]:
        """Remove user settings (``keys``, default all) in one transaction; returns those
        removed. The configuration file's values apply again from the next start or reload."""
        with self._transaction() as c:
            have = [r[0] for r in c.execute("SELECT key FROM settings ORDER BY key")]
            gone = have if keys is None else [k for k in have if k in set(keys)]
            c.executemany("DELETE FROM settings WHERE key = ?", [(k,) for k in gone])
        return gone

    def _load_kv(self, table: str) -> dict[str, Any]:
        with self._lock:
            rows = self._conn.execute(f"SELECT key, value FROM {table}").fetchall()
        out: dict[str, Any] = {}
        for key, text in rows:
            try:
                out[key] = json.loads(text)
            except ValueError:
                self.note_problem(f"{table} {key!r} is not JSON")
        return out

    # -- UDS SecurityAccess state (diagd.uds.security) -----------------------------------------
    # One row: the wrong-key counter and the end of the delay timer (unix s), so a restart or a
    # kill -9 does not reset a lockout. The table is created on first use (older files lack it).
    _SECURITY_TABLE = (
        "CREATE TABLE IF NOT EXISTS security_access (key TEXT PRIMARY KEY, "
        "failed_attempts INTEGER NOT NULL, delay_until_unix_s REAL, updated_unix_s REAL NOT NULL)"
    )

    def load_security_state(self) -> tuple[int, float | None]:
        """``(failed_attempts, delay_until_unix_s or None)``; ``(0, None)`` if never saved."""
        with self._transaction() as c:
            c.execute(self._SECURITY_TABLE)
            row = c.execute(
                "SELECT failed_attempts, delay_until_unix_s FROM security_access WHERE key = 'uds'"
            ).fetchone()
        if row is None:
            return 0, None
        attempts, until = row
        if not isinstance(attempts, int) or attempts < 0:
            self.note_problem(f"security_access failed_attempts={attempts!r} ignored")
            attempts = 0
        if until is not None and not (isinstance(until, (int, float)) and math.isfinite(until)):
            self.note_problem(f"security_access delay_until_unix_s={until!r} ignored")
            until = None
        return attempts, None if until is None else float(until)

    def save_security_state(self, failed_attempts: int, delay_until_unix_s: float | None) -> None:
        """Persist the SecurityAccess counter and delay end in one transaction."""
        with self._transaction() as c:
            c.execute(self._SECURITY_TABLE)
            c.execute(
                "INSERT OR REPLACE INTO security_access VALUES ('uds', ?, ?, ?)",
                (int(failed_attempts), delay_until_unix_s, time.time()),
            )

    def note_problem(self, what: str) -> None:
        """Record a problem found while reading the store (kept in ``load_problems``)."""
        msg = f"DTC store {self.path}: {what}"
        if msg not in self.load_problems:  # reading twice reports a bad row once
            self.load_problems.append(msg)

    # -- maintenance ---------------------------------------------------------------------------
    def integrity_check(self) -> str:
        """``PRAGMA integrity_check`` result: ``"ok"`` or the first problems found."""
        with self._lock:
            return "; ".join(r[0] for r in self._conn.execute("PRAGMA integrity_check"))

    def close(self) -> None:
        """Checkpoint the WAL into the main file and close (idempotent)."""
        with self._lock:
            if self._conn is None:
                return
            try:
                self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error:
                pass  # another process holds the WAL; the data is safe in it regardless
            self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> DtcStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_SQLITE_CORRUPT, _SQLITE_NOTADB = 11, 26


def _open_error(path: Path, exc: sqlite3.Error) -> StoreError:
    """Corrupt/not-a-database errors become StoreCorruptError (the file may be moved aside);
    anything else (cannot open, locked, I/O) is a plain StoreError: the file may be fine."""
    code = getattr(exc, "sqlite_errorcode", None)  # Python >= 3.11
    if code is not None:
        corrupt = code & 0xFF in (_SQLITE_CORRUPT, _SQLITE_NOTADB)
    else:
        corrupt = any(w in str(exc) for w in ("not a database", "malformed"))
    if corrupt:
        return StoreCorruptError(f"DTC store {path}: not a readable SQLite database ({exc})")
    return StoreError(f"DTC store {path}: cannot open: {exc}")


def _row_to_stored(row: tuple) -> StoredDtc:
    dtc, status, fdc, occ, aging, fcyc, mfc, mfs, conf, snap = row

    def _int(name: str, v: Any, lo: int, hi: int) -> int:
        if not isinstance(v, int) or not lo <= v <= hi:
            raise ValueError(f"{name}={v!r} outside {lo}..{hi}")
        return v

    snapshot = None
    if snap is not None:
        snapshot = json.loads(snap)
        if not isinstance(snapshot, dict):
            raise ValueError("snapshot is not a JSON object")
    if not isinstance(conf, (int, float)):
        raise ValueError(f"confidence={conf!r} is not a number")
    return StoredDtc(
        dtc=_int("dtc", dtc, 0, 0xFFFFFF),
        status=_int("status", status, 0, 0xFF),
        fdc=_int("fdc", fdc, -128, 127),
        occurrence=_int("occurrence", occ, 0, 255),
        aging=_int("aging", aging, 0, 1 << 31),
        failed_cycles=_int("failed_cycles", fcyc, 0, 1 << 31),
        max_fdc_cycle=_int("max_fdc_cycle", mfc, -128, 127),
        max_fdc_since_clear=_int("max_fdc_since_clear", mfs, -128, 127),
        confidence=float(conf),
        snapshot=snapshot,
    )
