"""The neighbours stage: the particle densities ``ρ_p`` that the features divide by.

:func:`densities` is the stage: the feature blocks that inferred nodes read
(:func:`feature_blocks`), the particles that reach them (:func:`touch_mask`) and their
kernel densities (:func:`particle_density`). The densities' default search is a
compiled cell list; :func:`radius_pairs` is the fixed-radius search behind the other
methods: Open3D's batched ``o3d.core.nns`` and SciPy's ``cKDTree``, with ``"brute"``
the O(N²) reference the tests compare them to. All return, for each query point, its
neighbours within ``radius`` (strictly closer than ``radius``; the query itself included
when it is a data point).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from o3d_fluidsurf._types import NeighborMethod
from o3d_fluidsurf.engine.features import KERNEL_RADIUS, poly6
from o3d_fluidsurf.errors import InputError, MemoryBudgetError
from o3d_fluidsurf.kernels.features import density, touches
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import (
    BLOCK,
    KEY_LIMIT,
    bounding_box,
    linear_index,
    pack_keys,
    run_starts,
)

__all__ = ["densities", "feature_blocks", "touch_mask", "particle_density", "radius_pairs"]

# Cell list for the densities: cells of R/2 searched ±2 (125 cells of (R/2)³ hold ~1.9×
# the particles inside the kernel sphere, against ~6.4× for cells of R searched ±1).
_DENSITY_SPLIT = 2
_DENSITY_CELL = KERNEL_RADIUS / _DENSITY_SPLIT


def _compiled(choice: bool | None) -> bool:
    """The neighbours stage's one backend choice: ``choice``, or the kernels' switch when None."""
    return use_compiled() if choice is None else choice


def densities(
    u: np.ndarray, keys: np.ndarray, *, method: NeighborMethod = "cells", compiled: bool | None = None
) -> np.ndarray:
    """The stage: ``1/ρ_p`` of the particles that reach a feature block in ``keys``, else 0.

    u : (N, 3) float64, particles in cell units; keys : (K,) int64, sorted feature-block
    keys (:func:`feature_blocks`). Returns (N,) float64. Deep inside and far outside,
    where no inferred node reads a feature, particles need no density.
    """
    compiled = _compiled(compiled)
    need = touch_mask(u, keys, compiled=compiled)
    rho = particle_density(u, method=method, mask=need, compiled=compiled)
    return np.divide(1.0, rho, out=np.zeros_like(rho), where=need)


#: Query points per batch: bounds the memory of the pair lists (~200 pairs a particle).
_CHUNK = 50_000


def radius_pairs(
    points: np.ndarray,
    radius: float,
    *,
    queries: np.ndarray | None = None,
    method: NeighborMethod = "open3d",
    chunk: int = _CHUNK,
) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield the neighbour pairs of ``queries`` among ``points``, a batch at a time.

    Parameters
    ----------
    points : (N, 3) float64, the data points.
    radius : float, search radius (same unit as the points).
    queries : (Q, 3) float64 or None (then ``points``).
    method : "open3d", "scipy" or "brute".

    Yields
    ------
    start : int, index of the batch's first query.
    query : (P,) int64, query index of each pair (absolute, ``start`` included).
    neighbor : (P,) int64, data-point index of each pair.
    dist2 : (P,) float64, squared distance of each pair (``< radius²``).
    """
    if queries is None:
        queries = points
    if method == "open3d":
        yield from _open3d_pairs(points, queries, radius, chunk)
    elif method == "scipy":
        yield from _scipy_pairs(points, queries, radius, chunk)
    elif method == "brute":
        yield from _brute_pairs(points, queries, radius, max(1, min(chunk, 2_000_000 // max(len(points), 1))))
    else:
        raise InputError(f"method must be 'open3d', 'scipy' or 'brute', got {method!r}")


def _open3d_pairs(points, queries, radius, chunk):
    import open3d.core as o3c

    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor.from_numpy(np.ascontiguousarray(points)))
    if not nns.fixed_radius_index(radius):
        raise RuntimeError("open3d could not build its fixed-radius index")
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        q = o3c.Tensor.from_numpy(np.ascontiguousarray(queries[start : start + chunk]))
        idx, dist2, splits = nns.fixed_radius_search(q, radius, sort=False)
        idx = idx.numpy().astype(np.int64, copy=False)
        dist2 = dist2.numpy().astype(np.float64, copy=False)
        counts = np.diff(splits.numpy().astype(np.int64))
        query = np.repeat(np.arange(start, start + len(counts), dtype=np.int64), counts)
        keep = dist2 < r2  # open3d includes the boundary; the kernel is zero there anyway
        yield start, query[keep], idx[keep], dist2[keep]


def _scipy_pairs(points, queries, radius, chunk):
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        qtree = cKDTree(queries[start : start + chunk])
        coo = qtree.sparse_distance_matrix(tree, radius, output_type="ndarray")
        d2 = coo["v"].astype(np.float64) ** 2
        keep = d2 < r2
        yield start, coo["i"][keep].astype(np.int64) + start, coo["j"][keep].astype(np.int64), d2[keep]


def _brute_pairs(points, queries, radius, chunk):
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        q = queries[start : start + chunk]
        d2 = ((q[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
        qi, j = np.nonzero(d2 < r2)
        yield start, qi.astype(np.int64) + start, j.astype(np.int64), d2[qi, j]


def feature_blocks(tiles: np.ndarray, tile: int, margin: int) -> np.ndarray:
    """Sorted keys of the feature blocks under the input boxes of ``tiles``: coarse cells
    ``[tile·t − 4 − k, tile·t + tile + 3 + k)`` with ``k = margin`` (the boxes the jobs gather)."""
    t, k = tile, margin
    lo = np.floor_divide(tiles * t - 4 - k, BLOCK)
    hi = np.floor_divide(tiles * t + t + 3 + k - 1, BLOCK)
    span = int((hi - lo).max(initial=0)) + 1
    r = np.arange(span)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    keys: list[np.ndarray] = [np.zeros(0, np.int64)]
    for s in range(0, len(tiles), 8192):
        cand = lo[s : s + 8192, None, :] + rel[None]
        ok = (cand <= hi[s : s + 8192, None, :]).all(axis=-1)
        keys.append(np.unique(pack_keys(cand[ok])))
    return np.unique(np.concatenate(keys))


def touch_mask(u: np.ndarray, keys: np.ndarray, *, compiled: bool | None = None) -> np.ndarray:
    """Particles whose kernel stencil, on any stagger, meets a block in ``keys``.

    u : (N, 3) float64, particles in cell units; keys : (K,) int64, sorted block keys.
    On stagger ``s ∈ {0, ½}³`` a particle reaches the cells ``floor(u − s − R − ½) + 1 + [0, 2R)``
    (see :func:`o3d_fluidsurf.engine.features.cell_features`); over all staggers that is
    ``[floor(u − R − 1) + 1, floor(u − R − ½) + 2R]`` per axis. Returns (N,) bool.
    """
    lo_off = -KERNEL_RADIUS - 1.0
    hi_off = -KERNEL_RADIUS - 0.5 + (2 * KERNEL_RADIUS - 1)
    if _compiled(compiled):
        return touches(np.ascontiguousarray(u, np.float64), keys, lo_off, hi_off)  # type: ignore[no-any-return]
    return _touch_mask_numpy(u, keys, lo_off, hi_off)


def _touch_mask_numpy(u: np.ndarray, keys: np.ndarray, lo_off: float, hi_off: float) -> np.ndarray:
    """The reference of :func:`touch_mask` (a stencil spans at most 2 blocks per axis)."""
    lo = np.floor_divide(np.floor(u + lo_off).astype(np.int64) + 1, BLOCK)
    hi = np.floor_divide(np.floor(u + hi_off).astype(np.int64) + 1, BLOCK)
    out = np.zeros(len(u), bool)
    for corner in np.ndindex(2, 2, 2):
        b = np.where(np.asarray(corner) == 1, hi, lo)
        out |= np.isin(pack_keys(b), keys)
    return out


def particle_density(
    u: np.ndarray, *, method: NeighborMethod = "cells", mask: np.ndarray | None = None, compiled: bool | None = None
) -> np.ndarray:
    """Kernel density ``ρ_p = Σ_q W(|u_p − u_q|, R)`` of each particle, ``q = p`` included.

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    method : ``"cells"`` (compiled cell list, the fastest measured here; open3d on the
        reference kernels) or a back end of :func:`radius_pairs`.
    mask : (N,) bool or None; only ``ρ_p`` with ``mask[p]`` are computed (every
        particle still counts as a neighbour), the others are 0.
    compiled : the compiled cell list for ``"cells"`` (None: the kernels' switch).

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
        if _compiled(compiled):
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
            groups = run_starts(sorted_keys[queries])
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
