"""Triangle meshes of a narrow-band SDF: block-wise marching cubes, welded (docs/method.md §7).

Marching cubes (Lewiner et al.'s variant as scikit-image implements it, topologically
consistent across cell faces) covers the band block by block: one 9³ node box per 8³
block, the block's own nodes plus a one-node overlap into its neighbours, so every grid
cell is meshed by exactly one block, the one holding the cell's lowest corner. Never a
dense volume over the bounding box.

Welding is exact: every marching-cubes vertex lies on a grid edge (or, in a few
ambiguous cases, inside one cell), so a vertex is identified by that edge (lower node,
axis) and its position computed in float64 from the two node values. Two blocks that
meet at a seam therefore produce the very same vertex, with no distance tolerance.

Two implementations give the same mesh, chosen once per call by the kernels' switch
(:func:`_compiled_kernels`): the compiled kernels (:mod:`o3d_fluidsurf.kernels.meshing`)
run over all blocks at once, numbering each crossing edge's vertex in the block that
owns the edge while meshing, so there is nothing left to weld, and replace the pymeshlab
clean-up by exact checks that it would change nothing (:func:`_clean_fast`); the
reference calls scikit-image per box, welds by sorting edge keys, and always runs pymeshlab.
"""

from __future__ import annotations

import math
import time
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import pack_keys, unpack_keys
from o3d_fluidsurf.structures.level_set import LevelSet
from o3d_fluidsurf.structures.mesh import ArrayMesh
from o3d_fluidsurf.structures.timings import add_seconds

if TYPE_CHECKING:  # pragma: no cover
    import open3d as o3d

__all__ = ["extract_mesh", "extract_mesh_arrays", "marching_cubes_band"]

#: Node values closer than this many ``h`` to the iso value are pushed away from it (to
#: ``iso ± 1–1.75 margin``). Every vertex then sits clearly inside its edge, about
#: ``1e-3`` of an edge or more from a node for a distance field, so (a) its edge can be
#: told from skimage's float32 output and (b) no sliver triangles thinner than ~1e-3·h
#: arise where a node lies (almost) on the surface: Open3D's ``is_self_intersecting``
#: reports such slivers (up to ~3e-4·h thick) as intersections although exact
#: arithmetic finds none. The surface moves by at most ~2e-3·h, and only next to those
#: nodes, where the interpolation error is smallest.
_ISO_MARGIN_H = 1e-3
#: Amplitude (fraction of the band) of a fixed pattern added to every node value so that
#: no cell face is an exact tie for marching cubes' face test (``ac = bd`` on a face
#: with alternating signs). Exact ties are common in clamped data (``±band`` nodes side
#: by side) and make the two cells that share the face mesh it differently, leaving
#: doubled triangles in the face and non-manifold edges.
_TIE_BREAK = 2e-5
#: Boxes gathered per batch (a 9³ box is 2.9 KB as float32, 5.8 KB as float64).
_BATCH = 1024


