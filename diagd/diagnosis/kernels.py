"""Compiled per-sample recursions: the free-running model, eq. 8 and the classifier for batches
(LLVM IR through llvmlite, ``llvmkernels``), the online step (numba, ``stepkernel``).

The numpy code in ``model.py``, ``detect.py``, ``classify.py`` and ``pipeline.py`` is the
reference; these kernels compute the same recursions in compiled loops (equal to within
round-off, ~1e-15; eq. 8 bit for bit) and are used only where they pay: ``Diagnoser.run`` on
``BATCH_MIN_SAMPLES`` samples or more (below that, loading them costs more than it saves) or
once the kernels are loaded anyway, and ``Diagnoser.step`` after ``use_compiled()``.
Training never uses them, so a model file rebuilds byte for byte with or without them.

:func:`load` imports llvmlite and compiles the batch kernels (first run: about 0.2 s) or reads
their object code from ``llvmkernels``' cache, and runs each on a tiny input. :func:`step_kernel`
imports numba and compiles the step (first run: seconds) or loads it from numba's cache
(``cache=True``: next to this file, or, where the package folder is read-only,
``$NUMBA_CACHE_DIR`` or ``$XDG_CACHE_HOME/diagd/numba``; from the cache without numba's
registries, which only compiling needs). ``DIAGD_NO_JIT=1`` forces the numpy path; a missing or
broken llvmlite or numba gives the numpy path with one warning line.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import types
from pathlib import Path
from typing import Any

import numpy as np

from diagd.diagnosis import cachedirs
from diagd.lazylog import LazyLogger

log = LazyLogger(__name__)

# Diagnoser.run loads the kernels for batches at least this long: importing llvmlite and loading
# the cached object code takes about 0.05 s, the numpy model loop 7-30 us a sample.
BATCH_MIN_SAMPLES = 10_000
ENV_OFF = "DIAGD_NO_JIT"

_lock = threading.Lock()
_kernels: types.SimpleNamespace | None = None
_failed: str | None = None  # why the batch kernels are unavailable (warned once)
_step: Any = None  # the compiled step (numba)
_step_failed: str | None = None  # why it is unavailable (warned once)


def disabled() -> bool:
    """True when ``DIAGD_NO_JIT`` is set to anything but '' or '0'."""
    return os.environ.get(ENV_OFF, "") not in ("", "0")


def loaded() -> types.SimpleNamespace | None:
    """The kernels if :func:`load` has loaded them (and they are not disabled), else None."""
    return None if disabled() else _kernels


def failure() -> str | None:
    """Why loading the batch kernels failed (None: not tried, disabled, or loaded)."""
    return _failed


def step_failure() -> str | None:
    """Why loading the compiled step failed (None: not tried, disabled, or loaded)."""
    return _step_failed


def for_batch(n: int) -> types.SimpleNamespace | None:
    """The kernels for a batch of n samples: loaded, or loaded now when n is large enough."""
    if disabled():
        return None
    if _kernels is not None or n < BATCH_MIN_SAMPLES:
        return _kernels
    return load()


# -- the compile cache ---------------------------------------------------------------------------
def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/diagd/numba`` (``~/.cache/diagd/numba`` without it)."""
    return cachedirs.user_cache_root() / "numba"


