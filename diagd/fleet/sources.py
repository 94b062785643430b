"""Which logs a fleet run reads, which vehicle each belongs to, and which model diagnoses it.

Inputs are paths, globs, folders or fsspec URLs (``file://``, ``s3://`` where s3fs is
installed, ``memory://``, ...): :func:`expand_sources` lists them once, in the client. A folder
means every log below it (the suffixes ``diagd replay`` reads, optionally ``.gz``). Each log's
``url`` is what the results call it (a local path absolute, a URL as fsspec spells it).

Vehicles (:class:`VehiclePattern`): ``--vehicle-from '{vehicle}/{date}.log'`` is matched
against the last segments of the path, one pattern segment per path segment, counted from the
end; each ``{field}`` matches within its segment (``*`` matches any text there too);
``{vehicle}`` names the vehicle. Without a pattern the vehicle is the file's stem (``veh7.log.gz``:
``veh7``).

Models (:class:`ModelChoice`): ``--models DIR`` uses ``DIR/{vehicle}.npz`` (with its ``.json``)
where there is one, else the default (``--model``, else the shipped model). The model's and the
DBC's bytes travel with each task (a few KiB), so workers need no shared disk.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from diagd.fleet.deps import FleetError

GLOB_CHARS = re.compile(r"[*?\[]")
_FIELD = re.compile(r"\{([^{}]*)\}")


@dataclass(frozen=True)
class LogSource:
    """One log: ``url`` (its name in the results), the fsspec protocol and path, its size."""

    url: str
    protocol: str  # "file" for local paths
    fs_path: str
    size: int | None = None

    @property
    def name(self) -> str:
        return PurePosixPath(self.fs_path).name


def log_suffix(name: str) -> str:
    """The suffix that decides a log's format, ``.gz`` kept: ``a.log.gz`` -> ``.log.gz``."""
    suffixes = [s.lower() for s in PurePosixPath(name).suffixes]
    if suffixes[-1:] == [".gz"]:
        return "".join(suffixes[-2:])
    return suffixes[-1] if suffixes else ""


def is_log_name(name: str) -> bool:
    """True for a file name ``diagd replay`` reads (by suffix)."""
    from diagd.can.logs import log_format

    try:
        log_format(name)
    except Exception:
        return False
    return True


def stem(name: str) -> str:
    """The file name without its log suffix: ``veh7.log.gz`` -> ``veh7``."""
    base = PurePosixPath(name).name
    suf = log_suffix(base)
    return base[: -len(suf)] if suf and base.lower().endswith(suf) else base


def _is_url(text: str) -> bool:
    return re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", text) is not None


def expand_sources(args: list[str], *, warn=None) -> list[LogSource]:
    """Every log the arguments name, each once, in the order given (a glob's and a folder's
    matches sorted).

    :raises FleetError: a path that does not exist, or nothing to read at all."""
    import fsspec

    out: list[LogSource] = []
    seen: set[str] = set()
    for arg in args:
        try:
            fs, path, found = _list(fsspec, arg, warn)
        except FleetError:
            raise
        except ImportError as exc:  # fsspec: "Install s3fs to access S3"
            raise FleetError(f"{arg}: {exc} (pip install it beside diagd[fleet])") from None
        except Exception as exc:  # credentials, network, permissions: the storage's own words
            raise FleetError(f"cannot list {arg}: {type(exc).__name__}: {exc}") from None
        protocol = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
        protocol = "file" if protocol in ("file", "local") else protocol
        for p, info in found.items():
            url = p if protocol == "file" else fs.unstrip_protocol(p)
            if url in seen:
                continue
            seen.add(url)
            size = info.get("size")
            out.append(LogSource(url, protocol, p, int(size) if size is not None else None))
    if not out:
        raise FleetError(f"no logs in {' '.join(args)}")
    return out


def _list(fsspec, arg: str, warn) -> tuple[Any, str, dict[str, dict]]:
    """(filesystem, path, {file: info}) of one argument."""
    fs, path = fsspec.core.url_to_fs(arg if _is_url(arg) else os.path.abspath(arg))
    found: dict[str, dict] = {}
    if GLOB_CHARS.search(path):
        for p, info in sorted(fs.glob(path, detail=True).items()):
            if info.get("type") == "directory":
                found.update(_logs_below(fs, p))
            else:
                found[p] = info
        if not found and warn is not None:
            warn(f"{arg}: matches no file")
    elif fs.isdir(path):
        found = _logs_below(fs, path)
        if not found and warn is not None:
            warn(f"{arg}: a folder without logs")
    elif fs.exists(path):
        found = {path: fs.info(path)}
    else:
        raise FleetError(f"no such log or folder: {arg}")
    return fs, path, found


def _logs_below(fs, path: str) -> dict[str, dict]:
    found = fs.find(path, detail=True)
    return {p: info for p, info in sorted(found.items()) if is_log_name(p)}


