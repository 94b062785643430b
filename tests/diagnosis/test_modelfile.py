"""Model files: round trip, byte-reproducible writes, clear errors for missing/corrupt/foreign files,
and every hostile edit of a copy of the shipped model refused with one line naming file and key."""

import hashlib
import io
import json
import math
import re
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from diagd.diagnosis import modelfile
from diagd.diagnosis.modelfile import ModelFileError
from diagd.diagnosis.pipeline import Diagnoser
from diagd.resources import default_model_path

load_diagnoser = Diagnoser.from_file


@pytest.fixture(scope="module")
def shipped():
    return Diagnoser.from_file()


def _inputs(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "time_s": np.arange(n) * 0.02,
        "throttle_deg": np.repeat(rng.uniform(20, 60, n // 40), 40),
        "fuel_gps": np.repeat(rng.uniform(1, 3, n // 40), 40),
        "speed_rpm": 4000 + 50 * rng.normal(size=n),
        "map_kpa": 60 + rng.normal(size=n),
        "mat_degc": 25 + rng.normal(size=n),
    }


def test_shipped_default_model_loads_with_metadata(shipped):
    meta = json.loads(default_model_path().with_suffix(".json").read_text())
    assert meta["preset"] == "default" and meta["format_version"] == modelfile.FORMAT_VERSION == 3
    assert meta["signals"] is None  # engine.dbc's map
    assert meta["json_sha256"] == modelfile.json_sha256(meta)
    assert shipped.preset == "default" and shipped.classifier is not None
    assert meta["detector"]["hi"] == list(shipped.detector.hi)
    assert meta["scaling"]["y_lo"] == list(shipped.model.scaling_.y_lo)


def test_save_load_round_trip_is_exact_and_byte_reproducible(shipped, tmp_path):
    a = shipped.save(tmp_path / "m1.npz")
    b = shipped.save(tmp_path / "m2")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() == default_model_path().read_bytes()
    again = load_diagnoser(a)
    x = _inputs()
    va, vb = shipped.run(x), again.run(x)
    np.testing.assert_array_equal(va.residuals, vb.residuals)
    np.testing.assert_array_equal(va.class_outputs, vb.class_outputs)
    assert again.detector == shipped.detector


def _copy(tmp_path):
    src = default_model_path()
    dst = tmp_path / "m.npz"
    shutil.copy(src, dst)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def test_missing_files(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        load_diagnoser(tmp_path / "nope.npz")
    p = _copy(tmp_path)
    p.with_suffix(".json").unlink()
    with pytest.raises(ModelFileError, match=r"not found: .*m\.json"):
        load_diagnoser(p)


def test_corrupt_npz_is_caught_by_its_checksum(tmp_path):
    p = _copy(tmp_path)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="corrupt"):
        load_diagnoser(p)


def test_corrupt_or_foreign_json(tmp_path):
    p = _copy(tmp_path)
    js = p.with_suffix(".json")
    js.write_text("{not json")
    with pytest.raises(ModelFileError, match="not a readable JSON"):
        load_diagnoser(p)
    js.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ModelFileError, match="not a diagd model"):
        load_diagnoser(p)


def test_model_for_another_dbc_is_refused(tmp_path):
    p = _copy(tmp_path)
    _edit(p, lambda m: m.update(dbc_sha256="0" * 64))
    with pytest.raises(ModelFileError, match="another DBC"):
        load_diagnoser(p)
    # and against another DBC file given explicitly
    from diagd.can.dbc import default_dbc_path

    other = tmp_path / "other.dbc"
    other.write_text(default_dbc_path().read_text() + "\n")
    with pytest.raises(ModelFileError, match="another DBC"):
        load_diagnoser(_copy(tmp_path), dbc_path=other)


def test_inconsistent_metadata_is_one_clear_error(tmp_path):
    p = _copy(tmp_path)
    # arrays no longer fit the regressor layout: net1 sees 8 columns, its centres have 10
    _edit(p, lambda m: m["model"].update(u_lags=[[1, 2], [1], [1]]))
    with pytest.raises(ModelFileError, match=r"model\.net1\.W: shape \(23, 1\)"):
        load_diagnoser(p)
    _edit(p, lambda m: m.update(format_version=99))
    with pytest.raises(ModelFileError, match="format version 99"):
        load_diagnoser(p)


# --------------------------------------------------------------------------- hostile files


def _rehash(meta):
    if meta.get("format_version", 1) >= 2:
        try:
            meta["json_sha256"] = modelfile.json_sha256(meta)
        except ValueError:  # NaN/inf: no canonical form; the loader names the key instead
            pass
    return meta


def _edit(p, change, rehash=True):
    """Apply ``change(meta)`` to the .json (checksum recomputed unless ``rehash`` is False)."""
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    change(meta)
    js.write_text(json.dumps(_rehash(meta) if rehash else meta, indent=2))


def _edit_arrays(p, change):
    """Apply ``change(arrays)`` to the .npz and record its new checksum in the .json."""
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    data = modelfile._npz_bytes(arrays)
    p.write_bytes(data)
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))


def _refused(p, *words):
    """Loading fails with one ModelFileError line naming the file and each of ``words``."""
    with pytest.raises(ModelFileError) as e:
        load_diagnoser(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p.with_suffix("")) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def test_format_2_checksum_catches_a_hand_edit(tmp_path):
    p = _copy(tmp_path)
    _edit(p, lambda m: m.update(warmup_samples=0), rehash=False)
    _refused(p, "m.json", "json_sha256")


def test_format_1_file_loads_and_runs_like_format_2(shipped, tmp_path):
    p = _copy(tmp_path)

    def to_v1(m):
        m["format_version"] = 1
        del m["json_sha256"]

    _edit(p, to_v1)
    old = load_diagnoser(p)
    x = _inputs()
    np.testing.assert_array_equal(old.run(x).residuals, shipped.run(x).residuals)
    assert old.warmup_samples == shipped.warmup_samples
    # and is checked the same way otherwise
    _edit(p, lambda m: m.update(warmup_samples=-1))
    _refused(p, "warmup_samples")
    _edit(p, lambda m: m.update(json_sha256="0" * 64, warmup_samples=150))  # v1 has none
    _refused(p, "json_sha256", "unknown key")


def test_format_2_file_without_signal_map_loads_like_format_3(shipped, tmp_path):
    p = _copy(tmp_path)

    def to_v2(m):
        m["format_version"] = 2
        del m["signals"]

    _edit(p, to_v2)
    old = load_diagnoser(p)
    x = _inputs()
    np.testing.assert_array_equal(old.run(x).residuals, shipped.run(x).residuals)
    assert old.signals is None
    _edit(p, lambda m: m.update(signals=[1, 2]))
    _refused(p, "signals", "signal map")


@pytest.mark.parametrize(
    "key, change",
    [
        ("warmup_samples", lambda m: m.update(warmup_samples=-1)),
        ("warmup_samples", lambda m: m.update(warmup_samples=100_001)),
        ("warmup_samples", lambda m: m.update(warmup_samples=True)),
        ("warmup_samples", lambda m: m.update(warmup_samples=1.5)),
        ("warmup_samples", lambda m: m.update(warmup_samples="150")),
        ("warmup_samples", lambda m: m.update(warmup_samples=10**4000)),
        ("warmup_samples", lambda m: m.pop("warmup_samples")),
        ("detector.filter_x", lambda m: m["detector"].update(filter_x=math.nan)),
        ("detector.filter_x", lambda m: m["detector"].update(filter_x=1.0)),
        ("detector.filter_x", lambda m: m["detector"].update(filter_x=-0.1)),
        ("class_filter_x", lambda m: m.update(class_filter_x=math.nan)),
        ("detector.combined", lambda m: m["detector"].update(combined=0.0)),
        ("detector.combined", lambda m: m["detector"].update(combined=math.inf)),
        ("detector.hi[1]", lambda m: m["detector"]["hi"].__setitem__(1, -0.1)),
        ("detector.lo", lambda m: m["detector"].update(lo=[0.1, 0.1])),
        ("detector.lo[2]", lambda m: m["detector"]["lo"].__setitem__(2, None)),
        ("detector.extra", lambda m: m["detector"].update(extra=1)),
        ("classifier.threshold", lambda m: m["classifier"].update(threshold=0.0)),
        ("classifier.n_centres", lambda m: m["classifier"].update(n_centres=5000)),
        ("classifier.inputs", lambda m: m["classifier"].update(inputs="magic")),
        ("classifier.input_scale[0]", lambda m: m["classifier"]["input_scale"].__setitem__(0, 0)),
        ("model.n_centres", lambda m: m["model"].update(n_centres=10**6)),
        ("model.n_centres", lambda m: m["model"].update(n_centres=0)),
        ("model.u_lags[0][0]", lambda m: m["model"]["u_lags"][0].__setitem__(0, -1)),
        ("model.y_lags[2][0]", lambda m: m["model"]["y_lags"][2].__setitem__(0, 10**9)),
        ("model.y_lags[1]", lambda m: m["model"]["y_lags"].__setitem__(1, [1, 1])),
        ("model.mu", lambda m: m["model"].update(mu=0)),
        ("model.form", lambda m: m["model"].update(form=None)),
        ("model.shared", lambda m: m["model"].update(shared=1)),
        ("scaling.y_hi[0]", lambda m: m["scaling"]["y_hi"].__setitem__(0, m["scaling"]["y_lo"][0])),
        ("scaling.u_lo[1]", lambda m: m["scaling"]["u_lo"].__setitem__(1, -math.inf)),
        ("scaling.u_lo", lambda m: m["scaling"].update(u_lo="x")),
        ("info.sample_time_s", lambda m: m["info"].update(sample_time_s=0)),
        ("info.note[1]", lambda m: m["info"].update(note=[1, math.nan])),
        ("preset", lambda m: m.update(preset=["default"])),
        ("npz_sha256", lambda m: m.update(npz_sha256=None)),
        ("surprise", lambda m: m.update(surprise=1)),
    ],
)
def test_every_setting_is_checked(tmp_path, key, change):
    p = _copy(tmp_path)
    _edit(p, change)
    _refused(p, "m.json", key + ":")


def test_warmup_1e999_and_nan_tokens_in_the_text(tmp_path):
    p = _copy(tmp_path)
    js = p.with_suffix(".json")
    text = js.read_text()
    js.write_text(text.replace('"warmup_samples": 150', '"warmup_samples": 1e999'))
    _refused(p, "warmup_samples", "not a finite number")
    js.write_text(text.replace('"filter_x": 0.9', '"filter_x": NaN'))
    _refused(p, "detector.filter_x", "not a finite number")
    js.write_text(re.sub(r'"combined": [0-9.e-]+', '"combined": -Infinity', text))
    _refused(p, "detector.combined", "not a finite number")


def test_deep_nesting_and_oversized_json_are_clean_errors(tmp_path):
    p = _copy(tmp_path)
    js = p.with_suffix(".json")
    text = js.read_text()
    deep = "[" * 200_000 + "]" * 200_000
    js.write_text(text.replace('"built_by"', f'"deep": {deep}, "built_by"'))
    _refused(p, "nested 200002 levels deep")
    js.write_text(
        text.replace(
            '"built_by"',
            '"deep": [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]], "built_by"',
        )
    )
    _refused(p, "nested 34 levels deep, at most 32")
    # brackets inside strings are text, not nesting
    js.write_text(text)
    _edit(p, lambda m: m["info"].update(note="[" * 1000))
    assert load_diagnoser(p).meta["note"] == "[" * 1000
    js.write_text(text.replace('"built_by"', f'"pad": "{"x" * (1 << 20)}", "built_by"'))
    _refused(p, "more than 1048576 bytes")
    js.write_text("{" * 100_000)  # unreadable anyway: still one line, no RecursionError
    _refused(p, "nested")


@pytest.mark.parametrize(
    "name, words, change",
    [
        (
            "nan weight",
            ("model.net0.W", "NaN"),
            lambda a: a["model.net0.W"].__setitem__((0, 0), np.nan),
        ),
        (
            "inf centre",
            ("classifier.centres", "NaN or inf"),
            lambda a: a["classifier.centres"].__setitem__((3, 1), np.inf),
        ),
        (
            "nan width",
            ("model.net2.widths",),
            lambda a: a["model.net2.widths"].__setitem__(0, np.nan),
        ),
        (
            "zero width",
            ("classifier.widths", "widths must be in"),
            lambda a: a["classifier.widths"].__setitem__(0, 0.0),
        ),
        (
            "huge weight",
            ("model.net1.W", "beyond"),
            lambda a: a["model.net1.W"].__setitem__((0, 0), 1e300),
        ),
        (
            "(1000, 1) W",
            ("model.net0.W", "shape (1000, 1)"),
            lambda a: a.update({"model.net0.W": np.zeros((1000, 1))}),
        ),
        (
            "(1000, 1) widths",
            ("model.net0.widths", "shape (1000, 1)"),
            lambda a: a.update({"model.net0.widths": np.ones((1000, 1))}),
        ),
        (
            "one node less",
            ("model.net0", "11 nodes"),
            lambda a: a.update({"model.net0.widths": a["model.net0.widths"][:11]}),
        ),
        (
            "classifier outputs",
            ("classifier.W", "shape (50, 4)"),
            lambda a: a.update({"classifier.W": a["classifier.W"][:, :4]}),
        ),
        (
            "int dtype",
            ("model.net0.widths", "dtype <i8"),
            lambda a: a.update({"model.net0.widths": np.ones(12, dtype=np.int64)}),
        ),
        (
            "extra array",
            ("model.net3.W", "do not call for"),
            lambda a: a.update({"model.net3.W": np.zeros((3, 1))}),
        ),
        ("missing array", ("classifier.W", "missing"), lambda a: a.pop("classifier.W")),
    ],
)
def test_every_array_is_checked(tmp_path, name, words, change):
    p = _copy(tmp_path)
    _edit_arrays(p, change)
    _refused(p, "m.npz", *words)


def _bomb_npz(p, nodes):
    """The shipped model with a classifier of ``nodes`` zero nodes, streamed: ~1 KB per MB."""
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("classifier.")}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k, a in arrays.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, a)
            zf.writestr(k + ".npy", b.getvalue())
        for k, shape, v in (
            ("centres", (nodes, 3), 0.0),
            ("widths", (nodes,), 1.0),
            ("W", (nodes, 5), 0.0),
        ):
            with zf.open(f"classifier.{k}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(
                    f, {"descr": "<f8", "fortran_order": False, "shape": shape}
                )
                chunk = np.full(1 << 17, v).tobytes()
                for _ in range(int(np.prod(shape)) // (1 << 17)):
                    f.write(chunk)
    data = buf.getvalue()
    p.write_bytes(data)
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))
    return len(data)