def cache_dir(package_dir: Path | None = None) -> Path | None:
    """Where the compiled code is cached: None for numba's own place next to this file (when
    it is writable), else ``$NUMBA_CACHE_DIR`` or :func:`user_cache_dir`. Sets
    ``NUMBA_CACHE_DIR`` for the user folder, so numba (imported later) uses it."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    pkg = package_dir if package_dir is not None else Path(__file__).resolve().parent
    if cachedirs.writable(pkg / "__pycache__"):
        return None
    d = user_cache_dir()
    os.environ["NUMBA_CACHE_DIR"] = str(d)
    return d


# -- loading ---------------------------------------------------------------------------------
def _jit(numba):
    """numba.njit with the cache (without it when no cache folder works: one warning)."""
    warned = []

    def jit(fn, signature=None):
        args = () if signature is None else (signature,)
        try:
            return numba.njit(*args, cache=True, nogil=True)(fn)
        except RuntimeError as exc:  # no cache locator works: compile on each run
            if not warned:
                log.warning("diagd: numba cannot cache compiled code (%s): compiling each run", exc)
                warned.append(exc)
            return numba.njit(*args, nogil=True)(fn)

    return jit


def _batch_kernels() -> types.SimpleNamespace:
    """The batch kernels (``diagd.diagnosis.llvmkernels``), compiled or read from its cache."""
    from diagd.diagnosis.llvmkernels import LlvmKernels

    llvm = LlvmKernels()
    ns = types.SimpleNamespace()
    ns.free_run_loop = llvm.free_run_loop
    ns.eq8_loop = llvm.eq8_loop
    ns.table_bytes = llvm.table_bytes
    ns.version = llvm.version
    ns.compiled = llvm.compiled  # this load compiled them (the cache was empty or stale)

    def eq8(x, filter_x, e0=None):
        a = np.asarray(x, dtype=float)
        flat = np.ascontiguousarray(a.reshape(len(a), -1))
        out = np.empty(flat.shape)
        z = np.zeros(flat.shape[1]) if e0 is None else np.asarray(e0, dtype=float).reshape(-1)
        ns.eq8_loop(flat, float(filter_x), np.ascontiguousarray(z), out)
        return out.reshape(a.shape)

    ns.eq8 = eq8

    def classify(clf, er, filter_x, co0):
        """eq8(clf.predict_raw(er), filter_x, e0=co0) in one loop (``llvmclassify``)."""
        M, Gt, bias = clf.compiled_arrays
        direction = clf.inputs == "direction"
        scale = clf.input_scale if direction and clf.input_scale is not None else (1.0,) * 3
        out = np.empty((len(er), len(bias)))
        ns.classify_loop(
            np.ascontiguousarray(er, dtype=float), 1.0 / np.asarray(scale, dtype=float),
            direction, np.ascontiguousarray(M.T), np.ascontiguousarray(Gt),
            np.ascontiguousarray(bias, dtype=float), float(filter_x),
            np.ascontiguousarray(co0, dtype=float), out,
        )  # fmt: skip
        return out

    ns.candump_fixed = llvm.candump_fixed
    ns.classify_loop = llvm.classify_loop
    ns.classify = classify
    return ns


def _smoke(ns: types.SimpleNamespace) -> None:
    """Run every batch kernel once on a tiny input: wrong code fails here, not mid-replay."""
    a = np.arange(6.0).reshape(3, 2)
    out = ns.eq8(a, 0.5)
    if not np.allclose(out[:, 0], [0.0, 1.0, 2.5]):
        raise RuntimeError(f"eq8 kernel gives {out[:, 0]}")
    res = np.zeros((3, 3))
    ns.free_run_loop(np.zeros((3, 4)), np.zeros((2, 4)), np.ones((3, 1)),
                     np.zeros(1, np.int64), np.zeros(4), 1, True, -1.0, 2.0, res, 1)  # fmt: skip
    if not np.array_equal(res[1:], [[1.0] * 3, [2.0] * 3]):  # y += exp(0), clipped at 2
        raise RuntimeError(f"free-running kernel gives {res[1:].tolist()}")
    co = np.empty((2, 1))  # one Gaussian at 0 of width 1, weight 2, bias 1; X = 0.5
    mt = np.array([[-1.0], [0.0], [0.0], [0.0], [0.0], [0.0], [0.0]])
    ns.classify_loop(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.ones(3), False, mt,
                     np.array([[2.0]]), np.ones(1), 0.5, np.zeros(1), co)  # fmt: skip
    if not np.allclose(co[:, 0], [1.5, 0.75 + (1.0 + 2.0 / math.e) / 2]):
        raise RuntimeError(f"classifier kernel gives {co[:, 0]}")
    x = np.array([-0.000123456789, 2.5, np.nan])
    cols = [(np.array([7, -12, 0]), "d"), (x, ".6g"), (x, ".4f"),
            (np.array(["none", "air_leak", "none"], dtype=object), "s")]  # fmt: skip
    text = ns.table_bytes(cols)
    if text != b"7,-0.000123457,-0.0001,none\n-12,2.5,2.5000,air_leak\n0,nan,nan,none\n":
        raise RuntimeError(f"text kernel gives {text!r}")


@contextlib.contextmanager
def _without_scipy_blas():
    """While numba loads its array-math registry: its BLAS probe imports scipy.linalg (0.5 s),
    which no kernel here needs. Not hidden when scipy.linalg is loaded already."""
    name = "scipy.linalg.cython_blas"
    if name in sys.modules or "numba.np.arraymath" in sys.modules:
        yield
        return
    sys.modules[name] = None  # an import of it raises ImportError
    try:
        yield
    finally:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


@contextlib.contextmanager
def _lean_cache_loads():
    """While the kernels load: numba's cache, before it loads code, refreshes the target
    context, which imports and installs every registry numba has (its np.random, typed
    containers, jitclass, linalg ...: 0.15-0.3 s, half of a warm load). Code from the cache
    needs none of it, only numba's runtime (NRT); a compile (cache miss) refreshes the context
    itself (``numba.core.compiler``). Anything unexpected in numba: its own way."""
    try:
        from numba.core import caching
        from numba.core.runtime import rtsys

        cls = caching.Cache
        orig = cls.__dict__["load_overload"]
        load_one, guard = cls._load_overload, cls._guard_against_spurious_io_errors
    except (ImportError, AttributeError, KeyError):
        yield
        return

    def load_overload(self, sig, target_context):
        try:
            rtsys.initialize(target_context)
            with guard(self):
                return load_one(self, sig, target_context)
        except Exception:  # let numba load it its own way (or say why it cannot)
            return orig(self, sig, target_context)

    cls.load_overload = load_overload
    try:
        yield
    finally:
        cls.load_overload = orig


def load() -> types.SimpleNamespace | None:
    """The batch kernels (compiled, or loaded from the cache); None (one warning) when that
    fails."""
    global _kernels, _failed
    if disabled():
        return None
    if _kernels is not None or _failed is not None:
        return _kernels
    with _lock:
        if _kernels is not None or _failed is not None:
            return _kernels
        try:
            ns = _batch_kernels()
            _smoke(ns)
        except Exception as exc:  # ImportError, an LLVM error, a kernel that computes wrong
            _failed = f"{type(exc).__name__}: {exc}".splitlines()[0]
            log.warning("diagd: compiled kernels unavailable (%s): using the numpy path", _failed)
            return None
        _kernels = ns
        return ns


def step_kernel():
    """The compiled ``Diagnoser.step`` (``diagd.diagnosis.stepkernel``, numba), compiled or
    loaded from numba's cache on first use; None (one warning) when numba is unavailable."""
    global _step, _step_failed
    if disabled():
        return None
    if _step is not None or _step_failed is not None:
        return _step
    with _lock:
        if _step is not None or _step_failed is not None:
            return _step
        try:
            where = cache_dir()
            import numba

            if where is not None:  # numba may have been imported before NUMBA_CACHE_DIR was set
                setattr(numba.config, "CACHE_DIR", str(where))  # noqa: B010
            from diagd.diagnosis import stepkernel

            with _without_scipy_blas(), _lean_cache_loads():
                _step = stepkernel.compile_step(_jit(numba))
        except Exception as exc:  # ImportError, a numba/numpy mismatch, a compile error
            _step_failed = f"{type(exc).__name__}: {exc}".splitlines()[0]
            log.warning("diagd: compiled step unavailable (%s): using numpy", _step_failed)
            return None
        return _step


def forget() -> None:
    """Forget the loads and failures (tests)."""
    global _kernels, _failed, _step, _step_failed
    _kernels = _failed = _step = _step_failed = None
