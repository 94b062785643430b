"""Model files: the arrays in a numpy ``.npz``, the settings beside it in a ``.json``.

``MODEL.npz`` holds the networks' centres, widths and weights; ``MODEL.json`` holds the metadata:
format version, diagd version, preset, scaling, model/classifier settings, detector thresholds
and filter constants, the SHA-256 of the DBC the model was trained for and of the ``.npz``, and
(format 2) ``json_sha256``, the SHA-256 of the canonical JSON of all its other keys
(:func:`canonical_json`), so an edited setting is caught like a corrupt array, and (format 3)
``signals``, the signal map of the vehicle's DBC (null: engine.dbc's). The ``.npz`` is written
with fixed zip timestamps so a rebuild from the same data is byte-identical.

Nothing is used before it is checked (format 1 files, without ``json_sha256``, are checked the
same way otherwise): the ``.json`` is at most 1 MiB and 32 levels deep, every number in it is
finite, every setting has its type and range (:data:`LIMITS`); the ``.npz`` is at most 64 MiB,
holds exactly the arrays the settings call for, and each zip member's uncompressed size and npy
header (dtype, shape) are checked against the shapes derived from the settings before a byte
of it is decompressed beyond the header; array values are finite and bounded. Anything missing,
corrupt, out of range or made for another DBC raises ``ModelFileError`` with a one-line message
naming the file and the key.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import zipfile
import zlib
from pathlib import Path

import numpy as np

from diagd import __version__
from diagd.diagnosis.ambient import AmbientCompensation
from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import DetectorConfig
from diagd.diagnosis.envelope import ThresholdEnvelope
from diagd.diagnosis.model import EngineModel, ModelConfig, Scaling, _regressor_layout
from diagd.diagnosis.modelsettings import (  # noqa: F401  (re-exported: their old home)
    _HEX64,
    _TOP_KEYS,
    LIMITS,
    MAX_ABS_SIGNAL,
    MAX_LAG,
    MAX_NODES,
    MAX_WARMUP,
    MIN_SPAN,
    _Bad,
    _check_meta,
    _show,
)
from diagd.errors import DbcError, DiagdError
from diagd.resources import dbc_sha256, default_model_path
from diagd.schema import CHANNELS, FAULTS

FORMAT = "diagd-model"
FORMAT_VERSION = 3  # written; 1 (no json_sha256) and 2 (no signal map) are still read
READ_VERSIONS = (1, 2, 3)

MAX_JSON_BYTES = 1 << 20
MAX_JSON_DEPTH = 32
MAX_NPZ_BYTES = 64 << 20  # the .npz file as stored
MAX_MEMBERS = 16
NPY_HEADER_MAX = 4096  # bytes allowed for a member's npy header (numpy writes 128)
# Array values: scaled units are ~[0, 1] (direction inputs [-1, 1]); far beyond is no model.
MAX_ABS_CENTRE = 1e6
MAX_ABS_WEIGHT = 1e12
WIDTH_RANGE = (1e-12, 1e6)

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)


class ModelFileError(DiagdError):
    """A model file is missing, unreadable, inconsistent or made for another DBC."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


def canonical_json(meta: dict) -> str:
    """The text ``json_sha256`` hashes: every key but ``json_sha256``, sorted, no spaces."""
    body = {k: v for k, v in meta.items() if k != "json_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)


def json_sha256(meta: dict) -> str:
    return hashlib.sha256(canonical_json(meta).encode("ascii")).hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            arr = io.BytesIO()
            np.lib.format.write_array(arr, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, arr.getvalue())
    return buf.getvalue()


def save_diagnoser(diag, path: str | Path, dbc_path: str | Path | None = None) -> Path:
    """Write ``path`` (.npz) and its .json; returns the .npz path.

    What would not load is not written: the settings and arrays get the checks ``load_parts``
    makes (ModelFileError)."""
    npz, js = _paths(path)
    arrays = dict(diag.model.get_state())
    if diag.classifier is not None:
        arrays.update(diag.classifier.get_state())
    data = _npz_bytes(arrays)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "diagd_version": __version__,
        "preset": diag.preset,
        "dbc_sha256": dbc_sha256(dbc_path),
        "npz_sha256": hashlib.sha256(data).hexdigest(),
        "scaling": diag.model.scaling_.to_dict(),
        "model": diag.model.config.to_dict(),
        "detector": diag.detector.to_dict(),
        "classifier": None if diag.classifier is None else diag.classifier.settings(),
        "class_filter_x": diag.class_filter_x,
        "warmup_samples": diag.warmup_samples,
        "info": diag.meta,
        "signals": getattr(diag, "signals", None),  # the signal map; None: engine.dbc's
    }
    if getattr(diag, "ambient", None) is not None:
        # only when there is one, so that files without it (the shipped default) are unchanged
        meta["ambient"] = diag.ambient.to_dict()
    if getattr(diag, "envelope", None) is not None:
        meta["envelope"] = diag.envelope.to_dict()  # likewise
    try:
        meta = json.loads(json.dumps(meta, allow_nan=False))  # plain JSON types, as loaded
        meta["json_sha256"] = json_sha256(meta)
        _check_meta(meta)
        _check_arrays(
            {k: np.asarray(a, dtype=float) for k, a in arrays.items()}, _array_specs(meta)
        )
    except (ValueError, TypeError, _Bad) as exc:
        raise ModelFileError(
            f"{js}: refusing to write a model that would not load: {exc}"
        ) from None
    npz.parent.mkdir(parents=True, exist_ok=True)
    npz.write_bytes(data)
    js.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return npz


