"""Compiled kernels of the pruning stage: window sums, tile labels, box gathers, window minima."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.runtime import (
    _serial_twin,
    _serialised,
    _with_slp,
    njit,
    pack_key,
    prange,
)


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
                    dst[z] = -1 if a > threshold else (1 if a == 0 else 0)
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
                        n += 1 if row[z + d] == -1 else 0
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
                    if v == -1 and acc[y, z] < span:
                        v = 0
                    out[t, x, y, z] = v
    return out


_window_sums = njit(inline="always")(_window_sums_py)
tile_labels = _serialised(njit(cache=True, nogil=True, parallel=True)(_tile_labels_py))


def _gather_boxes_py(keys, data, fill, lows, size):  # pragma: no cover - compiled below
    """Dense boxes ``[lows[t], lows[t] + size)³`` of 8³ blocks ``(keys, data)``, ``fill`` elsewhere."""
    nt = lows.shape[0]
    out = np.empty((nt, size, size, size), data.dtype)
    nk = keys.shape[0]
    for t in prange(nt):
        lx, ly, lz = lows[t, 0], lows[t, 1], lows[t, 2]
        for bx in range(lx >> 3, ((lx + size - 1) >> 3) + 1):
            x0 = max(bx * 8, lx)
            x1 = min(bx * 8 + 8, lx + size)
            for by in range(ly >> 3, ((ly + size - 1) >> 3) + 1):
                y0 = max(by * 8, ly)
                y1 = min(by * 8 + 8, ly + size)
                for bz in range(lz >> 3, ((lz + size - 1) >> 3) + 1):
                    z0 = max(bz * 8, lz)
                    z1 = min(bz * 8 + 8, lz + size)
                    key = pack_key(bx, by, bz)
                    pos = np.searchsorted(keys, key)
                    hit = pos < nk and keys[pos] == key
                    for x in range(x0, x1):
                        for y in range(y0, y1):
                            for z in range(z0, z1):
                                out[t, x - lx, y - ly, z - lz] = data[pos, x & 7, y & 7, z & 7] if hit else fill
    return out


gather_boxes = _serialised(njit(cache=True, nogil=True, parallel=True)(_gather_boxes_py))
gather_boxes_serial = njit(cache=True, nogil=True)(_serial_twin(_gather_boxes_py))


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


window_min = _serialised(_with_slp(njit(cache=True, nogil=True, parallel=True)(_window_min_py)))
window_min_serial = _with_slp(njit(cache=True, nogil=True)(_serial_twin(_window_min_py)))
