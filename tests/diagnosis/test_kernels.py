"""The compiled kernels (the batch ones through llvmlite, the step through numba) against the
numpy reference: run and step, on both presets.

Equal within 1e-12 (eq. 8 bit for bit), the same detections, isolations and warm-up flags;
through gaps, restarts, held filters and skipped samples. The paper preset's free-running
model amplifies round-off (at places threefold a sample: 1e-16 grows past 1e-12 within 8
samples of a start and to 1e-3 within a few hundred; the numpy path's own step and batch
disagree as much), so there the comparison restarts the model every ``PAPER_SEGMENT`` samples,
with a 2-sample warm-up so that detection is exercised; DIAGD_NO_JIT and a missing numba
give the numpy path (one warning); the compile cache falls back to a user folder; training
never touches the kernels. The kernels are compiled once (their caches) and loaded once per
test session.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from diagd.diagnosis import cachedirs, kernels
from diagd.diagnosis.detect import _eq8_loop
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import FAULTS, Sample
from tests.diagnosis.test_gaps import _samples

pytest.importorskip("numba")
simulate = pytest.importorskip("virtual_ecu.simulate").simulate
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario

TOL = 1e-12
PAPER_SEGMENT = 5  # samples between restarts of the paper preset's model (module docstring)
FIELDS = ("time_s", "map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")


@pytest.fixture(scope="module")
def kern():
    if kernels.disabled():
        pytest.skip("DIAGD_NO_JIT is set")
    ns = kernels.load()
    assert ns is not None, kernels.failure()
    return ns


@pytest.fixture(scope="module")
def paper_run():
    return simulate(load_scenario("paper"))


@pytest.fixture(scope="module")
def presets(paper_run):
    """Both presets: the shipped default model and a paper-preset diagnoser trained as
    ``diagd.build_default_model`` trains (the paper's settings, one healthy run)."""
    from diagd.diagnosis.train import train_diagnoser

    healthy = simulate(dataclasses.replace(load_scenario("healthy"), seed=100))
    p, _ = train_diagnoser([healthy], [(paper_run, paper_run.fault)], preset="paper")
    paper = Diagnoser(p.model, p.detector, p.classifier, class_filter_x=p.class_filter_x,
                      warmup_samples=2, preset="paper")  # fmt: skip
    return {"default": Diagnoser.from_file(), "paper": paper}


def _restarts(preset, n, extra=()):
    if preset != "paper":
        return sorted(extra)
    return sorted({*range(PAPER_SEGMENT, n, PAPER_SEGMENT), *extra})


def test_the_paper_model_amplifies_round_off(presets, paper_run):
    """Why the paper preset is compared in short segments: numpy's own step and batch paths
    (the same recursion, products grouped differently) part within a few hundred samples."""
    d = presets["paper"]
    d.use_compiled(False)
    batch = d.run(paper_run)
    d.reset()
    online = np.array([d.step(s).residuals for s in _samples(_fields(paper_run))[:600]])
    d.use_compiled(None)
    d.reset()
    diff = np.abs(online - batch.residuals[:600]).max(1)
    assert diff[:30].max() < TOL
    assert diff.max() > 1e-6


def _fields(r):
    a = {f: np.asarray(getattr(r, f), dtype=float) for f in FIELDS}
    a["counter"] = np.arange(len(a["time_s"])) % 16
    return a


def _gapped(r):
    """The paper run with every kind of irregularity the step handles: dropped samples (1, 3,
    12, 20, 40 in a row: bridged, counter-decided, time-decided, restart), repeated and
    backward time stamps, non-finite signals, alive-counter glitches on time (a +5 jump, one
    corrupted counter), ECU restarts (a jump to 0 on time; 0 after 15 after a silence)."""
    n = len(r)
    keep = np.ones(n, dtype=bool)
    for a, m in ((700, 1), (1300, 3), (2100, 12), (3150, 20), (3700, 40), (4410, 2), (5000, 7)):
        keep[a : a + m] = False
    a = {f: np.asarray(getattr(r, f), dtype=float).copy() for f in FIELDS}
    a["counter"] = np.arange(n) % 16
    a["time_s"][2500] = a["time_s"][2499]  # a repeated time stamp
    a["time_s"][2600] = a["time_s"][2598]  # one going back
    a["map_kpa"][900] = math.nan  # skipped samples
    a["speed_rpm"][3000] = math.inf
    a["time_s"][3400] = math.nan  # a sample with no time: diagnosed as consecutive
    c = a["counter"]
    c[1600:] = (c[1600:] + 5) % 16  # a +5 glitch on time (the counter goes on from there)
    c[1800] = (c[1800] + 7) % 16  # one corrupted counter
    c[2800:] = (c[2800:] - c[2800]) % 16  # an ECU restart on time
    c[4500:] = (c[4500:] - c[4800] + 16) % 16  # (a glitch) so that 4800 is a 0 after a 15 ...
    a["time_s"][4800:] += 0.1  # ... after a silence: an ECU restart
    return {f: v[keep] for f, v in a.items()}


def _same_batch(v, w):
    for name in ("detected", "fault", "warming_up", "sample"):
        np.testing.assert_array_equal(getattr(v, name), getattr(w, name), err_msg=name)
    for name in ("residuals", "combined", "confidence", "class_outputs", "predicted"):
        np.testing.assert_allclose(getattr(v, name), getattr(w, name), rtol=0, atol=TOL,
                                   err_msg=name)  # fmt: skip


def _same_step(v, w):
    """The same verdict (sample numbers go on across runs: compared by _same_steps)."""
    assert (v.detected, v.fault, v.warming_up) == (w.detected, w.fault, w.warming_up)
    assert math.isnan(v.time_s) == math.isnan(w.time_s)
    np.testing.assert_allclose(v.residuals, w.residuals, rtol=0, atol=TOL)
    np.testing.assert_allclose(v.combined, w.combined, rtol=0, atol=TOL)
    np.testing.assert_allclose(v.confidence, w.confidence, rtol=0, atol=TOL)
    np.testing.assert_allclose(v.class_outputs, w.class_outputs, rtol=0, atol=TOL)


def _same_steps(ref, got):
    assert len(ref) == len(got)
    assert [v.sample - ref[0].sample for v in ref] == [w.sample - got[0].sample for w in got]
    for v, w in zip(ref, got, strict=True):
        _same_step(v, w)


def test_the_gap_constants_are_those_of_gaps():
    """The compiled step repeats diagd.diagnosis.gaps' constants (its docstring: why)."""
    from diagd.diagnosis import gaps, stepkernel

    for name in ("COUNTER_MODULUS", "COUNTER_TRUST_SAMPLES", "FAST_STEP"):
        assert getattr(stepkernel, name) == getattr(gaps, name), name


def test_eq8_kernel_is_bit_identical_to_the_loop(kern):
    x = np.random.default_rng(4).normal(size=(5000, 5))
    for fx in (0.0, 0.5, 0.9, 0.999):
        assert np.array_equal(kern.eq8(x, fx), _eq8_loop(x, fx, 0))
    assert kern.eq8(x[:, 0], 0.9).shape == (5000,)


@pytest.fixture(scope="module")
def ir_exp():
    """llvmmath.emit_exp alone, compiled for this CPU: exp over an array."""
    import ctypes

    import llvmlite.binding as ll
    from llvmlite import ir

    from diagd.diagnosis.llvmmath import at, emit_exp, loop

    dbl, i64 = ir.DoubleType(), ir.IntType(64)
    mod = ir.Module("exp_test")
    f = ir.Function(mod, ir.FunctionType(ir.VoidType(), [dbl.as_pointer(), i64,
                                                         dbl.as_pointer()]), "vexp")  # fmt: skip
    x, n, out = f.args
    b = ir.IRBuilder(f.append_basic_block("entry"))
    loop(b, ir.Constant(i64, 0), n,
         lambda b, i: b.store(emit_exp(mod, b, at(b, x, i)), b.gep(out, [i])), "x")  # fmt: skip
    b.ret_void()
    ll.initialize_native_target()
    ll.initialize_native_asmprinter()
    tm = ll.Target.from_triple(ll.get_process_triple()).create_target_machine(
        cpu=ll.get_host_cpu_name(), features=ll.get_host_cpu_features().flatten(), opt=3
    )
    m = ll.parse_assembly(str(mod))
    engine = ll.create_mcjit_compiler(m, tm)
    engine.finalize_object()
    fn = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p)(
        engine.get_function_address("vexp")
    )

    def vexp(v):
        v = np.ascontiguousarray(v, dtype=float)
        o = np.empty_like(v)
        fn(v.ctypes.data, len(v), o.ctypes.data)
        return o

    vexp.engine = engine  # kept alive with the function
    return vexp