# --------------------------------------------------------------------------- JSON checks


def _json_depth(text: str) -> int:
    """Deepest nesting of [ and { outside strings."""
    b = np.frombuffer(_STRING.sub('""', text).encode("utf-8", "replace"), dtype=np.uint8)
    step = (b == ord("[")).astype(np.int64) + (b == ord("{"))
    step -= (b == ord("]")).astype(np.int64) + (b == ord("}"))
    return int(np.cumsum(step).max(initial=0))


def _read_bounded(path: Path, cap: int) -> bytes:
    """The bytes of ``path``, ModelFileError beyond ``cap`` bytes (checked before reading)."""
    try:
        with path.open("rb") as f:
            size = max(f.seek(0, io.SEEK_END), 0)
            f.seek(0)
            raw = f.read(cap + 1) if size <= cap else b""
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if size > cap or len(raw) > cap:
        raise ModelFileError(f"{path}: more than {cap} bytes, too large for a model file")
    return raw


def _read_json(js: Path) -> dict:
    raw = _read_bounded(js, MAX_JSON_BYTES)
    try:
        text = raw.decode("utf-8")
        depth = _json_depth(text)
        if depth > MAX_JSON_DEPTH:
            msg = f"nested {depth} levels deep, at most {MAX_JSON_DEPTH}"
            raise ModelFileError(f"{js}: not a diagd model description ({msg})")
        meta = json.loads(text)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        msg = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise ModelFileError(f"{js}: not a readable JSON model description ({msg})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{js}: not a diagd model description (no format {FORMAT!r})")
    return meta


# --------------------------------------------------------------------------- array checks


def _array_specs(meta: dict) -> dict[str, tuple]:
    """Every array the (checked) settings call for: its spec is (shape with None for the node
    count k, extra rows beside the k nodes (W: linear and bias terms), most k, net, kind)."""
    cfg = ModelConfig.from_dict({**ModelConfig().to_dict(), **meta["model"]})
    _, cols, _, _ = _regressor_layout(cfg)
    specs: dict[str, tuple[tuple[int | None, ...], int, int, str, str]] = {}
    n_nets = 1 if cfg.shared else len(CHANNELS)
    n_out = len(CHANNELS) if cfg.shared else 1
    for n in range(n_nets):
        dim = len(cols[n])
        extra = (dim if cfg.linear else 0) + int(cfg.bias)
        net = f"model.net{n}"
        specs[f"{net}.centres"] = ((None, dim), 0, cfg.n_centres, net, "centre")
        specs[f"{net}.widths"] = ((None,), 0, cfg.n_centres, net, "width")
        specs[f"{net}.W"] = ((None, n_out), extra, cfg.n_centres, net, "weight")
    clf = meta.get("classifier")
    if clf is not None:
        s = {**FaultClassifier().settings(), **clf}
        k = s["n_centres"]
        specs["classifier.centres"] = ((None, len(CHANNELS)), 0, k, "classifier", "centre")
        specs["classifier.widths"] = ((None,), 0, k, "classifier", "width")
        specs["classifier.W"] = ((None, len(FAULTS)), int(s["bias"]), k, "classifier", "weight")
    return specs


