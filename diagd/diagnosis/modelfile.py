"""Model files: the arrays in a numpy ``.npz``, the settings beside it in a ``.json``.

``MODEL.npz`` holds the networks' centres, widths and weights; ``MODEL.json`` holds the metadata:
format version, diagd version, preset, scaling, model/classifier settings, detector thresholds
and filter constants, the SHA-256 of the DBC the model was trained for and of the ``.npz``.
The ``.npz`` is written with fixed zip timestamps so a rebuild from the same data is
byte-identical. Anything missing, corrupt or made for another DBC raises ``ModelFileError`` with
a one-line message naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from diagd import __version__
from diagd.diagnosis.classify import FaultClassifier
from diagd.diagnosis.detect import DetectorConfig
from diagd.diagnosis.model import EngineModel, ModelConfig, Scaling
from diagd.errors import DbcError, DiagdError
from diagd.resources import dbc_sha256, default_model_path

FORMAT = "diagd-model"
FORMAT_VERSION = 1


class ModelFileError(DiagdError):
    """A model file is missing, unreadable, inconsistent or made for another DBC."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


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
    """Write ``path`` (.npz) and its .json; returns the .npz path."""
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
    }
    npz.parent.mkdir(parents=True, exist_ok=True)
    npz.write_bytes(data)
    js.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return npz


def load_parts(path: str | Path | None = None, dbc_path: str | Path | None = None) -> dict:
    """Read a model file pair (default: the shipped model) into ``Diagnoser`` keyword arguments.

    ``Diagnoser.from_file`` builds the diagnoser from them, so this module needs no import of the
    pipeline above it.

    :raises ModelFileError: missing, unreadable, inconsistent, or made for another DBC."""

    npz, js = _paths(path if path is not None else default_model_path())
    for p in (npz, js):
        if not p.is_file():
            raise ModelFileError(f"model file not found: {p}")
    try:
        meta = json.loads(js.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{js}: not a readable JSON model description ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{js}: not a diagd model description (no format {FORMAT!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{js}: model format version {meta.get('format_version')!r}, this diagd reads {FORMAT_VERSION}"
        )
    try:
        want = dbc_sha256(dbc_path)
    except (DbcError, OSError) as exc:
        raise ModelFileError(f"cannot hash the DBC to check {js} against: {exc}") from None
    if meta.get("dbc_sha256") != want:
        raise ModelFileError(
            f"{js}: made for another DBC (sha256 {str(meta.get('dbc_sha256'))[:12]}..., "
            f"this one is {want[:12]}...); retrain with `diagd train`"
        )
    try:
        data = npz.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"{npz}: cannot read ({exc})") from None
    if hashlib.sha256(data).hexdigest() != meta.get("npz_sha256"):
        raise ModelFileError(f"{npz}: corrupt or does not belong to {js.name} (checksum mismatch)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        model = EngineModel.from_state(
            ModelConfig.from_dict(meta["model"]), Scaling.from_dict(meta["scaling"]), arrays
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
        )
    except (KeyError, ValueError, TypeError, IndexError, zipfile.BadZipFile, OSError) as exc:
        raise ModelFileError(
            f"{npz}: inconsistent model file ({type(exc).__name__}: {exc})"
        ) from None
    return parts