def _node_pattern(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two deterministic functions of global node indices ``nodes (..., 3) int64``.

    Returns
    -------
    parity : (...) float64 in {0, 1}, ``(xy + yz + zx) mod 2``; its mixed difference over
        any cell face is odd, so ``p(a) + p(c) - p(b) - p(d) = ±1`` for the corners a, b,
        c, d in order around the face.
    noise : (...) float64 in [0, 1), a hash of the index.
    """
    x, y, z = nodes[..., 0], nodes[..., 1], nodes[..., 2]
    parity = ((x * y + y * z + z * x) & 1).astype(np.float64)
    u = nodes.astype(np.uint64) * np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], np.uint64)
    hsh = u[..., 0] ^ u[..., 1] ^ u[..., 2]
    hsh ^= hsh >> np.uint64(29)
    noise = (hsh & np.uint64(0xFFFFF)).astype(np.float64) / float(1 << 20)
    return parity, noise


def _condition(values: np.ndarray, low_nodes: np.ndarray, iso: float, delta: float, amp: float) -> np.ndarray:
    """Node values as marching cubes gets them: tie-broken, and kept ``delta`` off ``iso``.

    A pure function of (value, global node), so every block that holds a node agrees.

    Parameters
    ----------
    values : (T, S, S, S) float64, boxes of φ clamped to ±band.
    low_nodes : (T, 3) int64, global node index of each box's ``[0, 0, 0]``.
    amp : float, world units, the tie-break amplitude.

    Returns
    -------
    (T, S, S, S) float32 with no entry within ``delta`` of ``iso``; entries at or above
    ``iso`` count as outside.
    """
    size = values.shape[1]
    r = np.arange(size, dtype=np.int64)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)
    parity, noise = _node_pattern(low_nodes[:, None, None, None, :] + rel[None])
    # The parity term decides every exactly tied face; the smaller noise term keeps
    # other coincidences from lining up without being able to cancel it.
    v = values + amp * (parity + 0.25 * noise)
    d = v - iso
    near = np.abs(d) < delta
    if near.any():
        push = delta * (1.0 + 0.5 * parity[near] + 0.25 * noise[near])
        v[near] = np.where(d[near] < 0, iso - push, iso + push)
    return v.astype(np.float32)


def _compiled_kernels() -> ModuleType | None:
    """The compiled marching-cubes kernels, or None where the reference runs: the stage's one backend choice."""
    if not use_compiled():
        return None
    from o3d_fluidsurf.kernels import meshing as mc_kernels

    return mc_kernels


def _candidates(surface: "LevelSet", iso: float) -> tuple[np.ndarray, np.ndarray]:
    """Blocks whose 9³ box may straddle ``iso``, and where their box's nodes are stored.

    A cell belongs to the block of its lowest corner; cells touching a stored block may
    have that corner in an absent neighbour (at -1 along some axes), e.g. where a band
    ends abruptly, so those neighbours are meshed too. Fill (+band) stands in for absent
    nodes.

    Returns
    -------
    cand : (C, 3) int64, block coordinates, sorted lexicographically.
    src : (C, 8) int64, index into ``surface.grid.data`` of block ``cand + (sx, sy, sz)``
        at ``4 sx + 2 sy + sz``, -1 where absent.
    """
    sgrid = surface.grid
    band = float(surface.band)
    shifts = np.array(list(np.ndindex(2, 2, 2)), dtype=np.int64)
    # Packed keys sort like (x, y, z) rows and are unique'd much faster than rows.
    cand = unpack_keys(np.unique(pack_keys((sgrid.coords[:, None, :] - shifts[None]).reshape(-1, 3))))
    # Cheap pre-filter before gathering boxes: a box can only straddle iso if the blocks
    # it reads from (its own and the 7 above it, +band where absent) do.
    # _condition only adds 0 … 1.25·amp before pushing values off iso, so a node ends up
    # below iso only if it was below, and above only if it was above iso - 1.25·amp.
    amp = _TIE_BREAK * band
    flat = sgrid.data.reshape(len(sgrid), -1)
    bmin = np.append(np.clip(flat.min(axis=1).astype(np.float64), -band, band), band)  # last: absent
    bmax = np.append(np.clip(flat.max(axis=1).astype(np.float64), -band, band), band)
    src = np.stack([sgrid.lookup(cand + sh) for sh in shifts], axis=1)  # (C, 8), -1 → the +band entry
    keep = (bmin[src].min(axis=1) < iso) & (bmax[src].max(axis=1) + 1.25 * amp >= iso)
    return cand[keep], src[keep]


def marching_cubes_band(surface: "LevelSet", iso: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Welded marching-cubes triangles of the ``iso`` level of ``surface``.

    Node values are conditioned first (:func:`_condition`): a fixed pattern of
    ``2e-5·band`` breaks exact ties and values within ``1e-3·h`` of ``iso`` are moved off
    it, which moves the surface by at most ~2e-3·h and only next to such nodes.

    Parameters
    ----------
    surface : FluidSurface.
    iso : float, world units.

    The compiled kernels (all blocks at once, vertices keyed by grid edge while meshing)
    or, under :func:`~o3d_fluidsurf.kernels.runtime.reference_kernels`, the reference
    (scikit-image per 9³ box, then welded) give the same triangles over the same
    vertices (positions equal up to float rounding).

    Returns
    -------
    vertices : (V, 3) float64, world positions ``(node + origin_index) · h``; every one
        is used by some triangle.
    triangles : (F, 3) int64, vertex indices, counter-clockwise seen from outside
        (right-hand normals point towards increasing φ).
    """
    mck = _compiled_kernels()
    if mck is None:
        return _marching_cubes_band_reference(surface, iso)
    vertices, faces, _flags = _marching_cubes_band_fast(surface, iso, mck)
    return vertices, faces


def _marching_cubes_band_fast(
    surface: "LevelSet", iso: float, mck: ModuleType
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`marching_cubes_band` by the compiled kernels ``mck`` (:mod:`o3d_fluidsurf.kernels.meshing`).

    Three parallel passes over the candidate blocks: condition their 9³ boxes; number the
    sign-changing edges each block owns (those whose lower node it holds) and count its
    triangles; write vertices and triangles at offsets from prefix sums. A triangle's
    edge vertex is found in the owner block's numbering, so vertices shared across
    blocks are one vertex from the start: nothing to weld.

    Each pass is a :func:`~o3d_fluidsurf.structures.timings.scope` ("marching cubes: candidates",
    "…: condition", "…: count", "…: emit", "…: check") for benchmarks.

    Returns
    -------
    vertices : (V, 3) float64; triangles : (F, 3) int64, as :func:`marching_cubes_band`.
    flags : (F,) uint8, ``mck.TRI_IN_FACE`` / ``TRI_HAS_CENTRE``: which triangles
        the clean-up has to look at (:func:`_clean_fast`).
    """
    empty = np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8)
    sgrid = surface.grid
    if len(sgrid) == 0:
        return empty
    if sgrid.block != 8:  # the kernels hard-code 8³ blocks (OpenVDB's leaves)
        vertices, faces = _marching_cubes_band_reference(surface, iso)
        return vertices, faces, np.full(faces.shape[0], 3, np.uint8)  # every check applies
    band = float(surface.band)
    delta = min(_ISO_MARGIN_H * float(surface.voxel_size), 1e-2 * band)
    clock = [time.perf_counter()]

    def lap(name: str) -> None:  # the pass that just ended, into the active profile
        now = time.perf_counter()
        add_seconds(f"marching cubes: {name}", now - clock[0])
        clock[0] = now

    cand, src = _candidates(surface, iso)
    lap("candidates")
    n = cand.shape[0]
    if n == 0:
        return empty
    data = np.ascontiguousarray(sgrid.data)
    origin = np.ascontiguousarray(surface.origin_index, dtype=np.int64)
    boxes = np.empty((n, 9, 9, 9), np.float32)
    straddle = np.empty(n, np.bool_)
    # The fill in the grid's dtype, as BlockGrid.gather_boxes hands it to the reference.
    grid = (data, data.dtype.type(sgrid.fill), np.ascontiguousarray(src))
    levels = (band, iso, delta, _TIE_BREAK * band)
    mck.condition_boxes(grid, np.ascontiguousarray(cand), origin, levels, (boxes, straddle))
    lap("condition")
    edge_rank = np.empty((n, 8, 8, 8, 3), np.int16)  # ≤ 1536 edges per block
    cell_row = np.empty((n, 512), np.int16)  # < 4,096 tiling rows
    n_edge = np.empty(n, np.int64)
    n_tri = np.empty(n, np.int64)
    n_centre = np.empty(n, np.int64)
    mck.count_cells(boxes, straddle, iso, (edge_rank, cell_row, n_edge, n_tri, n_centre))
    lap("count")
    e_base = np.concatenate([[0], np.cumsum(n_edge)])
    c_base = np.concatenate([[0], np.cumsum(n_centre)]) + e_base[-1]
    t_base = np.concatenate([[0], np.cumsum(n_tri)])
    if t_base[-1] == 0:
        return empty
    keys = pack_keys(cand)  # cand is sorted, so are its keys
    shifts = np.array(list(np.ndindex(2, 2, 2)), dtype=np.int64)
    want = pack_keys((cand[:, None, :] + shifts[None]).reshape(-1, 3))
    pos = np.minimum(np.searchsorted(keys, want), n - 1)
    nbr = np.where(keys[pos] == want, pos, -1).reshape(n, 8)
    vertices = np.empty((int(c_base[-1]), 3), np.float64)
    faces = np.empty((int(t_base[-1]), 3), np.int64)
    flags = np.empty(int(t_base[-1]), np.uint8)
    errors = np.zeros(n, np.int64)
    blocks = (boxes, cand, nbr, edge_rank, cell_row, e_base, t_base, c_base)
    mck.emit_mesh(straddle, blocks, iso, origin, float(surface.voxel_size), (vertices, faces, flags, errors))
    lap("emit")
    if errors.any():
        raise MeshError("internal error: a marching-cubes triangle uses a grid edge that does not cross iso")
    # Lewiner's tilings use every crossing edge of a cell and each triangle three
    # different edges, so this finds nothing; it is cheap insurance that the output keeps
    # the reference's form (no unused vertex, no collapsed triangle).
    repeated, unused = mck.check_faces(faces, vertices.shape[0])
    if repeated:
        ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        faces, flags = faces[ok], flags[ok]
    if repeated or unused:
        used = np.zeros(vertices.shape[0], np.bool_)
        used[faces.ravel()] = True
        remap = np.cumsum(used) - 1
        vertices, faces = vertices[used], remap[faces]
    lap("check")
    return vertices, faces, flags


def _marching_cubes_band_reference(surface: "LevelSet", iso: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`marching_cubes_band` the slow, obviously correct way: scikit-image per 9³ box, welded.

    Kept as the fast path's reference (``tests/test_mesh.py`` compares the two).

    Returns
    -------
    vertices : (V, 3) float64, world positions ``(node + origin_index) · h``.
    triangles : (F, 3) int64, vertex indices, counter-clockwise seen from outside
        (right-hand normals point towards increasing φ).
    """
    from skimage.measure import marching_cubes

    sgrid = surface.grid
    band = float(surface.band)
    if len(sgrid) == 0:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)
    b = sgrid.block
    box = b + 1
    delta = min(_ISO_MARGIN_H * float(surface.voxel_size), 1e-2 * band)
    amp = _TIE_BREAK * band
    cand, _src = _candidates(surface, iso)

    keys_parts: list[np.ndarray] = []  # (V_i, 4) int64: lower node (local) and edge axis
    pos_parts: list[np.ndarray] = []  # (V_i, 3) float64: position in local node units
    face_parts: list[np.ndarray] = []
    n_vert = 0
    for s in range(0, cand.shape[0], _BATCH):
        lows = cand[s : s + _BATCH] * b
        boxes = np.clip(sgrid.gather_boxes(lows, box).astype(np.float64), -band, band)
        boxes = _condition(boxes, lows + surface.origin_index, iso, delta, amp)
        # No node equals iso now, so "straddles" means values on both sides.
        lo_v = boxes.reshape(boxes.shape[0], -1).min(axis=1)
        hi_v = boxes.reshape(boxes.shape[0], -1).max(axis=1)
        for t in np.flatnonzero((lo_v < iso) & (hi_v > iso)):
            vals = boxes[t]
            verts, faces, _n, _v = marching_cubes(vals, level=iso, allow_degenerate=True)
            if faces.shape[0] == 0:  # pragma: no cover - straddling boxes always cross
                continue
            # A vertex on a grid edge has exactly one coordinate that is not whole, and
            # _condition keeps that one at least delta / (2·band) ≳ 1e-4 from a whole number,
            # far above float32 resolution at ≤ 8. Lewiner's method also puts a vertex
            # inside the cell for some ambiguous cases (several coordinates not whole).
            r = np.rint(verts)
            frac = np.abs(verts - r)
            whole = frac < 1e-6
            on_edge = whole.sum(axis=1) == 2
            axis = np.argmax(frac, axis=1)
            node = np.floor(verts).astype(np.int64)  # the cell's lowest corner
            rows = np.flatnonzero(on_edge)
            node[rows] = r[rows].astype(np.int64)
            node[rows, axis[rows]] = np.floor(verts[rows, axis[rows]]).astype(np.int64)
            if np.any(frac[rows, axis[rows]] < 1e-5) or np.any(node < 0) or np.any(node >= box):
                raise MeshError("internal error: a marching-cubes vertex does not lie inside a grid edge")
            other = node[rows].copy()
            other[np.arange(rows.size), axis[rows]] += 1
            n0, n1 = node[rows], other
            va = vals[n0[:, 0], n0[:, 1], n0[:, 2]].astype(np.float64)
            vb = vals[n1[:, 0], n1[:, 1], n1[:, 2]].astype(np.float64)
            # Recomputed in float64 from the two node values: the same in every block.
            local = verts.astype(np.float64)
            local[rows] = n0
            local[rows, axis[rows]] += (iso - va) / (vb - va)
            kind = np.where(on_edge, axis, 3)  # 3: a cell-interior vertex, keyed by its cell
            keys_parts.append(np.concatenate([node + lows[t], kind[:, None].astype(np.int64)], axis=1))
            pos_parts.append(local + lows[t])
            face_parts.append(faces.astype(np.int64) + n_vert)
            n_vert += verts.shape[0]
    if not face_parts:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)
    keys = np.concatenate(keys_parts)
    local_pos = np.concatenate(pos_parts)
    faces = np.concatenate(face_parts)
    _uniq, first, inverse = _unique_rows(keys)
    faces = inverse[faces]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[ok]
    # Local positions are small numbers; the global offset is added in float64 last, so
    # surfaces far from the world origin keep their precision.
    vertices = (local_pos[first] + surface.origin_index) * float(surface.voxel_size)
    return vertices, faces


def _unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique rows of ``keys (M, 4) int64`` → ``(unique (U, 4), first (U,), inverse (M,))``."""
    lo = keys[:, :3].min(axis=0)
    span = keys[:, :3].max(axis=0) - lo + 1
    if np.all(span < (1 << 20)):  # pack into one int64: 3 × 20 bits + 2 bits of axis
        rel = keys[:, :3] - lo
        packed = (rel[:, 0] << 42) | (rel[:, 1] << 22) | (rel[:, 2] << 2) | keys[:, 3]
        _u, first, inverse = np.unique(packed, return_index=True, return_inverse=True)
    else:
        _u, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return keys[first], first, inverse.reshape(-1)


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """Numbers of boundary edges (one face) and non-manifold edges (> 2 faces)."""
    if faces.shape[0] == 0:
        return 0, 0
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    _u, counts = np.unique((e[:, 0] << 32) | e[:, 1], return_counts=True)  # indices < 2³¹
    return int((counts == 1).sum()), int((counts > 2).sum())


def _clean(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pymeshlab clean-up: duplicate vertices/faces, zero-area faces, unreferenced vertices.

    The result is kept only if it is no less closed and manifold than the input (a removed
    zero-area face whose vertices stay apart would open a hole).
    """
    try:
        import pymeshlab
    except ImportError as exc:
        raise MeshError("mesh clean-up needs pymeshlab (pip install pymeshlab); or call with clean=False") from exc
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32)))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    v2 = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f2 = np.asarray(m.face_matrix(), dtype=np.int64)
    before = _edge_counts(faces)
    after = _edge_counts(f2)
    if after[0] > before[0] or after[1] > before[1]:
        return vertices, faces
    return v2, f2


def _clean_fast(
    vertices: np.ndarray, faces: np.ndarray, flags: np.ndarray | None, mck: ModuleType
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_clean` for marching-cubes output, without pymeshlab when it has nothing to do.

    Each of pymeshlab's four steps is shown to be a no-op here, or checked exactly:

    * duplicate vertices: none. Edge vertices lie strictly inside distinct grid edges
      (``_condition`` keeps them ≳1e-4 of an edge from either node) and centre vertices
      strictly inside distinct cells, so no two positions coincide.
    * duplicate faces: two equal triangles from different cells would lie in the face
      they share; only triangles flagged ``TRI_IN_FACE`` can (all of them when ``flags``
      is None), and those are compared.
    * zero-area faces: checked for every triangle, exactly as MeshLab does (cross
      product of the edge vectors equal to zero).
    * unreferenced vertices: counted.

    If any check finds something, the mesh goes to :func:`_clean` after all, so the
    result is always what :func:`_clean` would return (up to the order of vertices and
    triangles).

    Parameters
    ----------
    vertices : (V, 3) float64; faces : (F, 3) int64; flags : (F,) uint8 or None, from
        :func:`_marching_cubes_band_fast`; mck : the compiled kernels.
    """
    if faces.shape[0] == 0:
        return vertices, faces
    suspect = faces if flags is None else faces[(flags & mck.TRI_IN_FACE) != 0]
    dup = False
    if suspect.shape[0] > 1:
        tri = np.sort(suspect, axis=1)
        if vertices.shape[0] < (1 << 21):  # three indices in one int64 key
            key = (tri[:, 0] << 42) | (tri[:, 1] << 21) | tri[:, 2]
            key.sort()
            dup = bool(np.any(key[1:] == key[:-1]))
        else:
            _u, counts = np.unique(tri, axis=0, return_counts=True)
            dup = bool((counts > 1).any())
    repeated, unused = mck.check_faces(faces, vertices.shape[0])
    if dup or repeated or unused or mck.count_zero_area(vertices, faces) > 0:
        return _clean(vertices, faces)
    return vertices, faces


def extract_mesh(surface: "LevelSet", iso: float = 0.0, clean: bool = True) -> "o3d.geometry.TriangleMesh":
    """Mesh the ``iso`` level of ``surface`` (marching cubes over the narrow band).

    :func:`extract_mesh_arrays` as an ``open3d.geometry.TriangleMesh`` (same vertices,
    triangles and vertex normals); see there for the parameters and errors.
    """
    return extract_mesh_arrays(surface, iso, clean).to_open3d()


def extract_mesh_arrays(surface: "LevelSet", iso: float = 0.0, clean: bool = True) -> ArrayMesh:
    """Mesh the ``iso`` level of ``surface`` (marching cubes over the narrow band), without Open3D.

    Parameters
    ----------
    surface : FluidSurface, φ negative inside.
    iso : float, world units, the level to mesh; must lie strictly inside ``(-band, band)``.
    clean : bool, run the pymeshlab clean-up (duplicates, zero-area faces, unreferenced
        vertices) without letting it open the mesh. The fast path first checks whether
        it would change anything (:func:`_clean_fast`) and calls pymeshlab only then;
        the reference (:func:`~o3d_fluidsurf.kernels.runtime.reference_kernels`) always runs it.

    Returns
    -------
    ArrayMesh, vertices (V, 3) float64 in world coordinates, triangles (T, 3) int32
    oriented outwards (towards increasing φ), vertex normals (V, 3) float64 (Open3D's
    area-weighted ones); empty (no vertices) when the surface has no ``iso`` crossing.
    A closed fluid body gives a closed two-manifold mesh.

    Raises
    ------
    MeshError
        ``iso`` is outside the band, or the clean-up library is missing where needed.
    InputError
        ``iso`` is not a real number.
    InputTypeError
        ``surface`` is not a FluidSurface.
    """
    if not isinstance(surface, LevelSet):
        raise InputTypeError(f"surface must be a FluidSurface, got {type(surface).__name__}")
    if isinstance(iso, bool) or not isinstance(iso, (int, float, np.integer, np.floating)):
        raise InputError(f"iso must be a real number, got {type(iso).__name__}")
    iso = float(iso)
    band = float(surface.band)
    if not math.isfinite(iso) or not (-band < iso < band):
        raise MeshError(f"iso={iso:g} lies outside the narrow band (-{band:g}, {band:g}); φ is clamped there")
    mck = _compiled_kernels()
    if mck is not None:
        vertices, faces, flags = _marching_cubes_band_fast(surface, iso, mck)
    else:
        vertices, faces = _marching_cubes_band_reference(surface, iso)
    if faces.shape[0] == 0:
        return ArrayMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    if clean:
        vertices, faces = _clean_fast(vertices, faces, flags, mck) if mck is not None else _clean(vertices, faces)
    return ArrayMesh(vertices, faces).compute_vertex_normals()