def _shape_text(spec: tuple) -> str:
    k = "k" + (f" + {spec[1]}" if spec[1] else "")
    dims = [k if d is None else str(d) for d in spec[0]]
    return f"({', '.join(dims)}{',' if len(dims) == 1 else ''}) with 1 <= k <= {spec[2]}"


def _check_shape(name: str, shape: tuple, spec: tuple) -> int:
    """The node count k of an array of this shape, or _Bad."""
    want, extra, max_k = spec[0], spec[1], spec[2]
    ok = len(shape) == len(want) and all(
        w is None or s == w for s, w in zip(shape, want, strict=False)
    )
    k = shape[0] - extra if ok else 0
    if not ok or not 1 <= k <= max_k:
        raise _Bad(name, f"shape {shape}, the settings call for {_shape_text(spec)}")
    return k


def _check_values(name: str, a: np.ndarray, spec: tuple) -> None:
    kind = spec[4]
    if not np.isfinite(a).all():
        raise _Bad(name, "holds NaN or infinite values")
    if kind == "width":
        lo, hi = WIDTH_RANGE
        if not ((a >= lo) & (a <= hi)).all():
            raise _Bad(name, f"widths must be in [{lo:g}, {hi:g}]")
    else:
        bound = MAX_ABS_CENTRE if kind == "centre" else MAX_ABS_WEIGHT
        if a.size and float(np.abs(a).max()) > bound:
            raise _Bad(name, f"values beyond +-{bound:g}")


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, spec: tuple) -> np.ndarray:
    """One array, its npy header (dtype, shape) and size checked before its data is read."""
    if info.flag_bits & 0x1:
        raise _Bad(name, "encrypted")
    with zf.open(info) as f:
        head = f.read(NPY_HEADER_MAX)  # decompresses this much at most
        buf = io.BytesIO(head)
        fmt = np.lib.format
        try:
            version = fmt.read_magic(buf)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f"npy version {version}")
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read(buf)
        except (ValueError, SyntaxError, TypeError, EOFError) as exc:
            raise _Bad(name, f"not an npy array ({str(exc).splitlines()[0][:80]})") from None
        if dtype != np.dtype("<f8") or fortran:
            raise _Bad(name, f"dtype {dtype.str}{' in Fortran order' if fortran else ''}, not <f8")
        _check_shape(name, tuple(shape), spec)
        size = 8 * math.prod(shape)
        offset = buf.tell()
        if info.file_size != offset + size:
            raise _Bad(
                name, f"{info.file_size} bytes for shape {tuple(shape)}, not {offset + size}"
            )
        raw = head[offset:] + f.read(max(size - (len(head) - offset), 0))
    if len(raw) != size:
        raise _Bad(name, f"{len(raw)} data bytes for shape {tuple(shape)}, not {size}")
    return np.frombuffer(raw, dtype="<f8").reshape(shape).copy()


def _check_arrays(arrays: dict[str, np.ndarray], specs: dict) -> None:
    """Exactly the arrays the settings call for, each of its shape, finite and bounded."""
    for name in sorted(specs.keys() ^ arrays.keys()):
        raise _Bad(name, "missing" if name in specs else "an array the settings do not call for")
    nets: dict[str, int] = {}
    for name, a in arrays.items():
        spec = specs[name]
        k = _check_shape(name, a.shape, spec)
        if nets.setdefault(spec[3], k) != k:
            raise _Bad(name, f"{k} nodes, the other arrays of {spec[3]} have {nets[spec[3]]}")
        _check_values(name, a, spec)


def _load_arrays(npz: Path, data: bytes, specs: dict) -> dict[str, np.ndarray]:
    try:
        end = data.rfind(b"PK\x05\x06", max(len(data) - 65557, 0))  # zip's end record
        n = int.from_bytes(data[end + 10 : end + 12], "little") if end >= 0 else 0
        with zipfile.ZipFile(io.BytesIO(data)) as zf:  # its directory: counted first, above
            if max(n, len(zf.infolist())) > MAX_MEMBERS:
                raise _Bad("npz", f"{n} members, a model has at most {MAX_MEMBERS}")
            arrays = {}
            for i in zf.infolist():
                name = i.filename[:-4] if i.filename.endswith(".npy") else i.filename
                if name not in specs or name in arrays:
                    raise _Bad(name, "an array the settings do not call for (or twice)")
                arrays[name] = _read_member(zf, i, name, specs[name])
        _check_arrays(arrays, specs)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise ModelFileError(f"{npz}: not a readable model archive ({exc})") from None
    except _Bad as exc:
        raise ModelFileError(f"{npz}: {exc}") from None
    return arrays


