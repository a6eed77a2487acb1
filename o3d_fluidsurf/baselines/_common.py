"""Machinery the baselines share: validation, the sparse node set near the particles,
compiled particle → node scatters over 8³ blocks, and the level-set scale of a kernel.

Every baseline evaluates a field on the nodes ``N · h`` that lie within some reach of a
particle, never on a dense box. Nodes are grouped in :data:`~o3d_fluidsurf.structures.blocks.BLOCK`³
blocks aligned with OpenVDB leaves (the grid origin is a whole number of blocks), and
each block gathers the particles whose reach touches it, so a block is written by one
thread only (``numba.prange`` over blocks, no atomics).

Coordinates inside the compiled loops are in node units relative to the grid origin
(``u = x / h − origin_index``), float64, so data far from the world origin keeps its
precision and a translation by whole blocks translates the output exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.kernels import mesh_distance, splats
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid, pack_keys, unpack_keys
from o3d_fluidsurf.structures.particles import as_positions, check_voxel_size
from o3d_fluidsurf.surface import FluidSurface

__all__ = [
    "BlockScatter",
    "check_inputs",
    "cubic_spline",
    "flat_level_scale",
    "make_scatter",
    "neighbor_pairs",
    "neighbor_sums",
    "node_coordinates",
    "SplatKernels",
    "splat_kernels",
    "surface_from_blocks",
]

#: Default half-width of the band in units of ``h``: ours stores ``±4Δx = ±8h``.
DEFAULT_BAND_H = 8.0


def check_inputs(
    positions: Any, voxel_size: Any, particle_spacing: Any, band: Any
) -> tuple[np.ndarray, float, float, float]:
    """Validate the common arguments of every baseline.

    Returns
    -------
    positions : (N, 3) float64
    h : float, node spacing.
    dp : float, particle spacing Δp.
    band : float, half-width of the band in world units (``band`` is given in ``h``).
    """
    p = as_positions(positions, name="positions")
    h = check_voxel_size(voxel_size)
    dp = check_voxel_size(particle_spacing, name="particle_spacing")
    band_h = check_voxel_size(band, name="band")
    if band_h < 1.0:
        raise InputError(f"band is in units of voxel_size and must be >= 1, got {band!r}")
    return p, h, dp, band_h * h


def neighbor_pairs(
    points: np.ndarray, radius: float, *, method: str = "kdtree"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All ordered pairs of particles closer than ``radius``, each particle with itself included.

    Parameters
    ----------
    points : (N, 3) float64
    radius : float
    method : "kdtree" (``cKDTree.query_pairs``, each unordered pair found once and
        mirrored; fastest here) or a method of :func:`o3d_fluidsurf.engine.neighbors.radius_pairs`
        ("scipy", "open3d", "brute") — the references.

    Returns
    -------
    i, j : (P,) int64, pair indices (both orders, plus ``(i, i)``).
    d2 : (P,) float64, squared distances ``< radius²``.
    """
    n = points.shape[0]
    if method == "kdtree":
        from scipy.spatial import cKDTree

        pairs = cKDTree(points).query_pairs(radius, output_type="ndarray").astype(np.int64)
        d2 = ((points[pairs[:, 0]] - points[pairs[:, 1]]) ** 2).sum(axis=1)
        keep = d2 < radius * radius  # query_pairs includes the boundary
        a, b, d2 = pairs[keep, 0], pairs[keep, 1], d2[keep]
        self_idx = np.arange(n, dtype=np.int64)
        return (
            np.concatenate([a, b, self_idx]),
            np.concatenate([b, a, self_idx]),
            np.concatenate([d2, d2, np.zeros(n)]),
        )
    from o3d_fluidsurf.engine.neighbors import radius_pairs

    qs, js, ds = [], [], []
    for _, q, j, d2 in radius_pairs(points, radius, method=method):  # type: ignore[arg-type]
        qs.append(q)
        js.append(j)
        ds.append(d2)
    return np.concatenate(qs), np.concatenate(js), np.concatenate(ds)


@dataclass(frozen=True)
class SplatKernels:
    """The baselines' loops, all compiled or all plain Python (:func:`splat_kernels`).

    Signatures and meaning: :mod:`o3d_fluidsurf.kernels.splats` and
    :mod:`o3d_fluidsurf.kernels.mesh_distance`.
    """

    compiled: bool
    block_ranges: Callable[..., np.ndarray]
    expand_pairs: Callable[..., None]
    neighbor_sums: Callable[..., None]
    scatter_zb: Callable[..., None]
    scatter_cubic: Callable[..., None]
    scatter_aniso: Callable[..., None]
    triangle_distances: Callable[..., None]


