"""Open3D pipeline: crop a particle frame, reconstruct, decimate, colour by speed, write GLB.

    python -m pipelines.examples.example_crop_decimate_glb [--input FRAME] [--out out] [--keep 0.5] [--reduction 4]

1. read a frame with its per-particle velocity (``read_particle_data``) and view it as an
   ``open3d.geometry.PointCloud``;
2. crop it with an ``AxisAlignedBoundingBox`` (the lower ``--keep`` fraction along x of
   the particles' own box, unless ``--min``/``--max`` are given);
3. ``o3d_fluidsurf.reconstruct`` the cropped cloud;
4. decimate the mesh with ``simplify_quadric_decimation``;
5. colour its vertices by the speed interpolated from the particles
   (``o3d_fluidsurf.ops.attributes.interpolate``, SPH kernel of radius 3Δx);
6. write a binary glTF (``.glb``) for any web viewer or Blender.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

import o3d_fluidsurf as fs
from o3d_fluidsurf.formats.mesh_files import write_mesh
from o3d_fluidsurf.formats.particle_files import read_particle_data
from o3d_fluidsurf.ops.attributes import default_radius, interpolate

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "tests" / "data" / "dam_break_frame_9_6859_particles.bgeo"

# A perceptually ordered ramp (dark blue → teal → yellow), enough for a speed map.
_RAMP = np.array([[0.18, 0.05, 0.43], [0.13, 0.38, 0.56], [0.12, 0.62, 0.54], [0.44, 0.81, 0.34], [0.99, 0.91, 0.15]])


def colour_map(values: np.ndarray) -> np.ndarray:
    """``(M,)`` values → ``(M, 3)`` RGB in [0, 1], min → dark blue, max → yellow."""
    lo, hi = float(values.min()), float(values.max())
    t = (values - lo) / (hi - lo) if hi > lo else np.zeros_like(values)
    x = t * (len(_RAMP) - 1)
    i = np.minimum(x.astype(int), len(_RAMP) - 2)
    f = (x - i)[:, None]
    return (1 - f) * _RAMP[i] + f * _RAMP[i + 1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", type=Path, default=DEFAULT, help="particle file with a velocity attribute")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--keep", type=float, default=0.5, help="fraction of the x extent kept by the default crop box")
    ap.add_argument("--min", type=float, nargs=3, metavar=("X", "Y", "Z"), help="crop box lower corner")
    ap.add_argument("--max", type=float, nargs=3, metavar=("X", "Y", "Z"), help="crop box upper corner")
    ap.add_argument("--reduction", type=float, default=4.0, help="decimate to 1/REDUCTION of the triangles")
    ap.add_argument("--voxel-size", type=float, default=None, help="Δx (default: ~2 particles per cell)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)

    data = read_particle_data(a.input, ["velocity"])
    pcd = data.to_point_cloud()
    lo, hi = pcd.get_min_bound(), pcd.get_max_bound()
    if a.min is None or a.max is None:
        hi = hi.copy()
        hi[0] = lo[0] + a.keep * (hi[0] - lo[0])
    box = o3d.geometry.AxisAlignedBoundingBox(np.asarray(a.min or lo, float), np.asarray(a.max or hi, float))
    index = np.asarray(box.get_point_indices_within_bounding_box(pcd.points), dtype=np.int64)
    if index.size == 0:
        print(f"the crop box {box} holds no particles", file=sys.stderr)
        return 2
    cropped = pcd.select_by_index(index.tolist())  # an Open3D op; the attributes follow via the same indices
    particles = data.subset(index)

    t0 = time.perf_counter()
    surface = fs.reconstruct(cropped, a.voxel_size)
    mesh = surface.to_mesh()
    t1 = time.perf_counter()
    target = max(4, int(len(mesh.triangles) / a.reduction))
    small = mesh.simplify_quadric_decimation(target_number_of_triangles=target)
    small.compute_vertex_normals()

    radius = default_radius(surface)
    speed = np.linalg.norm(
        interpolate(particles.positions, particles.attribute("velocity"), np.asarray(small.vertices), radius), axis=1
    )
    small.vertex_colors = o3d.utility.Vector3dVector(colour_map(speed))
    glb = write_mesh(small, a.out / f"{a.input.name.split('.')[0]}_cropped.glb")

    print(
        f"{len(particles):,} of {len(data):,} particles in the box; reconstructed in {t1 - t0:.1f} s; "
        f"{len(mesh.triangles):,} → {len(small.triangles):,} triangles; "
        f"speed {speed.min():.3g}…{speed.max():.3g} (radius {radius:.3g})"
    )
    print(glb)
    return 0


if __name__ == "__main__":
    sys.exit(main())
