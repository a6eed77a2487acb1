"""The pruning stage (docs/method.md §6) — which nodes need the network at all.

Fine cells have size ``Δx/2`` and fine cell ``F`` covers ``[F, F+1)·Δx/2`` in the
local frame. The feature window of fine node ``N`` (coarse node ``n`` on stagger
``(a, b, c)``, ``N = 2n + (a, b, c)``) is exactly the fine cells ``[N−8, N+8)³``, so one
count per fine node serves all eight staggers. Counts come from a summed-volume table
per tile, never from loops over windows.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from o3d_fluidsurf.engine.budget import FEATURE_REACH_FINE, check_budget, check_extent, estimate_memory
from o3d_fluidsurf.kernels.pruning import INFER, INSIDE, OUTSIDE, tile_labels, window_min, window_min_serial
from o3d_fluidsurf.kernels.pruning import stagger_flags as stagger_flags_kernel
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid, bounding_box, linear_index, pack_keys, unpack_keys
from o3d_fluidsurf.structures.particles import grid_origin

__all__ = [
    "PrunedTiles",
    "prune",
    "WINDOW_FINE",
    "occupancy_grid",
    "candidate_tiles",
    "window_counts",
    "classify",
    "feature_inside",
    "label_tiles",
    "stagger_flags",
    "INSIDE",
    "OUTSIDE",
    "INFER",
]

#: Fine cells per axis in one node's window (8 coarse cells of two fine cells each).
WINDOW_FINE = 16
_HALF = WINDOW_FINE // 2


def occupancy_grid(fine_cells: np.ndarray) -> BlockGrid:
    """Fine cells holding at least one particle.

    Parameters
    ----------
    fine_cells : (N, 3) int64, the fine cell of each particle, ``floor(2 u)``.

    Returns
    -------
    occupancy : BlockGrid of uint8 (1 = occupied), fill 0.
    """
    fine_cells = np.asarray(fine_cells, np.int64).reshape(-1, 3)
    if fine_cells.shape[0] == 0:
        return BlockGrid.empty(0, np.uint8)
    bcoords = fine_cells >> 3
    keys, inverse = _block_index(bcoords)
    local = fine_cells - (bcoords << 3)
    data = np.zeros((keys.shape[0], BLOCK, BLOCK, BLOCK), np.uint8)
    data[inverse, local[:, 0], local[:, 1], local[:, 2]] = 1
    return BlockGrid(keys, data, 0)


def _block_index(bcoords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct block keys of ``bcoords`` (N, 3) and each row's index into them.

    What ``np.unique(pack_keys(bcoords), return_inverse=True)`` gives (the reference
    in the tests), without its sort where the blocks' bounding box is small enough for
    a dense table (at most 2 N + 2²⁰ blocks: near 8 N the table was 2.6× slower than
    the sort, measured): keys sort like the box's linear index, z fastest.
    """
    n = bcoords.shape[0]
    lo, dims, total = bounding_box(bcoords)
    if total > 2 * n + (1 << 20):
        keys, inverse = np.unique(pack_keys(bcoords), return_inverse=True)
        return keys, inverse.reshape(-1)
    linear = linear_index(bcoords, lo, dims)
    present = np.zeros(total, np.bool_)
    present[linear] = True
    cells = np.flatnonzero(present)
    slot = np.cumsum(present, dtype=np.int64) - 1
    coords = np.stack(np.unravel_index(cells, tuple(int(d) for d in dims)), axis=-1) + lo
    return pack_keys(coords), slot[linear]


