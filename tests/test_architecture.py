"""The layout's rules, checked on the source: layers import only downwards, no import cycle, the
numerics load without the CAN/UDS libraries, no module grows past the size a reader can hold."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "diagd"

# Lowest first. A module may import from its own layer and from layers with a smaller number.
LAYERS = {
    "diagd": 0,  # __init__: the version only
    "diagd.errors": 0,
    "diagd.schema": 0,
    "diagd.lazylog": 0,  # a module's logger, logging imported at its first message
    "diagd.startup": 0,  # the garbage collector held off during a command's start-up
    "diagd.resources": 1,
    "diagd.diagnosis": 2,
    "diagd.can": 2,
    "diagd.dtc": 3,
    "diagd.uds": 4,
    "diagd.runtime": 5,
    "diagd.views": 6,
    "diagd.fleet": 6,  # beside views (uses its figure helpers); the cli runs it
    "diagd.cli": 7,
    "diagd.__main__": 8,
    "diagd.build_default_model": 8,
}
MAX_LINES = 600


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(path: Path, name: str) -> set[str]:
    """Every diagd module ``name`` imports, at the top or inside a function (both make a cycle)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "diagd")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "diagd":
                continue
            out.add(mod)
            for a in node.names:  # `from diagd.views import plots` imports a module
                out.add(f"{mod}.{a.name}")
    mods = _modules()
    return {m for m in out if m in mods and m != name}


def _layer(mod: str) -> int:
    best = None
    for prefix, layer in LAYERS.items():
        inside = mod == prefix or mod.startswith(prefix + ".")
        if inside and (best is None or len(prefix) > len(best[0])):
            best = (prefix, layer)
    assert best is not None, f"{mod} is in no layer: add its package to LAYERS"
    return best[1]


GRAPH = {name: _imports(path, name) for name, path in _modules().items()}


def test_every_module_has_a_layer():
    for mod in GRAPH:
        _layer(mod)


def test_layers_import_only_downwards():
    bad = [
        f"{mod} (layer {_layer(mod)}) imports {dep} (layer {_layer(dep)})"
        for mod, deps in GRAPH.items()
        for dep in deps
        if _layer(dep) > _layer(mod) and dep != "diagd"
    ]
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    # Tarjan would do; a DFS that reports the first back edge names the cycle plainly.
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH.get(m, ())):
            if d.startswith(m + ".") or m.startswith(d + "."):
                continue  # a package and its own submodules
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d) :] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_modules_stay_small():
    big = {
        str(p.relative_to(ROOT)): n
        for p in PKG.rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not big, f"modules over {MAX_LINES} lines: {big}"


def test_every_module_says_what_it_is_for():
    missing = [
        str(p.relative_to(ROOT))
        for p in PKG.rglob("*.py")
        if p.name != "__main__.py" and not ast.get_docstring(ast.parse(p.read_text()))
    ]
    assert not missing, f"modules without a docstring: {missing}"


def test_no_docstring_cites_files_outside_the_repository():
    hits = [
        str(p.relative_to(ROOT))
        for p in list(PKG.rglob("*.py")) + list((ROOT / "virtual_ecu").rglob("*.py"))
        if "shared/" in p.read_text(encoding="utf-8")
    ]
    assert not hits, f"cite the paper or docs/, not shared/: {hits}"


BLOCK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"can", "cantools", "isotp", "udsoncan", "matplotlib"}:
            raise ImportError(f"blocked: {name}")
sys.meta_path.insert(0, Block())
import pkgutil, importlib, diagd.diagnosis
for m in pkgutil.iter_modules(diagd.diagnosis.__path__):
    importlib.import_module("diagd.diagnosis." + m.name)
from diagd.diagnosis.pipeline import Diagnoser
d = Diagnoser.from_file()
print("ok", d.preset)
"""


def test_numerics_need_no_can_libraries():
    """The whole diagnosis package imports, and the shipped model loads, with python-can,
    cantools, can-isotp, udsoncan and matplotlib unimportable."""
    r = subprocess.run([sys.executable, "-c", BLOCK], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok")


@pytest.mark.parametrize(
    "pkg", sorted({m.split(".")[1] for m in GRAPH if m.count(".") >= 1} - {"__main__"})
)
def test_each_package_imports_alone(pkg):
    r = subprocess.run(
        [sys.executable, "-c", f"import diagd.{pkg}"], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
