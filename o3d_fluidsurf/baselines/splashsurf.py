"""splashsurf (Löschner, Böttcher, Jeske & Bender 2023) through ``pysplashsurf``.

``pysplashsurf`` is optional (``pip install o3d_fluidsurf[baselines]``); importing this
module works without it and calling a method then raises :class:`ImportError`.

Settings, splashsurf's own conventions and recommended values:

- particle radius ``r = Δp / 2``: splashsurf's particle rest volume is ``(2r)³``, so a
  particle then has the volume ``Δp³`` the sampling gives it and ``ρ ≈ ρ₀`` inside;
- smoothing length ``2r`` (``smoothing_length = 2`` in multiples of ``r``), i.e. compact
  support ``4r = 2Δp`` of its cubic spline kernel;
- marching-cubes cube size ``= h`` (``voxel_size``); iso-surface threshold 0.6 (its default).

``splashsurf``: φ from splashsurf's own level-set function, the colour field
``c(x) = Σ_j (m / ρ_j) W(|x − x_j|)`` with splashsurf's particle densities ``ρ_j``
(``reconstruct_surface(..., global_neighborhood_list=True).particle_densities``), evaluated
by our compiled scatter on our nodes (splashsurf does not return its grid values;
the test compares ours with ``pysplashsurf.SphInterpolator`` and checks that splashsurf's
own marching-cubes vertices lie on our zero level). ``φ = (0.6 − c) · scale`` with the
flat-surface scale of the kernel (:func:`~._common.flat_level_scale`), ``+band`` where
no particle reaches. splashsurf's grid nodes are whole multiples of ``h``, like ours, so
meshing φ reproduces splashsurf's unsmoothed mesh.

``splashsurf_smoothed``: splashsurf's recommended post-processing — weighted Laplacian
mesh smoothing (``mesh_smoothing_weights=True``, 25 iterations) with marching-cubes
clean-up — changes only its mesh, so φ is the signed distance to that mesh: sign from
Open3D's ray-casting occupancy (``RaycastingScene.compute_occupancy``) at every node,
magnitude the exact point–triangle distance (compiled) within ``distance_reach`` (3h)
of the mesh and ``band`` beyond. (Open3D's ``compute_signed_distance`` gives the same
values but took ~60 µs a node here, minutes per frame at ``h = 1/200``.)
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from o3d_fluidsurf.baselines._common import (
    DEFAULT_BAND_H,
    BlockScatter,
    check_inputs,
    flat_level_scale,
    make_scatter,
    node_coordinates,
    splat_kernels,
    surface_from_blocks,
)
from o3d_fluidsurf.structures.blocks import BLOCK
from o3d_fluidsurf.structures.particles import check_voxel_size
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["splashsurf", "splashsurf_cubic", "splashsurf_smoothed"]

#: splashsurf's default (and our) rest density; it cancels in ``m / ρ``.
_REST_DENSITY = 1000.0


def _pysplashsurf() -> Any:
    try:
        import pysplashsurf
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError("the splashsurf baselines need pysplashsurf: pip install 'o3d_fluidsurf[baselines]'") from exc
    return pysplashsurf


def splashsurf_cubic(r: np.ndarray, support: float) -> np.ndarray:
    """splashsurf's cubic spline kernel ``W(r)`` of compact support ``support`` (integral 1)."""
    q = np.asarray(r, dtype=np.float64) / support
    sigma = 8.0 / (math.pi * support**3)
    return sigma * np.where(q <= 0.5, 6.0 * (q**3 - q**2) + 1.0, np.where(q <= 1.0, 2.0 * (1.0 - q) ** 3, 0.0))


def _settings(dp: float, h: float, radius_factor: float, smoothing_length: float) -> tuple[float, float, float]:
    r = 0.5 * dp * check_voxel_size(radius_factor, name="radius_factor")
    sl = check_voxel_size(smoothing_length, name="smoothing_length")
    return r, sl, h / r


def splashsurf(
    positions: Any,
    *,
    voxel_size: float,
    particle_spacing: float,
    iso: float = 0.6,
    radius_factor: float = 1.0,
    smoothing_length: float = 2.0,
    band: float = DEFAULT_BAND_H,
    threads: bool = True,
) -> FluidSurface:
    """splashsurf's level-set function (unsmoothed) as a narrow-band φ.

    Parameters
    ----------
    positions, voxel_size, particle_spacing, band : as every baseline takes them (:mod:`o3d_fluidsurf.baselines`).
    iso : float, splashsurf's iso-surface threshold (default 0.6).
    radius_factor : float, particle radius in units of ``Δp / 2`` (default 1).
    smoothing_length : float, in multiples of the particle radius (default 2).
    threads : bool, splashsurf's multi-threading.

    Returns
    -------
    FluidSurface with φ = (iso − c) · scale, negative inside.
    """
    ps = _pysplashsurf()
    t0 = time.perf_counter()
    p, h, dp, band_w = check_inputs(positions, voxel_size, particle_spacing, band)
    r, sl, cube = _settings(dp, h, radius_factor, smoothing_length)
    rec = ps.reconstruct_surface(
        p,
        particle_radius=r,
        rest_density=_REST_DENSITY,
        smoothing_length=sl,
        cube_size=cube,
        iso_surface_threshold=iso,
        multi_threading=threads,
        global_neighborhood_list=True,
    )
    rho = np.asarray(rec.particle_densities, dtype=np.float64)
    t1 = time.perf_counter()
    surface = _colour_surface(p, rho, r, sl, h, iso, band_w)
    surface.stats.update(
        method="splashsurf",
        particle_radius=r,
        compact_support=2.0 * sl * r,
        seconds_splashsurf=t1 - t0,
        seconds=time.perf_counter() - t0,
    )
    return surface