def candidate_tiles(occupancy: BlockGrid, tile: int, margin: int = _HALF) -> np.ndarray:
    """Tiles of fine nodes whose nodes may see a particle.

    Tile ``t`` holds the fine nodes ``[tile·t, tile·t + tile)³``. It is a candidate when
    the region ``[tile·t − margin, tile·t + tile + margin)³`` of fine cells meets an
    occupied block (a superset of the tiles with a non-empty window when
    ``margin = 8``).

    Returns
    -------
    tiles : (T, 3) int64, sorted tile coordinates.
    """
    if len(occupancy) == 0:
        return np.zeros((0, 3), np.int64)
    b = occupancy.coords
    lo_cell = b * BLOCK
    hi_cell = lo_cell + BLOCK
    # tile·t − margin < hi_cell and tile·t + tile + margin > lo_cell
    tmin = np.floor_divide(lo_cell - tile - margin, tile) + 1
    tmax = -np.floor_divide(-(hi_cell + margin), tile) - 1
    span = int((tmax - tmin).max()) + 1
    r = np.arange(span)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    keys: list[np.ndarray] = []
    for start in range(0, b.shape[0], 65536):
        cand = tmin[start : start + 65536, None, :] + rel[None]
        ok = (cand <= tmax[start : start + 65536, None, :]).all(axis=-1)
        keys.append(np.unique(pack_keys(cand[ok])))
    return unpack_keys(np.unique(np.concatenate(keys)))


def window_counts(occupancy: BlockGrid, tiles: np.ndarray, tile: int, pad: int = 0) -> np.ndarray:
    """Occupied fine cells in every node's 16³ window, through a summed-volume table.

    Parameters
    ----------
    occupancy : BlockGrid from :func:`occupancy_grid`.
    tiles : (T, 3) int64 tile coordinates; tile ``t`` holds fine nodes ``[tile·t, tile·t+tile)``.
    tile : int, tile edge in fine nodes.
    pad : int, extra nodes on each side (the counts cover ``[tile·t − pad, tile·t + tile + pad)``).

    Returns
    -------
    counts : (T, E, E, E) int32 with ``E = tile + 2·pad``.
    """
    edge = tile + 2 * pad
    size = edge + WINDOW_FINE
    occ = occupancy.gather_boxes(tiles * tile - pad - _HALF, size).astype(np.int32)
    sat = np.zeros((occ.shape[0], size + 1, size + 1, size + 1), np.int32)
    sat[:, 1:, 1:, 1:] = occ.cumsum(1).cumsum(2).cumsum(3)
    w = WINDOW_FINE

    # node i of the box has its window at box cells [i, i + 16): inclusion–exclusion
    def s(x0: int, y0: int, z0: int) -> np.ndarray:
        return sat[:, x0 : x0 + edge, y0 : y0 + edge, z0 : z0 + edge]

    return s(w, w, w) - s(0, w, w) - s(w, 0, w) - s(w, w, 0) + s(0, 0, w) + s(0, w, 0) + s(w, 0, 0) - s(0, 0, 0)


def _compiled(choice: bool | None) -> bool:
    """The pruning stage's one backend choice: ``choice``, or the kernels' switch when None."""
    return use_compiled() if choice is None else choice


def label_tiles(
    occupancy: BlockGrid,
    tiles: np.ndarray,
    tile: int,
    inside_fraction: float,
    margin: int,
    *,
    compiled: bool | None = None,
) -> np.ndarray:
    """Prune labels of the fine nodes of each tile.

    The paper's rule (:func:`classify`), then the inside region is eroded by ``margin``
    nodes: an inside node within Chebyshev distance ``margin`` of a node that is not
    inside is inferred instead. At high particle densities the paper's count passes
    its threshold less than 1Δx below the surface; the erosion keeps every pruned node
    at least ``margin`` nodes away from the inferred band, so the zero level set and
    the values next to it never depend on pruning.

    The compiled kernel (gather, running-sum counts, classes and erosion per tile in
    one pass) or the numpy reference (summed-volume table and scipy's minimum filter),
    by ``compiled`` (None: :func:`~o3d_fluidsurf.kernels.runtime.use_compiled`); the same labels.

    Returns
    -------
    labels : (T, tile, tile, tile) int8, ``INSIDE``, ``OUTSIDE`` or ``INFER``.
    """
    if not _compiled(compiled):
        return _label_tiles_numpy(occupancy, tiles, tile, inside_fraction, margin)
    tiles = np.asarray(tiles, np.int64).reshape(-1, 3)
    if occupancy.data.dtype != np.uint8:
        raise ValueError("occupancy must be a uint8 BlockGrid from occupancy_grid()")
    edge = tile + 2 * margin
    lows = np.ascontiguousarray(tiles * tile - margin - _HALF)
    threshold = float(inside_fraction * WINDOW_FINE**3)
    return tile_labels(occupancy.keys, occupancy.data, lows, edge + WINDOW_FINE, edge, threshold, margin)  # type: ignore[no-any-return]


