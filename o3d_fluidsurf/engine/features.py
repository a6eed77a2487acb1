"""The features stage: cell features ``m_c`` (docs/method.md §3) in sparse blocks.

Everything here works in *cell units*: positions are divided by ``Δx`` and taken
relative to a world-aligned origin. ``m_c`` is a ratio of two kernel sums, so the
kernel's ``1/Δx³`` normalisation cancels and the features do not depend on the unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from o3d_fluidsurf._types import NeighborMethod
from o3d_fluidsurf.engine.neighbors import radius_pairs
from o3d_fluidsurf.errors import InputError, MemoryBudgetError
from o3d_fluidsurf.kernels.features import density, splat_fine
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import KEY_LIMIT, BlockGrid, bounding_box, linear_index, pack_keys, unpack_keys

__all__ = [
    "KERNEL_RADIUS",
    "poly6",
    "particle_density",
    "cell_features",
    "stagger_features",
    "StaggeredFeatures",
    "FINE_BLOCK",
]

#: Fine-lattice points per axis of one 8³ coarse block of all eight staggers.
FINE_BLOCK = 16

#: Kernel support ``R`` in units of Δx (docs/method.md §3). The network is trained for this value.
KERNEL_RADIUS = 3.0

# Cell offsets a particle can reach: centres (c + ½) within R of u need
# c ∈ (u − R − ½, u + R − ½), i.e. 2R = 6 integers from floor(u − R − ½) + 1.
_REACH = int(2 * KERNEL_RADIUS)
_STENCIL = np.stack(np.meshgrid(*(np.arange(_REACH),) * 3, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.int64)

# Cell list for the densities: cells of R/2 searched ±2 (125 cells of (R/2)³ hold ~1.9×
# the particles inside the kernel sphere, against ~6.4× for cells of R searched ±1).
_DENSITY_SPLIT = 2
_DENSITY_CELL = KERNEL_RADIUS / _DENSITY_SPLIT

#: Particles per batch when splatting (bounds the (P, 216) temporaries to ~100 MB).
_SPLAT_CHUNK = 16_384


def poly6(r2: np.ndarray, radius: float = KERNEL_RADIUS) -> np.ndarray:
    """Poly6 kernel ``W(r, R) = 315/(64 π R⁹) (R² − r²)³`` for ``r < R``, else 0.

    Parameters
    ----------
    r2 : array of float64, squared distances ``r²``.
    radius : float, support ``R`` (same unit as ``r``).

    Returns
    -------
    W : array like ``r2``; integrates to 1 over R³.
    """
    r2 = np.asarray(r2, dtype=np.float64)
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    d = np.maximum(R2 - r2, 0.0)
    return c * d * d * d


def particle_density(u: np.ndarray, *, method: NeighborMethod = "cells", mask: np.ndarray | None = None) -> np.ndarray:
    """Kernel density ``ρ_p = Σ_q W(|u_p − u_q|, R)`` of each particle, ``q = p`` included.

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    method : ``"cells"`` (compiled cell list, the fastest measured here; falls back to
        open3d without numba) or a back end of :mod:`o3d_fluidsurf.engine.neighbors`.
    mask : (N,) bool or None; only ``ρ_p`` with ``mask[p]`` are computed (every
        particle still counts as a neighbour), the others are 0.

    Returns
    -------
    rho : (N,) float64, in particles per cell³ (≥ W(0) > 0 where computed).
    """
    n = u.shape[0]
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (n,):
            raise InputError(f"mask must have shape ({n},) like the particles, got {mask.shape}")
    if method == "cells":
        if use_compiled():
            cells = np.floor(u / _DENSITY_CELL).astype(np.int64)
            if n and int(np.abs(cells).max()) >= KEY_LIMIT - 2 * _DENSITY_SPLIT - 2:
                # the cell keys pack 21 bits per axis (the kernel searches ±2 cells): further
                # out they would alias other cells
                raise MemoryBudgetError(
                    f"the particles reach more than {KEY_LIMIT - 2 * _DENSITY_SPLIT - 2:,} density cells "
                    f"({_DENSITY_CELL:g} feature cells each) from the grid origin along one axis: raise voxel_size"
                )
            keys = pack_keys(cells)
            order = np.argsort(keys, kind="stable")
            sorted_keys = keys[order]
            # particles sorted by cell: neighbours are contiguous in memory
            xs, ys, zs = (np.ascontiguousarray(u[order, axis], np.float64) for axis in range(3))
            # queries by position in the sorted order, so that a cell's queries are a run
            queries = np.arange(n) if mask is None else np.flatnonzero(mask[order])
            groups = _run_starts(sorted_keys[queries])
            table, lo, dims = _cell_table(cells[order], _DENSITY_SPLIT)
            rho = np.zeros(n)
            rho[order[queries]] = density(
                xs, ys, zs, sorted_keys, queries, groups, KERNEL_RADIUS, _DENSITY_SPLIT, table, lo, dims
            )
            return rho
        method = "open3d"
    rho = np.zeros(n, dtype=np.float64)
    for _, q, _, d2 in radius_pairs(u, KERNEL_RADIUS, method=method):
        rho += np.bincount(q, weights=poly6(d2), minlength=n)
    if mask is not None:
        rho[~mask] = 0.0
    return rho


def _run_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """Starts of the runs of equal values in ``sorted_keys``, and its length at the end:
    run ``i`` is ``[starts[i], starts[i + 1])``. (R + 1,) int64."""
    n = sorted_keys.shape[0]
    heads = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) if n else np.zeros(0, np.int64)
    return np.append(heads, n).astype(np.int64)


def _cell_table(sorted_cells: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense run starts of cells sorted in key order, over their bounding box widened by ``pad``.

    Entry ``c`` (linear index of the cell ``lo + (i, j, k)``, z fastest) is the first
    particle of that cell or of any later one, so the particles of the z-run of cells
    ``c … c + w − 1`` are ``[table[c], table[c + w])``. Returns empty arrays (the kernel
    then searches the keys) when the box has more than ``8 N + 2²⁰`` cells: scattered
    particles must not cost memory in proportion to their bounding box.
    """
    n = sorted_cells.shape[0]
    empty = (np.zeros(0, np.int64), np.zeros(3, np.int64), np.zeros(3, np.int64))
    if n == 0:
        return empty
    lo, dims, total = bounding_box(sorted_cells, pad)
    if total > 8 * n + (1 << 20):
        return empty
    table = np.zeros(total + 1, np.int32 if n < 2**31 - 1 else np.int64)
    np.cumsum(np.bincount(linear_index(sorted_cells, lo, dims), minlength=total), out=table[1:])
    return table, lo, dims


