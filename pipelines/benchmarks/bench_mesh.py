"""Time mesh extraction (``FluidSurface.to_mesh``) per sub-stage, reference against fast.

    python -m pipelines.benchmarks.bench_mesh [--scene dam|analytic] [--particles 1000000] [--repeat 1]

``dam`` (default) reconstructs the synthetic dam-break scene of ``bench_stages.py`` once
(the shipped model; minutes at 1 M particles) and caches the narrow band as an ``.npz``
under the temporary directory, so later runs time the mesh stage alone on the very same
surface (``--refresh`` reconstructs it again). ``analytic`` needs no network: the exact SDF of the same scene's shapes (a 2:1:1
block, a sphere above it and small droplets), sampled at the same ``h`` and clamped.

Sub-stages, through the public API only: marching cubes + welding
(``marching_cubes_band(surface, method=...)``) and the whole ``extract_mesh(surface,
method=...)`` (marching cubes, clean-up — pymeshlab for the reference, its exact
pre-checks for the fast path — conversion to Open3D and vertex normals); their
difference is reported as clean-up + Open3D. Both methods run on the same surface in the
same process, and the script checks that they give the same mesh (up to vertex
relabelling, triangle order and 1e-9·h in positions).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from o3d_fluidsurf.formats.atomic import write_atomic
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.ops.meshing import extract_mesh, marching_cubes_band
from o3d_fluidsurf.structures.blocks import BlockGrid
from o3d_fluidsurf.surface import FluidSurface


def _cache_path(n_particles: int) -> Path:
    return Path(tempfile.gettempdir()) / f"o3d_fluidsurf_bench_mesh_dam_{n_particles}.npz"


def dam_surface(n_particles: int, refresh: bool = False) -> FluidSurface:
    """The reconstructed dam-break scene of ``n_particles`` (cached after the first call)."""
    path = _cache_path(n_particles)
    if path.is_file() and not refresh:
        z = np.load(path)
        grid = BlockGrid(z["keys"], z["data"], float(z["fill"]))
        return FluidSurface(grid, float(z["voxel_size"]), z["origin_index"], float(z["band"]))
    import o3d_fluidsurf as fs
    from pipelines.benchmarks.scenes import dam_break_scene

    points, dx = dam_break_scene(n_particles)
    t0 = time.perf_counter()
    s = fs.reconstruct(points, dx)
    print(f"reconstructed {len(points):,} particles in {time.perf_counter() - t0:.1f} s (cached to {path})")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                keys=s.grid.keys,
                data=s.grid.data,
                fill=s.grid.fill,
                voxel_size=s.voxel_size,
                origin_index=s.origin_index,
                band=s.band,
            )

    write_atomic(path, write)
    return s


def analytic_surface(n_particles: int, seed: int = 0) -> FluidSurface:
    """Exact SDF of the dam-break shapes at the spacing ``reconstruct`` would use, clamped to 4 h."""
    spacing = 1.0 / 100.0
    dx = spacing * 2.0 ** (1.0 / 3.0)
    h = dx / 2.0
    band = 4.0 * h
    side = (0.85 * n_particles / 2.0) ** (1.0 / 3.0) * spacing
    size = np.array([2 * side, side, side])
    r = (0.13 * n_particles * 3 / (4 * np.pi)) ** (1.0 / 3.0) * spacing
    centre = np.array([side, 0.5 * side, side + 1.6 * r])
    rng = np.random.default_rng(seed)
    drops = rng.uniform([0.0, 0.0, side], [2 * side, side, side + 3.5 * r], (int(2e-4 * n_particles), 3))
    drop_r = rng.uniform(1.5 * h, 4.0 * h, drops.shape[0])
    lo = np.floor(-band / h).astype(np.int64) - 2
    hi = np.ceil(np.array([2 * side, side, side + 3.5 * r + 4 * h]) / h).astype(np.int64) + 6
    axes = [np.arange(lo, b, dtype=np.int64) * h for b in hi]
    phi = np.full(tuple(len(a) for a in axes), band, np.float32)
    for i, x in enumerate(axes[0]):  # one x slab at a time keeps memory small
        y, z = np.meshgrid(axes[1], axes[2], indexing="ij")
        p = np.stack([np.full_like(y, x), y, z], axis=-1)
        q = np.abs(p - size / 2) - size / 2
        box = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        d = np.minimum(box, np.linalg.norm(p - centre, axis=-1) - r)
        near = np.abs(drops[:, 0] - x) < 5 * h
        for c, rr in zip(drops[near], drop_r[near]):
            d = np.minimum(d, np.linalg.norm(p - c, axis=-1) - rr)
        phi[i] = np.clip(d, -band, band)
    return FluidSurface.from_dense(phi, origin=np.full(3, lo * h), voxel_size=h, band=band)


def _timed(fn: Callable[[], object]) -> tuple[object, tuple[float, float]]:
    """``fn()`` and its (wall, CPU) seconds; CPU counts every thread of the process."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - t0, time.process_time() - c0)