def _label_tiles_numpy(
    occupancy: BlockGrid, tiles: np.ndarray, tile: int, inside_fraction: float, margin: int
) -> np.ndarray:
    """The reference of :func:`label_tiles`: a summed-volume table and scipy's minimum filter."""
    from scipy.ndimage import minimum_filter1d

    counts = window_counts(occupancy, tiles, tile, pad=margin)
    labels = classify(counts, inside_fraction)
    if margin > 0:
        inside = labels == INSIDE
        # Erosion by a cube is a separable minimum filter; the box border counts as
        # not inside, which is only conservative (it lies outside the cropped tile).
        core = inside.view(np.uint8)
        for axis in (1, 2, 3):
            core = minimum_filter1d(core, 2 * margin + 1, axis=axis, mode="constant", cval=0)
        labels[inside & (core == 0)] = INFER
        labels = labels[:, margin:-margin, margin:-margin, margin:-margin]
    return np.ascontiguousarray(labels)


def feature_inside(
    cells: np.ndarray, tile: int, threshold: float, *, parallel: bool = True, compiled: bool | None = None
) -> np.ndarray:
    """Our inside rule, from the features the network would see (docs/method.md §6 welcomes one).

    A node is inside when every feature in its 8³ window, widened by ``k`` cells on
    each side, is at least ``threshold``: ``m_c ≈ 1`` deep in the fluid whatever the
    density (partition of unity) and falls towards 0 within R of the surface, so such
    a window lies in the fluid with ``k`` cells to spare; every node within ``k`` of
    it passes the plain-window test too, which keeps pruned nodes away from the band.
    Unlike the occupancy count it works at 1–2 particles per cell.

    Parameters
    ----------
    cells : (T, tile + 7 + 2k, …) float32, features of each tile widened by ``k``.
    tile : int, coarse nodes per tile edge.
    parallel : bool, the compiled kernel on all kernel threads or on the calling one.
    compiled : the compiled kernel or the numpy reference (None: the kernels' switch).

    Returns
    -------
    inside : (T, tile, tile, tile) bool.
    """
    cells = np.asarray(cells)
    if cells.ndim != 4 or len(set(cells.shape[1:])) != 1 or cells.shape[1] < tile:
        raise ValueError(f"cells must be (T, E, E, E) boxes with E >= tile = {tile}, got shape {cells.shape}")
    if not _compiled(compiled):
        return _feature_inside_numpy(cells, tile, threshold)
    kernel = window_min if parallel else window_min_serial
    return kernel(np.ascontiguousarray(cells, np.float32), int(tile), np.float32(threshold))  # type: ignore[no-any-return]


def _feature_inside_numpy(cells: np.ndarray, tile: int, threshold: float) -> np.ndarray:
    """The reference of :func:`feature_inside`: numpy's sliding windows (the same result)."""
    from numpy.lib.stride_tricks import sliding_window_view

    w = cells.shape[1] - tile + 1  # window edge 8 + 2k
    m = cells
    for axis in (1, 2, 3):
        m = sliding_window_view(m, w, axis=axis).min(axis=-1)
    return m >= threshold


def classify(counts: np.ndarray, inside_fraction: float) -> np.ndarray:
    """Label nodes: ``INSIDE`` (-1) when more than ``inside_fraction`` of the 4096 fine
    cells are occupied, ``OUTSIDE`` (+1) when none is, else ``INFER`` (0). → int8 like counts."""
    threshold = inside_fraction * WINDOW_FINE**3
    labels = np.zeros(counts.shape, np.int8)
    labels[counts > threshold] = INSIDE
    labels[counts == 0] = OUTSIDE
    return labels


