"""Compiled kernels of job planning and assembly: job labels and stores, block flags, stagger flags."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.runtime import _serialised, njit, prange


def _job_labels_py(labels, members, tile, a, b, c, step, deep):  # pragma: no cover - compiled below
    """Prune labels of the regions of one network job (see ``reconstruct._Reconstruction._jobs``).

    Region ``s`` is ``g³`` tiles ``members[s]`` (−1: absent, labelled outside); tile
    ``t`` contributes its nodes ``labels[t, a::step, b::step, c::step]``. Where ``deep``
    (the feature rule, same shape as the result; empty: none) holds, infer becomes
    inside. Returns (S, g·tile, g·tile, g·tile) int8.
    """
    ns, g = members.shape[0], members.shape[1]
    e = g * tile
    out = np.empty((ns, e, e, e), np.int8)
    use_deep = deep.shape[0] > 0
    for s in range(ns):
        for i in range(g):
            for j in range(g):
                for l in range(g):
                    t = members[s, i, j, l]
                    for x in range(tile):
                        for y in range(tile):
                            for z in range(tile):
                                X, Y, Z = i * tile + x, j * tile + y, l * tile + z
                                v = np.int8(1)
                                if t >= 0:
                                    v = labels[t, a + step * x, b + step * y, c + step * z]
                                    if v == 0 and use_deep and deep[s, X, Y, Z]:
                                        v = np.int8(-1)
                                out[s, X, Y, Z] = v
    return out


def _job_store_py(labels, values, members, tile, a, b, c, step, sub_labels, phi, dx, band):  # pragma: no cover
    """Write one job's labels and values back into the tiles (the inverse of ``_job_labels_py``).

    ``phi`` holds ``φ/Δx`` of the infer nodes in C order over ``sub_labels`` (the order
    of ``np.nonzero``); it is scaled by ``dx`` and clamped to ``±band``; inside nodes
    get ``−band``, outside ones keep their value. Returns the number of infer nodes.
    """
    ns, g = members.shape[0], members.shape[1]
    e = g * tile
    n = 0
    for s in range(ns):
        for X in range(e):
            for Y in range(e):
                for Z in range(e):
                    v = sub_labels[s, X, Y, Z]
                    t = members[s, X // tile, Y // tile, Z // tile]
                    if t < 0:
                        continue
                    x, y, z = a + step * (X % tile), b + step * (Y % tile), c + step * (Z % tile)
                    labels[t, x, y, z] = v
                    if v == 0:
                        f = phi[n] * dx
                        values[t, x, y, z] = -band if f < -band else (band if f > band else f)
                        n += 1
                    elif v == -1:
                        values[t, x, y, z] = -band
    return n


# called from the network's worker threads: one thread each, no launch lock
job_labels = njit(cache=True, nogil=True)(_job_labels_py)
job_store = njit(cache=True, nogil=True)(_job_store_py)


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
    """Counts of the labels −1, 0 and +1 in ``labels`` (T, X, Y, Z) int8 (any strides) → (3,) int64."""
    out = np.zeros(3, np.int64)
    for t in range(labels.shape[0]):
        for x in range(labels.shape[1]):
            for y in range(labels.shape[2]):
                row = labels[t, x, y]
                for z in range(row.shape[0]):
                    out[row[z] + 1] += 1
    return out


block_flags = _serialised(njit(cache=True, nogil=True, parallel=True)(_block_flags_py))
take_blocks = _serialised(njit(cache=True, nogil=True, parallel=True)(_take_blocks_py))
label_counts = njit(cache=True, nogil=True)(_label_counts_py)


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


stagger_flags = _serialised(njit(cache=True, nogil=True, parallel=True)(_stagger_flags_py))
