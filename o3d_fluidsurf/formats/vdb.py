"""OpenVDB level sets out: the narrow band as a FloatGrid, extra grids, metadata."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError, OutputError, VDBError
from o3d_fluidsurf.formats.checks import check_vdb_file
from o3d_fluidsurf.formats.vdb_read import (
    COORD_LIMIT,
    META_BAND,
    META_BAND_VOXELS,
    META_FEATURE_VOXEL_SIZE,
    META_VERSION,
    VELOCITY_GRID_NAMES,
    import_openvdb,
)
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid
from o3d_fluidsurf.structures.level_set import LevelSet

#: Bytes a written leaf takes, about (for the "needed" of a full disk and free-space checks).
VDB_BYTES_PER_LEAF = 1400

_COPY_GROUP = 4  # blocks per axis in one copyFromArray call (32³ voxels)


_COPY_BYTES = 32 << 20  # groups staged per batch (peak: twice this, the array and its transposed copy)


#: What ``extra_grids`` maps a grid name to: values at :func:`band_nodes` (``(M,)`` or
#: ``(M, 3)``), or a function of their world positions ``(M, 3) float64`` returning them.
ExtraGridValues = np.ndarray | Callable[[np.ndarray], Any]


def _library_version() -> str:
    try:
        from o3d_fluidsurf._version import __version__
    except ImportError:  # pragma: no cover - a partial install
        return "unknown"
    return str(__version__)


# ---------------------------------------------------------------------------------- write
def band_nodes(surface: "LevelSet") -> np.ndarray:
    """The global node indices (OpenVDB voxel ``ijk``) where ``|φ| < band``, block by block.

    These are the level set's active voxels as :func:`write_vdb` writes them (less the
    few ``±band`` voxels it activates to keep the flood fill exact) and where the extra
    grids are active. World position of node ``ijk``: ``ijk · surface.voxel_size``.

    Returns
    -------
    nodes : (M, 3) int64.
    """
    band32 = np.float32(surface.band)
    data = np.clip(np.asarray(surface.grid.data, dtype=np.float32), -band32, band32)
    k, i, j, l = np.nonzero(np.abs(data) < band32)
    return surface.grid.coords[k] * BLOCK + np.stack([i, j, l], axis=1) + surface.origin_index


def _extra_values(name: str, spec: Any, nodes: np.ndarray, h: float) -> np.ndarray:
    """The float32 values ``(M,)`` or ``(M, 3)`` of extra grid ``name`` at ``nodes``."""
    m = nodes.shape[0]
    values = spec(nodes.astype(np.float64) * h) if callable(spec) else spec
    arr = np.asarray(values)
    if arr.dtype.kind not in "fiu":
        raise InputError(f"extra grid {name!r}: values must be numbers, got dtype {arr.dtype}")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if not (arr.shape == (m,) or arr.shape == (m, 3)):
        raise InputError(
            f"extra grid {name!r}: values must have shape ({m},) or ({m}, 3) — one per band node, see band_nodes() — "
            f"got {arr.shape}"
        )
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise InputError(f"extra grid {name!r}: values must be finite (as float32)")
    return arr


def _groups_per_batch(tail: tuple[int, ...]) -> int:
    """Dense groups of :func:`_copy_groups` staged at a time (``_COPY_BYTES`` of them)."""
    edge = _COPY_GROUP * BLOCK
    return max(1, _COPY_BYTES // (4 * edge**3 * int(np.prod(tail, dtype=np.int64))))


def _copy_groups(grid: Any, origins: np.ndarray, dense: np.ndarray, tolerance: Any) -> None:
    """``copyFromArray`` of each dense group ``dense[q]`` at voxel ``origins[q]``.

    One call per group of ``_COPY_GROUP³`` leaves instead of one per leaf: each call has
    a fixed cost that dominated the writer when it was paid per leaf
    (``docs/performance.md``, "The VDB writer"). A call sets every voxel of its box (values within ``tolerance`` of the
    background become inactive background), except that leaf-sized parts holding only
    background are skipped and keep what was there: groups must not overlap.

    Parameters
    ----------
    origins : (G, 3) int64, voxel ijk of each group's first voxel.
    dense : (G, E, E, E) or (G, E, E, E, 3) float32, the groups' values.
    """
    for q in range(origins.shape[0]):
        grid.copyFromArray(dense[q], ijk=tuple(int(x) for x in origins[q]), tolerance=tolerance)


def _copy_blocks(
    grid: Any, coords: np.ndarray, origin: np.ndarray, data: np.ndarray, hide: np.ndarray, fill: np.float32
) -> None:
    """Copy 8³ blocks of a level set into ``grid`` through :func:`_copy_groups`.

    Block ``k`` holds the voxels ``origin + coords[k]·8 + [0, 8)³``; its nodes flagged in
    ``hide`` are written as ``fill``, the grid's background at this point, as are the
    absent blocks of a group, so they make no voxels. Blocks hidden entirely are left out.
    The values are staged one batch of groups at a time (no full copy of ``data``).

    Parameters
    ----------
    coords : (K, 3) int64, distinct block coordinates.
    origin : (3,) int64, voxel ijk of block coordinate (0, 0, 0)'s first node.
    data : (K, 8, 8, 8) float32, the values of each block.
    hide : (K, 8, 8, 8) bool, nodes written as ``fill``.
    """
    keep = np.flatnonzero(~hide.all(axis=(1, 2, 3)))
    if keep.size == 0:
        return
    g, edge = _COPY_GROUP, _COPY_GROUP * BLOCK
    kept = coords[keep]
    group = np.floor_divide(kept, g)
    keys, inverse = np.unique(group, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    starts = np.searchsorted(inverse[order], np.arange(keys.shape[0] + 1))
    local = kept - group * g
    per = _groups_per_batch(())
    for q0 in range(0, keys.shape[0], per):
        q1 = min(keys.shape[0], q0 + per)
        rows = order[starts[q0] : starts[q1]]
        dense = np.full((q1 - q0, g, g, g, BLOCK, BLOCK, BLOCK), fill, dtype=np.float32)
        li = local[rows]
        k = keep[rows]
        dense[inverse[rows] - q0, li[:, 0], li[:, 1], li[:, 2]] = np.where(hide[k], fill, data[k])
        dense = np.ascontiguousarray(dense.transpose(0, 1, 4, 2, 5, 3, 6)).reshape(q1 - q0, edge, edge, edge)
        _copy_groups(grid, origin + keys[q0:q1] * edge, dense, 0.0)


def _build_extra_grid(vdb: Any, name: str, nodes: np.ndarray, values: np.ndarray, h: float) -> Any:
    """A FloatGrid or Vec3SGrid, active exactly at ``nodes`` (M, 3) with ``values`` (M,) / (M, 3)."""
    vector = values.ndim == 2
    # Voxels are copied in against a sentinel background, so that values equal to the
    # final background 0 (a fluid at rest) still become active; the background is then
    # changed to 0 in C++ (which also rewrites the inactive sentinels), not voxel by voxel.
    sentinel = np.float32(np.finfo(np.float32).max)
    if values.size and bool((values == sentinel).any()):  # pragma: no cover - a value at float32's maximum
        raise InputError(f"extra grid {name!r}: values must be below float32's largest value")
    if vector:
        grid = vdb.Vec3SGrid((float(sentinel),) * 3)
        grid.vectorType = (
            vdb.VectorType.CONTRAVARIANT_RELATIVE if name.lower() in VELOCITY_GRID_NAMES else vdb.VectorType.INVARIANT
        )
        tolerance: Any = (0.0, 0.0, 0.0)
        shape: tuple[int, ...] = (BLOCK, BLOCK, BLOCK, 3)
    else:
        grid = vdb.FloatGrid(float(sentinel))
        tolerance = 0.0
        shape = (BLOCK, BLOCK, BLOCK)
    grid.name = name
    grid.gridClass = vdb.GridClass.UNKNOWN
    grid.transform = vdb.createLinearTransform(voxelSize=h)
    version = _library_version()
    grid.creator = f"o3d_fluidsurf {version}"
    grid[META_VERSION] = version
    zero = (0.0, 0.0, 0.0) if vector else 0.0
    if nodes.shape[0] == 0:
        grid.background = zero
        return grid
    edge = _COPY_GROUP * BLOCK
    groups = np.floor_divide(nodes, edge)
    order = np.lexsort((groups[:, 2], groups[:, 1], groups[:, 0]))
    nodes, values, groups = nodes[order], values[order], groups[order]
    starts = np.flatnonzero(np.r_[True, np.any(groups[1:] != groups[:-1], axis=1)])
    starts = np.r_[starts, nodes.shape[0]]
    local = nodes - groups * edge
    per = _groups_per_batch(shape[3:])
    for q0 in range(0, starts.size - 1, per):
        q1 = min(starts.size - 1, q0 + per)
        rows = slice(int(starts[q0]), int(starts[q1]))
        dense = np.full((q1 - q0, edge, edge, edge) + shape[3:], sentinel, dtype=np.float32)
        slot = np.repeat(np.arange(q1 - q0), np.diff(starts[q0 : q1 + 1]))
        li = local[rows]
        dense[slot, li[:, 0], li[:, 1], li[:, 2]] = values[rows]
        _copy_groups(grid, groups[starts[q0:q1]] * edge, dense, tolerance)
    grid.background = zero
    return grid


def _build_grid(vdb: Any, surface: "LevelSet", name: str) -> Any:
    """The OpenVDB level set of ``surface``, checked voxel for voxel against it.

    Only the narrow band goes in as voxels: ``-band`` nodes are written as background so
    that they stay inactive, and ``signedFloodFill`` then gives them, and the interior
    tiles, ``-band`` again. Flood fill takes each inactive value's sign from a
    face-adjacent neighbour, so the few ``±band`` nodes that touch a node of the other
    sign (where a field jumps, e.g. a band cut off by the stored region or a noisy
    network output) are written as *active* voxels: with them in place the fill is
    exact everywhere (see :func:`_sign_violations`); :func:`_check_grid` checks the result.
    """
    h = float(surface.voxel_size)
    band = float(surface.band)
    band32 = np.float32(band)
    sgrid = surface.grid
    if sgrid.block != BLOCK:
        raise InputError(f"surface blocks must be {BLOCK}³ (OpenVDB leaves), got {sgrid.block}³")
    data = np.clip(np.asarray(sgrid.data, dtype=np.float32), -band32, band32)
    if not np.isfinite(data).all():
        raise InputError("surface values must be finite")
    origins = sgrid.coords * BLOCK + surface.origin_index  # (K, 3) voxel ijk of each block's node 0
    if origins.shape[0] and (origins.min() < -COORD_LIMIT or origins.max() + BLOCK > COORD_LIMIT):
        raise VDBError("the surface's node indices do not fit OpenVDB's 32-bit coordinates")

    grid = vdb.FloatGrid(band)
    grid.name = name
    grid.gridClass = vdb.GridClass.LEVEL_SET
    grid.transform = vdb.createLinearTransform(voxelSize=h)
    version = _library_version()
    grid.creator = f"o3d_fluidsurf {version}"

    keep_on, outside_on = _sign_violations(sgrid, data, band32)
    hide = (data <= -band32) & ~keep_on  # written as background, restored by the fill
    _copy_blocks(grid, sgrid.coords, surface.origin_index, data, hide, band32)
    # +band nodes next to inside nodes: active so the fill cannot carry "inside" past them.
    k, i, j, l = np.nonzero(keep_on & (data >= band32))
    plus = np.concatenate([origins[k] + np.stack([i, j, l], axis=1), outside_on + surface.origin_index])
    acc = grid.getAccessor()
    for ijk in plus.tolist():
        acc.setValueOn(tuple(ijk), float(band32))
    grid.signedFloodFill()
    grid.prune(0)  # constant inactive leaves (e.g. all -band) become tiles

    _check_grid(grid, data, keep_on, len(outside_on), origins)

    grid[META_BAND_VOXELS] = band / h
    grid[META_BAND] = band
    grid[META_VERSION] = version
    fvs = surface.stats.get(META_FEATURE_VOXEL_SIZE) if isinstance(surface.stats, dict) else None
    if isinstance(fvs, (int, float)) and not isinstance(fvs, bool) and math.isfinite(fvs) and fvs > 0:
        grid[META_FEATURE_VOXEL_SIZE] = float(fvs)
    return grid


def _sign_violations(sgrid: BlockGrid, data: np.ndarray, band32: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """The ``±band`` nodes with a face neighbour of the other sign.

    Signed flood fill gives each inactive voxel and tile the sign of a face-adjacent
    neighbour along its scanline (or, for the tiles ahead of the first child, of one
    adjacent to them). That is right everywhere when no inactive node has a face
    neighbour of the other sign (``φ < 0`` versus not) — true of every proper narrow
    band, where ``|φ|`` changes by at most ``h < band`` between neighbours. Nodes that
    break it are returned here so the writer can make them active. Absent nodes count as
    ``+band``; only pairs touching a stored block can break it.

    Parameters
    ----------
    data : (K, 8, 8, 8) float32, ``sgrid``'s values clamped to ±band.

    Returns
    -------
    stored : (K, 8, 8, 8) bool, stored ``±band`` nodes that break the rule.
    absent : (M, 3) int64, local indices of absent nodes (``+band``) next to inside nodes.
    """
    neg = data < 0
    inactive = np.abs(data) >= band32
    mark = np.zeros(data.shape, dtype=bool)
    coords = sgrid.coords
    r = np.arange(BLOCK, dtype=np.int64)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)  # (B, B, B, 3) local node of each entry
    absent: list[np.ndarray] = [np.zeros((0, 3), np.int64)]
    for axis in range(3):
        # Views with the axis under test first (after the block index); writes go through.
        n_, i_, m_ = (np.moveaxis(x, axis + 1, 1) for x in (neg, inactive, mark))
        rel_ = np.moveaxis(rel, axis, 0)
        step = np.zeros(3, dtype=np.int64)
        step[axis] = 1
        # Pairs inside a block.
        diff = n_[:, :-1] != n_[:, 1:]
        m_[:, :-1] |= diff & i_[:, :-1]
        m_[:, 1:] |= diff & i_[:, 1:]
        # Pairs across the upper face, to a stored neighbour ...
        up = sgrid.lookup(coords + step)
        k = np.flatnonzero(up >= 0)
        u = up[k]
        diff = n_[k, -1] != n_[u, 0]
        m_[k, -1] |= diff & i_[k, -1]
        m_[u, 0] |= diff & i_[u, 0]
        # ... or to an absent one (+band: not inside, inactive), and likewise below.
        for face, blocks, offset in ((-1, np.flatnonzero(up < 0), step), (0, None, -step)):
            if blocks is None:
                blocks = np.flatnonzero(sgrid.lookup(coords - step) < 0)
            inside = n_[blocks, face]  # (n, B, B)
            m_[blocks, face] |= inside & i_[blocks, face]
            b_, p, q = np.nonzero(inside)
            absent.append(coords[blocks[b_]] * BLOCK + rel_[face][p, q] + offset)
    nodes = np.concatenate(absent)
    if nodes.shape[0]:
        nodes = np.unique(nodes, axis=0)
    return mark, nodes


#: Inactive nodes whose value :func:`_check_grid` reads back from the built grid.
_SPOT_CHECKS = 4096


def _check_grid(grid: Any, data: np.ndarray, keep_on: np.ndarray, n_outside: int, origins: np.ndarray) -> None:
    """Check the built grid against the data we hold, cheaply (it replaced a full read-back).

    The flood fill's signs need no read-back: :func:`_sign_violations` made active every
    inactive node with a face neighbour of the other sign, and under that condition the
    fill is exact (``tests/test_vdb.py`` compares whole grids read back from files). What
    is checked here, without walking the voxels: the grid has exactly the active voxels
    written (a group copy lost or doubled, a voxel written as background, shows in the
    count), and a fixed sample of inactive nodes reads back as the surface's ``±band``
    (a fill gone wrong flips whole regions, which a sample finds).

    Parameters
    ----------
    data : (K, 8, 8, 8) float32, the surface's block values clamped to ±band.
    keep_on : (K, 8, 8, 8) bool, ``±band`` nodes written as active voxels.
    n_outside : int, absent nodes written as active ``+band`` voxels.
    origins : (K, 3) int64, voxel ijk of local node 0 of each block.

    Raises
    ------
    VDBError
        The grid differs from the surface ("internal error": a bug, not bad input).
    """
    band32 = np.float32(grid.background)
    active = (np.abs(data) < band32) | keep_on
    expected = int(np.count_nonzero(active)) + int(n_outside)
    got = int(grid.activeVoxelCount())
    if got != expected:
        raise VDBError(f"internal error: the written grid has {got:,} active voxels, the surface {expected:,}")
    if data.size == 0:
        return
    flat = np.random.default_rng(0).integers(0, data.size, _SPOT_CHECKS)
    flat = flat[~active.reshape(-1)[flat]]
    k, i, j, l = np.unravel_index(flat, data.shape)
    nodes = origins[k] + np.stack([i, j, l], axis=1)
    acc = grid.getAccessor()
    got_values = np.array([acc.getValue(tuple(ijk)) for ijk in nodes.tolist()], dtype=np.float32)
    wrong = np.flatnonzero(got_values != data[k, i, j, l])
    if wrong.size:
        raise VDBError(
            f"internal error: {wrong.size} of {flat.size} sampled inactive voxels of the written grid differ "
            f"from the surface (first at ijk {tuple(nodes[wrong[0]].tolist())})"
        )


def write_vdb(
    surface: "LevelSet",
    path: str | os.PathLike[str],
    name: str = "surface",
    *,
    extra_grids: Mapping[str, ExtraGridValues] | None = None,
) -> None:
    """Write ``surface`` as an OpenVDB level set (docs/method.md §7), atomically, with optional extra grids.

    The grid goes to a temporary file in the target directory that is moved over
    ``path`` with :func:`os.replace` (:func:`o3d_fluidsurf.formats.atomic.atomic_output`): readers
    never see a partial file, and on any failure neither a new file nor the temporary
    is left, while an existing ``path`` is kept unchanged.

    Parameters
    ----------
    surface : FluidSurface, the narrow band to write.
    path : destination ``.vdb`` path (its directory must exist).
    name : str, grid name (default ``"surface"``, Houdini's convention for SDFs).
    extra_grids : mapping grid name → values, or None
        Further grids in the same file (e.g. ``{"vel": ...}``), active on the band
        nodes :func:`band_nodes` ``(M, 3)``. Values: an array ``(M,)`` (→ FloatGrid) or
        ``(M, 3)`` (→ Vec3SGrid, vector type *contravariant relative* for the names
        in :data:`VELOCITY_GRID_NAMES`, else *invariant*), or a callable taking the
        nodes' world positions ``(M, 3) float64`` and returning such an array (e.g.
        interpolated particle attributes, :mod:`o3d_fluidsurf.ops.attributes`). Stored as
        float32.

    Raises
    ------
    VDBError
        Bindings missing, the directory does not exist, ``path`` is a directory, or
        OpenVDB failed.
    OutputError
        The file could not be written completely (no space, quota, I/O error, a folder
        that is not writable); nothing is left at ``path`` but what was there before.
    InputError
        ``name`` is empty or not a string; an extra grid's name is empty, repeats
        ``name``, or its values have the wrong shape or are not finite.
    InputTypeError
        ``surface`` is not a FluidSurface, or ``extra_grids`` not a mapping.
    """
    from o3d_fluidsurf.formats.atomic import atomic_output

    if not isinstance(surface, LevelSet):
        raise InputTypeError(f"surface must be a FluidSurface, got {type(surface).__name__}")
    if not isinstance(name, str) or not name:
        raise InputError(f"grid name must be a non-empty str, got {name!r}")
    if extra_grids is not None and not isinstance(extra_grids, Mapping):
        raise InputTypeError(f"extra_grids must be a mapping grid name → values, got {type(extra_grids).__name__}")
    extras = dict(extra_grids or {})
    for extra_name in extras:
        if not isinstance(extra_name, str) or not extra_name:
            raise InputError(f"extra grid names must be non-empty str, got {extra_name!r}")
        if extra_name == name:
            raise InputError(f"extra grid {extra_name!r} has the level set's name; choose another")
    fspath = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(fspath))
    if not os.path.isdir(parent):  # before the (possibly long) grid build
        raise VDBError(f"cannot write {fspath!r}: directory {parent!r} does not exist")
    if os.path.isdir(fspath):
        raise VDBError(f"cannot write {fspath!r}: it is a directory")
    vdb = import_openvdb()
    grids = [_build_grid(vdb, surface, name)]
    if extras:
        nodes = band_nodes(surface)
        h = float(surface.voxel_size)
        for extra_name, spec in extras.items():
            values = _extra_values(extra_name, spec, nodes, h)
            grids.append(_build_extra_grid(vdb, extra_name, nodes, values, h))
    # ~1.4 kB a leaf per grid, compressed (measured: 1.77 MB for 1,296 leaves)
    expected = VDB_BYTES_PER_LEAF * max(len(surface.grid), 1) * len(grids)
    try:
        # OpenVDB reports no short write: the header walk of check_vdb_file finds a cut file
        with atomic_output(fspath, verify=check_vdb_file, expected_bytes=expected) as tmp:
            vdb.write(os.fspath(tmp), grids)
    except (VDBError, OutputError):
        raise
    except Exception as exc:
        raise VDBError(f"writing {fspath!r} failed: {exc}") from exc
