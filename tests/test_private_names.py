"""No private name crosses a module boundary (issue 22): a name another module uses is public.

Checked over the package, ``pipelines/`` and ``training/``: ``from m import _x``, and
``m._x`` where ``m`` is an imported module. A private *module* (``_types``, ``_version``,
``baselines/_common``) may be imported inside its own package; the names it holds are public.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = ("o3d_fluidsurf", "pipelines", "training")


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _is_ours(module: str) -> bool:
    top = module.split(".")[0]
    return top in TREES or (ROOT / "training" / f"{top}.py").exists()


def private_imports(path: Path) -> list[str]:
    """Every private name ``path`` takes from another module of ours, as "line: what"."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    modules: set[str] = set()  # local names bound to imported modules of ours
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if _is_ours(a.name):
                    modules.add(a.asname or a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and _is_ours(node.module):
            for a in node.names:
                if _private(a.name):
                    found.append(f"{node.lineno}: from {node.module} import {a.name}")
                elif _is_package(node.module) and importlib.util.find_spec(f"{node.module}.{a.name}"):
                    modules.add(a.asname or a.name)
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and _private(node.attr)
            and isinstance(node.value, ast.Name)
            and node.value.id in modules
        ):
            found.append(f"{node.lineno}: {node.value.id}.{node.attr}")
    return sorted(found, key=lambda s: int(s.split(":")[0]))


def _is_package(module: str) -> bool:
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return False
    return spec is not None and spec.submodule_search_locations is not None


def test_no_private_name_crosses_a_module():
    bad = {}
    for tree in TREES:
        for p in sorted((ROOT / tree).rglob("*.py")):
            hits = private_imports(p)
            if hits:
                bad[p.relative_to(ROOT).as_posix()] = hits
    assert bad == {}


def test_the_check_finds_private_imports(tmp_path):
    src = tmp_path / "probe.py"
    src.write_text(
        "from o3d_fluidsurf.engine.reconstruct import _Stages\n"
        "import o3d_fluidsurf.formats.vdb as vdb\n"
        "from o3d_fluidsurf.formats import frame\n"
        "vdb._hidden()\nframe._other\n"
        "from numpy import _core\n"  # not ours: allowed
    )
    assert private_imports(src) == [
        "1: from o3d_fluidsurf.engine.reconstruct import _Stages",
        "4: vdb._hidden",
        "5: frame._other",
    ]