def splat_kernels(compiled: bool | None = None) -> SplatKernels:
    """The baselines' kernels: compiled, or their plain-Python loops (the same arithmetic).

    ``compiled`` None asks :func:`~o3d_fluidsurf.kernels.runtime.use_compiled`, the
    package's one switch (``O3D_FLUIDSURF_KERNELS=reference``); the plain loops are what a
    machine without numba runs, slow but exact.
    """
    if use_compiled() if compiled is None else compiled:
        return SplatKernels(
            True,
            splats.block_ranges,
            splats.expand_pairs,
            splats.neighbor_sums,
            splats.scatter_zb,
            splats.scatter_cubic,
            splats.scatter_aniso,
            mesh_distance.triangle_distances,
        )
    return SplatKernels(
        False,
        splats.block_ranges_py,
        splats.expand_pairs_py,
        splats.neighbor_sums_py,
        splats.scatter_zb_py,
        splats.scatter_cubic_py,
        splats.scatter_aniso_py,
        mesh_distance.triangle_distances_py,
    )


def neighbor_sums(points: np.ndarray, radius: float, hs: float) -> np.ndarray:
    """The neighbour sums of Yu & Turk's kernels in one compiled pass, ``(N, 12) float64``.

    Columns: ``Σ w``, ``Σ w d`` (3), ``Σ w d dᵀ`` (xx, xy, xz, yy, yz, zz), neighbour count
    (itself included), ``Σ P(|d| / hs)`` — see :func:`o3d_fluidsurf.kernels.splats.neighbor_sums_py`.
    The reference is the same sums over :func:`neighbor_pairs`.
    """
    # cells relative to the data's corner keep the keys small and the offsets exact
    x = np.ascontiguousarray(points - points.min(axis=0))
    cell = radius * (1.0 + 1e-9)
    g = np.floor(x / cell).astype(np.int64)
    keys = pack_keys(g)
    order = np.argsort(keys, kind="stable")
    out = np.empty((x.shape[0], 12), np.float64)
    splat_kernels().neighbor_sums(x, keys[order], order.astype(np.int64), cell, radius, hs, out)
    return out


# --------------------------------------------------------------------- kernels
def cubic_spline(q: np.ndarray) -> np.ndarray:
    """The M4 cubic B-spline ``P(q)`` with support ``q < 2`` (unnormalised).

    ``W(r, h) = P(|r| / h) / (π h³)`` integrates to 1 over R³. Yu & Turk's kernel.
    """
    q = np.asarray(q, dtype=np.float64)
    a = np.maximum(2.0 - q, 0.0)
    b = np.maximum(1.0 - q, 0.0)
    return 0.25 * a * a * a - b * b * b


def flat_level_scale(kernel: Callable[[np.ndarray], np.ndarray], support: float, iso: float) -> tuple[float, float]:
    """Distance per unit of a colour field at its ``iso`` level next to a flat surface.

    For a radial kernel ``W`` (integral 1, support ``support``) and fluid filling the
    half-space ``z < 0`` uniformly, the colour field is ``c(z) = ∫_{z}^{∞} A(t) dt`` with
    ``A(t) = 2π ∫_{|t|}^{support} W(r) r dr`` the integral of ``W`` over a plane at
    distance ``t``, so ``|c'(z)| = A(z)``. This returns where ``c = iso`` and ``1 / A``
    there: ``(iso − c) / A`` is then the signed distance to first order at a flat
    surface (continuum limit). A constant scale keeps the method's own zero set exactly
    (a per-node ``1 / |∇c|`` would move it between nodes) and the evaluation's
    ``|φ| / |∇φ|`` does not depend on it.

    Parameters
    ----------
    kernel : callable, ``W(r)`` for an array of radii (same length unit as ``support``).
    support : float, compact support radius.
    iso : float in (0, 1), the level.

    Returns
    -------
    z_iso : float, signed height of the level above the fluid's boundary plane.
    scale : float, ``1 / |c'(z_iso)|``, length per unit of the field.
    """
    if not 0.0 < iso < 1.0:
        raise InputError(f"iso must lie in (0, 1) for a colour field, got {iso!r}")
    n = 4001
    t = np.linspace(0.0, support, n)
    w = kernel(t) * t
    # A(t) = 2π ∫_t^support W(r) r dr by the trapezoid rule from the top down
    seg = 0.5 * (w[1:] + w[:-1]) * np.diff(t)
    a = 2.0 * np.pi * np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
    aseg = 0.5 * (a[1:] + a[:-1]) * np.diff(t)
    c_out = np.concatenate([np.cumsum(aseg[::-1])[::-1], [0.0]])  # c(z) for z = t >= 0
    total = 2.0 * c_out[0]  # ∫ A over the whole line = 1 up to quadrature error
    c_out = c_out / total
    a = a / total
    if iso <= 0.5:  # outside: c(z) decreases from 1/2 at z = 0 to 0 at the support
        z = float(np.interp(iso, c_out[::-1], t[::-1]))
    else:  # inside: c(−z) = 1 − c(z)
        z = -float(np.interp(1.0 - iso, c_out[::-1], t[::-1]))
    slope = float(np.interp(abs(z), t, a))
    return z, 1.0 / slope


