"""The package's shape (issue 22): no import cycle (deferred and ``TYPE_CHECKING`` imports
counted), the layers kept (``pyproject.toml``'s import-linter contracts, ``TYPE_CHECKING``
imports included), one backend choice per stage, small modules and functions.

Cross-module private names: ``tests/test_private_names.py``.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "o3d_fluidsurf"

#: Modules allowed past ~500 lines, each with the reason it reads better whole.
LONG_MODULES = {
    # the marching-cubes tables and the compiled passes that index them belong together
    "kernels/meshing.py": 800,
    # one reader per particle format (ply, vtk, xyz, bgeo, npz, ...) behind one dispatch table
    "formats/particle_files.py": 620,
    # marching cubes over the band: the compiled passes' driver and its numpy reference side by side
    "ops/meshing.py": 560,
}

#: Functions allowed past ~80 lines (docstring not counted), each with its reason.
LONG_FUNCTIONS = {
    # numba kernels: one loop nest per block; split into calls the compiled code would pay per cell
    "kernels/meshing.py:_cell_row": 100,
    "kernels/meshing.py:_emit_block": 100,
    "kernels/pruning.py:_tile_labels_py": 100,
    # the compiled marching cubes' passes in order, each one profiling scope
    "ops/meshing.py:_marching_cubes_band_fast": 110,
    # the VDB reader: one pass over the file's grids, each kind checked where it is read
    "formats/vdb_read.py:read_vdb": 95,
}

#: The stage modules that choose compiled or reference kernels: each asks ``use_compiled`` in one place.
MAX_BACKEND_CHOICES = 1


def _import_graph():
    grimp = pytest.importorskip("grimp")
    return grimp.build_graph("o3d_fluidsurf", exclude_type_checking_imports=False)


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
        assert lines <= LONG_MODULES.get(rel, 500), f"{rel} has {lines} lines"


def _function_lengths(path: Path) -> dict[str, int]:
    """``{name: lines}`` of every function in ``path``, its docstring not counted."""
    out = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines = node.end_lineno - node.lineno + 1  # type: ignore[operator]
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                lines -= first.end_lineno - first.lineno + 1  # type: ignore[operator]
            out[node.name] = max(lines, out.get(node.name, 0))
    return out


def test_functions_stay_short():
    long = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE).as_posix()
        for name, lines in _function_lengths(p).items():
            if lines > LONG_FUNCTIONS.get(f"{rel}:{name}", 80):
                long[f"{rel}:{name}"] = lines
    assert long == {}


def test_one_backend_choice_per_module():
    # "compiled or reference" is resolved once per stage module (its _compiled helper) and handed down
    counts = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        calls = len(re.findall(r"\buse_compiled\(\)", p.read_text()))
        if calls:
            counts[p.relative_to(PACKAGE).as_posix()] = calls
    assert counts, "no module asks use_compiled: the check lost its target"
    assert {k: v for k, v in counts.items() if v > MAX_BACKEND_CHOICES} == {}
    # the model does not import the kernel runtime: the compiled head is handed to it
    assert "kernels.runtime" not in (PACKAGE / "model" / "network.py").read_text()