def test_the_kernels_exponential_is_within_an_ulp_of_numpys(kern, ir_exp):
    """llvmmath.emit_exp against numpy's exp: over the whole range, subnormal results, the
    overflow and underflow edges, infinities, NaN and signed zeros."""
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.uniform(-50, 0, 200_000), rng.uniform(-745, 709.7, 200_000),
                        rng.uniform(-1, 1, 100_000), np.arange(-1100, 1100) * np.log(2) / 2])  # fmt: skip
    with np.errstate(over="ignore"):
        ref = np.exp(x)
    got = ir_exp(x)
    normal = np.isfinite(ref) & (ref >= 2.0**-1022)
    ulp = np.abs(got[normal] - ref[normal]) / np.spacing(ref[normal])
    assert ulp.max() <= 1.0
    assert np.mean(ulp == 0) > 0.9
    sub = ~normal & np.isfinite(ref)  # subnormal results: within one subnormal step
    assert np.abs(got[sub] - ref[sub]).max() <= 2.0**-1074 * 2
    edges = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 709.78, 709.79, 710, 1e300,
                      -745.13, -745.2, -1e300, 1e-300, -1e-300])  # fmt: skip
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(ir_exp(edges), np.exp(edges))


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_classifier_kernel_equals_numpy(kern, presets, preset):
    """The classifier and its filter in one loop against predict_raw and eq. 8 (the default
    classifier takes the residuals' direction, the paper's the residuals), from a state."""
    d = presets[preset]
    clf = d.classifier
    rng = np.random.default_rng(12)
    er = rng.normal(0, 0.05, (5000, 3))
    er[100] = 0.0  # a zero residual: the direction's norm floor
    er[200] = [1e-300, 0.0, 0.0]
    co0 = rng.uniform(0, 1, len(FAULTS))
    ref = kern.eq8(clf.predict_raw(er), d.class_filter_x, e0=co0)
    np.testing.assert_allclose(kern.classify(clf, er, d.class_filter_x, co0), ref, rtol=0,
                               atol=TOL)  # fmt: skip
    assert kern.classify(clf, er[:0], d.class_filter_x, co0).shape == (0, len(FAULTS))


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_free_run_kernel_equals_numpy(kern, presets, preset):
    m = presets[preset].model
    us = np.random.default_rng(5).uniform(-0.1, 1.1, (4000, 2))
    ys0 = np.array([0.4, 0.5, 0.6])
    a = m.runner().run_scaled(us, ys0)
    b = m.runner().run_scaled(us, ys0, compiled=kern)
    np.testing.assert_allclose(a, b, rtol=0, atol=TOL)


