"""The batch kernels as LLVM IR compiled by llvmlite: the free-running model's loop and eq. 8
(and the classifier with its filter, ``llvmclassify``; the trace's CSV text, ``llvmtext``).

Why not numba for these: importing numba and loading its cached code takes 0.4-0.5 s a run,
more than the kernels save on a replay of a few minutes' log. llvmlite (the code generator numba
is built on, installed from wheels with it) imports in about 0.05 s, and this module's cached
object code loads in a few milliseconds. The IR is written out here for the two loops; the numpy
loops (``model.FreeRunner._loop``, ``detect._eq8_loop``) stay the reference, tested equal within
1e-12 (eq. 8 bit for bit) in tests/diagnosis/test_kernels.py. The Gaussians' exponentials are
``llvmmath.emit_exp`` (vectorised, within 1 ulp of numpy's ``exp``), not the C library's. The
online step stays on numba (``stepkernel``): the live daemon loads it once and keeps it.

The object code is cached under a key of this file's source, llvmlite's and LLVM's versions, the
target triple and the CPU's name and features: in ``$DIAGD_KERNEL_CACHE_DIR`` when it is set, else
in ``__pycache__`` next to this file, or where that is read-only in ``$XDG_CACHE_HOME/diagd/llvm``. A cache file carries the SHA-256 of its code; a
damaged or foreign one is compiled again and replaced (written atomically, so that a crash never
leaves half a file). The functions take raw pointers, so the wrappers check every array's dtype,
layout and shape first: a wrong one raises instead of reading out of bounds.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import sys
import tempfile
import types
from pathlib import Path
from typing import Any

import numpy as np

from diagd.diagnosis import cachedirs, llvmcandump, llvmclassify, llvmmath, llvmtext
from diagd.diagnosis.llvmmath import at, emit_exp, loop

# the modules whose IR is in the object code besides this one's (the cache key reads them all)
KERNEL_SOURCES = (llvmmath, llvmclassify, llvmcandump, llvmtext)

MAGIC = b"diagd-llvm-kernels-1\n"
ENV_CACHE = "DIAGD_KERNEL_CACHE_DIR"
_P, _I, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
# eq8(a, n, c, fx, e0, out); free_run(Qu, n, nq, MyT, Gt, ny, gy, src, k_rbf, incr, lo, hi, out,
# k0, zy, q, ex): every array C-contiguous, float64 but gy (int64).
_EQ8_ARGS = (_P, _I, _I, _D, _P, _P)
_FREE_RUN_ARGS = (_P, _I, _I, _P, _P, _I, _P, _P, _I, _I, _D, _D, _P, _I, _P, _P, _P)
# classify(er, n, inv, direction, MT, k, Gt, c, bias, fx, co0, out, a) (llvmclassify)
_CLASSIFY_ARGS = (_P, _I, _P, _I, _P, _I, _P, _I, _P, _D, _P, _P, _P)
# candump_fixed(buf, starts, k, tmpl, fixed, nf, tsc, nt, i0, i1, d0, d1, rt, hexval, id_max,
#               ok, scaled, ids, data, rx)
_CANDUMP_ARGS = (_P, _P, _I, _P, _P, _I, _P, _I, _I, _I, _I, _I, _I, _P, _I, _P, _P, _P, _P, _P)
# table_text(n, ncol, kinds, decs, cols, strs, offs, out, slow, slow_cap, n_slow) -> length
_TEXT_ARGS = (_I, _I, _P, _P, _P, _P, _P, _P, _P, _I, _P)


# -- the IR ----------------------------------------------------------------------------------------
def build_module() -> Any:
    """The kernels' ``llvmlite.ir.Module`` (imported here: only a compile needs llvmlite.ir)."""
    from llvmlite import ir

    dbl, i64 = ir.DoubleType(), ir.IntType(64)
    pd, pi = dbl.as_pointer(), i64.as_pointer()
    zero, three = ir.Constant(i64, 0), ir.Constant(i64, 3)
    mod = ir.Module("diagd_kernels")

    # eq. 8 down each column of a (n, c) from e0: e = (1 - X) r + X e, as detect._eq8_loop
    f = ir.Function(mod, ir.FunctionType(ir.VoidType(), [pd, i64, i64, dbl, pd, pd]), "eq8")
    a, n, c, fx, e0, out = f.args
    b = ir.IRBuilder(f.append_basic_block("entry"))
    e_slot = b.alloca(dbl)  # in the entry block, so that it becomes a register
    yf = b.fsub(ir.Constant(dbl, 1.0), fx)

    def column(b, j):
        b.store(at(b, e0, j), e_slot)

        def row(b, i):
            k = b.add(b.mul(i, c), j)
            e = b.fadd(b.fmul(yf, at(b, a, k)), b.fmul(fx, b.load(e_slot)))
            b.store(e, e_slot)
            b.store(e, b.gep(out, [k]))

        loop(b, zero, n, row, "row")

    loop(b, zero, c, column, "col")
    b.ret_void()

    # FreeRunner.run_scaled's loop (model.FreeRunner._loop, the numpy reference): out[k] for
    # k >= k0; src holds [y(k-1) (3), zy(k-1)] and is updated in place; MyT is the fed-back
    # terms' columns of M, transposed, summed column by column as a row's dot product would be.
    f = ir.Function(mod, ir.FunctionType(ir.VoidType(), [pd, i64, i64, pd, pd, i64, pi, pd,
                                                         i64, i64, dbl, dbl, pd, i64, pd, pd,
                                                         pd]), "free_run")  # fmt: skip
    Qu, n, nq, MyT, Gt, ny, gy, src, krbf, incr, lo, hi, out, k0, zy, q, ex = f.args
    b = ir.IRBuilder(f.append_basic_block("entry"))
    accs = b.alloca(dbl, size=3)
    acc = [b.gep(accs, [ir.Constant(i64, ch)]) for ch in range(3)]
    d0 = ir.Constant(dbl, 0.0)

    def add_to(b, p, v):
        b.store(b.fadd(b.load(p), v), p)

    def sample(b, k):
        loop(b, zero, ny, lambda b, i: b.store(at(b, src, at(b, gy, i)), b.gep(zy, [i])), "gy")
        loop(b, zero, nq, lambda b, r: b.store(d0, b.gep(q, [r])), "q0")

        def fed_back(first_row, square):
            def term(b, i):
                z = at(b, zy, i)
                w = b.fmul(z, z) if square else z
                base = b.mul(b.add(first_row, i), nq)
                loop(b, zero, nq,
                     lambda b, r: add_to(b, b.gep(q, [r]), b.fmul(at(b, MyT, b.add(base, r)), w)),
                     "term")  # fmt: skip

            return term

        loop(b, zero, ny, fed_back(zero, True), "sq")
        loop(b, zero, ny, fed_back(ny, False), "lin")
        row_q = b.mul(k, nq)
        loop(b, zero, nq, lambda b, r: add_to(b, b.gep(q, [r]), at(b, Qu, b.add(row_q, r))), "qu")
        loop(b, zero, krbf, lambda b, i: b.store(emit_exp(mod, b, at(b, q, i)), b.gep(ex, [i])),
             "exp")  # fmt: skip
        row_o = b.mul(k, three)
        # the three channels' sums side by side, each Gaussian by Gaussian as a dot product
        # sums (three chains at once instead of one after the other)
        for ch in range(3):
            b.store(d0, acc[ch])

        def gauss(b, i):
            ei = at(b, ex, i)
            for ch in range(3):
                g = at(b, Gt, b.add(b.mul(ir.Constant(i64, ch), krbf), i))
                add_to(b, acc[ch], b.fmul(g, ei))

        loop(b, zero, krbf, gauss, "dot")

        def channel(b, ch):
            y = b.fadd(b.load(b.gep(accs, [ch])), at(b, q, b.add(krbf, ch)))
            y = b.select(b.icmp_signed("!=", incr, zero), b.fadd(y, at(b, src, ch)), y)
            # min(max(y, lo), hi) as Python (and numba) evaluate it: a NaN stays NaN
            y = b.select(b.fcmp_ordered(">", lo, y), lo, y)
            y = b.select(b.fcmp_ordered("<", hi, y), hi, y)
            b.store(y, b.gep(out, [b.add(row_o, ch)]))

        loop(b, zero, three, channel, "ch")
        loop(b, zero, three, lambda b, ch: b.store(at(b, out, b.add(row_o, ch)), b.gep(src, [ch])),
             "y")  # fmt: skip
        loop(b, zero, ny, lambda b, i: b.store(at(b, zy, i), b.gep(src, [b.add(three, i)])), "zy")

    loop(b, k0, n, sample, "k")
    b.ret_void()

    llvmclassify.add_classify_function(mod)  # the classifier and its filter
    llvmcandump.add_candump_function(mod)  # candump lines of one layout
    llvmtext.add_text_function(mod)  # the trace's CSV text
    return mod