def _colour_surface(
    p: np.ndarray, rho: np.ndarray, r: float, sl: float, h: float, iso: float, band_w: float
) -> FluidSurface:
    support = 2.0 * sl * r  # splashsurf: compact support = twice the smoothing length
    mass = (2.0 * r) ** 3 * _REST_DENSITY
    volume = mass / rho
    _, scale = flat_level_scale(lambda rr: splashsurf_cubic(rr, support), support, iso)
    sc = make_scatter(p, h, support)
    acc = np.zeros((sc.n_blocks, BLOCK, BLOCK, BLOCK), np.float64)
    # node units: W scales by h⁻³ and V by h³
    splat_kernels().scatter_cubic(sc.block_coords, sc.offsets, sc.particles, sc.u, support / h, volume / h**3, acc)
    phi = np.where(acc > 0.0, (iso - acc) * scale, band_w)
    return surface_from_blocks(sc, phi, h, band_w, {"iso": iso, "scale": scale, "band": band_w})


def splashsurf_smoothed(
    positions: Any,
    *,
    voxel_size: float,
    particle_spacing: float,
    iso: float = 0.6,
    radius_factor: float = 1.0,
    smoothing_length: float = 2.0,
    smoothing_iters: int = 25,
    mesh_cleanup: bool = True,
    distance_reach: float = 3.0,
    band: float = DEFAULT_BAND_H,
    threads: bool = True,
) -> FluidSurface:
    """Signed distance to splashsurf's weighted-Laplacian-smoothed mesh.

    Parameters
    ----------
    positions, voxel_size, particle_spacing, iso, radius_factor, smoothing_length,
    band, threads : as :func:`splashsurf`.
    smoothing_iters : int, mesh smoothing iterations (splashsurf recommends 25).
    mesh_cleanup : bool, marching-cubes clean-up before smoothing (recommended with it).
    distance_reach : float, units of ``h``: exact distances within this distance of the
        mesh, ``±band`` beyond (only the sign matters there).

    Returns
    -------
    FluidSurface; ``stats["mesh_vertices"]``, ``stats["mesh_triangles"]``.
    """
    ps = _pysplashsurf()
    t0 = time.perf_counter()
    p, h, dp, band_w = check_inputs(positions, voxel_size, particle_spacing, band)
    r, sl, cube = _settings(dp, h, radius_factor, smoothing_length)
    reach = check_voxel_size(distance_reach, name="distance_reach") * h
    mesh_data, _rec = ps.reconstruction_pipeline(
        p,
        particle_radius=r,
        rest_density=_REST_DENSITY,
        smoothing_length=sl,
        cube_size=cube,
        iso_surface_threshold=iso,
        multi_threading=threads,
        mesh_cleanup=mesh_cleanup,
        mesh_smoothing_weights=True,
        mesh_smoothing_iters=int(smoothing_iters),
    )
    mesh = mesh_data.mesh
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    t1 = time.perf_counter()
    # nodes: every block the particles' kernels reach (the mesh lies inside that region)
    sc = make_scatter(p, h, 2.0 * sl * r)
    phi = mesh_signed_distance(vertices, triangles, sc, h, reach, band_w)
    stats = {
        "method": "splashsurf_smoothed",
        "particle_radius": r,
        "iso": iso,
        "smoothing_iters": int(smoothing_iters),
        "mesh_vertices": int(vertices.shape[0]),
        "mesh_triangles": int(triangles.shape[0]),
        "band": band_w,
        "seconds_splashsurf": t1 - t0,
        "seconds": time.perf_counter() - t0,
    }
    return surface_from_blocks(sc, phi, h, band_w, stats)


# ------------------------------------------------------------ mesh distance
def mesh_signed_distance(
    vertices: np.ndarray, triangles: np.ndarray, sc: BlockScatter, h: float, reach: float, band: float
) -> np.ndarray:
    """Signed distance to a closed mesh at every node of ``sc``'s blocks, ``(K, B, B, B)``.

    Inside (negative) by Open3D's ray-casting occupancy; magnitude exact within
    ``reach`` (world units) of a triangle, ``band`` beyond.
    """
    import open3d as o3d

    nodes = node_coordinates(sc).reshape(-1, 3)
    dist = np.full(nodes.shape[0], np.inf, np.float64)
    if triangles.shape[0]:
        v = vertices / h - sc.origin_index  # node units, like the nodes
        lookup = _block_lookup(sc)
        splat_kernels().triangle_distances(v, triangles, reach / h, sc.block_coords, lookup[0], lookup[1], dist)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),  # type: ignore[call-overload]
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),  # type: ignore[call-overload]
        )
        inside = scene.compute_occupancy(o3d.core.Tensor(nodes.astype(np.float32))).numpy() > 0  # type: ignore[call-overload]
    else:
        inside = np.zeros(nodes.shape[0], bool)
    mag = np.minimum(dist * h, band)
    return np.where(inside, -mag, mag).reshape(sc.n_blocks, BLOCK, BLOCK, BLOCK)


def _block_lookup(sc: BlockScatter) -> tuple[np.ndarray, np.ndarray]:
    """A dense index box over the blocks: ``(lo (3,), index (X, Y, Z) int64, -1 absent)``."""
    lo = sc.block_coords.min(axis=0)
    hi = sc.block_coords.max(axis=0)
    index = np.full(tuple(hi - lo + 1), -1, np.int64)
    c = sc.block_coords - lo
    index[c[:, 0], c[:, 1], c[:, 2]] = np.arange(sc.n_blocks)
    return lo, index
