"""The llvmlite batch kernels' own parts: the object-code cache (hit, miss, damaged, foreign,
read-only folder) and the checks that keep raw pointers in bounds. Their results against the
numpy reference are tests/diagnosis/test_kernels.py's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("llvmlite")

from diagd.diagnosis import llvmkernels  # noqa: E402
from diagd.diagnosis.detect import _eq8_loop  # noqa: E402
from diagd.diagnosis.llvmkernels import LlvmKernels  # noqa: E402


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    """A cache folder filled by one compile, and the kernels compiled into it."""
    folder = tmp_path_factory.mktemp("llvm-cache")
    return folder, LlvmKernels(folder)


def _eq8_ok(k: LlvmKernels) -> bool:
    x = np.random.default_rng(3).normal(size=(300, 2))
    out = np.empty_like(x)
    k.eq8_loop(x, 0.9, np.zeros(2), out)
    return bool(np.array_equal(out, _eq8_loop(x, 0.9, 0)))


def test_a_compile_fills_the_cache_and_the_next_load_reads_it(cached):
    folder, first = cached
    assert first.compiled and first.cache_path is not None and first.cache_path.parent == folder
    again = LlvmKernels(folder)
    assert not again.compiled and again.cache_path == first.cache_path
    assert _eq8_ok(first) and _eq8_ok(again)
    assert not list(folder.glob(".diagd-llvm-*"))  # no temporary file left behind


@pytest.mark.parametrize("damage", ["truncated", "flipped", "foreign", "empty"])
def test_a_damaged_cache_file_is_compiled_again(cached, tmp_path, damage):
    folder, first = cached
    path = tmp_path / first.cache_path.name
    blob = first.cache_path.read_bytes()
    bad = {
        "truncated": blob[: len(blob) // 2],
        "flipped": blob[:-10] + bytes([blob[-10] ^ 0xFF]) + blob[-9:],
        "foreign": b"\x7fELF" + blob[4:],
        "empty": b"",
    }[damage]
    path.write_bytes(bad)
    assert llvmkernels.read_cached(path) is None
    k = LlvmKernels(tmp_path)
    assert k.compiled and _eq8_ok(k)
    assert llvmkernels.read_cached(path) is not None  # replaced by a good one


def test_an_unwritable_cache_folder_still_gives_the_kernels(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    k = LlvmKernels(blocker / "cache")  # mkdir fails: compiled, not stored
    assert k.compiled and k.cache_path is None and _eq8_ok(k)


def test_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.delenv(llvmkernels.ENV_CACHE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    pkg = tmp_path / "site-packages" / "diagd" / "diagnosis"
    pkg.mkdir(parents=True)
    assert llvmkernels.cache_dir(pkg) == pkg / "__pycache__"
    from diagd.diagnosis import cachedirs

    monkeypatch.setattr(cachedirs, "writable", lambda folder: folder != pkg / "__pycache__")
    assert llvmkernels.cache_dir(pkg) == tmp_path / "xdg" / "diagd" / "llvm"
    monkeypatch.setenv(llvmkernels.ENV_CACHE, str(tmp_path / "mine"))
    assert llvmkernels.cache_dir(pkg) == tmp_path / "mine"  # the user's choice wins


def test_the_key_follows_the_target(cached):
    import llvmlite.binding as ll

    keys = {llvmkernels.cache_key(ll, "x86_64-unknown-linux-gnu", cpu, "+avx2")
            for cpu in ("znver2", "skylake")}  # fmt: skip
    assert len(keys) == 2


def test_arrays_that_would_read_out_of_bounds_are_refused(cached):
    _, k = cached
    x = np.zeros((10, 2))
    with pytest.raises(ValueError, match="e0"):
        k.eq8_loop(x, 0.5, np.zeros(3), np.empty((10, 2)))
    with pytest.raises(ValueError, match="out"):
        k.eq8_loop(x, 0.5, np.zeros(2), np.empty((9, 2)))
    with pytest.raises(TypeError, match="a:"):
        k.eq8_loop(np.zeros((2, 10)).T, 0.5, np.zeros(2), np.empty((10, 2)))  # not C-order
    with pytest.raises(TypeError, match="e0"):
        k.eq8_loop(x, 0.5, np.zeros(2, np.float32), np.empty((10, 2)))
    args = dict(Qu=np.zeros((5, 4)), MyT=np.zeros((2, 4)), Gt=np.ones((3, 1)),
                gy=np.zeros(1, np.int64), src=np.zeros(4), k_rbf=1, incr=True, lo=-1.0,
                hi=2.0, out=np.zeros((5, 3)), k0=1)  # fmt: skip
    k.free_run_loop(**args)  # consistent: runs
    for key, bad, err in [
        ("gy", np.array([4], np.int64), ValueError),  # src has 4 entries
        ("gy", np.array([-1], np.int64), ValueError),
        ("gy", np.zeros(1, np.int32), TypeError),
        ("src", np.zeros(3), ValueError),
        ("out", np.zeros((4, 3)), ValueError),
        ("Gt", np.ones((3, 2)), ValueError),  # k_rbf 1
        ("k0", 6, ValueError),
        ("k_rbf", 2, ValueError),  # Gt (3, 1)
    ]:
        with pytest.raises(err):
            k.free_run_loop(**dict(args, **{key: bad}))


def test_the_key_follows_every_module_that_writes_ir(cached, tmp_path, monkeypatch):
    """Each llvm*.py beside llvmkernels writes part of the object code: a change to any of them
    must give another cache file, not load the old code."""
    import llvmlite.binding as ll

    folder = Path(llvmkernels.__file__).parent
    writers = {p.stem for p in folder.glob("llvm*.py")} - {"llvmkernels"}
    assert {m.__name__.rsplit(".", 1)[1] for m in llvmkernels.KERNEL_SOURCES} == writers
    before = llvmkernels.cache_key(ll, "x86_64-unknown-linux-gnu", "znver2", "+avx2")
    for mod in llvmkernels.KERNEL_SOURCES:
        copy = tmp_path / Path(mod.__file__).name
        copy.write_bytes(Path(mod.__file__).read_bytes() + b"# changed\n")
        with monkeypatch.context() as m:
            m.setattr(mod, "__file__", str(copy))
            assert (
                llvmkernels.cache_key(ll, "x86_64-unknown-linux-gnu", "znver2", "+avx2") != before
            )


def test_the_classifier_and_candump_kernels_refuse_inconsistent_arrays(cached):
    _, k = cached
    cls = dict(er=np.zeros((4, 3)), inv=np.ones(3), direction=True, MT=np.zeros((7, 2)),
               Gt=np.zeros((5, 2)), bias=np.zeros(5), fx=0.9, co0=np.zeros(5),
               out=np.zeros((4, 5)))  # fmt: skip
    k.classify_loop(**cls)  # consistent: runs
    for key, bad, err in [("er", np.zeros((4, 2)), ValueError), ("MT", np.zeros((6, 2)), ValueError),
                          ("Gt", np.zeros((5, 3)), ValueError), ("out", np.zeros((3, 5)), ValueError),
                          ("co0", np.zeros(4), ValueError),
                          ("er", np.zeros((4, 3), np.float32), TypeError)]:  # fmt: skip
        with pytest.raises(err):
            k.classify_loop(**dict(cls, **{key: bad}))
    line = np.frombuffer(b"(1.5) c 123#ab", np.uint8).copy()
    buf = np.tile(line, 3)
    cd = dict(buf=buf, starts=np.array([0, 14, 28]), tmpl=line,
              fixed=np.array([0, 2, 4, 5, 6, 7, 11]), tsc=np.array([1, 3]),
              spans=(8, 11, 12, 14), rt=-1, hexval=np.full(256, -1, np.int16), id_max=0x37)  # fmt: skip
    ok, *_ = k.candump_fixed(**cd)  # consistent: runs (no hex digit: every row refused)
    assert not ok.any()
    for key, bad in [("starts", np.array([0, 14, 29])), ("starts", np.array([-1])),
                     ("spans", (8, 11, 12, 15)), ("spans", (8, 11, 12, 13)), ("rt", 14),
                     ("fixed", np.array([0, 20])), ("fixed", np.array([-1])), ("rt", -2),
                     ("hexval", np.full(255, -1, np.int16))]:  # fmt: skip
        with pytest.raises(ValueError):
            k.candump_fixed(**dict(cd, **{key: bad}))
    with pytest.raises(TypeError):
        k.candump_fixed(**dict(cd, starts=np.array([0, 14], np.int32)))


PROBE = """
import json, sys
from pathlib import Path
import numpy as np
from diagd.diagnosis.detect import _eq8_loop
from diagd.diagnosis.llvmkernels import LlvmKernels
k = LlvmKernels(Path(sys.argv[1]))
x = np.random.default_rng(3).normal(size=(300, 2))
out = np.empty_like(x)
k.eq8_loop(x, 0.9, np.zeros(2), out)
text = k.table_bytes([(x[:, 0], ".6g"), (np.arange(300), "d")]).decode()
want = "".join(f"{a:.6g},{b}\\n" for a, b in zip(x[:, 0].tolist(), range(300)))
print(json.dumps({"binding": "llvmlite.binding" in sys.modules, "compiled": k.compiled,
                  "eq8": bool(np.array_equal(out, _eq8_loop(x, 0.9, 0))), "text": text == want,
                  "version": k.version, "cache": str(k.cache_path)}))
"""


@pytest.mark.parametrize("binding", ["direct", "llvmlite.binding"])
def test_cached_code_loads_without_llvmlite_binding(cached, binding):
    """The usual run reads the cache through libllvmlite's C functions (llvmlite.binding's
    import: 40 ms); DIAGD_LLVMLITE_BINDING=1 (or another llvmlite) goes llvmlite's way."""
    import json
    import os
    import platform
    import subprocess
    import sys

    import llvmlite

    folder, first = cached
    env = {k: v for k, v in os.environ.items() if k != "DIAGD_LLVMLITE_BINDING"}
    if binding != "direct":
        env["DIAGD_LLVMLITE_BINDING"] = "1"
    r = subprocess.run([sys.executable, "-c", PROBE, str(folder)], capture_output=True,
                       text=True, timeout=120, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["eq8"] and got["text"] and not got["compiled"]
    assert got["version"] == first.version and got["cache"] == str(first.cache_path)
    direct = (
        binding == "direct"
        and sys.platform.startswith("linux")
        and llvmlite.__version__.startswith(llvmkernels._DIRECT_LLVMLITE)
        and platform.machine().lower() not in ("arm64", "aarch64")
    )
    assert got["binding"] is not direct
