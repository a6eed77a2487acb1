"""``make demo``: a real SPlisHSPlasH dam-break frame → OpenVDB level set, mesh and picture.

python -m pipelines.examples.demo [--input tests/data/dam_break_frame_23_24389_particles.bgeo] [--out out]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import o3d_fluidsurf as fs
from o3d_fluidsurf.formats.images import render_mesh_png
from o3d_fluidsurf.formats.mesh_files import write_mesh
from o3d_fluidsurf.formats.particle_files import read_particles

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "tests" / "data" / "dam_break_frame_23_24389_particles.bgeo"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", type=Path, default=DEFAULT)
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--voxel-size", type=float, default=None, help="Δx (default: ~2 particles per cell)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    points = read_particles(a.input)
    t0 = time.perf_counter()
    surface = fs.reconstruct(points, a.voxel_size, progress=True)  # Δx None: ~2 particles per cell
    t1 = time.perf_counter()
    stem = a.input.name.split(".")[0]
    vdb = a.out / f"{stem}.vdb"
    surface.to_vdb(vdb)
    mesh = surface.to_mesh()
    ply = write_mesh(mesh, a.out / f"{stem}.ply")
    png = render_mesh_png(mesh, a.out / f"{stem}.png", title=f"{stem}: {len(points):,} particles", up="y")
    print(
        f"{len(points):,} particles, voxel size {surface.stats['feature_voxel_size']:.4g}, reconstructed in {t1 - t0:.1f} s;"
        f" mesh {len(mesh.vertices):,} vertices, watertight={mesh.is_watertight()}"
    )
    for p in (vdb, ply, png):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