# -- the cache -------------------------------------------------------------------------------------
def cache_dir(package_dir: Path | None = None) -> Path:
    """``$DIAGD_KERNEL_CACHE_DIR``; else ``__pycache__`` next to this file when it is writable,
    else ``$XDG_CACHE_HOME/diagd/llvm`` (``~/.cache/diagd/llvm`` without it)."""
    if os.environ.get(ENV_CACHE):
        return Path(os.environ[ENV_CACHE])
    pkg = package_dir if package_dir is not None else Path(__file__).resolve().parent
    if cachedirs.writable(pkg / "__pycache__"):
        return pkg / "__pycache__"
    return cachedirs.user_cache_root() / "llvm"


def cache_key(ll: Any, triple: str, cpu: str, features: str) -> str:
    """What the object code depends on: this file and the modules that write the rest of its
    IR (``KERNEL_SOURCES``), llvmlite, LLVM (``ll``: llvmlite.binding, or anything with its
    ``llvm_version_info``) and the target."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    for mod in KERNEL_SOURCES:
        h.update(Path(str(mod.__file__)).read_bytes())
    for part in (_llvmlite_version(), ll.llvm_version_info, triple, cpu, features):
        h.update(repr(part).encode() + b"\0")
    return h.hexdigest()[:20]


def _llvmlite_version() -> str:
    import llvmlite

    return str(llvmlite.__version__)


# -- loading the cached code without llvmlite's Python modules -----------------------------------
# Importing llvmlite.binding takes about 40 ms (its 30-odd modules; loading its library, 9 ms):
# a tenth of a long replay. Loading cached code needs a dozen of the library's C functions,
# declared here as llvmlite 0.50 declares them (binding/targets.py, executionengine.py,
# object_file.py, module.py), and used only with that llvmlite on Linux; anything else, any
# failure, or a cache miss: llvmlite.binding, as before.
_DIRECT_LLVMLITE = ("0.50.",)  # versions whose C functions match the declarations below
_C = ctypes.c_char_p
_DIRECT_FUNCTIONS: dict[str, tuple[Any, tuple]] = {
    "LLVMPY_InitializeNativeTarget": (None, ()),
    "LLVMPY_InitializeNativeAsmPrinter": (None, ()),
    "LLVMPY_GetVersionInfo": (ctypes.c_uint, ()),
    "LLVMPY_GetProcessTriple": (None, (ctypes.POINTER(_C),)),
    "LLVMPY_GetHostCPUName": (None, (ctypes.POINTER(_C),)),
    "LLVMPY_GetHostCPUFeatures": (ctypes.c_int, (ctypes.POINTER(_C),)),
    "LLVMPY_DisposeString": (None, (_C,)),
    "LLVMPY_GetTargetFromTriple": (_P, (_C, ctypes.POINTER(_C))),
    "LLVMPY_CreateTargetMachine": (
        _P,
        (_P, _C, _C, _C, ctypes.c_int, _C, _C, ctypes.c_int, ctypes.c_int, _C),
    ),  # fmt: skip
    "LLVMPY_GetGlobalContext": (_P, ()),
    "LLVMPY_ParseAssembly": (_P, (_P, _C, ctypes.POINTER(_C))),
    "LLVMPY_CreateMCJITCompiler": (_P, (_P, _P, ctypes.c_bool, ctypes.POINTER(_C))),
    "LLVMPY_CreateObjectFile": (_P, (_C, ctypes.c_size_t)),
    "LLVMPY_MCJITAddObjectFile": (None, (_P, _P)),
    "LLVMPY_FinalizeObject": (None, (_P,)),
    "LLVMPY_GetFunctionAddress": (ctypes.c_uint64, (_P, _C)),
}


class _DirectLoad:
    """The cached object code in an MCJIT engine of llvmlite's library, through its C functions
    (see above). The engine lives as long as the process (it is never disposed of)."""

    def __init__(self, lib: Any, engine: int, path: Path, version: str, keep: list) -> None:
        self._lib, self._engine, self.path, self.version = lib, engine, path, version
        self._keep = keep  # the object code's bytes, while the engine holds the object file

    def get_function_address(self, name: str) -> int:
        return int(self._lib.LLVMPY_GetFunctionAddress(self._engine, name.encode("ascii")))

    @classmethod
    def of_cache(cls, folder: Path) -> _DirectLoad | None:
        """The engine over the cache file in ``folder``, or None (not this way: see above)."""
        if os.environ.get("DIAGD_LLVMLITE_BINDING") or "llvmlite.binding" in sys.modules:
            return None  # asked for, or loaded already: llvmlite's own way costs nothing more
        try:
            import llvmlite  # the package alone: its version

            lib_path = Path(llvmlite.__file__).parent / "binding" / "libllvmlite.so"
            if (
                not sys.platform.startswith("linux")
                or not str(llvmlite.__version__).startswith(_DIRECT_LLVMLITE)
                or platform.machine().lower() in ("arm64", "aarch64")  # llvmlite's own memory
                or not lib_path.is_file()
            ):
                return None
            lib = ctypes.CDLL(str(lib_path))
            for name, (res, args) in _DIRECT_FUNCTIONS.items():
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, list(args)
            return cls._load(lib, folder, str(llvmlite.__version__))
        except Exception:  # whatever it is, llvmlite.binding says it properly
            return None

    @classmethod
    def _load(cls, lib: Any, folder: Path, llvmlite_version: str) -> _DirectLoad | None:
        def text(fn, *args) -> str:
            out = _C(None)
            fn(*args, ctypes.byref(out))
            try:
                return (out.value or b"").decode("utf-8")
            finally:
                if out.value is not None:
                    lib.LLVMPY_DisposeString(out)

        lib.LLVMPY_InitializeNativeTarget()
        lib.LLVMPY_InitializeNativeAsmPrinter()
        v = int(lib.LLVMPY_GetVersionInfo())
        llvm = []
        while v:
            llvm.append(v & 0xFF)
            v >>= 8
        llvm_version = tuple(reversed(llvm))
        triple = text(lib.LLVMPY_GetProcessTriple)
        cpu = text(lib.LLVMPY_GetHostCPUName)
        flags = {f[1:]: f[0] == "+" for f in text(lib.LLVMPY_GetHostCPUFeatures).split(",") if f}
        features = ",".join(f"{'+' if on else '-'}{k}" for k, on in sorted(flags.items()))
        key = cache_key(
            types.SimpleNamespace(llvm_version_info=llvm_version), triple, cpu, features
        )
        path = folder / f"diagd-kernels-{key}.o"
        code = read_cached(path)
        if code is None:
            return None  # compiling needs llvmlite.binding anyway

        def made(handle: Any, err: Any, what: str) -> Any:
            if not handle:
                raise RuntimeError(f"{what}: {(err.value or b'').decode(errors='replace')}")
            return handle

        err = _C(None)
        target = made(lib.LLVMPY_GetTargetFromTriple(triple.encode(), ctypes.byref(err)), err,
                      "target")  # fmt: skip
        tm = made(lib.LLVMPY_CreateTargetMachine(target, triple.encode(), cpu.encode(),
                                                 features.encode(), 3, b"default", b"jitdefault",
                                                 0, 0, b""), err, "target machine")  # fmt: skip
        module = made(lib.LLVMPY_ParseAssembly(lib.LLVMPY_GetGlobalContext(), b"",
                                               ctypes.byref(err)), err, "module")  # fmt: skip
        engine = made(lib.LLVMPY_CreateMCJITCompiler(module, tm, False, ctypes.byref(err)), err,
                      "engine")  # fmt: skip
        obj = made(lib.LLVMPY_CreateObjectFile(code, len(code)), err, "object file")
        lib.LLVMPY_MCJITAddObjectFile(engine, obj)
        lib.LLVMPY_FinalizeObject(engine)
        version = f"llvmlite {llvmlite_version}, LLVM {llvm_version[0]}"
        return cls(lib, engine, path, version, [code])


def read_cached(path: Path) -> bytes | None:
    """The object code in a cache file, or None if it is missing, foreign or damaged."""
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    head = len(MAGIC) + 32
    if len(blob) <= head or not blob.startswith(MAGIC):
        return None
    code = blob[head:]
    return code if hashlib.sha256(code).digest() == blob[len(MAGIC) : head] else None


def write_cached(path: Path, code: bytes) -> bool:
    """Store object code atomically (a temporary file renamed); False if the folder refuses."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".diagd-llvm-")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(MAGIC + hashlib.sha256(code).digest() + code)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        return False
    return True


