"""Compiled kernels of the pruning stage and its labels: window sums, tile labels, window minima, stagger flags."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.blocks import pack_key
from o3d_fluidsurf.kernels.runtime import (
    njit,
    prange,
    serial_twin,
    serialised,
    with_slp,
)

#: The pruning labels of a node, defined here once (the kernels compare them as int8):
#: deep inside (φ = −band), far outside (φ = +band), or to be inferred by the network.
INSIDE = -1
OUTSIDE = 1
INFER = 0


def _window_sums_py(box, w, o):  # pragma: no cover - compiled below
    """Sums of every ``w³`` window of ``box`` (E, E, E) int16 with ``E = o + w − 1`` → (o, o, o) int32.

    Running sums along z per row (int16: at most ``w·max``), then along y and x a whole
    z-row or plane at a time, so that those vectorise (int32, any ``w``); O(1) per
    cell and axis, whatever ``w``.
    """
    e = box.shape[0]
    sz = np.empty((e, e, o), np.int16)
    for x in range(e):
        for y in range(e):
            row = box[x, y]
            acc = 0
            for z in range(w):
                acc += row[z]
            dst = sz[x, y]
            dst[0] = acc
            for z in range(1, o):
                acc += row[z + w - 1] - row[z - 1]
                dst[z] = acc
    sy = np.zeros((e, o, o), np.int32)
    for x in range(e):
        first = sy[x, 0]
        for y in range(w):
            src = sz[x, y]
            for z in range(o):
                first[z] += src[z]
        for y in range(1, o):
            prev = sy[x, y - 1]
            add = sz[x, y + w - 1]
            sub = sz[x, y - 1]
            dst = sy[x, y]
            for z in range(o):
                dst[z] = prev[z] + add[z] - sub[z]
    out = np.zeros((o, o, o), np.int32)
    first = out[0]
    for x in range(w):
        src = sy[x]
        for y in range(o):
            for z in range(o):
                first[y, z] += src[y, z]
    for x in range(1, o):
        prev = out[x - 1]
        add = sy[x + w - 1]
        sub = sy[x - 1]
        dst = out[x]
        for y in range(o):
            for z in range(o):
                dst[y, z] = prev[y, z] + add[y, z] - sub[y, z]
    return out


def _tile_labels_py(keys, data, lows, size, edge, threshold, margin):  # pragma: no cover - compiled below
    """Prune labels of whole tiles in one pass (see :func:`o3d_fluidsurf.engine.pruning.label_tiles`).

    For tile ``t`` the occupancy box ``[lows[t], lows[t] + size)³`` (``size = edge + 16``)
    is gathered from the uint8 blocks ``(keys, data)``, the occupied cells of every
    node's 16³ window are counted by three running sums along the axes, the counts are
    classified (> threshold inside, 0 outside, else infer) and the inside region is
    eroded by ``margin`` (Chebyshev); the result is cropped by ``margin``.

    The window counts come from :func:`_window_sums_py`; the erosion's running counts
    along y and x likewise advance whole z-rows at a time (int32: up to 2·margin + 1).

    Returns (T, edge − 2·margin, …) int8.
    """
    w = 16
    nt = lows.shape[0]
    e2 = edge - 2 * margin
    span = 2 * margin + 1
    out = np.empty((nt, e2, e2, e2), np.int8)
    nk = keys.shape[0]
    for t in prange(nt):
        box = np.zeros((size, size, size), np.int16)
        lx, ly, lz = lows[t, 0], lows[t, 1], lows[t, 2]
        b0x, b0y, b0z = lx >> 3, ly >> 3, lz >> 3
        b1x, b1y, b1z = (lx + size - 1) >> 3, (ly + size - 1) >> 3, (lz + size - 1) >> 3
        for bx in range(b0x, b1x + 1):
            for by in range(b0y, b1y + 1):
                for bz in range(b0z, b1z + 1):
                    key = pack_key(bx, by, bz)
                    pos = np.searchsorted(keys, key)
                    if pos >= nk or keys[pos] != key:
                        continue
                    z0 = max(bz * 8 - lz, 0)
                    z1 = min(bz * 8 + 8 - lz, size)
                    for i in range(8):
                        x = bx * 8 + i - lx
                        if x < 0 or x >= size:
                            continue
                        for j in range(8):
                            y = by * 8 + j - ly
                            if y < 0 or y >= size:
                                continue
                            for z in range(z0, z1):
                                box[x, y, z] = data[pos, i, j, z + lz - bz * 8]
        cnt = _window_sums(box, w, edge)
        lab = np.empty((edge, edge, edge), np.int8)
        for x in range(edge):
            for y in range(edge):
                src = cnt[x, y]
                dst = lab[x, y]
                for z in range(edge):
                    a = src[z]
                    dst[z] = INSIDE if a > threshold else (OUTSIDE if a == 0 else INFER)
        if margin == 0:
            out[t] = lab
            continue
        # erosion of the inside set by a (2m+1)³ cube, separable: inside counts over
        # z-windows per row, then over y and x windows of whole rows; a node stays
        # inside when its cube holds span³ inside nodes (the box border is never
        # reached: the result is cropped by the margin)
        iz = np.zeros((edge, edge, e2), np.int8)
        for x in range(edge):
            for y in range(edge):
                row = lab[x, y]
                o = iz[x, y]
                for z in range(e2):
                    n = 0
                    for d in range(span):
                        n += 1 if row[z + d] == INSIDE else 0
                    o[z] = 1 if n == span else 0
        iy = np.zeros((edge, e2, e2), np.int32)  # counts up to span = 2m + 1
        for x in range(edge):
            for y in range(e2):
                o = iy[x, y]
                for d in range(span):
                    src = iz[x, y + d]
                    for z in range(e2):
                        o[z] += src[z]
        for x in range(e2):
            acc = np.zeros((e2, e2), np.int32)
            for d in range(span):
                src = iy[x + d]
                for y in range(e2):
                    for z in range(e2):
                        acc[y, z] += 1 if src[y, z] == span else 0
            for y in range(e2):
                for z in range(e2):
                    v = lab[x + margin, y + margin, z + margin]
                    if v == INSIDE and acc[y, z] < span:
                        v = INFER
                    out[t, x, y, z] = v
    return out


_window_sums = njit(inline="always")(_window_sums_py)
tile_labels = serialised(njit(cache=True, nogil=True, parallel=True)(_tile_labels_py))


def _window_min_py(cells, out_edge, threshold):  # pragma: no cover - compiled below
    """Whether ``min`` of every ``w³`` window (``w = edge − out_edge + 1``) of each box is ``≥ threshold``.

    The same as "no cell of the window is below the threshold": the below-threshold
    cells are counted by :func:`_window_sums_py` (O(1) per cell and axis, whatever
    ``w``). Returns (T, out_edge, …) bool.
    """
    nt, e = cells.shape[0], cells.shape[1]
    w = e - out_edge + 1
    o = out_edge
    out = np.empty((nt, o, o, o), np.bool_)
    if cells.shape[2] != e or cells.shape[3] != e:
        raise ValueError("window_min needs cubic boxes")
    for t in prange(nt):
        below = np.empty((e, e, e), np.int16)
        for x in range(e):
            for y in range(e):
                src = cells[t, x, y]
                dst = below[x, y]
                for z in range(e):
                    dst[z] = 1 if src[z] < threshold else 0
        cnt = _window_sums(below, w, o)
        for x in range(o):
            for y in range(o):
                src = cnt[x, y]
                dst = out[t, x, y]
                for z in range(o):
                    dst[z] = src[z] == 0
    return out


window_min = serialised(with_slp(njit(cache=True, nogil=True, parallel=True)(_window_min_py)))
window_min_serial = with_slp(njit(cache=True, nogil=True)(serial_twin(_window_min_py)))


def _stagger_flags_py(labels, value):  # pragma: no cover - compiled below
    """``out[t, a, b, c]``: whether tile ``t`` has a node ``(x, y, z)`` of parity ``(a, b, c)``
    labelled ``value``. labels (T, E, E, E) int8 → (T, 2, 2, 2) bool (one pass; numpy's
    reduction over the strided parity axes is ~20× slower, measured)."""
    nt, ex, ey, ez = labels.shape
    out = np.zeros((nt, 2, 2, 2), np.bool_)
    for t in prange(nt):
        for x in range(ex):
            for y in range(ey):
                row = labels[t, x, y]
                for z in range(ez):
                    if row[z] == value:
                        out[t, x & 1, y & 1, z & 1] = True
    return out


stagger_flags = serialised(njit(cache=True, nogil=True, parallel=True)(_stagger_flags_py))