@pytest.mark.parametrize("preset", ["default", "paper"])
@pytest.mark.parametrize("data", ["paper", "gapped"])
def test_run_compiled_equals_numpy(kern, presets, paper_run, preset, data):
    d = presets[preset]
    a = paper_run if data == "paper" else _gapped(paper_run)
    restarts = _restarts(preset, len(a["time_s"] if data == "gapped" else a), (1000, 4000))
    try:
        d.use_compiled(False)
        ref = d.run(a, restarts=restarts)
        d.use_compiled(True)
        fast = d.run(a, restarts=restarts)
    finally:
        d.use_compiled(None)
    _same_batch(ref, fast)
    if data == "paper" and preset == "default":  # the comparison covered every isolation
        assert set(ref.fault[ref.detected]) >= set(FAULTS)


@pytest.mark.parametrize("preset", ["default", "paper"])
@pytest.mark.parametrize("data", ["paper", "gapped"])
def test_step_compiled_equals_numpy(kern, presets, paper_run, preset, data):
    d = presets[preset]
    a = _fields(paper_run) if data == "paper" else _gapped(paper_run)
    samples = _samples(a)
    cut = set(_restarts(preset, len(samples)))

    def steps():
        d.reset()
        out = []
        for k, s in enumerate(samples):
            if k in cut:
                d.reset()
            out.append(d.step(s))
        return out

    try:
        d.use_compiled(False)
        ref = steps()
        assert d.use_compiled(True)
        fast = steps()
    finally:
        d.use_compiled(None)
        d.reset()
    _same_steps(ref, fast)
    if data == "gapped":  # the run went through holds, restarts and skipped samples
        assert sum(v.warming_up for v in ref) > presets[preset].warmup_samples + 2
    assert any(v.detected for v in ref)