# --------------------------------------------------------------------------- loading


def load_parts(path: str | Path | None = None, dbc_path: str | Path | None = None) -> dict:
    """Read a model file pair (default: the shipped model) into ``Diagnoser`` keyword arguments.

    ``Diagnoser.from_file`` builds the diagnoser from them, so this module needs no import of the
    pipeline above it.

    :raises ModelFileError: missing, unreadable, out of range, inconsistent, or made for another
        DBC (module docstring)."""

    if path is not None and Path(path).suffix not in ("", ".npz", ".json") and Path(path).is_file():
        raise ModelFileError(f"{path}: not a model file (MODEL.npz with MODEL.json beside it)")
    npz, js = _paths(path if path is not None else default_model_path())
    for p in (npz, js):
        if not p.is_file():
            raise ModelFileError(f"model file not found: {p}")
    meta = _read_json(js)
    version = meta.get("format_version")
    if type(version) is not int or version not in READ_VERSIONS:
        raise ModelFileError(
            f"{js}: model format version {_show(version)}, this diagd reads "
            + " and ".join(map(str, READ_VERSIONS))
        )
    if version >= 2:
        try:
            ok = meta.get("json_sha256") == json_sha256(meta)
        except (ValueError, TypeError):  # NaN or inf somewhere: caught by name below
            ok = True
        if not ok:
            raise ModelFileError(
                f"{js}: json_sha256: does not match the settings (edited or corrupt)"
            )
    try:
        _check_meta(meta)
    except _Bad as exc:
        raise ModelFileError(f"{js}: {exc}") from None
    try:
        want = dbc_sha256(dbc_path)
    except (DbcError, OSError) as exc:
        raise ModelFileError(f"cannot hash the DBC to check {js} against: {exc}") from None
    if meta["dbc_sha256"] != want:
        raise ModelFileError(
            f"{js}: made for another DBC (sha256 {str(meta.get('dbc_sha256'))[:12]}..., "
            f"this one is {want[:12]}...): pass the model's DBC with --dbc, or retrain"
        )
    specs = _array_specs(meta)
    # no bigger than its arrays at most can be (stored, not compressed), plus zip overhead
    most = sum(NPY_HEADER_MAX + 8 * math.prod((k + x, *d[1:])) for d, x, k, *_ in specs.values())
    data = _read_bounded(npz, min(MAX_NPZ_BYTES, most + most // 100 + (64 << 10)))
    if hashlib.sha256(data).hexdigest() != meta["npz_sha256"]:
        raise ModelFileError(f"{npz}: corrupt or does not belong to {js.name} (checksum mismatch)")
    arrays = _load_arrays(npz, data, specs)
    try:
        model = EngineModel.from_state(
            ModelConfig.from_dict({**ModelConfig().to_dict(), **meta["model"]}),
            Scaling.from_dict(meta["scaling"]),
            arrays,
        )
        clf = None
        if meta.get("classifier") is not None:
            clf = FaultClassifier.from_state(meta["classifier"], arrays)
        parts = dict(
            model=model,
            detector=DetectorConfig.from_dict(meta["detector"]),
            classifier=clf,
            class_filter_x=float(meta["class_filter_x"]),
            warmup_samples=int(meta["warmup_samples"]),
            preset=str(meta["preset"]),
            meta=meta.get("info") or {},
            signals=meta.get("signals"),
            ambient=(
                None
                if meta.get("ambient") is None
                else AmbientCompensation.from_dict(meta["ambient"])
            ),
            envelope=(
                None
                if meta.get("envelope") is None
                else ThresholdEnvelope.from_dict(meta["envelope"])
            ),
        )
        compiled = [model.stack_.M, model.stack_.Gt]
        if clf is not None:
            compiled += [clf._M, clf._Gt, clf._b]
        if not all(np.isfinite(m).all() for m in compiled):
            raise ValueError("the networks overflow (non-finite compiled matrices)")
    except (KeyError, ValueError, TypeError, IndexError, OverflowError) as exc:
        raise ModelFileError(
            f"{npz}: inconsistent model file ({type(exc).__name__}: {exc})"
        ) from None
    return parts
