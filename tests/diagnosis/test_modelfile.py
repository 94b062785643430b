"""Model files: round trip, byte-reproducible writes, clear errors for missing/corrupt/foreign files."""

import json
import shutil

import numpy as np
import pytest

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
    assert meta["preset"] == "default" and meta["format_version"] == 1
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
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["dbc_sha256"] = "0" * 64
    js.write_text(json.dumps(meta))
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
    js = p.with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["model"]["u_lags"] = [[1], [1], [1]]  # arrays no longer fit the regressor layout
    js.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="inconsistent model file"):
        load_diagnoser(p)
    meta["format_version"] = 99
    js.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="format version 99"):
        load_diagnoser(p)