def test_switching_paths_mid_run_carries_the_state(kern, presets, paper_run):
    d = presets["default"]
    samples = _samples(_gapped(paper_run))
    try:
        d.use_compiled(False)
        d.reset()
        ref = [d.step(s) for s in samples]
        d.reset()
        got = []
        for k, s in enumerate(samples):
            if k % 1000 == 500:  # on, off, on ... mid-run, mid-gap-hold alike
                d.use_compiled(k % 2000 == 500)
            got.append(d.step(s))
    finally:
        d.use_compiled(None)
        d.reset()
    _same_steps(ref, got)


def test_set_detector_and_odd_samples_in_the_compiled_step(kern, presets, paper_run):
    d = presets["default"]
    a = {f: v[:400] for f, v in _fields(paper_run).items()}
    samples = _samples(a)
    odd = [
        dataclasses.replace(samples[200], map_kpa=None),  # not a number: skipped
        Sample(str(samples[201].time_s), 9, 101, *dataclasses.astuple(samples[201])[3:]),
        dataclasses.replace(samples[202], counter=None),
    ]
    samples[200:203] = odd
    orig = d.detector
    strict = dataclasses.replace(orig, combined=orig.combined / 4)
    out = {}
    try:
        for on in (False, True):
            d.use_compiled(on)
            d.set_detector(orig)
            d.reset()
            vs = [d.step(s) for s in samples[:300]]
            d.set_detector(strict)
            vs += [d.step(s) for s in samples[300:]]
            out[on] = vs
    finally:
        d.set_detector(orig)
        d.use_compiled(None)
        d.reset()
    _same_steps(out[False], out[True])
    assert out[True][200].warming_up and not out[True][201].warming_up


def test_no_jit_variable_forces_the_numpy_path(kern, presets, paper_run, monkeypatch):
    d = presets["default"]
    ref = d.run(paper_run)
    monkeypatch.setenv("DIAGD_NO_JIT", "1")
    assert kernels.for_batch(10**9) is None and kernels.loaded() is None
    assert d.use_compiled(True) is False
    d.use_compiled(None)
    a = d.run(paper_run)
    d.use_compiled(False)
    b = d.run(paper_run)  # the reference, bit for bit
    d.use_compiled(None)
    assert np.array_equal(a.residuals, b.residuals)
    assert np.array_equal(a.class_outputs, b.class_outputs)
    np.testing.assert_allclose(a.residuals, ref.residuals, rtol=0, atol=TOL)


@pytest.fixture
def fresh_kernels():
    """Forget the loaded kernels for one test, and get them back after it."""
    saved = (kernels._kernels, kernels._failed, kernels._step, kernels._step_failed)
    kernels.forget()
    yield
    kernels._kernels, kernels._failed, kernels._step, kernels._step_failed = saved


def test_missing_llvmlite_falls_back_with_one_warning(fresh_kernels, monkeypatch, caplog,
                                                      presets, paper_run):  # fmt: skip
    monkeypatch.setitem(sys.modules, "llvmlite.binding", None)  # its import raises ImportError
    d = presets["default"]
    with caplog.at_level(logging.WARNING, logger="diagd.diagnosis.kernels"):
        assert kernels.load() is None
        assert kernels.for_batch(10**9) is None
        v = d.run(paper_run)  # the numpy path
    lines = [r for r in caplog.records if r.name == "diagd.diagnosis.kernels"]
    assert len(lines) == 1 and "numpy path" in lines[0].getMessage()
    assert "llvmlite" in kernels.failure()
    assert len(v) == len(paper_run)