class VehiclePattern:
    """``--vehicle-from``: fields from the last path segments (module docstring)."""

    def __init__(self, pattern: str) -> None:
        self.pattern = pattern
        segs = [s for s in pattern.strip("/").split("/") if s]
        if not segs:
            raise FleetError(f"--vehicle-from {pattern!r}: empty pattern")
        self._segs = [self._segment(s) for s in segs]
        names = [n for s in segs for n in _FIELD.findall(s)]
        if "vehicle" not in names:
            raise FleetError(
                f"--vehicle-from {pattern!r}: no {{vehicle}} field (e.g. '{{vehicle}}/{{date}}.log')"
            )
        if len(set(names)) != len(names):
            raise FleetError(f"--vehicle-from {pattern!r}: a field appears twice")

    def _segment(self, seg: str) -> re.Pattern:
        out, pos = [], 0
        for m in _FIELD.finditer(seg):
            out.append(self._literal(seg[pos : m.start()]))
            name = m.group(1)
            if not name.isidentifier():
                raise FleetError(f"--vehicle-from {self.pattern!r}: bad field name {{{name}}}")
            out.append(f"(?P<{name}>[^/]+?)")
            pos = m.end()
        out.append(self._literal(seg[pos:]))
        return re.compile("".join(out))

    @staticmethod
    def _literal(text: str) -> str:
        return ".*?".join(re.escape(part) for part in text.split("*"))

    def fields(self, path: str) -> dict[str, str] | None:
        """The fields of ``path`` (a local path or a URL's path), None if it does not match."""
        parts = [p for p in path.replace("\\", "/").split("/") if p]
        if len(parts) < len(self._segs):
            return None
        out: dict[str, str] = {}
        for rx, part in zip(self._segs, parts[-len(self._segs) :], strict=True):
            m = rx.fullmatch(part)
            if m is None:
                return None
            out.update(m.groupdict())
        return out

    def vehicle(self, path: str) -> str | None:
        f = self.fields(path)
        return f["vehicle"] if f is not None and f.get("vehicle") else None


def vehicle_of(src: LogSource, pattern: VehiclePattern | None) -> str | None:
    """The vehicle of a log: the pattern's ``{vehicle}`` (None: the path does not match), or
    the file's stem without a pattern."""
    if pattern is None:
        return stem(src.fs_path)
    return pattern.vehicle(src.fs_path)


@dataclass(frozen=True)
class Blob:
    """A file's name and bytes, and their SHA-256 (a model's .npz+.json pair, or a DBC)."""

    name: str
    sha256: str
    files: tuple[tuple[str, bytes], ...]  # (suffix, bytes): (".npz", ...), (".json", ...)

    def materialize(self, root: str | Path) -> Path:
        """Write the files under ``root/<sha256>/`` once; returns the path to load (the .npz,
        or the DBC file)."""
        d = Path(root) / self.sha256[:32]
        d.mkdir(parents=True, exist_ok=True)
        first = None
        for suffix, data in self.files:
            p = d / f"file{suffix}"
            if not p.is_file() or p.stat().st_size != len(data):
                tmp = p.with_name(f".{p.name}.{os.getpid()}")
                tmp.write_bytes(data)
                os.replace(tmp, p)
            first = first or p
        assert first is not None
        return first


def _blob(name: str, paths: list[Path]) -> Blob:
    files = []
    h = hashlib.sha256()
    for p in paths:
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise FleetError(f"cannot read {p}: {exc.strerror or exc}") from None
        files.append((p.suffix, data))
        h.update(hashlib.sha256(data).digest())
    return Blob(name, h.hexdigest(), tuple(files))


def model_blob(path: str | Path | None) -> Blob:
    """The model file pair at ``path`` (default: the shipped model) as a Blob; its sha256 is
    the .npz's and .json's together, its name the file stem (``default`` for the shipped one)."""
    from diagd.resources import default_model_path

    p = Path(path) if path is not None else default_model_path()
    base = p.with_suffix("") if p.suffix in (".npz", ".json") else p
    npz, js = base.with_name(base.name + ".npz"), base.with_name(base.name + ".json")
    for f in (npz, js):
        if not f.is_file():
            raise FleetError(f"model file not found: {f}")
    return _blob(base.name, [npz, js])


def dbc_blob(path: str | Path | None) -> Blob:
    """The DBC at ``path`` (default: the shipped one) as a Blob."""
    from diagd.resources import default_dbc_path

    p = Path(path) if path is not None else default_dbc_path()
    if not p.is_file():
        raise FleetError(f"DBC file not found: {p}")
    return _blob(p.name, [p])


class ModelChoice:
    """The model of each vehicle: ``models_dir/{vehicle}.npz`` if there is one, else the
    default; each file pair read once."""

    def __init__(self, default: str | Path | None, models_dir: str | Path | None) -> None:
        self.default = model_blob(default)
        self.models_dir = Path(models_dir) if models_dir is not None else None
        if self.models_dir is not None and not self.models_dir.is_dir():
            raise FleetError(f"--models {models_dir}: not a folder")
        self._cache: dict[str, Blob] = {}

    def for_vehicle(self, vehicle: str | None) -> Blob:
        if self.models_dir is None or not vehicle:
            return self.default
        if vehicle not in self._cache:
            own = self.models_dir / f"{vehicle}.npz"
            ok = own.is_file() and own.with_suffix(".json").is_file() and vehicle not in (".", "..")
            self._cache[vehicle] = model_blob(own) if ok else self.default
        return self._cache[vehicle]