def test_oversized_arrays_refused_before_decompressing(tmp_path):
    p = _copy(tmp_path)
    size = _bomb_npz(p, 1 << 19)  # 512 Ki nodes: 36 MiB of arrays in a ~40 KB npz
    assert size < 1 << 17
    code = (
        "import resource, sys\n"
        "from diagd.diagnosis.pipeline import Diagnoser\n"
        "from diagd.diagnosis.modelfile import ModelFileError\n"
        "r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"
        f"    Diagnoser.from_file({str(p)!r})\n"
        "except ModelFileError as exc:\n"
        "    print(exc)\n"
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - r0) // 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    msg, grew_mib = out.stdout.splitlines()
    assert "classifier.centres: shape (524288, 3)" in msg, msg
    assert int(grew_mib) < 20, out.stdout


def test_npz_header_shape_is_checked_before_reading_the_data(tmp_path):
    p = _copy(tmp_path)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k, a in arrays.items():
            b = io.BytesIO()
            if k == "model.net0.widths":  # header says 10**12 nodes, 96 bytes of data follow
                np.lib.format.write_array_header_1_0(
                    b, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)}
                )
                b.write(a.tobytes())
            else:
                np.lib.format.write_array(b, a)
            zf.writestr(k + ".npy", b.getvalue())
    data = buf.getvalue()
    p.write_bytes(data)
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))
    _refused(p, "model.net0.widths", "shape (1000000000000,)")


