"""Compiled marching cubes over all blocks of a narrow band at once (numba).

The triangulation is Lewiner et al.'s (*Efficient implementation of marching cubes'
cases with topological guarantees*, JGT 2003), decision for decision the one
scikit-image's ``marching_cubes`` makes, driven by scikit-image's own look-up tables
(``skimage.measure._marching_cubes_lewiner_luts``): the reference path of
:mod:`o3d_fluidsurf.ops.meshing` calls scikit-image per 9³ box, and ``tests/test_mesh.py``
checks that both give the same triangles. What changes is the bookkeeping: vertices are
keyed by their grid edge while meshing (one vertex per sign-changing edge, numbered by
the block that holds the edge's lower node), so no welding pass is needed afterwards.

Corner and edge numbers below are Lewiner's. scikit-image reads a volume ``im[z, y, x]``,
so its ``x`` is our array axis 2 and its ``z`` our axis 0.
"""

from __future__ import annotations

import base64

import numpy as np

from o3d_fluidsurf.kernels.runtime import njit, prange, serialised

__all__ = [
    "TRI_HAS_CENTRE",
    "TRI_IN_FACE",
    "check_faces",
    "condition_boxes",
    "count_cells",
    "count_zero_area",
    "emit_mesh",
]

#: scikit-image's ``FLT_EPSILON`` (``np.spacing(1.0)``, a double epsilon despite the name).
_EPS = float(np.spacing(1.0))

#: Corner ``n`` of a cell as an offset ``(di, dj, dk)`` in array axes (Lewiner's corner n
#: is at ``x, y, z`` = 0 1 1 0 0 1 1 0, 0 0 1 1 0 0 1 1, 0 0 0 0 1 1 1 1).
_CORNER = np.array(
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]], dtype=np.int64
)
#: Corners at the two ends of Lewiner's edges 0–11 (12 is the cell-centre vertex).
_EDGE_ENDS = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]], dtype=np.int64
)
#: Lower node of each edge (array-axis offset in the cell) and the array axis it runs along.
_EDGE_LOW = np.minimum(_CORNER[_EDGE_ENDS[:, 0]], _CORNER[_EDGE_ENDS[:, 1]])
_EDGE_AXIS = np.argmax(np.abs(_CORNER[_EDGE_ENDS[:, 0]] - _CORNER[_EDGE_ENDS[:, 1]]), axis=1).astype(np.int64)
#: Lewiner's faces 1–6 as corners (A, B, C, D) in order around the face.
_FACE = np.array(
    [[0, 0, 0, 0], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0], [0, 3, 2, 1], [4, 7, 6, 5]], dtype=np.int64
)
#: The interior test of cases 6, 7, 12, 13 along a reference edge ``e``: ``t`` is where φ
#: vanishes on the edge between corners p and q, and B, C, D are interpolated at ``t``
#: along the three parallel edges, each ``(from, to)``; A is 0 there by construction.
#: One row per reference edge, as eight corner digits: p, q, B0, B1, C0, C1, D0, D1.
_EDGE_TEST = np.array(
    [[int(c) for c in row] for row in ("01327645 12034756 23105467 30216574 45763201 56470312 "
                                       "67541023 74652130 04372615 15043726 26150437 37261504").split()],
    dtype=np.int64,
)  # fmt: skip

_UNIT = np.eye(3, dtype=np.int64)

#: Hash multipliers of ``mesh._node_pattern`` (its numpy twin).
_H0 = np.uint64(0x9E3779B97F4A7C15)
_H1 = np.uint64(0xC2B2AE3D27D4EB4F)
_H2 = np.uint64(0x165667B19E3779F9)

# Triangle flags (emit_mesh's ``flags``): what clean-up has to look at.
#: All three vertices on edges of one cell face (tunnel cases 7.4.2, 10.1.2, 12.1.2,
#: 13.5.2): the only triangles another cell could repeat.
TRI_IN_FACE = 1
#: Uses the cell-centre vertex: the only triangles whose vertices could be collinear.
TRI_HAS_CENTRE = 2


def _lut(name: str) -> np.ndarray:
    """One of scikit-image's Lewiner tables, decoded: ``(shape, base64 int8)`` → int8 array."""
    from skimage.measure import _marching_cubes_lewiner_luts as luts

    shape, text = getattr(luts, name)
    return np.frombuffer(base64.decodebytes(text.encode("utf-8")), dtype=np.int8).reshape(shape).astype(np.int64)


