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

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.kernels.runtime import HAVE_NUMBA, njit, pack_key, prange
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


def _neighbor_sums_py(x, sorted_keys, order, cell, radius, hs, out):  # pragma: no cover - compiled
    """Per particle, over its neighbours ``j`` closer than ``radius`` (itself included):
    ``out[i] = [Σ w, Σ w d (3), Σ w d dᵀ (xx, xy, xz, yy, yz, zz), count, Σ P(|d| / hs)]``
    with ``d = x_j − x_i``, ``w = 1 − (|d| / radius)³`` and ``P`` the M4 cubic spline.
    A cell list of cell size ``cell >= radius``: the 3×3 cells around, z-runs consecutive."""
    n = x.shape[0]
    r2 = radius * radius
    for i in prange(n):
        gx = int(math.floor(x[i, 0] / cell))
        gy = int(math.floor(x[i, 1] / cell))
        gz = int(math.floor(x[i, 2] / cell))
        acc = np.zeros(13)
        for a in range(-1, 2):
            for b in range(-1, 2):
                k0 = pack_key(gx + a, gy + b, gz - 1)
                start = np.searchsorted(sorted_keys, k0)
                end = np.searchsorted(sorted_keys, k0 + 3)
                for s in range(start, end):
                    j = order[s]
                    dx = x[j, 0] - x[i, 0]
                    dy = x[j, 1] - x[i, 1]
                    dz = x[j, 2] - x[i, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < r2:
                        d = math.sqrt(d2)
                        t = d / radius
                        w = 1.0 - t * t * t
                        acc[0] += w
                        acc[1] += w * dx
                        acc[2] += w * dy
                        acc[3] += w * dz
                        acc[4] += w * dx * dx
                        acc[5] += w * dx * dy
                        acc[6] += w * dx * dz
                        acc[7] += w * dy * dy
                        acc[8] += w * dy * dz
                        acc[9] += w * dz * dz
                        acc[10] += 1.0
                        q = d / hs
                        u2 = max(2.0 - q, 0.0)
                        u1 = max(1.0 - q, 0.0)
                        acc[11] += 0.25 * u2 * u2 * u2 - u1 * u1 * u1
        for c in range(12):
            out[i, c] = acc[c]


def neighbor_sums(points: np.ndarray, radius: float, hs: float) -> np.ndarray:
    """The neighbour sums of Yu & Turk's kernels in one compiled pass, ``(N, 12) float64``.

    Columns: ``Σ w``, ``Σ w d`` (3), ``Σ w d dᵀ`` (xx, xy, xz, yy, yz, zz), neighbour count
    (itself included), ``Σ P(|d| / hs)`` — see :func:`_neighbor_sums_py`. The reference
    is the same sums over :func:`neighbor_pairs`.
    """
    if not HAVE_NUMBA:  # pragma: no cover
        raise ImportError("the baselines need numba (a dependency of o3d_fluidsurf)")
    # cells relative to the data's corner keep the keys small and the offsets exact
    x = np.ascontiguousarray(points - points.min(axis=0))
    cell = radius * (1.0 + 1e-9)
    g = np.floor(x / cell).astype(np.int64)
    keys = pack_keys(g)
    order = np.argsort(keys, kind="stable")
    out = np.empty((x.shape[0], 12), np.float64)
    _neighbor_sums(x, keys[order], order.astype(np.int64), cell, radius, hs, out)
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


def _block_ranges_py(u, reach):  # pragma: no cover - compiled below
    """Per particle the inclusive block range its reach box touches, ``(N, 6) int64``."""
    n = u.shape[0]
    out = np.empty((n, 6), np.int64)
    for p in range(n):
        for a in range(3):
            lo = int(math.ceil(u[p, a] - reach[p, a]))
            hi = int(math.floor(u[p, a] + reach[p, a]))
            out[p, a] = lo >> 3
            out[p, 3 + a] = hi >> 3
    return out


def _expand_pairs_py(ranges, counts_offsets, out_blocks, out_particles):  # pragma: no cover
    n = ranges.shape[0]
    for p in range(n):
        s = counts_offsets[p]
        for i in range(ranges[p, 0], ranges[p, 3] + 1):
            for j in range(ranges[p, 1], ranges[p, 4] + 1):
                for k in range(ranges[p, 2], ranges[p, 5] + 1):
                    out_blocks[s, 0] = i
                    out_blocks[s, 1] = j
                    out_blocks[s, 2] = k
                    out_particles[s] = p
                    s += 1


_block_ranges = njit(cache=True, nogil=True)(_block_ranges_py)
_expand_pairs = njit(cache=True, nogil=True)(_expand_pairs_py)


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
    if not HAVE_NUMBA:  # pragma: no cover - numba is a dependency
        raise ImportError("the baselines need numba (a dependency of o3d_fluidsurf)")
    n = positions.shape[0]
    r = np.broadcast_to(np.asarray(reach, dtype=np.float64).reshape(-1, 1) if np.ndim(reach) == 1 else reach, (n, 3))
    r = np.ascontiguousarray(r, dtype=np.float64) / h
    if not np.isfinite(r).all() or (r < 0).any():
        raise InputError("reach must be finite and non-negative")
    g = positions / h
    lo = np.floor((g - r).min(axis=0)).astype(np.int64) - 1
    origin = np.floor_divide(lo, BLOCK) * BLOCK
    u = np.ascontiguousarray(g - origin)
    ranges = _block_ranges(u, r)
    per = np.prod(ranges[:, 3:] - ranges[:, :3] + 1, axis=1)
    offs = np.concatenate([[0], np.cumsum(per)]).astype(np.int64)
    blocks = np.empty((int(offs[-1]), 3), np.int64)
    parts = np.empty(int(offs[-1]), np.int64)
    _expand_pairs(ranges, offs, blocks, parts)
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


# ----------------------------------------------------- compiled scatters
def _scatter_zb_py(block_coords, offsets, particles, u, radius, acc):  # pragma: no cover
    """Zhu–Bridson sums per node: ``acc[..., 0] = Σ k``, ``acc[..., 1:4] = Σ k (x_p − x)``.

    ``k(s) = max(0, 1 − s²)³``, ``s = |x − x_p| / radius`` (node units).
    """
    nb = block_coords.shape[0]
    r2 = radius * radius
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            i0 = max(int(math.ceil(px - radius)) - bx, 0)
            i1 = min(int(math.floor(px + radius)) - bx, 7)
            j0 = max(int(math.ceil(py - radius)) - by, 0)
            j1 = min(int(math.floor(py + radius)) - by, 7)
            k0 = max(int(math.ceil(pz - radius)) - bz, 0)
            k1 = min(int(math.floor(pz + radius)) - bz, 7)
            for i in range(i0, i1 + 1):
                dx = px - (bx + i)
                for j in range(j0, j1 + 1):
                    dy = py - (by + j)
                    for k in range(k0, k1 + 1):
                        dz = pz - (bz + k)
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < r2:
                            t = 1.0 - d2 / r2
                            w = t * t * t
                            acc[b, i, j, k, 0] += w
                            acc[b, i, j, k, 1] += w * dx
                            acc[b, i, j, k, 2] += w * dy
                            acc[b, i, j, k, 3] += w * dz


def _scatter_cubic_py(block_coords, offsets, particles, u, support, weight, acc):  # pragma: no cover
    """``acc[node] += weight_p · W(|x − x_p|)``, splashsurf's cubic spline of compact
    support ``support`` (node units): ``σ = 8 / (π support³)``, ``q = r / support``,
    ``σ (6 (q³ − q²) + 1)`` for ``q <= 1/2``, ``2σ (1 − q)³`` for ``q <= 1``."""
    nb = block_coords.shape[0]
    r2 = support * support
    sigma = 8.0 / (math.pi * support**3)
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            wp = weight[p] * sigma
            i0 = max(int(math.ceil(px - support)) - bx, 0)
            i1 = min(int(math.floor(px + support)) - bx, 7)
            j0 = max(int(math.ceil(py - support)) - by, 0)
            j1 = min(int(math.floor(py + support)) - by, 7)
            k0 = max(int(math.ceil(pz - support)) - bz, 0)
            k1 = min(int(math.floor(pz + support)) - bz, 7)
            for i in range(i0, i1 + 1):
                dx = px - (bx + i)
                for j in range(j0, j1 + 1):
                    dy = py - (by + j)
                    for k in range(k0, k1 + 1):
                        dz = pz - (bz + k)
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < r2:
                            q = math.sqrt(d2) / support
                            if q <= 0.5:
                                w = 6.0 * (q * q * q - q * q) + 1.0
                            else:
                                t = 1.0 - q
                                w = 2.0 * t * t * t
                            acc[b, i, j, k] += wp * w


def _scatter_aniso_py(block_coords, offsets, particles, u, g, reach, weight, acc):  # pragma: no cover
    """``acc[node] += weight_p · P(|G_p (x − x_p)|)``, ``P`` the M4 cubic spline (support 2).

    ``g`` is ``(N, 3, 3)`` in inverse node units; ``reach (N, 3)`` bounds the support's box.
    """
    nb = block_coords.shape[0]
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            i0 = max(int(math.ceil(px - reach[p, 0])) - bx, 0)
            i1 = min(int(math.floor(px + reach[p, 0])) - bx, 7)
            j0 = max(int(math.ceil(py - reach[p, 1])) - by, 0)
            j1 = min(int(math.floor(py + reach[p, 1])) - by, 7)
            k0 = max(int(math.ceil(pz - reach[p, 2])) - bz, 0)
            k1 = min(int(math.floor(pz + reach[p, 2])) - bz, 7)
            g00, g01, g02 = g[p, 0, 0], g[p, 0, 1], g[p, 0, 2]
            g10, g11, g12 = g[p, 1, 0], g[p, 1, 1], g[p, 1, 2]
            g20, g21, g22 = g[p, 2, 0], g[p, 2, 1], g[p, 2, 2]
            wp = weight[p]
            for i in range(i0, i1 + 1):
                dx = (bx + i) - px
                for j in range(j0, j1 + 1):
                    dy = (by + j) - py
                    for k in range(k0, k1 + 1):
                        dz = (bz + k) - pz
                        a0 = g00 * dx + g01 * dy + g02 * dz
                        a1 = g10 * dx + g11 * dy + g12 * dz
                        a2 = g20 * dx + g21 * dy + g22 * dz
                        q2 = a0 * a0 + a1 * a1 + a2 * a2
                        if q2 < 4.0:
                            q = math.sqrt(q2)
                            t = 2.0 - q
                            w = 0.25 * t * t * t
                            if q < 1.0:
                                t1 = 1.0 - q
                                w -= t1 * t1 * t1
                            acc[b, i, j, k] += wp * w


_jit = njit(cache=True, nogil=True, parallel=True)
scatter_zb = _jit(_scatter_zb_py)
scatter_cubic = _jit(_scatter_cubic_py)
scatter_aniso = _jit(_scatter_aniso_py)
_neighbor_sums = _jit(_neighbor_sums_py)