def test_missing_numba_leaves_the_step_on_numpy_with_one_warning(fresh_kernels, monkeypatch,
                                                                 caplog, presets):  # fmt: skip
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba raises ImportError
    d = presets["default"]
    with caplog.at_level(logging.WARNING, logger="diagd.diagnosis.kernels"):
        assert d.use_compiled(True) is False
        assert kernels.step_kernel() is None
        d.use_compiled(None)
        assert kernels.load() is not None  # the batch kernels do not need numba
    lines = [r for r in caplog.records if r.name == "diagd.diagnosis.kernels"]
    assert len(lines) == 1 and "numpy" in lines[0].getMessage()
    assert "numba" in kernels.step_failure()


def test_a_broken_kernel_falls_back_with_one_warning(fresh_kernels, monkeypatch, caplog):
    def broken():
        raise RuntimeError("LLVM ERROR: simulated")

    monkeypatch.setattr(kernels, "_batch_kernels", broken)
    with caplog.at_level(logging.WARNING, logger="diagd.diagnosis.kernels"):
        assert kernels.load() is None and kernels.load() is None
    assert len(caplog.records) == 1 and "simulated" in caplog.records[0].getMessage()


def test_a_kernel_that_computes_wrong_is_not_used(fresh_kernels, monkeypatch, caplog):
    real = kernels._batch_kernels

    def wrong():
        ns = real()
        ns.eq8 = lambda x, fx, e0=None: np.zeros(np.shape(x))
        return ns

    monkeypatch.setattr(kernels, "_batch_kernels", wrong)
    with caplog.at_level(logging.WARNING, logger="diagd.diagnosis.kernels"):
        assert kernels.load() is None
    assert "eq8 kernel gives" in kernels.failure()


def test_cache_folder_falls_back_to_the_user_cache_when_read_only(tmp_path, monkeypatch):
    # cache_dir sets NUMBA_CACHE_DIR itself: recorded first, so that the undo puts back the
    # environment as it was before the test, not the folder this test made
    monkeypatch.setenv("NUMBA_CACHE_DIR", "set-by-this-test")
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    pkg = tmp_path / "site-packages" / "diagd" / "diagnosis"
    pkg.mkdir(parents=True)
    assert kernels.cache_dir(pkg) is None  # writable: numba's own __pycache__ next to it
    monkeypatch.setattr(cachedirs, "writable", lambda folder: folder != pkg / "__pycache__")
    want = tmp_path / "xdg" / "diagd" / "numba"
    assert kernels.cache_dir(pkg) == want
    assert kernels.os.environ["NUMBA_CACHE_DIR"] == str(want)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert kernels.cache_dir(pkg) == tmp_path / "mine"  # the user's choice wins


def test_the_read_only_test_leaves_the_environment_as_it_was():
    assert "xdg" not in os.environ.get("NUMBA_CACHE_DIR", "")  # runs after the one above


def test_a_read_only_file_system_is_not_writable(tmp_path):
    assert cachedirs.writable(tmp_path / "new")
    if sys.platform.startswith("linux"):
        assert not cachedirs.writable(Path("/proc/diagd-probe"))


def test_training_never_uses_the_kernels(monkeypatch, paper_run):
    from diagd.diagnosis.train import train_diagnoser

    def refuse(*a, **k):
        raise AssertionError("training used the compiled kernels")

    monkeypatch.setattr(kernels, "load", refuse)
    monkeypatch.setattr(kernels, "for_batch", refuse)
    healthy = simulate(dataclasses.replace(load_scenario("healthy"), seed=100, samples=1500))
    d, _ = train_diagnoser([healthy], [(paper_run, paper_run.fault)], preset="default")
    assert d.classifier is not None


def _chunked(d, a, cuts, restarts=()):
    """run(resume=True) over a cut into pieces at ``cuts`` (restarts: indices in a)."""
    d.reset()
    bounds = [0, *cuts, len(a["time_s"])]
    parts = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        piece = {k: v[lo:hi] for k, v in a.items()}
        rs = [r - lo for r in restarts if lo <= r < hi]
        parts.append(d.run(piece, restarts=rs, resume=True))
    d.reset()
    return {k: np.concatenate([getattr(p, k) for p in parts]) for k in vars(parts[0])}


