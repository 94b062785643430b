"""Loading the compiled step (numba): from numba's cache without numba's registries (the lean
load, ``kernels._lean_cache_loads``), a cache miss compiled as before, numba's cache class
left as it was. Each load runs in a fresh interpreter, so that what this test session loaded
already does not hide what a load imports."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from diagd.diagnosis import kernels

pytest.importorskip("numba")

# Modules only numba's registries import (``CPUContext.load_additional_registries``).
REGISTRY_ONLY = ("numba.np.random.generator_methods", "numba.typed.typeddict", "numba.np.linalg")

PROBE = """
import json, sys
from diagd.diagnosis import kernels, modelfile
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import Sample
from numba.core import caching

before = caching.Cache.__dict__["load_overload"]
fn = kernels.step_kernel()
samples = [Sample(0.02 * k, k % 16, 60.0 + k % 7, 25.0, 2500.0 + 3 * k, 20.0, 2.0)
           for k in range(60)]
out = {}
for on in (False, True):
    d = Diagnoser(**modelfile.load_parts())
    d.use_compiled(on)
    out[on] = [d.step(s).residuals for s in samples]
print(json.dumps({
    "loaded": fn is not None,
    "failure": kernels.step_failure(),
    "same_steps": bool(fn is not None and all(
        max(abs(x - y) for x, y in zip(a, b)) < 1e-12 for a, b in zip(out[False], out[True]))),
    "restored": caching.Cache.__dict__["load_overload"] is before,
    "hits": 0 if fn is None else sum(fn.stats.cache_hits.values()),
    "modules": sorted(m for m in sys.modules if m.startswith("numba.")),
}))
"""


def _load_in_fresh_process(env: dict[str, str]) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_cache_miss_compiles_and_the_next_load_skips_numbas_registries(tmp_path):
    if kernels.disabled():
        pytest.skip("DIAGD_NO_JIT is set")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))  # empty: compiled first
    first = _load_in_fresh_process(env)
    assert first["loaded"], first["failure"]
    assert first["hits"] == 0  # compiled, with the registries
    assert set(REGISTRY_ONLY) <= set(first["modules"])
    got = _load_in_fresh_process(env)
    assert got["loaded"], got["failure"]
    assert got["hits"] == 1  # from the cache
    assert not set(REGISTRY_ONLY) & set(got["modules"])
    for run in (first, got):
        assert run["same_steps"]  # as the numpy step, within 1e-12
        assert run["restored"]  # numba's cache class as it was


def test_a_failing_lean_load_falls_back_to_numbas_own(monkeypatch):
    """An unexpected error in the lean load: numba loads the code its own way."""
    from numba.core import caching
    from numba.core.runtime import rtsys

    calls = []
    orig = caching.Cache.__dict__["load_overload"]
    monkeypatch.setattr(caching.Cache, "load_overload",
                        lambda self, sig, ctx: calls.append(sig) or "numba's")  # fmt: skip

    def broken(ctx):
        raise RuntimeError("simulated")

    monkeypatch.setattr(rtsys, "initialize", broken)
    with kernels._lean_cache_loads():
        assert caching.Cache.load_overload is not orig
        assert caching.Cache.load_overload(object(), "sig", None) == "numba's"
    assert calls == ["sig"]