def same_mesh(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray, atol: float) -> bool:
    """Are two meshes the same up to vertex relabelling, triangle order and ``atol`` in positions?

    Vertices are matched by sorting their positions (well defined when no two vertices of
    a mesh lie within ``atol``, true for marching cubes); a triangle is compared as the
    cyclic sequence of its vertices, so orientation counts.
    """
    if va.shape != vb.shape or fa.shape != fb.shape:
        return False
    oa, ob = np.lexsort(va.T[::-1]), np.lexsort(vb.T[::-1])
    if not np.allclose(va[oa], vb[ob], rtol=0.0, atol=atol):
        return False
    rank_a = np.empty(len(va), np.int64)
    rank_a[oa] = np.arange(len(va))
    rank_b = np.empty(len(vb), np.int64)
    rank_b[ob] = np.arange(len(vb))

    def canonical(f: np.ndarray) -> np.ndarray:
        r = np.argmin(f, axis=1)  # rotate each triangle to start at its smallest index
        c = np.take_along_axis(f, (r[:, None] + np.arange(3)[None]) % 3, axis=1)
        return c[np.lexsort(c.T[::-1])]

    return bool(np.array_equal(canonical(rank_a[fa]), canonical(rank_b[fb])))


def run(surface: FluidSurface, method: str) -> tuple[dict[str, tuple[float, float]], np.ndarray, np.ndarray]:
    """Sub-stage (wall, CPU) timings of ``extract_mesh(surface)`` on the compiled kernels
    (``method="fast"``) or their references (``"reference"``), and its mesh."""
    t: dict[str, tuple[float, float]] = {}
    backend = reference_kernels() if method == "reference" else contextlib.nullcontext()
    with backend:
        _vf, t["marching cubes + weld"] = _timed(lambda: marching_cubes_band(surface, 0.0))
        mesh, whole = _timed(lambda: extract_mesh(surface, 0.0))
    mc = t["marching cubes + weld"]
    t["clean-up + Open3D"] = (max(whole[0] - mc[0], 0.0), max(whole[1] - mc[1], 0.0))  # a difference: noisy
    t["total"] = whole
    return t, np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=["dam", "analytic"], default="dam")
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=1, help="fast-path repeats (min is reported)")
    ap.add_argument("--no-reference", action="store_true", help="time the fast path only")
    ap.add_argument("--refresh", action="store_true", help="reconstruct the dam scene again (new model or code)")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    surface = dam_surface(a.particles, a.refresh) if a.scene == "dam" else analytic_surface(a.particles)
    nodes = len(surface.grid) * surface.grid.block**3
    band_nodes = int((np.abs(surface.grid.data) < surface.band).sum())
    print(
        f"scene {a.scene}: {len(surface.grid):,} blocks ({nodes:,} nodes, {band_nodes:,} strictly inside ±band), "
        f"h = {surface.voxel_size:.5f}"
    )
    # Compile the kernels outside the timings (numba caches them on disk after the first run).
    tiny = FluidSurface.from_dense(np.linspace(-1, 1, 27).reshape(3, 3, 3), origin=(0, 0, 0), voxel_size=1.0, band=1.0)
    extract_mesh(tiny)
    rows: dict[str, dict[str, tuple[float, float]]] = {}
    fast_t: dict[str, tuple[float, float]] = {}
    for _ in range(a.repeat):
        t, vf, ff = run(surface, "fast")
        if not fast_t or t["total"][0] < fast_t["total"][0]:  # the fastest repeat, whole
            fast_t = t
    rows["fast"] = fast_t
    print(f"fast mesh: {len(vf):,} vertices, {len(ff):,} triangles")
    if not a.no_reference:
        rows["reference"], vr, fr = run(surface, "reference")
        same = same_mesh(vr, fr, vf, ff, atol=1e-9 * surface.voxel_size)
        print(f"reference mesh: {len(vr):,} vertices, {len(fr):,} triangles; same as fast: {same}")
    import numba

    print(
        f"\nseconds, wall (CPU, all threads); numba threads {numba.get_num_threads()}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}"
    )
    print(f"{'sub-stage':<24}" + "".join(f"{m:>22}" for m in rows) + ("   speed-up (wall)" if len(rows) == 2 else ""))
    for k in fast_t:
        cells = []
        for row in rows.values():
            w, c = row.get(k, (math.nan, math.nan))
            cells.append(" " * 22 if math.isnan(w) else f"{w:>12.3f}" + (" " * 9 if math.isnan(c) else f" ({c:6.3f})"))
        line = f"{k:<24}" + "".join(f"{x:>22}" for x in cells)
        if len(rows) == 2 and k in rows["reference"]:
            fast_wall = rows["fast"][k][0]
            line += f"{rows['reference'][k][0] / fast_wall:>10.1f}×" if fast_wall >= 1e-3 else f"{'–':>11}"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
