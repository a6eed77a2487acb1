"""Band skipping (issue 17): surface neutrality, node counts, Lipschitz bound and inference speed-up.

python -m pipelines.benchmarks.bench_band_skip [--bands 4 2 1.5] [--particles 300000] [--repeat 3] [--threads 1]

For each scene (the real frames in tests/data, and a synthetic dam break with
``--particles``) and band, reconstructs with ``band_skipping`` off and on, alternating
(ABAB… in one process), and prints: the largest |Δφ| over the nodes in the band of
either run (in Δx), the nodes off by more than 10⁻⁵·Δx (the cheap test's misses the
fallback did not catch), the nodes skipped and recomputed by the fallback, the nodes
inferred, whether the meshes have the same vertices and faces and their largest vertex
offset (in Δx), and the median inference time of each. With band 4 (no clamping in
range) it measures the network's Lipschitz ratio max |φ(p) − φ(q)| / |p − q| over
neighbouring nodes (axis, face- and body-diagonal) both inferred and inside the band.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from pathlib import Path

import numpy as np

import o3d_fluidsurf as fs
from o3d_fluidsurf.formats.particle_files import read_particles
from o3d_fluidsurf.structures.blocks import unpack_keys

ROOT = Path(__file__).resolve().parents[2]
FRAMES = [
    "dam_break_frame_23_24389_particles.bgeo",
    "dam_break_frame_9_6859_particles.bgeo",
    "double_dam_break_frame_01_4732_particles.vtk",
    "cube_2366_particles.vtk",
    "free_particles_125_particles.vtk",
]


def node_values(surface: fs.FluidSurface) -> dict[tuple[int, int, int], np.ndarray]:
    grid = surface.level_set.grid if hasattr(surface, "level_set") else surface.grid
    return {tuple(int(v) for v in k): d for k, d in zip(unpack_keys(grid.keys), grid.data)}


def compare(a: fs.FluidSurface, b: fs.FluidSurface, band: float, dx: float) -> tuple[float, int, int]:
    """Largest |Δφ|/Δx over nodes in the band of either, nodes off by > 1e-5 Δx, nodes in the band."""
    va, vb = node_values(a), node_values(b)
    worst, wrong, inband = 0.0, 0, 0
    fill = np.full((8, 8, 8), np.float32(band))
    for k in set(va) | set(vb):
        x, y = va.get(k, fill), vb.get(k, fill)
        m = (np.abs(x) < band) | (np.abs(y) < band)
        if not m.any():
            continue
        d = np.abs(x[m].astype(np.float64) - y[m]) / dx
        worst = max(worst, float(d.max()))
        wrong += int((d > 1e-5).sum())
        inband += int(m.sum())
    return worst, wrong, inband


def mesh_offset(a: fs.FluidSurface, b: fs.FluidSurface, dx: float) -> tuple[bool, float]:
    ma, mb = a.to_mesh(), b.to_mesh()
    va, vb = np.asarray(ma.vertices), np.asarray(mb.vertices)
    fa, fb = np.asarray(ma.triangles), np.asarray(mb.triangles)
    if va.shape != vb.shape or fa.shape != fb.shape:
        return False, float("inf")
    same_faces = bool(np.array_equal(fa, fb))
    return same_faces, float(np.abs(va - vb).max(initial=0.0)) / dx


def lipschitz(surface: fs.FluidSurface, band: float) -> float:
    """max |Δφ| / distance over neighbouring nodes strictly inside the band (pruned nodes sit at ±band)."""
    _, h, phi = surface.to_dense()
    ok = np.abs(phi) < band * (1 - 1e-6)
    best = 0.0
    for d in itertools.product((-1, 0, 1), repeat=3):
        if d <= (0, 0, 0):
            continue
        sl_a = tuple(slice(max(0, -s), phi.shape[i] - max(0, s)) for i, s in enumerate(d))
        sl_b = tuple(slice(max(0, s), phi.shape[i] - max(0, -s)) for i, s in enumerate(d))
        both = ok[sl_a] & ok[sl_b]
        if both.any():
            diff = np.abs(phi[sl_a][both].astype(np.float64) - phi[sl_b][both])
            best = max(best, float(diff.max()) / (h * float(np.linalg.norm(d))))
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bands", type=float, nargs="+", default=[4.0, 2.0, 1.5])
    ap.add_argument("--particles", type=int, nargs="*", default=[])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", nargs="*", default=FRAMES)
    ap.add_argument("--lipschitz", type=float, default=None, help="band_skip_lipschitz (default: the parameter's)")
    a = ap.parse_args(argv)
    scenes = [(f.split("_particles")[0], read_particles(ROOT / "tests" / "data" / f), None) for f in a.frames]
    for n in a.particles:
        from pipelines.benchmarks.scenes import dam_break_scene

        pts, dx = dam_break_scene(n)
        scenes.append((f"dam break {len(pts):,}", pts, dx))
    extra = {} if a.lipschitz is None else {"band_skip_lipschitz": a.lipschitz}
    print(
        "scene | band | max |Δφ|/Δx in band | nodes off > 1e-5 Δx | in band | skipped | fallback | "
        "inferred off → on | mesh same | mesh max offset/Δx | inference s off → on | ratio | L"
    )
    for name, pts, dx in scenes:
        for band in a.bands:
            p_off = fs.ReconstructionParams(band=band, band_skipping=False)
            p_on = fs.ReconstructionParams(band=band, band_skipping=True, **extra)  # type: ignore[arg-type]
            t_off, t_on = [], []
            for _ in range(a.repeat):
                off = fs.reconstruct(pts, dx, params=p_off, threads=a.threads)
                on = fs.reconstruct(pts, dx, params=p_on, threads=a.threads)
                t_off.append(off.stats["timings_s"]["inference"])
                t_on.append(on.stats["timings_s"]["inference"])
            h = off.stats["feature_voxel_size"]
            worst, wrong, inband = compare(off, on, band * h, h)
            same, offset = mesh_offset(off, on, h)
            lip = f"{lipschitz(off, band * h):.3f}" if band >= 4 and len(pts) < 50_000 else "-"
            mo, mn = statistics.median(t_off), statistics.median(t_on)
            print(
                f"{name} | {band:g} | {worst:.2e} | {wrong} | {inband:,} | {on.stats['nodes_band_skipped']:,} | "
                f"{on.stats['nodes_band_fallback']:,} | {off.stats['nodes_inferred']:,} → {on.stats['nodes_inferred']:,} | "
                f"{same} | {offset:.2e} | {mo:.3f} → {mn:.3f} | {mn / mo:.3f} | {lip}",
                flush=True,
            )
    print(time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