def test_not_a_zip_is_one_clear_error(tmp_path):
    p = _copy(tmp_path)
    data = b"PK\x03\x04 not really a zip"
    p.write_bytes(data)
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))
    _refused(p, "not a readable model archive")


def test_refused_on_save_what_would_not_load(shipped, tmp_path):
    import copy

    d = copy.copy(shipped)
    d.warmup_samples = -5
    with pytest.raises(ModelFileError, match="warmup_samples"):
        d.save(tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()


def test_cli_prints_one_line_and_exits_2(tmp_path):
    p = _copy(tmp_path)
    _edit_arrays(p, lambda a: a["model.net0.W"].__setitem__((0, 0), np.nan))
    log = tmp_path / "one.log"
    log.write_text("(1.000000) vcan0 123#00\n")
    out = subprocess.run(
        [sys.executable, "-m", "diagd", "replay", str(log), "--model", str(p)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert "m.npz" in out.stderr and "model.net0.W" in out.stderr


def test_npz_larger_than_its_settings_allow_or_with_many_members(tmp_path):
    p = _copy(tmp_path)
    data = p.read_bytes() + bytes(200_000)  # 200 KB more than 12 + 50-node networks can take
    p.write_bytes(data)
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))
    _refused(p, "m.npz", "too large for a model file")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k in range(1000):  # the zip directory is counted before it is read
            zf.writestr(f"a{k}.npy", b"")
    p.write_bytes(data := buf.getvalue())
    _edit(p, lambda m: m.update(npz_sha256=hashlib.sha256(data).hexdigest()))
    _refused(p, "m.npz", "1000 members, a model has at most 16")
