"""The trace's bulk text (numpy, no format call per value; the compiled kernel of
``diagd.diagnosis.llvmtext``) is byte for byte Python's format()."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from diagd.diagnosis import kernels
from diagd.runtime import trace
from diagd.runtime.trace import TraceWriter, table_text
from diagd.schema import Sample, Verdict


def _compiled(columns):
    ns = kernels.load()
    assert ns is not None, kernels.failure()
    return ns.table_bytes(columns).decode("ascii")


@pytest.fixture(params=["numpy", "compiled"])
def text(request):
    """Each way of making the text: the numpy reference, the compiled kernel."""
    if request.param == "numpy":
        return table_text
    if kernels.disabled():
        pytest.skip("DIAGD_NO_JIT is set")
    return _compiled


EDGES = [
    0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 1e-5, 1e-4, 9.999995e-5, 0.1, 0.5,
    1.5, 2.5, 999999.5, 999999.4, 123456.5, 99999.95, 9.9999950000001, 1e5, 1e6, 1e16, 1e25,
    1e-15, 9.99999e-16, 1e100, 1e-100, 5e-324, 1.7976931348623157e308, 0.000123456789,
    -0.00049999995, 4503599627370495.5, 2.0**52, 2.0**53 + 2, 1700000000.0000005,
    1700000000.123456, -1e-7,
]  # fmt: skip


def _values(n=40_000, seed=0):
    rng = np.random.default_rng(seed)
    bits = np.frombuffer(rng.integers(0, 2**63, n, dtype=np.uint64).tobytes(), np.float64)
    return np.concatenate([
        np.array(EDGES),
        rng.normal(size=n) * 10.0 ** rng.integers(-18, 28, n),
        rng.uniform(-1, 1, n),
        bits,  # any double at all
        np.round(rng.uniform(0, 2e9, n), 6),  # candump time stamps
        np.arange(-3000, 3000) / 128.0,  # exact binary fractions: ties at every spec
        np.arange(n) * 0.02,
    ])  # fmt: skip


@pytest.mark.parametrize("spec", [".6g", ".6f", ".4f"])
def test_floats_as_python_formats_them(spec, text):
    x = _values()
    got = text([(x, spec)]).split("\n")[:-1]
    want = [format(v, spec) for v in x.tolist()]
    bad = [(v, g, w) for v, g, w in zip(x.tolist(), got, want, strict=True) if g != w]
    assert not bad, bad[:10]


def test_integers_strings_and_rows(text):
    k = np.array([0, 7, -12, 123456789012, 10**18, -(10**18), 9])
    names = np.array(
        ["none", "map_sensor", "none", "air_leak", "injector", "", "none"], dtype=object
    )
    x = np.array([0.5, -1e-9, math.nan, 1e7, 3.25, -0.0, 1e-300])  # 1e-300: left to Python
    got = text([(k, "d"), (names, "s"), (x, ".6g"), (x, ".4f"), (names, "s")])
    want = "".join(
        f"{a},{b},{c:.6g},{c:.4f},{b}\n"
        for a, b, c in zip(k.tolist(), names, x.tolist(), strict=True)
    )
    assert got == want


def test_compiled_text_leaves_many_values_to_python(monkeypatch):
    """More values than the kernel notes in one call (SLOW_CAP): it is called again with room."""
    if kernels.disabled():
        pytest.skip("DIAGD_NO_JIT is set")
    from diagd.diagnosis import llvmtext

    monkeypatch.setattr(llvmtext, "SLOW_CAP", 3)
    x = np.array([1e-300, 2.5e-301, 1e30, 0.1, 1e-320, 7e40, 1e26, 3.0])
    got = _compiled([(x, ".6g"), (np.arange(8), "d"), (x * 1e-10, ".6g")])
    want = "".join(f"{v:.6g},{k},{v * 1e-10:.6g}\n" for k, v in enumerate(x.tolist()))
    assert got == want


@pytest.mark.parametrize("way", ["numpy", "compiled"])
def test_write_arrays_is_write_row_by_row(tmp_path, monkeypatch, way):
    if way == "compiled":
        if kernels.disabled():
            pytest.skip("DIAGD_NO_JIT is set")
        assert kernels.load() is not None
    else:
        monkeypatch.setattr(trace.kernels, "loaded", lambda: None)
    rng = np.random.default_rng(1)
    n = 3000
    t = 1.7e9 + np.cumsum(rng.uniform(0.0, 0.04, n))
    t[100] = t[99] - 0.3  # a reordered frame: elapsed goes back (negative near the start)
    res = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-8, 2, (n, 1))
    res[5] = [0.0, -0.0, math.nan]
    v = SimpleNamespace(
        residuals=res,
        combined=np.sqrt((res * res).sum(1)),
        detected=rng.random(n) < 0.3,
        fault=np.array(rng.choice(["none", "speed_sensor", "mat_sensor"], n), dtype=object),
        confidence=rng.random(n),
    )
    for spans in ((7000.0, 80.0, 60.0), None):
        a, b = TraceWriter(tmp_path / "a.csv", spans=spans), TraceWriter(tmp_path / "b.csv", spans)
        a.set_origin(float(t[200]))
        b.set_origin(float(t[200]))
        a.write_arrays(t, v, stop=1234)
        a.write_arrays(t[1234:], SimpleNamespace(**{k: x[1234:] for k, x in vars(v).items()}))
        for k in range(n):
            r = res[k]
            b.write(
                Sample(float(t[k]), 0, 0.0, 0.0, 0.0, 0.0, 0.0),
                Verdict(k, float(t[k]), (float(r[0]), float(r[1]), float(r[2])),
                        float(v.combined[k]), bool(v.detected[k]), str(v.fault[k]),
                        float(v.confidence[k])),
            )  # fmt: skip
        a.close()
        b.close()
        assert a.rows == b.rows == n
        assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