# Every tiling table, flattened into one list of rows; a tiling is addressed by its base
# row plus ``config`` (times the sub-table count, plus the sub-table, for 3-D tables).
_TILINGS = (
    "TILING1",
    "TILING2",
    "TILING3_1",
    "TILING3_2",
    "TILING4_1",
    "TILING4_2",
    "TILING5",
    "TILING6_1_1",
    "TILING6_1_2",
    "TILING6_2",
    "TILING7_1",
    "TILING7_2",
    "TILING7_3",
    "TILING7_4_1",
    "TILING7_4_2",
    "TILING8",
    "TILING9",
    "TILING10_1_1",
    "TILING10_1_1_",
    "TILING10_1_2",
    "TILING10_2",
    "TILING10_2_",
    "TILING11",
    "TILING12_1_1",
    "TILING12_1_1_",
    "TILING12_1_2",
    "TILING12_2",
    "TILING12_2_",
    "TILING13_1",
    "TILING13_1_",
    "TILING13_2",
    "TILING13_2_",
    "TILING13_3",
    "TILING13_3_",
    "TILING13_4",
    "TILING13_5_1",
    "TILING13_5_2",
    "TILING14",
)


def _build_tables() -> dict[str, np.ndarray]:
    base: dict[str, int] = {}
    n_sub: dict[str, int] = {}
    starts: list[int] = []
    n_tri: list[int] = []
    edges: list[list[int]] = []
    centre: list[int] = []
    for name in _TILINGS:
        t = _lut(name)
        base[name] = len(starts)
        n_sub[name] = t.shape[1] if t.ndim == 3 else 1
        for row in t.reshape(-1, t.shape[-1]):
            starts.append(len(edges) // 3)
            n_tri.append(row.size // 3)
            edges.extend(row.tolist())
            centre.append(bool(np.any(row == 12)))
    tri = np.asarray(edges, dtype=np.int64).reshape(-1, 3)
    # A cell face is (axis, side); an edge lies on the faces where both its ends agree.
    ends = _CORNER[_EDGE_ENDS]  # (12, 2, 3)
    on_face = np.zeros((13, 6), dtype=bool)
    for axis in range(3):
        for side in range(2):
            on_face[:12, 2 * axis + side] = (ends[:, 0, axis] == side) & (ends[:, 1, axis] == side)
    flags = np.where(np.all(on_face[tri], axis=1).any(axis=1), TRI_IN_FACE, 0)
    flags |= np.where(np.any(tri == 12, axis=1), TRI_HAS_CENTRE, 0)
    out = {
        "base": np.array([base[n] for n in _TILINGS], np.int64),
        "n_sub": np.array([n_sub[n] for n in _TILINGS], np.int64),
        "row_start": np.asarray(starts, np.int64),
        "row_ntri": np.asarray(n_tri, np.int64),
        "row_centre": np.asarray(centre, np.bool_),
        "tri": tri,
        "tri_flag": flags.astype(np.uint8),
    }
    for name in ("CASES", "TEST3", "TEST4", "TEST6", "TEST7", "TEST10", "TEST12", "TEST13", "SUBCONFIG13"):
        out[name] = _lut(name)
    out["T13_5_1"] = _lut("TILING13_5_1")
    return out


_T = _build_tables()
_BASE = _T["base"]
_NSUB = _T["n_sub"]
_ROW_START = _T["row_start"]
_ROW_NTRI = _T["row_ntri"]
_ROW_CENTRE = _T["row_centre"]
_TRI = _T["tri"]
_TRI_FLAG = _T["tri_flag"]
_CASES = _T["CASES"]
_TEST3 = _T["TEST3"]
_TEST4 = _T["TEST4"]
_TEST6 = _T["TEST6"]
_TEST7 = _T["TEST7"]
_TEST10 = _T["TEST10"]
_TEST12 = _T["TEST12"]
_TEST13 = _T["TEST13"]
_SUB13 = _T["SUBCONFIG13"]
_LUT13_5_1 = _T["T13_5_1"]
# Indices into _TILINGS, named for the decision code.
(
    _T1,
    _T2,
    _T3_1,
    _T3_2,
    _T4_1,
    _T4_2,
    _T5,
    _T6_1_1,
    _T6_1_2,
    _T6_2,
    _T7_1,
    _T7_2,
    _T7_3,
    _T7_4_1,
    _T7_4_2,
    _T8,
    _T9,
    _T10_1_1,
    _T10_1_1_,
    _T10_1_2,
    _T10_2,
    _T10_2_,
    _T11,
    _T12_1_1,
    _T12_1_1_,
    _T12_1_2,
    _T12_2,
    _T12_2_,
    _T13_1,
    _T13_1_,
    _T13_2,
    _T13_2_,
    _T13_3,
    _T13_3_,
    _T13_4,
    _T13_5_1,
    _T13_5_2,
    _T14,
) = range(len(_TILINGS))


# ------------------------------------------------------------------ decisions
# The helpers get explicit signatures: called with literal arguments, numba would
# otherwise compile one specialisation per literal (dozens, minutes of compile time).
@njit("int64(int64, int64, int64)", cache=True)
def _row(tiling: int, config: int, sub: int) -> int:
    return _BASE[tiling] + config * _NSUB[tiling] + sub


@njit("boolean(float64[::1], int64)", cache=True)
def _face_test(v: np.ndarray, face: int) -> bool:
    """Does the surface join the face's two positive corners (Lewiner's face test)?

    The sign of ``face`` says which answer the table's tiling assumes; an exact tie
    (``|AC - BD| < eps``) counts as ``face >= 0``.
    """
    f = face if face >= 0 else -face
    a, b, c, d = v[_FACE[f, 0]], v[_FACE[f, 1]], v[_FACE[f, 2]], v[_FACE[f, 3]]
    ac_bd = a * c - b * d
    if ac_bd > -_EPS and ac_bd < _EPS:
        return face >= 0
    return float(face) * a * ac_bd >= 0


@njit("boolean(float64[::1], int64, int64, int64, int64)", cache=True)
def _internal_test(v: np.ndarray, case: int, config: int, sub: int, s: int) -> bool:
    """Lewiner's interior test: do the cell's positive (or negative) corners connect inside?"""
    if case == 4 or case == 10:
        # The bilinear interpolant on the planes z = t (Lewiner's axis) has a saddle at t.
        a = (v[4] - v[0]) * (v[6] - v[2]) - (v[7] - v[3]) * (v[5] - v[1])
        b = v[2] * (v[4] - v[0]) + v[0] * (v[6] - v[2]) - v[1] * (v[7] - v[3]) - v[3] * (v[5] - v[1])
        t = -b / (2 * a + _EPS)
        if t < 0 or t > 1:
            return s > 0
        at = v[0] + (v[4] - v[0]) * t
        bt = v[3] + (v[7] - v[3]) * t
        ct = v[2] + (v[6] - v[2]) * t
        dt = v[1] + (v[5] - v[1]) * t
    else:
        if case == 6:
            edge = _TEST6[config, 2]
        elif case == 7:
            edge = _TEST7[config, 4]
        elif case == 12:
            edge = _TEST12[config, 3]
        else:  # 13
            edge = _LUT13_5_1[config, sub, 0]
        e = _EDGE_TEST[edge]
        t = v[e[0]] / (v[e[0]] - v[e[1]] + _EPS)
        at = 0.0
        bt = v[e[2]] + (v[e[3]] - v[e[2]]) * t
        ct = v[e[4]] + (v[e[5]] - v[e[4]]) * t
        dt = v[e[6]] + (v[e[7]] - v[e[6]]) * t
    test = (1 if at >= 0 else 0) + (2 if bt >= 0 else 0) + (4 if ct >= 0 else 0) + (8 if dt >= 0 else 0)
    if test == 5:
        # scikit-image's routine ends without a return value in the other branch, which
        # Cython makes 0 (false), whatever s is; so does this one, to give its triangles.
        return s > 0 if at * ct - bt * dt < _EPS else False
    if test == 10:
        return s > 0 if at * ct - bt * dt >= _EPS else False
    if test == 7 or test == 11 or test == 13 or test == 14 or test == 15:
        return s < 0
    return s > 0


@njit("int64(float64[::1], int64)", cache=True)
def _cell_row(v: np.ndarray, index: int) -> int:
    """Row of the flattened tiling tables that triangulates cube ``index``; -1: none.

    ``v`` (8,) float64 are the corner values minus the iso value, Lewiner's numbering.
    """
    case = _CASES[index, 0]
    config = _CASES[index, 1]
    if case <= 0:
        return -1
    if case == 1:
        return _row(_T1, config, 0)
    if case == 2:
        return _row(_T2, config, 0)
    if case == 3:
        return _row(_T3_2, config, 0) if _face_test(v, _TEST3[config]) else _row(_T3_1, config, 0)
    if case == 4:
        return _row(_T4_1, config, 0) if _internal_test(v, 4, config, 0, _TEST4[config]) else _row(_T4_2, config, 0)
    if case == 5:
        return _row(_T5, config, 0)
    if case == 6:
        if _face_test(v, _TEST6[config, 0]):
            return _row(_T6_2, config, 0)
        if _internal_test(v, 6, config, 0, _TEST6[config, 1]):
            return _row(_T6_1_1, config, 0)
        return _row(_T6_1_2, config, 0)
    if case == 7:
        sub = 0
        for bit in range(3):
            if _face_test(v, _TEST7[config, bit]):
                sub += 1 << bit
        if sub == 0:
            return _row(_T7_1, config, 0)
        if sub == 1 or sub == 2 or sub == 4:
            return _row(_T7_2, config, sub >> 1)  # 1, 2, 4 → sub-tables 0, 1, 2
        if sub == 3 or sub == 5 or sub == 6:
            return _row(_T7_3, config, (sub - 3) >> 1 if sub < 6 else 2)  # 3, 5, 6 → 0, 1, 2
        if _internal_test(v, 7, config, 0, _TEST7[config, 3]):
            return _row(_T7_4_2, config, 0)
        return _row(_T7_4_1, config, 0)
    if case == 8:
        return _row(_T8, config, 0)
    if case == 9:
        return _row(_T9, config, 0)
    if case == 10 or case == 12:
        tests = _TEST10 if case == 10 else _TEST12
        f0 = _face_test(v, tests[config, 0])
        f1 = _face_test(v, tests[config, 1])
        if case == 10:
            t11, t11_, t12, t2, t2_ = _T10_1_1, _T10_1_1_, _T10_1_2, _T10_2, _T10_2_
        else:
            t11, t11_, t12, t2, t2_ = _T12_1_1, _T12_1_1_, _T12_1_2, _T12_2, _T12_2_
        if f0 and f1:
            return _row(t11_, config, 0)
        if f0:
            return _row(t2, config, 0)
        if f1:
            return _row(t2_, config, 0)
        if _internal_test(v, case, config, 0, tests[config, 2]):
            return _row(t11, config, 0)
        return _row(t12, config, 0)
    if case == 11:
        return _row(_T11, config, 0)
    if case == 13:
        bits = 0
        for bit in range(6):
            if _face_test(v, _TEST13[config, bit]):
                bits += 1 << bit
        s = _SUB13[bits]
        if s == 0:
            return _row(_T13_1, config, 0)
        if s <= 6:
            return _row(_T13_2, config, s - 1)
        if s <= 18:
            return _row(_T13_3, config, s - 7)
        if s <= 22:
            return _row(_T13_4, config, s - 19)
        if s <= 26:
            k = s - 23
            if _internal_test(v, 13, config, k, _TEST13[config, 6]):
                return _row(_T13_5_1, config, k)
            return _row(_T13_5_2, config, k)
        if s <= 38:
            return _row(_T13_3_, config, s - 27)
        if s <= 44:
            return _row(_T13_2_, config, s - 39)
        if s == 45:
            return _row(_T13_1_, config, 0)
        return -1  # impossible sub-configuration (scikit-image meshes nothing either)
    if case == 14:
        return _row(_T14, config, 0)
    return -1


@njit("int64(float32[:, :, ::1], int64, int64, int64, float64, float64[::1])", cache=True)
def _load_cell(box: np.ndarray, i: int, j: int, k: int, iso: float, v: np.ndarray) -> int:
    """Corner values minus ``iso`` into ``v`` (Lewiner's numbering); returns the cube index."""
    index = 0
    for n in range(8):
        x = np.float64(box[i + _CORNER[n, 0], j + _CORNER[n, 1], k + _CORNER[n, 2]]) - iso
        v[n] = x
        if x > 0.0:
            index |= 1 << n
    return index


# ------------------------------------------------------------------- passes
# Each pass is a serial per-block function under a thin prange loop: numba's parallel
# transform then only sees one call, which keeps compile time to seconds.
@njit(cache=True)
def _condition_block(c: int, grid: tuple, cand: np.ndarray, origin: np.ndarray, levels: tuple, out: tuple) -> None:
    data, fill, src = grid
    band, iso, delta, amp = levels
    boxes, straddle = out
    lo = np.inf
    hi = -np.inf
    for i in range(9):
        gx = cand[c, 0] * 8 + i + origin[0]
        for j in range(9):
            gy = cand[c, 1] * 8 + j + origin[1]
            for k in range(9):
                gz = cand[c, 2] * 8 + k + origin[2]
                b = src[c, (i >> 3) * 4 + (j >> 3) * 2 + (k >> 3)]
                val = np.float64(data[b, i & 7, j & 7, k & 7]) if b >= 0 else np.float64(fill)
                val = min(max(val, -band), band)  # type: ignore[arg-type]
                # mesh._node_pattern and mesh._condition, operation for operation, so that
                # both paths see bit-identical node values.
                parity = np.float64((gx * gy + gy * gz + gz * gx) & 1)
                hsh = (np.uint64(gx) * _H0) ^ (np.uint64(gy) * _H1) ^ (np.uint64(gz) * _H2)
                hsh ^= hsh >> np.uint64(29)
                noise = np.float64(hsh & np.uint64(0xFFFFF)) / 1048576.0
                x = val + amp * (parity + 0.25 * noise)
                d = x - iso
                if abs(d) < delta:
                    push = delta * (1.0 + 0.5 * parity + 0.25 * noise)
                    x = iso - push if d < 0 else iso + push
                f = np.float32(x)
                boxes[c, i, j, k] = f
                lo = min(lo, f)  # type: ignore[assignment]
                hi = max(hi, f)  # type: ignore[assignment]
    straddle[c] = lo < iso and hi > iso


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def condition_boxes(grid: tuple, cand: np.ndarray, origin: np.ndarray, levels: tuple, out: tuple) -> None:
    """9³ node boxes of the candidate blocks, conditioned as ``mesh._condition`` does.

    Parameters
    ----------
    grid : ``(data, fill, src)``:
    data : (K, 8, 8, 8) float32 (or float64), the grid's blocks; fill : the absent value,
        of data's dtype.
    src : (C, 8) int64, block index of candidate ``c``'s block + shift ``(sx, sy, sz)`` at
        ``4 sx + 2 sy + sz``, -1 where absent.
    cand : (C, 3) int64, candidate block coordinates; origin : (3,) int64, node offset.
    levels : ``(band, iso, delta, amp)``, float, world units, as in ``mesh._condition``.
    out : ``(boxes, straddle)``: boxes (C, 9, 9, 9) float32, out; straddle (C,) bool, out,
        values on both sides of iso.
    """
    for c in prange(cand.shape[0]):
        _condition_block(c, grid, cand, origin, levels, out)


@njit(cache=True)
def _count_block(c: int, boxes: np.ndarray, iso: float, out: tuple) -> None:
    edge_rank, cell_row, n_edge, n_tri, n_centre = out
    box = boxes[c]
    above = np.empty((9, 9, 9), np.uint8)
    for i in range(9):
        for j in range(9):
            for k in range(9):
                above[i, j, k] = 1 if np.float64(box[i, j, k]) - iso > 0.0 else 0
    ne = 0
    for i in range(8):
        for j in range(8):
            for k in range(8):
                up = above[i, j, k]
                for a in range(3):
                    if up != above[i + _UNIT[a, 0], j + _UNIT[a, 1], k + _UNIT[a, 2]]:
                        edge_rank[c, i, j, k, a] = ne
                        ne += 1
                    else:
                        edge_rank[c, i, j, k, a] = -1
    nt = 0
    nc = 0
    v = np.empty(8, np.float64)
    for i in range(8):
        for j in range(8):
            for k in range(8):
                index = 0
                for n in range(8):
                    index |= np.int64(above[i + _CORNER[n, 0], j + _CORNER[n, 1], k + _CORNER[n, 2]]) << n  # type: ignore[assignment]
                row = -1
                if index != 0 and index != 255:
                    _load_cell(box, i, j, k, iso, v)
                    row = _cell_row(v, index)
                    if row >= 0:
                        nt += _ROW_NTRI[row]
                        nc += _ROW_CENTRE[row]
                cell_row[c, (i * 8 + j) * 8 + k] = row
    n_edge[c] = ne
    n_tri[c] = nt
    n_centre[c] = nc


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def count_cells(boxes: np.ndarray, straddle: np.ndarray, iso: float, out: tuple) -> None:
    """Number the sign-changing edges each block owns, and triangulate its cells.

    A block owns the edges whose lower node is one of its 8³ nodes, and the cells whose
    lowest corner is.

    Parameters
    ----------
    boxes : (C, 9, 9, 9) float32, conditioned (no value equals iso); straddle : (C,) bool.
    out : ``(edge_rank, cell_row, n_edge, n_tri, n_centre)``, written:

    edge_rank : (C, 8, 8, 8, 3) int16, out, each owned crossing edge's rank in its block
        (-1: no crossing), along array axis 0, 1, 2.
    cell_row : (C, 512) int16, out, the tiling row of each owned cell (-1: no triangle).
    n_edge, n_tri, n_centre : (C,) int64, out, vertices on edges, triangles and
        cell-centre vertices of each block.
    """
    for c in prange(boxes.shape[0]):
        if straddle[c]:
            _count_block(c, boxes, iso, out)
        else:
            _clear_block(c, out)


@njit(cache=True)
def _clear_block(c: int, out: tuple) -> None:
    """No crossing in block ``c``: no edges, no cells, no vertices."""
    edge_rank, cell_row, n_edge, n_tri, n_centre = out
    edge_rank[c] = -1
    cell_row[c] = -1
    n_edge[c] = 0
    n_tri[c] = 0
    n_centre[c] = 0


@njit(cache=True)
def _emit_block(c: int, blocks: tuple, iso: float, origin: np.ndarray, h: float, out: tuple) -> None:
    boxes, cand, nbr, edge_rank, cell_row, e_base, t_base, c_base = blocks
    vertices, faces, flags, errors = out
    box = boxes[c]
    lx, ly, lz = cand[c, 0] * 8, cand[c, 1] * 8, cand[c, 2] * 8
    for i in range(8):
        for j in range(8):
            for k in range(8):
                for a in range(3):
                    r = edge_rank[c, i, j, k, a]
                    if r < 0:
                        continue
                    # Linear interpolation in float64 from the two (float32) node values:
                    # the position the reference recomputes for every edge vertex.
                    va = np.float64(box[i, j, k])
                    vb = np.float64(box[i + _UNIT[a, 0], j + _UNIT[a, 1], k + _UNIT[a, 2]])
                    t = (iso - va) / (vb - va)
                    vid = e_base[c] + r
                    vertices[vid, 0] = (np.float64(lx + i) + (t if a == 0 else 0.0) + origin[0]) * h
                    vertices[vid, 1] = (np.float64(ly + j) + (t if a == 1 else 0.0) + origin[1]) * h
                    vertices[vid, 2] = (np.float64(lz + k) + (t if a == 2 else 0.0) + origin[2]) * h
    v = np.empty(8, np.float64)
    ids = np.empty(3, np.int64)
    ti = t_base[c]
    ci = c_base[c]
    for cell in range(512):
        row = np.int64(cell_row[c, cell])
        if row < 0:
            continue
        i, j, k = cell >> 6, (cell >> 3) & 7, cell & 7
        centre = -1
        if _ROW_CENTRE[row]:
            # scikit-image's centre of mass of the corners, weights 1/|φ|, summed in its
            # order and rounded to float32 in box coordinates as it returns it.
            _load_cell(box, i, j, k, iso, v)
            w0 = 1.0 / (_EPS + abs(v[0]))
            w1 = 1.0 / (_EPS + abs(v[1]))
            w2 = 1.0 / (_EPS + abs(v[2]))
            w3 = 1.0 / (_EPS + abs(v[3]))
            w4 = 1.0 / (_EPS + abs(v[4]))
            w5 = 1.0 / (_EPS + abs(v[5]))
            w6 = 1.0 / (_EPS + abs(v[6]))
            w7 = 1.0 / (_EPS + abs(v[7]))
            fx = ((w1 + w2) + w5) + w6
            fy = ((w2 + w3) + w6) + w7
            fz = ((w4 + w5) + w6) + w7
            ff = ((((((w0 + w1) + w2) + w3) + w4) + w5) + w6) + w7
            centre = ci
            ci += 1
            vertices[centre, 0] = (np.float64(np.float32(i + fz / ff)) + lx + origin[0]) * h
            vertices[centre, 1] = (np.float64(np.float32(j + fy / ff)) + ly + origin[1]) * h
            vertices[centre, 2] = (np.float64(np.float32(k + fx / ff)) + lz + origin[2]) * h
        start = _ROW_START[row]
        for tri in range(_ROW_NTRI[row]):
            for m in range(3):
                e = _TRI[start + tri, m]
                if e == 12:
                    ids[m] = centre
                    continue
                ni = i + _EDGE_LOW[e, 0]
                nj = j + _EDGE_LOW[e, 1]
                nk = k + _EDGE_LOW[e, 2]
                owner = nbr[c, (ni >> 3) * 4 + (nj >> 3) * 2 + (nk >> 3)]
                r = -1
                if owner >= 0:
                    r = edge_rank[owner, ni & 7, nj & 7, nk & 7, _EDGE_AXIS[e]]
                if r < 0:
                    errors[c] = 1
                    ids[m] = 0
                else:
                    ids[m] = e_base[owner] + r
            # Lewiner's triangles reversed: scikit-image's default (``descent``) order.
            faces[ti, 0] = ids[2]
            faces[ti, 1] = ids[1]
            faces[ti, 2] = ids[0]
            flags[ti] = _TRI_FLAG[start + tri]
            ti += 1


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def emit_mesh(straddle: np.ndarray, blocks: tuple, iso: float, origin: np.ndarray, h: float, out: tuple) -> None:
    """Write the vertices and triangles :func:`count_cells` counted.

    Parameters
    ----------
    straddle : (C,) bool, the blocks with a crossing.
    blocks : ``(boxes, cand, nbr, edge_rank, cell_row, e_base, t_base, c_base)``, the
        per-block arrays of :func:`count_cells` and these:
    nbr : (C, 8) int64, candidate index of block ``c`` + shift (as ``src``), -1 if none.
    e_base, t_base, c_base : (C,) int64, first edge vertex, triangle and centre vertex of
        each block (centre vertices are numbered after all edge vertices).
    out : ``(vertices, faces, flags, errors)``, written:

    vertices : (V, 3) float64, out, world positions ``(node + origin) · h``.
    faces : (F, 3) int64, out, counter-clockwise seen from larger φ.
    flags : (F,) uint8, out, :data:`TRI_IN_FACE` / :data:`TRI_HAS_CENTRE`.
    errors : (C,) int64, out, 1 where a triangle needed an edge no block numbered (a bug).
    """
    for c in prange(straddle.shape[0]):
        if straddle[c]:
            _emit_block(c, blocks, iso, origin, h, out)


@njit(cache=True)
def check_faces(faces: np.ndarray, n_vertices: int) -> tuple[int, int]:
    """``(triangles with a repeated index, vertices no triangle uses)`` of ``faces (F, 3) int64``."""
    used = np.zeros(n_vertices, np.bool_)
    repeated = 0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if a == b or b == c or a == c:
            repeated += 1
        used[a] = True
        used[b] = True
        used[c] = True
    return repeated, n_vertices - int(used.sum())


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def count_zero_area(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Triangles whose edge vectors' cross product is exactly zero (MeshLab's null faces).

    vertices : (V, 3) float64; faces : (F, 3) int64.
    """
    n = 0
    for f in prange(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ux = vertices[b, 0] - vertices[a, 0]
        uy = vertices[b, 1] - vertices[a, 1]
        uz = vertices[b, 2] - vertices[a, 2]
        wx = vertices[c, 0] - vertices[a, 0]
        wy = vertices[c, 1] - vertices[a, 1]
        wz = vertices[c, 2] - vertices[a, 2]
        if uy * wz - uz * wy == 0.0 and uz * wx - ux * wz == 0.0 and ux * wy - uy * wx == 0.0:
            n += 1
    return n
