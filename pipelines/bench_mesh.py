"""Time mesh extraction (``FluidSurface.to_mesh``) per sub-stage, reference against fast.

    python pipelines/bench_mesh.py [--scene dam|analytic] [--particles 1000000] [--repeat 1]

``dam`` (default) reconstructs the synthetic dam-break scene of ``bench_stages.py`` once
(the shipped model; minutes at 1 M particles) and caches the narrow band as an ``.npz``
under the temporary directory, so later runs time the mesh stage alone on the very same
surface (``--refresh`` reconstructs it again). ``analytic`` needs no network: the exact SDF of the same scene's shapes (a 2:1:1
block, a sphere above it and small droplets), sampled at the same ``h`` and clamped.

Sub-stages: marching cubes + welding (``marching_cubes_band``), clean-up (pymeshlab for
the reference; the exact checks of ``mesh._clean_fast`` for the fast path), conversion to
Open3D (vertices, triangles, vertex normals). Both methods run on the same surface in the
same process, and the script checks that they give the same mesh.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from o3d_fluidsurf.formats import meshing as mesh_mod
from o3d_fluidsurf.formats.atomic import write_atomic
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
    from scenes import dam_break_scene

    import o3d_fluidsurf as fs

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


def run(surface: FluidSurface, method: str) -> tuple[dict[str, tuple[float, float]], np.ndarray, np.ndarray]:
    """Sub-stage (wall, CPU) timings of one ``extract_mesh`` equivalent, and its mesh."""
    import open3d as o3d

    t: dict[str, tuple[float, float]] = {}
    if method == "reference":
        (v, f), t["marching cubes + weld"] = _timed(lambda: mesh_mod._marching_cubes_band_reference(surface, 0.0))
        (v2, f2), t["clean-up"] = _timed(lambda: mesh_mod._clean(v, f))
    else:
        passes: dict[str, float] = {}
        (v, f, flags), t["marching cubes + weld"] = _timed(
            lambda: mesh_mod._marching_cubes_band_fast(surface, 0.0, timings=passes)
        )
        for k, x in passes.items():
            t[f"  {k}"] = (x, math.nan)
        (v2, f2), t["clean-up"] = _timed(lambda: mesh_mod._clean_fast(v, f, flags))

    def to_o3d() -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh()
        m.vertices = o3d.utility.Vector3dVector(np.ascontiguousarray(v2, dtype=np.float64))
        m.triangles = o3d.utility.Vector3iVector(np.ascontiguousarray(f2, dtype=np.int32))
        m.compute_vertex_normals()
        return m

    _m, t["to Open3D + normals"] = _timed(to_o3d)
    top = [x for k, x in t.items() if not k.startswith(" ")]
    t["total"] = (sum(x[0] for x in top), sum(x[1] for x in top))
    return t, v2, f2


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
    mesh_mod.extract_mesh(tiny)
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
        same = mesh_mod._same_mesh(vr, fr, vf, ff, atol=1e-9 * surface.voxel_size)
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
            line += f"{rows['reference'][k][0] / max(rows['fast'][k][0], 1e-9):>10.1f}×"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
