"""φ of two versions of o3d_fluidsurf on the same scenes, node by node (float32).

    python -m pipelines.tools.compare_versions [--before 0cf2a37] [--precision float32] [--json OUT]

The performance work must not change results: this reconstructs the test scenes with
the package at git revision ``--before`` (checked out into a temporary worktree) and
with the working tree, each in its own subprocess (``PYTHONPATH`` set to that tree's root;
the particles are read and the synthetic scene is made once, here, and handed to both as
``.npy`` files), and prints for every scene the
largest and mean difference of φ over all stored nodes, in units of Δx. 0cf2a37 is
the last commit before the performance issue's changes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

# Real frames shipped with the tests, and a synthetic dam break (the benchmark's scene).
SCENES = {
    "dam_break_frame_23": "tests/data/dam_break_frame_23_24389_particles.bgeo",
    "double_dam_break_frame_01": "tests/data/double_dam_break_frame_01_4732_particles.vtk",
    "cube": "tests/data/cube_2366_particles.vtk",
    "free_particles": "tests/data/free_particles_125_particles.vtk",
    "synthetic_100k": "synthetic:100000",
}

_WORKER = r"""
import sys, json, numpy as np
import o3d_fluidsurf as fs
scenes = json.loads(sys.argv[1]); out = sys.argv[2]; precision = sys.argv[3]
model = sys.argv[4] if len(sys.argv) > 4 and sys.argv[4] else None
kw = {} if model is None else {"model": model}
params = fs.ReconstructionParams(precision=precision) if precision != "default" else fs.ReconstructionParams()
for name, (path, dx) in scenes.items():
    pts = np.load(path)
    dx = fs.suggest_voxel_size(pts) if dx is None else dx
    s = fs.reconstruct(pts, dx, params=params, threads=2, **kw)
    g = s.grid
    k, i, j, l = np.nonzero(np.ones(g.data.shape, bool))
    nodes = g.coords[k] * g.block + np.stack([i, j, l], 1) + s.origin_index
    np.savez(f"{out}/{name}.npz", nodes=nodes, values=g.data[k, i, j, l], dx=dx, band=s.band)
    print(name, len(pts), s.stats["nodes_inferred"], flush=True)
"""


def write_scenes(folder: Path) -> dict[str, tuple[str, float | None]]:
    """Each scene's particles as ``.npy`` under ``folder``: name → (path, Δx or None for suggested)."""
    from o3d_fluidsurf.formats.particle_files import read_particles
    from pipelines.benchmarks.scenes import dam_break_scene

    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, tuple[str, float | None]] = {}
    for name, src in SCENES.items():
        dx: float | None = None
        if src.startswith("synthetic:"):
            pts, dx = dam_break_scene(int(src.split(":")[1]))
        else:
            pts = read_particles(ROOT / src)
        path = folder / f"{name}.npy"
        np.save(path, np.ascontiguousarray(pts, dtype=np.float64))
        out[name] = (str(path), None if dx is None else float(dx))
    return out


def _snapshot(
    package_root: Path, scenes: dict[str, tuple[str, float | None]], out: Path, precision: str, model: str = ""
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(package_root))
    subprocess.run(
        [sys.executable, "-c", _WORKER, json.dumps(scenes), str(out), precision, model],
        check=True,
        env=env,
        cwd=str(package_root),
    )


def compare(a_dir: Path, b_dir: Path) -> dict[str, dict[str, float]]:
    """Per scene: nodes in each, max and mean |Δφ| in Δx over the union of stored nodes."""
    out = {}
    for name in SCENES:
        A, B = np.load(a_dir / f"{name}.npz"), np.load(b_dir / f"{name}.npz")
        dx, band = float(A["dx"]), float(A["band"])
        nodes = np.concatenate([A["nodes"], B["nodes"]])
        uniq, inv = np.unique(nodes, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        va = np.full(len(uniq), band, np.float64)
        vb = np.full(len(uniq), band, np.float64)
        va[inv[: len(A["nodes"])]] = A["values"]
        vb[inv[len(A["nodes"]) :]] = B["values"]
        d = np.abs(va - vb) / dx
        out[name] = {
            "nodes_before": int(len(A["nodes"])),
            "nodes_after": int(len(B["nodes"])),
            "max_dx": float(d.max()),
            "mean_dx": float(d.mean()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="0cf2a37", help="git revision of the reference version")
    ap.add_argument("--precision", default="float32", help="float32, bfloat16, auto, or 'default' (each version's own)")
    ap.add_argument(
        "--model",
        default="",
        help="a shipped model's name for both versions (e.g. v1, once the default moved to v2-ft); "
        "default: each version's own default",
    )
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="o3dfs-compare-") as tmp:
        wt = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(wt), a.before], check=True)
        try:
            prec_before = "default" if a.precision == "default" else "float32" if a.precision == "auto" else a.precision
            scenes = write_scenes(Path(tmp) / "scenes")
            _snapshot(wt, scenes, Path(tmp) / "a", prec_before, a.model)
            _snapshot(ROOT, scenes, Path(tmp) / "b", a.precision, a.model)
            res = compare(Path(tmp) / "a", Path(tmp) / "b")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=False)
    print(f"\n{'scene':<28}{'nodes before':>14}{'nodes after':>13}{'max |Δφ|/Δx':>14}{'mean |Δφ|/Δx':>14}")
    for name, r in res.items():
        print(f"{name:<28}{r['nodes_before']:>14,}{r['nodes_after']:>13,}{r['max_dx']:>14.3g}{r['mean_dx']:>14.3g}")
    if a.json:
        a.json.write_text(json.dumps({"before": a.before, "precision": a.precision, "scenes": res}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