# --------------------------------------------------------------- node blocks
@dataclass
class BlockScatter:
    """Which particles reach which node block.

    Attributes
    ----------
    origin_index : (3,) int64, global node index of local node 0 (a multiple of BLOCK).
    u : (N, 3) float64, particle positions in local node units.
    block_coords : (K, 3) int64, local block coordinates, sorted by packed key.
    offsets : (K + 1,) int64, CSR offsets into ``particles``.
    particles : (P,) int64, for block ``k`` the particles ``particles[offsets[k]:offsets[k+1]]``.
    """

    origin_index: np.ndarray
    u: np.ndarray
    block_coords: np.ndarray
    offsets: np.ndarray
    particles: np.ndarray

    @property
    def n_blocks(self) -> int:
        return int(self.block_coords.shape[0])


def make_scatter(positions: np.ndarray, h: float, reach: np.ndarray | float) -> BlockScatter:
    """Group particles by the node blocks their reach touches.

    Parameters
    ----------
    positions : (N, 3) float64, world positions (kernel centres).
    h : float, node spacing.
    reach : float or (N,) or (N, 3) float64, world units: a node ``x`` can receive a
        contribution from particle ``p`` only if ``|x_a − p_a| <= reach[p, a]`` on
        every axis ``a`` (a box that holds the kernel's support).

    Returns
    -------
    BlockScatter
    """
    n = positions.shape[0]
    r = np.broadcast_to(np.asarray(reach, dtype=np.float64).reshape(-1, 1) if np.ndim(reach) == 1 else reach, (n, 3))
    r = np.ascontiguousarray(r, dtype=np.float64) / h
    if not np.isfinite(r).all() or (r < 0).any():
        raise InputError("reach must be finite and non-negative")
    g = positions / h
    lo = np.floor((g - r).min(axis=0)).astype(np.int64) - 1
    origin = np.floor_divide(lo, BLOCK) * BLOCK
    u = np.ascontiguousarray(g - origin)
    kernels = splat_kernels()
    ranges = kernels.block_ranges(u, r)
    per = np.prod(ranges[:, 3:] - ranges[:, :3] + 1, axis=1)
    offs = np.concatenate([[0], np.cumsum(per)]).astype(np.int64)
    blocks = np.empty((int(offs[-1]), 3), np.int64)
    parts = np.empty(int(offs[-1]), np.int64)
    kernels.expand_pairs(ranges, offs, blocks, parts)
    keys = pack_keys(blocks)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    parts = parts[order]
    ukeys, starts = np.unique(keys, return_index=True)
    offsets = np.concatenate([starts, [keys.shape[0]]]).astype(np.int64)
    return BlockScatter(origin.astype(np.int64), u, unpack_keys(ukeys), offsets, parts)


def node_coordinates(scatter: BlockScatter) -> np.ndarray:
    """Local node coordinates of every node of every block, ``(K, B, B, B, 3) float64``."""
    r = np.arange(BLOCK, dtype=np.float64)
    local = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)
    return scatter.block_coords[:, None, None, None, :].astype(np.float64) * BLOCK + local[None]


def surface_from_blocks(
    scatter: BlockScatter, values: np.ndarray, h: float, band: float, stats: dict[str, Any]
) -> FluidSurface:
    """Wrap ``values (K, B, B, B)`` (φ in world units) on the scatter's blocks.

    Values are clamped to ``±band``; blocks that are ``+band`` everywhere are dropped.
    """
    v = np.clip(np.nan_to_num(values, nan=band), -band, band).astype(np.float32)
    keep = (v < band).any(axis=(1, 2, 3))
    grid = BlockGrid.from_blocks(scatter.block_coords[keep], v[keep], fill=band)
    stats = dict(stats)
    stats.setdefault("blocks", int(keep.sum()))
    stats.setdefault("nodes_evaluated", int(scatter.n_blocks) * BLOCK**3)
    return FluidSurface(grid, h, scatter.origin_index, band, stats)
