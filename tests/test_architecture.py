"""The package's shape: no import cycle (deferred imports counted), the layers kept, small modules."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "o3d_fluidsurf"

#: Modules allowed past ~600 lines, each with the reason it reads better whole.
LONG_MODULES = {
    # the marching-cubes tables and the kernels that index them belong together
    "kernels/meshing.py": 800,
    # one command-line module: parser, options and commands read top to bottom
    "cli.py": 800,
}


def _import_graph():
    grimp = pytest.importorskip("grimp")
    return grimp.build_graph("o3d_fluidsurf", exclude_type_checking_imports=True)


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    mods = sorted(graph.modules)
    adj = {m: sorted(set(graph.find_modules_directly_imported_by(m)) & set(mods)) for m in mods}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []
    counter = 0
    for root in mods:
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on.add(v)
            if i < len(adj[v]):
                work.append((v, i + 1))
                w = adj[v][i]
                if w not in index:
                    work.append((w, 0))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            for w in adj[v]:
                if w in on:
                    low[v] = min(low[v], low[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle_deferred_imports_included():
    graph = _import_graph()
    assert len(graph.modules) > 40  # the whole package was scanned
    assert _cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
    grimp = pytest.importorskip("grimp")
    g = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        g.add_module(m)
    g.add_import(importer="p.a", imported="p.b")
    g.add_import(importer="p.b", imported="p.c")
    g.add_import(importer="p.c", imported="p.a")
    assert _cycles(g) == [["p.a", "p.b", "p.c"]]


@pytest.mark.skipif(
    shutil.which("lint-imports") is None and importlib.util.find_spec("importlinter") is None,
    reason="import-linter not installed (the dev extra)",
)
def test_layer_contracts_kept():
    exe = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(exe)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:]
    assert "BROKEN" not in out.stdout


def test_top_level_is_small_and_shadows_nothing():
    top = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(top) <= 8, top
    stdlib = set(sys.stdlib_module_names)
    for p in PACKAGE.rglob("*.py"):
        assert p.stem not in stdlib or p.stem in {"__init__", "__main__"}, f"{p} shadows the standard library"


def test_modules_stay_small():
    for p in PACKAGE.rglob("*.py"):
        rel = p.relative_to(PACKAGE).as_posix()
        lines = len(p.read_text().splitlines())
        assert lines <= LONG_MODULES.get(rel, 600), f"{rel} has {lines} lines"
