"""Compiled kernels of the assembly stage: which blocks to keep, their gather in key order, label counts."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.pruning import INSIDE
from o3d_fluidsurf.kernels.runtime import njit, prange, serialised


def _block_flags_py(values, band):  # pragma: no cover - compiled below
    """``out[t, i, j, k]``: whether 8³ block ``(i, j, k)`` of tile ``t`` of ``values``
    (T, E, E, E) float32, ``E = 8·n``, holds a value below ``band`` → (T, n, n, n) bool."""
    nt, e = values.shape[0], values.shape[1]
    n = e // 8
    out = np.zeros((nt, n, n, n), np.bool_)
    for t in prange(nt):
        for x in range(e):
            for y in range(e):
                row = values[t, x, y]
                for z in range(e):
                    if row[z] < band:
                        out[t, x >> 3, y >> 3, z >> 3] = True
    return out


def _take_blocks_py(values, tiles, sub):  # pragma: no cover - compiled below
    """The 8³ blocks ``sub[m]`` (M, 3) of tiles ``tiles[m]`` of ``values`` (T, E, E, E) → (M, 8, 8, 8)."""
    m = tiles.shape[0]
    out = np.empty((m, 8, 8, 8), values.dtype)
    for q in prange(m):
        t = tiles[q]
        x0, y0, z0 = 8 * sub[q, 0], 8 * sub[q, 1], 8 * sub[q, 2]
        for x in range(8):
            for y in range(8):
                src = values[t, x0 + x, y0 + y]
                dst = out[q, x, y]
                for z in range(8):
                    dst[z] = src[z0 + z]
    return out


def _label_counts_py(labels):  # pragma: no cover - compiled below
    """Counts of the labels INSIDE (−1), INFER (0) and OUTSIDE (+1) in ``labels`` (T, X, Y, Z) int8 (any strides) → (3,) int64."""
    out = np.zeros(3, np.int64)
    for t in range(labels.shape[0]):
        for x in range(labels.shape[1]):
            for y in range(labels.shape[2]):
                row = labels[t, x, y]
                for z in range(row.shape[0]):
                    out[row[z] - INSIDE] += 1  # INSIDE, INFER, OUTSIDE are −1, 0, 1
    return out


block_flags = serialised(njit(cache=True, nogil=True, parallel=True)(_block_flags_py))
take_blocks = serialised(njit(cache=True, nogil=True, parallel=True)(_take_blocks_py))
label_counts = njit(cache=True, nogil=True)(_label_counts_py)
