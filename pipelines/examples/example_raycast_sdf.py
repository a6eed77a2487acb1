"""Open3D pipeline: compare the reconstructed SDF with the mesh through a RaycastingScene.

    python -m pipelines.examples.example_raycast_sdf [--input FRAME] [--points 20000] [--seed 0]

1. reconstruct a particle frame (``o3d_fluidsurf.reconstruct``) and mesh it;
2. put the mesh into ``open3d.t.geometry.RaycastingScene`` and compute, at random query
   points in the narrow band, the mesh's signed distance (``compute_signed_distance``)
   and occupancy (``compute_occupancy``);
3. compare them with the reconstruction's own field, ``surface.sample`` (trilinear φ):
   inside/outside agreement and the distance difference in output voxels ``h``.

The mesh is φ's zero level set, so the two agree on inside/outside almost everywhere and
their distances agree closely near the surface; farther out φ is the network's estimate
of a distance, which the mesh distance measures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

import o3d_fluidsurf as fs
from o3d_fluidsurf.formats.particle_files import read_particles

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "tests" / "data" / "dam_break_frame_9_6859_particles.bgeo"


def compare(surface: fs.FluidSurface, mesh: o3d.geometry.TriangleMesh, n_points: int, seed: int) -> dict[str, float]:
    """Agreement of ``surface.sample`` with the mesh's signed distance and occupancy.

    Query points are uniform in the surface's bounds (grown by the band), kept where
    ``|φ| < band / 2`` (where φ is a distance, not the clamped band value).

    Returns
    -------
    dict with ``points`` (how many were compared), ``sign_agreement`` and
    ``occupancy_agreement`` (fractions), ``median_abs_diff_h``, ``p95_abs_diff_h`` and
    ``near_median_abs_diff_h`` (within one ``h`` of the surface), in units of ``h``.
    """
    rng = np.random.default_rng(seed)
    lo, hi = surface.bounds
    lo, hi = lo - surface.band, hi + surface.band
    qs, phis, found = [], [], 0
    for _ in range(50):  # the band is a thin shell of the box: draw until enough land in it
        q = rng.uniform(lo, hi, (4 * n_points, 3))
        phi = surface.sample(q)
        keep = np.abs(phi) < 0.5 * surface.band
        qs.append(q[keep])
        phis.append(phi[keep])
        found += int(keep.sum())
        if found >= n_points:
            break
    q, phi = np.concatenate(qs)[:n_points], np.concatenate(phis)[:n_points]

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    qt = o3d.core.Tensor(q.astype(np.float32))
    # Three rays per point: one ray that grazes an edge can flip a sign.
    d = scene.compute_signed_distance(qt, nsamples=3).numpy().astype(np.float64)
    occ = scene.compute_occupancy(qt, nsamples=3).numpy() > 0.5
    h = surface.voxel_size
    diff = np.abs(d - phi) / h
    near = np.abs(phi) < h
    return {
        "points": float(q.shape[0]),
        "sign_agreement": float(np.mean((d < 0) == (phi < 0))),
        "occupancy_agreement": float(np.mean(occ == (phi < 0))),
        "median_abs_diff_h": float(np.median(diff)),
        "p95_abs_diff_h": float(np.percentile(diff, 95)),
        "near_median_abs_diff_h": float(np.median(diff[near])) if near.any() else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", type=Path, default=DEFAULT)
    ap.add_argument("--points", type=int, default=20000, help="query points in the band")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--voxel-size", type=float, default=None, help="Δx (default: ~2 particles per cell)")
    a = ap.parse_args(argv)
    surface = fs.reconstruct(read_particles(a.input), a.voxel_size)
    mesh = surface.to_mesh()
    r = compare(surface, mesh, a.points, a.seed)
    print(
        f"{int(r['points']):,} points in the band of {a.input.name} (h = {surface.voxel_size:.4g}): "
        f"inside/outside agree {100 * r['sign_agreement']:.2f} % (signed distance), "
        f"{100 * r['occupancy_agreement']:.2f} % (occupancy); "
        f"|mesh distance − φ| median {r['median_abs_diff_h']:.3f} h, 95th percentile {r['p95_abs_diff_h']:.3f} h, "
        f"within 1 h of the surface median {r['near_median_abs_diff_h']:.3f} h"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