# -- the kernels -----------------------------------------------------------------------------------
def _f64(name: str, a: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(a, np.ndarray) or a.dtype != np.float64 or not a.flags.c_contiguous:
        raise TypeError(f"{name}: a C-contiguous float64 array is needed")
    if a.shape != shape:
        raise ValueError(f"{name}: shape {a.shape}, expected {shape}")


class LlvmKernels:
    """The compiled loops, with the signatures ``FreeRunner.run_scaled`` and
    ``kernels._batch_kernels`` call them by. ``compiled`` tells whether this load compiled (True) or read the cache;
    ``cache_path`` is the cache file (None: not stored)."""

    def __init__(self, cache_folder: Path | None = None) -> None:
        folder = cache_folder if cache_folder is not None else cache_dir()
        self.cache_path: Path | None
        direct = _DirectLoad.of_cache(folder)
        if direct is not None:  # the usual run: the cached code, without llvmlite's Python side
            self.compiled = False
            self.cache_path = direct.path
            self.engine: Any = direct
            self.version = direct.version
        else:
            self._load(folder)
        self._eq8 = self._function("eq8", _EQ8_ARGS)
        self._free_run = self._function("free_run", _FREE_RUN_ARGS)
        self._table_text = self._function("table_text", _TEXT_ARGS, ctypes.c_int64)
        self._classify = self._function("classify", _CLASSIFY_ARGS)
        self._candump = self._function("candump_fixed", _CANDUMP_ARGS)

    def _load(self, folder: Path) -> None:
        """Through llvmlite.binding: the cached code, or compiled (and cached) first."""
        import llvmlite.binding as ll

        ll.initialize_native_target()
        ll.initialize_native_asmprinter()
        triple = ll.get_process_triple()
        cpu, features = ll.get_host_cpu_name(), ll.get_host_cpu_features().flatten()
        tm = ll.Target.from_triple(triple).create_target_machine(
            cpu=cpu, features=features, opt=3, codemodel="jitdefault"
        )
        path = folder / f"diagd-kernels-{cache_key(ll, triple, cpu, features)}.o"
        code = read_cached(path)
        self.compiled = code is None
        if code is None:
            code = self._compile(ll, tm)
            self.cache_path = path if write_cached(path, code) else None
        else:
            self.cache_path = path
        self.engine = ll.create_mcjit_compiler(ll.parse_assembly(""), tm)
        self.engine.add_object_file(ll.ObjectFileRef.from_data(code))
        self.engine.finalize_object()
        self.version = f"llvmlite {_llvmlite_version()}, LLVM {ll.llvm_version_info[0]}"

    @staticmethod
    def _compile(ll: Any, tm: Any) -> bytes:
        mod = ll.parse_assembly(str(build_module()))
        mod.triple = tm.triple
        mod.verify()
        pb = ll.create_pass_builder(tm, ll.create_pipeline_tuning_options(speed_level=3))
        pb.getModulePassManager().run(mod, pb)
        return bytes(tm.emit_object(mod))

    def _function(self, name: str, args: tuple, ret: Any = None) -> Any:
        addr = self.engine.get_function_address(name)
        if not addr:
            raise RuntimeError(f"llvm kernels: no function {name!r} in the object code")
        return ctypes.CFUNCTYPE(ret, *args)(addr)  # ctypes lets go of the GIL during the call

    def table_bytes(self, columns: list[tuple[Any, str]]) -> bytes:
        """``diagd.runtime.trace.table_text(columns)`` as ASCII bytes (``llvmtext``)."""
        return llvmtext.table_bytes(self._table_text, columns)

    def eq8_loop(self, a: np.ndarray, fx: float, e0: np.ndarray, out: np.ndarray) -> None:
        """eq. 8 down each column of ``a`` (n, c) from ``e0`` (c,) into ``out`` (n, c)."""
        if a.ndim != 2:
            raise ValueError(f"eq8_loop: a has {a.ndim} dimensions, 2 expected")
        n, c = a.shape
        _f64("a", a, (n, c))
        _f64("e0", e0, (c,))
        _f64("out", out, (n, c))
        self._eq8(a.ctypes.data, n, c, float(fx), e0.ctypes.data, out.ctypes.data)

    def free_run_loop(self, Qu, MyT, Gt, gy, src, k_rbf, incr, lo, hi, out, k0) -> None:
        """``FreeRunner.run_scaled``'s loop: out[k] for k >= k0, src updated in place (see
        :func:`build_module`)."""
        n, nq = Qu.shape
        ny = len(gy)
        k_rbf = int(k_rbf)
        _f64("Qu", Qu, (n, nq))
        _f64("MyT", MyT, (2 * ny, nq))
        _f64("Gt", Gt, (3, k_rbf))
        _f64("src", src, (3 + ny,))
        _f64("out", out, (n, 3))
        if not isinstance(gy, np.ndarray) or gy.dtype != np.int64 or not gy.flags.c_contiguous:
            raise TypeError("gy: a C-contiguous int64 array is needed")
        if (
            nq < k_rbf + 3
            or not 0 <= int(k0) <= n
            or (ny and not (gy.min() >= 0 and gy.max() < 3 + ny))
        ):
            raise ValueError("free_run_loop: inconsistent sizes or gather indices")
        zy, q, ex = np.empty(ny), np.empty(nq), np.empty(k_rbf)
        self._free_run(
            Qu.ctypes.data, n, nq, MyT.ctypes.data, Gt.ctypes.data, ny, gy.ctypes.data,
            src.ctypes.data, k_rbf, int(bool(incr)), float(lo), float(hi), out.ctypes.data,
            int(k0), zy.ctypes.data, q.ctypes.data, ex.ctypes.data,
        )  # fmt: skip

    def classify_loop(self, er, inv, direction, MT, Gt, bias, fx, co0, out) -> None:
        """The classifier's outputs for the filtered residuals ``er`` (n, 3), filtered by eq. 8
        from ``co0`` (c,), into ``out`` (n, c) (see ``llvmclassify``)."""
        n = len(er)
        c, k = Gt.shape
        _f64("er", er, (n, 3))
        _f64("inv", inv, (3,))
        _f64("MT", MT, (llvmclassify.N_TERMS, k))
        _f64("Gt", Gt, (c, k))
        _f64("bias", bias, (c,))
        _f64("co0", co0, (c,))
        _f64("out", out, (n, c))
        a = np.empty(k)
        self._classify(
            er.ctypes.data, n, inv.ctypes.data, int(bool(direction)), MT.ctypes.data, k,
            Gt.ctypes.data, c, bias.ctypes.data, float(fx), co0.ctypes.data, out.ctypes.data,
            a.ctypes.data,
        )  # fmt: skip

    def candump_fixed(self, buf, starts, tmpl, fixed, tsc, spans, rt, hexval, id_max):
        """Rows at ``buf[starts]`` (uint8, int64) laid out as ``tmpl`` (uint8): ``fixed`` and
        ``tsc`` (int64) its fixed and timestamp-digit columns, ``spans`` (i0, i1, d0, d1) the
        ID's and the data's, ``rt`` the suffix's column (-1: none); see ``llvmcandump``.
        Returns (ok bool, scaled int64, ids int64, data uint8 (k, 8), rx bool)."""
        k, L = len(starts), len(tmpl)
        for name, arr, dt in (("buf", buf, np.uint8), ("starts", starts, np.int64),
                              ("tmpl", tmpl, np.uint8), ("fixed", fixed, np.int64),
                              ("tsc", tsc, np.int64), ("hexval", hexval, np.int16)):  # fmt: skip
            if not isinstance(arr, np.ndarray) or arr.dtype != dt or not arr.flags.c_contiguous:
                raise TypeError(f"{name}: a C-contiguous {np.dtype(dt).name} array is needed")
        i0, i1, d0, d1 = (int(v) for v in spans)
        cols = np.concatenate((fixed, tsc, [i0, i1 - 1], [d0, d1 - 1] if d1 > d0 else []))
        if (len(hexval) != 256 or not 0 <= i0 < i1 <= L or not 0 <= d0 <= d1 <= L
                or (d1 - d0) % 2 or d1 - d0 > 16 or len(tsc) > 18 or not -1 <= rt < L
                or cols.min() < 0 or cols.max() >= L):  # fmt: skip
            raise ValueError("candump_fixed: inconsistent layout")
        if k and (starts.min() < 0 or starts.max() + L > len(buf)):
            raise ValueError("candump_fixed: a row outside the buffer")
        ok, rx = np.empty(k, np.uint8), np.empty(k, np.uint8)
        scaled, ids = np.empty(k, np.int64), np.empty(k, np.int64)
        data = np.zeros((k, 8), np.uint8)
        self._candump(
            buf.ctypes.data, starts.ctypes.data, k, tmpl.ctypes.data, fixed.ctypes.data,
            len(fixed), tsc.ctypes.data, len(tsc), i0, i1, d0, d1, int(rt), hexval.ctypes.data,
            int(id_max), ok.ctypes.data, scaled.ctypes.data, ids.ctypes.data, data.ctypes.data,
            rx.ctypes.data,
        )  # fmt: skip
        return ok.view(bool), scaled, ids, data, rx.view(bool)