@pytest.mark.parametrize("compiled", [False, True])
def test_run_in_chunks_is_run_at_once(kern, presets, paper_run, compiled):
    """The decisions (detected, fault, warm-up) exactly; the model, the residual filters and
    the classifier's outputs to 1e-12 (numpy's SIMD sums and the matrix products round in an
    order that depends on the batch's length and alignment: 1e-17 apart on an AMD EPYC). Cut mid-warm-up, just after and inside bridged gaps, inside a filter hold, at a
    skipped sample, at a restart, between two single samples, mid-fault."""
    d = presets["default"]
    a = _gapped(paper_run)
    n = len(a["time_s"])
    t = a["time_s"]
    after_gap = [int(k) for k in np.flatnonzero(np.diff(t) > 0.03)[:6] + 1]
    cuts = sorted({1, 2, 77, 150, 151, 898, 899, 900, 1000, *after_gap,
                   *(g + 2 for g in after_gap), 3300, 4003, n - 1})  # fmt: skip
    restarts = [1000, 4000]
    try:
        d.use_compiled(compiled)
        whole = d.run(a, restarts=restarts)
        parts = _chunked(d, a, cuts, restarts)
        # and one piece a sample, through the holds and restarts of the first 1,400
        short = {k: v[:1400] for k, v in a.items()}
        ones = _chunked(d, short, list(range(1, 1400)), [1000])
        ref = d.run(short, restarts=[1000])
    finally:
        d.use_compiled(None)
    for k in ("detected", "fault", "warming_up"):
        np.testing.assert_array_equal(parts[k], getattr(whole, k), err_msg=k)
        np.testing.assert_array_equal(ones[k], getattr(ref, k), err_msg=f"ones {k}")
    for k in ("residuals", "combined", "predicted"):
        tol = {"rtol": 0, "atol": 1e-12}
        np.testing.assert_allclose(parts[k], getattr(whole, k), err_msg=k, **tol)
        np.testing.assert_allclose(ones[k], getattr(ref, k), err_msg=f"ones {k}", **tol)
    for k in ("class_outputs", "confidence"):  # BLAS sums these in a length-dependent order
        np.testing.assert_allclose(parts[k], getattr(whole, k), rtol=0, atol=TOL, err_msg=k)
        np.testing.assert_allclose(ones[k], getattr(ref, k), rtol=0, atol=TOL, err_msg=k)
    assert set(whole.fault[whole.detected]) >= {"map_sensor"}


def test_run_resume_goes_on_from_steps(kern, presets, paper_run):
    """step over the first samples, run(resume=True) over the rest: the verdicts of stepping
    through all of them."""
    d = presets["default"]
    a = _gapped(paper_run)
    samples = _samples(a)
    d.use_compiled(False)
    d.reset()
    ref = [d.step(s) for s in samples]
    d.reset()
    head = [d.step(s) for s in samples[:2110]]  # inside the 12-sample gap's hold
    tail = d.run({k: v[2110:] for k, v in a.items()}, resume=True)
    d.reset()
    for k in range(2110, len(samples)):
        v, w = ref[k], tail.verdict(k - 2110)
        assert (v.detected, v.fault, v.warming_up) == (w.detected, w.fault, w.warming_up), k
        np.testing.assert_allclose(v.residuals, w.residuals, rtol=0, atol=TOL)
        np.testing.assert_allclose(v.class_outputs, w.class_outputs, rtol=0, atol=TOL)
    _same_steps(ref[:2110], head)


def test_the_compiled_steps_verdict_maker_builds_the_same_verdict():
    from diagd.diagnosis.pipeline import _new_verdict
    from diagd.schema import Verdict

    kw = dict(sample=7, time_s=0.14, residuals=(0.1, -0.2, 0.3), combined=0.37, detected=True,
              fault="air_leak", confidence=0.8, class_outputs=(0.0, 0.1, 0.0, 0.0, 0.8),
              warming_up=False)  # fmt: skip
    made = _new_verdict(*kw.values())
    assert type(made) is Verdict and made == Verdict(**kw) and hash(made) == hash(Verdict(**kw))
    assert repr(made) == repr(Verdict(**kw))
    with pytest.raises(AttributeError):  # as frozen as the dataclass's own
        made.fault = "none"
    import dataclasses

    from diagd.schema import slots_constructor

    @dataclasses.dataclass(frozen=True)
    class Plain:  # no slots: nothing to set them through, the class itself is the constructor
        a: int

    assert slots_constructor(Plain) is Plain