def cell_features(u: np.ndarray, inv_rho: np.ndarray, *, blocks: np.ndarray | None = None) -> BlockGrid:
    """Splat particles into the sparse feature grid ``m_c = Σ_p W(|x_c − u_p|) / ρ_p``.

    Cell ``c`` has its centre at ``c + ½`` (cell units, relative to the origin that
    ``u`` is taken from; a stagger is applied by shifting ``u``).

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    inv_rho : (N,) float64, ``1 / ρ_p`` (may be 0 for particles that reach no block
        of ``blocks``).
    blocks : (K, 3) int64 block coordinates or None. Only these 8³ blocks are
        computed (exactly: every particle that reaches them is summed); None: every
        block within R of a particle.

    Returns
    -------
    features : BlockGrid of float32 8³ blocks, fill 0; with ``blocks=None`` it holds
        every cell within R of a particle (and only blocks touching one), else the
        blocks asked for (all of them, zeros included).
    """
    if use_compiled():
        return _cell_features_compiled(u, inv_rho, blocks)
    return _cell_features_numpy(u, inv_rho, blocks)


def _cell_features_numpy(u: np.ndarray, inv_rho: np.ndarray, blocks: np.ndarray | None) -> BlockGrid:
    """The reference of :func:`cell_features`: a vectorised numpy splat (the same values up to summation order)."""
    keys_parts: list[np.ndarray] = []
    sums_parts: list[np.ndarray] = []
    base_all = np.floor(u - (KERNEL_RADIUS + 0.5)).astype(np.int64) + 1
    # Spatially sorted batches touch compact sets of cells, so per-batch sums shrink.
    order = np.argsort(pack_keys(np.floor_divide(base_all, 8)), kind="stable")
    for start in range(0, u.shape[0], _SPLAT_CHUNK):
        sel = order[start : start + _SPLAT_CHUNK]
        cells = base_all[sel][:, None, :] + _STENCIL[None, :, :]
        d = (cells + 0.5) - u[sel][:, None, :]
        w = poly6((d * d).sum(axis=-1)) * inv_rho[sel][:, None]
        live = w > 0.0
        k = pack_keys(cells[live])
        uk, inv = np.unique(k, return_inverse=True)
        keys_parts.append(uk)
        sums_parts.append(np.bincount(inv, weights=w[live]))
    keys = np.concatenate(keys_parts) if keys_parts else np.zeros(0, np.int64)
    sums = np.concatenate(sums_parts) if sums_parts else np.zeros(0)
    uk, inv = np.unique(keys, return_inverse=True)
    total = np.bincount(inv, weights=sums)
    grid = BlockGrid.from_points(unpack_keys(uk), total, fill=0.0, dtype=np.float32)
    if blocks is None:
        return grid
    want = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    idx = grid.lookup(unpack_keys(want))
    data = np.zeros((want.shape[0], 8, 8, 8), np.float32)
    data[idx >= 0] = grid.data[idx[idx >= 0]]
    return BlockGrid(want, data, 0.0)