class PrunedTiles(NamedTuple):
    """What the pruning stage hands on.

    origin : (3,) int64, the grid origin in cells (whole cells: :func:`grid_origin`);
    u : (N, 3) float64, the particles in cell units relative to it; tiles : (T, 3) int64;
    labels : (T, 2t, 2t, 2t) int8, the fine nodes' labels (``INSIDE``, ``OUTSIDE``,
    ``INFER``); infer_any : (T, 2, 2, 2) bool (with doubling; else (T, 1, 1, 1)), whether a
    tile has a node of that stagger to infer.
    """

    origin: np.ndarray
    u: np.ndarray
    tiles: np.ndarray
    labels: np.ndarray
    infer_any: np.ndarray


def prune(positions: np.ndarray, dx: float, params: ReconstructionParams, *, compiled: bool) -> PrunedTiles:
    """The stage: fine-cell occupancy → candidate tiles → labels of their fine nodes.

    positions : (N, 3) float64, world units; dx : Δx; compiled : the kernels or their
    references. Checks the grid's extent and the memory budget before labelling.
    """
    p = params
    origin = grid_origin(positions, dx)
    # Relative to a whole-cell origin: far-away data keeps its precision.
    u = (positions - origin * dx) / dx
    fine_cells = np.floor(2.0 * u).astype(np.int64)
    check_extent(fine_cells, dx)
    tile2 = 2 * p.tile_nodes  # fine nodes per tile edge (all staggers)
    occ = occupancy_grid(fine_cells)
    margin = WINDOW_FINE // 2 + (0 if p.prune == "occupancy" else FEATURE_REACH_FINE)
    tiles = candidate_tiles(occ, tile2, margin)
    check_budget(
        estimate_memory(len(u), len(tiles), p),
        p,
        dx,
        f"{len(tiles):,} tiles of {tile2}³ nodes for {len(u):,} particles",
    )
    labels = _labels(occ, tiles, tile2, p, compiled)
    t_ = len(tiles)
    if p.doubling:  # per tile and stagger (fine node parity): does any node need the network
        infer_any = stagger_flags(labels, INFER, compiled=compiled)
    else:  # only the coarse nodes (even fine nodes) are inferred
        infer_any = (labels[:, ::2, ::2, ::2] == INFER).reshape(t_, 1, 1, 1, -1).any(axis=-1)
    return PrunedTiles(origin, u, tiles, labels, infer_any)


def _labels(occ: BlockGrid, tiles: np.ndarray, tile2: int, p: ReconstructionParams, compiled: bool) -> np.ndarray:
    if p.prune == "none":
        return np.zeros((len(tiles), tile2, tile2, tile2), np.int8)
    margin = int(np.ceil(2.0 * p.prune_margin))  # Δx → fine nodes
    # the compiled kernel keeps one tile's temporaries at a time: all tiles at once
    step = len(tiles) if compiled else 32
    out = np.empty((len(tiles), tile2, tile2, tile2), np.int8)
    for s in range(0, len(tiles), max(step, 1)):
        out[s : s + step] = label_tiles(
            occ, tiles[s : s + step], tile2, p.prune_inside_fraction, margin, compiled=compiled
        )
    return out


def stagger_flags(labels: np.ndarray, value: int, *, compiled: bool | None = None) -> np.ndarray:
    """(T, 2, 2, 2) bool: whether tile ``t`` of ``labels`` (T, E, E, E) int8 has a node of
    each parity (stagger) labelled ``value``. ``compiled``: the kernel or numpy (None: the switch)."""
    if _compiled(compiled):
        return stagger_flags_kernel(np.ascontiguousarray(labels), np.int8(value))  # type: ignore[no-any-return]
    t, e = labels.shape[0], labels.shape[1]
    return (labels == value).reshape(t, e // 2, 2, e // 2, 2, e // 2, 2).any(axis=(1, 3, 5))  # type: ignore[no-any-return]