def _cell_features_compiled(u: np.ndarray, inv_rho: np.ndarray, blocks: np.ndarray | None) -> BlockGrid:
    from o3d_fluidsurf.kernels.features import splat

    if u.shape[0] == 0 and blocks is None:
        return BlockGrid.empty(0.0)
    base = np.floor(u - (KERNEL_RADIUS + 0.5)).astype(np.int64) + 1
    start_blocks = np.floor_divide(base, 8)
    if blocks is None:
        # A particle's 6-cell stencil starts in block b = floor(base/8) and spans b or
        # b+1 per axis: the unique start blocks, each with its 8 neighbours, cover every
        # touched block (a few untouched ones are dropped below).
        starts = unpack_keys(np.unique(pack_keys(start_blocks)))
        corners = np.array(list(np.ndindex(2, 2, 2)), np.int64)
        keys = np.unique(pack_keys((starts[:, None, :] + corners[None]).reshape(-1, 3)))
    else:
        keys = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    data = np.zeros((keys.shape[0], 8, 8, 8), np.float64)
    if u.shape[0]:
        sx = start_blocks[:, 0]
        order = np.argsort(sx, kind="stable")
        lo = int(sx.min())
        slab_starts = np.searchsorted(sx[order], np.arange(lo, int(sx.max()) + 2)).astype(np.int64)
        splat(
            np.ascontiguousarray(u, np.float64),
            np.ascontiguousarray(inv_rho, np.float64),
            keys,
            data,
            KERNEL_RADIUS,
            slab_starts,
            order,
        )
    if blocks is None:
        live = data.reshape(len(keys), -1).any(axis=1)
        return BlockGrid(keys[live], data[live].astype(np.float32), 0.0)
    return BlockGrid(keys, data.astype(np.float32), 0.0)


@dataclass(frozen=True)
class StaggeredFeatures:
    """The cell features of all eight staggers (docs/method.md §5), block by block.

    Attributes
    ----------
    keys : (K,) int64, sorted packed coordinates (:func:`~o3d_fluidsurf.structures.blocks.pack_keys`)
        of 8³ blocks of coarse cells.
    data : (2, 2, 2, K, 8, 8, 8) float32, ``data[a, b, c, k]`` the features of block
        ``keys[k]`` on stagger ``(a, b, c)``: each stagger's blocks are contiguous.
    fill : float, the features of every cell outside the stored blocks (0).
    """

    keys: np.ndarray
    data: np.ndarray
    fill: float = 0.0

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @property
    def coords(self) -> np.ndarray:
        """(K, 3) int64 block coordinates."""
        return unpack_keys(self.keys)

    def stagger(self, abc: tuple[int, int, int]) -> BlockGrid:
        """The features of stagger ``abc`` ∈ {0, 1}³ as a grid of 8³ blocks (a view, no copy)."""
        a, b, c = (int(v) for v in abc)
        if not all(v in (0, 1) for v in (a, b, c)):
            raise InputError(f"abc must be a stagger in {{0, 1}}³, got {abc!r}")
        return BlockGrid(self.keys, self.data[a, b, c], self.fill)


def stagger_features(u: np.ndarray, inv_rho: np.ndarray, *, blocks: np.ndarray | None = None) -> StaggeredFeatures:
    """The features of all eight staggers (docs/method.md §5) in one pass over the particles.

    Stagger ``(a, b, c)`` holds :func:`cell_features` of the particles shifted by
    ``−(a, b, c)/2`` cells: its cell ``c`` is centred at ``c + ½ + (a, b, c)/2``.

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    inv_rho : (N,) float64, ``1 / ρ_p`` (0 for particles that need not be summed).
    blocks : (K, 3) int64 or None, coordinates of the 8³ coarse blocks to compute (on
        every stagger). None: every block within reach of a particle.

    Returns
    -------
    StaggeredFeatures with the blocks asked for (all of them, zeros included) or, with
    ``blocks=None``, the blocks non-zero on some stagger.
    """
    u = np.asarray(u, np.float64)
    inv_rho = np.asarray(inv_rho, np.float64)
    live = inv_rho > 0.0
    g = 2.0 * u[live] - 1.0  # the fine frame: point G at G + 1 half-cells
    if blocks is None:
        if g.shape[0] == 0:
            return StaggeredFeatures(np.zeros(0, np.int64), np.zeros((2, 2, 2, 0, 8, 8, 8), np.float32))
        starts = unpack_keys(np.unique(pack_keys(np.floor_divide(np.floor(g).astype(np.int64), FINE_BLOCK))))
        around = np.array(list(np.ndindex(3, 3, 3)), np.int64) - 1
        keys = np.unique(pack_keys((starts[:, None, :] + around[None]).reshape(-1, 3)))
    else:
        keys = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    if use_compiled():
        data = _stagger_splat_compiled(g, inv_rho[live], keys)
    else:  # the reference: eight numpy splats, one per stagger
        data = np.zeros((2, 2, 2, keys.shape[0], 8, 8, 8), np.float32)
        for abc in np.ndindex(2, 2, 2):
            shifted = _cell_features_numpy(u - 0.5 * np.asarray(abc, np.float64), inv_rho, unpack_keys(keys))
            data[abc] = shifted.data
    if blocks is None:
        nonzero = data.reshape(8, len(keys), -1).any(axis=(0, 2))
        return StaggeredFeatures(keys[nonzero], np.ascontiguousarray(data[:, :, :, nonzero]))
    return StaggeredFeatures(keys, data)


def _stagger_splat_compiled(g: np.ndarray, inv_rho: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """All eight staggers' blocks ``keys`` in one compiled splat on the fine lattice.

    g : (N, 3) float64, particles in half-cells (fine frame); inv_rho : (N,) float64 > 0.
    Returns (2, 2, 2, K, 8, 8, 8) float32.
    """
    pkeys_all = pack_keys(np.floor_divide(np.floor(g).astype(np.int64), FINE_BLOCK))
    order = np.argsort(pkeys_all, kind="stable")
    pk = pkeys_all[order]
    pstarts = _run_starts(pk)
    radius = 2.0 * KERNEL_RADIUS  # in half-cells
    # W in cell units: (R² − r²)³ = ((2R)² − (2r)²)³ / 64
    w = inv_rho[order] * (315.0 / (64.0 * math.pi * KERNEL_RADIUS**9) / 64.0)
    return splat_fine(  # type: ignore[no-any-return]
        np.ascontiguousarray(g[order]), np.ascontiguousarray(w), pk[pstarts[:-1]], pstarts, keys, radius
    )
