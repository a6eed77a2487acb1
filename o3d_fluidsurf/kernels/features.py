"""Compiled kernels of the feature stage: cell splat, particle density, the fine splat of all eight staggers
(and of the absolute-density channel, issue #25)."""

from __future__ import annotations

import math

import numpy as np

from o3d_fluidsurf.kernels.blocks import KEY_BITS, KEY_OFFSET, pack_key
from o3d_fluidsurf.kernels.runtime import njit, prange, serialised, with_slp


def _splat_py(u, inv_rho, keys, data, radius, slab_starts, order):  # pragma: no cover - compiled below
    """Add ``W(|c + ½ − u_p|)/ρ_p`` into the cells of the blocks ``keys`` (others are skipped).

    Particles come in x-slabs of one block (``order[slab_starts[s]:slab_starts[s+1]]``
    start their stencil in block column ``s`` of the slab list). A stencil spans two
    block columns at most, so slabs two apart never write the same block: even slabs
    run in parallel, then odd ones. Within a slab particles go in order, so the sums —
    and the result — do not depend on the number of threads.
    """
    n_slabs = slab_starts.shape[0] - 1
    for colour in range(2):
        for s2 in prange((n_slabs - colour + 1) // 2):
            s = 2 * s2 + colour
            _splat_range(u, inv_rho, keys, data, radius, order, slab_starts[s], slab_starts[s + 1])


def _splat_range_py(u, inv_rho, keys, data, radius, order, lo, hi):  # pragma: no cover - compiled below
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    reach = int(2 * radius)
    idx = np.empty((2, 2, 2), np.int64)
    nk = keys.shape[0]
    for t in range(lo, hi):
        p = order[t]
        bx = int(math.floor(u[p, 0] - radius - 0.5)) + 1
        by = int(math.floor(u[p, 1] - radius - 0.5)) + 1
        bz = int(math.floor(u[p, 2] - radius - 0.5)) + 1
        b0x, b0y, b0z = bx >> 3, by >> 3, bz >> 3
        # the stencil spans at most two blocks per axis: look the 8 up once
        found = False
        for i in range(2):
            for j in range(2):
                for k in range(2):
                    key = pack_key(b0x + i, b0y + j, b0z + k)
                    pos = np.searchsorted(keys, key)
                    if pos < nk and keys[pos] == key:
                        idx[i, j, k] = pos
                        found = True
                    else:
                        idx[i, j, k] = -1
        if not found:
            continue
        wp = c * inv_rho[p]
        for i in range(reach):
            cx = bx + i
            dx = cx + 0.5 - u[p, 0]
            for j in range(reach):
                cy = by + j
                dy = cy + 0.5 - u[p, 1]
                for k in range(reach):
                    cz = bz + k
                    dz = cz + 0.5 - u[p, 2]
                    r2 = dx * dx + dy * dy + dz * dz
                    if r2 < R2:
                        b = idx[(cx >> 3) - b0x, (cy >> 3) - b0y, (cz >> 3) - b0z]
                        if b >= 0:
                            d = R2 - r2
                            data[b, cx & 7, cy & 7, cz & 7] += wp * d * d * d


def _touches_py(u, keys, lo_off, hi_off):  # pragma: no cover - compiled below
    """Whether cells ``[floor(u + lo_off) + 1, floor(u + hi_off) + 1]`` (per axis) meet a block in ``keys``."""
    n = u.shape[0]
    out = np.zeros(n, np.bool_)
    nk = keys.shape[0]
    for p in prange(n):
        lo0 = (int(math.floor(u[p, 0] + lo_off)) + 1) >> 3
        lo1 = (int(math.floor(u[p, 1] + lo_off)) + 1) >> 3
        lo2 = (int(math.floor(u[p, 2] + lo_off)) + 1) >> 3
        hi0 = (int(math.floor(u[p, 0] + hi_off)) + 1) >> 3
        hi1 = (int(math.floor(u[p, 1] + hi_off)) + 1) >> 3
        hi2 = (int(math.floor(u[p, 2] + hi_off)) + 1) >> 3
        hit = False
        for i in range(lo0, hi0 + 1):
            for j in range(lo1, hi1 + 1):
                for k in range(lo2, hi2 + 1):
                    key = pack_key(i, j, k)
                    pos = np.searchsorted(keys, key)
                    if pos < nk and keys[pos] == key:
                        hit = True
        out[p] = hit
    return out


def _density_py(xs, ys, zs, sorted_keys, queries, group_starts, radius, m, table, lo, dims):  # pragma: no cover
    """ρ_p = Σ_q W(|u_p − u_q|) for ``p`` in ``queries``, over a cell list of cell size ``radius / m``.

    Positions come as three coordinate arrays sorted by cell key (``sorted_keys``);
    ``queries`` are sorted positions, grouped by cell (``group_starts``): a group shares
    its ``(2m+1)²`` ranges of neighbour cells (the z-neighbours are consecutive keys), so
    the binary searches are paid once per cell, not once per particle. With a dense
    ``table`` of run starts over the cells ``lo + [0, dims)`` (the cells in key order,
    the neighbours included; empty: none) the ranges are read from it instead. Groups are
    independent: the loop runs in parallel and the result does not depend on the
    thread count. The inner sums are vectorised, over slices (:func:`_row_sum_py`);
    their order is fixed by the build, not by the threads.
    """
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    nq = queries.shape[0]
    rho = np.zeros(nq, np.float64)
    h = radius / m
    ng = group_starts.shape[0] - 1
    nr = (2 * m + 1) * (2 * m + 1)
    use_table = table.shape[0] > 0
    for g in prange(ng):
        p0 = queries[group_starts[g]]
        gx = int(math.floor(xs[p0] / h))
        gy = int(math.floor(ys[p0] / h))
        gz = int(math.floor(zs[p0] / h))
        starts = np.empty(nr, np.int64)
        ends = np.empty(nr, np.int64)
        r = 0
        for i in range(-m, m + 1):
            for j in range(-m, m + 1):
                if use_table:
                    c0 = ((gx + i - lo[0]) * dims[1] + (gy + j - lo[1])) * dims[2] + (gz - m - lo[2])
                    starts[r] = table[c0]
                    ends[r] = table[c0 + 2 * m + 1]
                else:
                    k0 = pack_key(gx + i, gy + j, gz - m)
                    starts[r] = np.searchsorted(sorted_keys, k0)
                    ends[r] = np.searchsorted(sorted_keys, k0 + 2 * m + 1)
                r += 1
        for t in range(group_starts[g], group_starts[g + 1]):
            p = queries[t]
            px = xs[p]
            py = ys[p]
            pz = zs[p]
            acc = 0.0
            for r in range(nr):
                acc += _row_sum(px, py, pz, xs, ys, zs, starts[r], ends[r], R2)
            rho[t] = c * acc
    return rho


def _row_sum_py(px, py, pz, xs, ys, zs, q0, q1, R2):  # pragma: no cover - compiled below
    """Σ of ``(R² − r²)³₊`` between p and the particles ``[q0, q1)``.

    On slices from 0: the same loop over ``xs[q]`` from a runtime offset stays scalar in
    numba (measured: 2.5× slower at 1 M particles), over the slices it vectorises.
    """
    xv = xs[q0:q1]
    yv = ys[q0:q1]
    zv = zs[q0:q1]
    acc = 0.0
    for q in range(xv.shape[0]):
        dx = px - xv[q]
        dy = py - yv[q]
        dz = pz - zv[q]
        d = R2 - (dx * dx + dy * dy + dz * dz)
        d = d if d > 0.0 else 0.0
        acc += d * d * d
    return acc


def _splat_fine_py(g, w, pkeys, pstarts, bkeys, radius, w2, radius2):  # pragma: no cover - compiled below
    """Kernel sums on the fine lattice of all eight staggers at once, per 16³ block.

    Fine point ``G`` (integer, per axis) sits at ``G + 1`` half-cells from the origin:
    it is cell ``(G − a)/2`` of stagger ``a = G mod 2``. ``g`` holds the particles in
    the same frame (``2u − 1``, so that ``|G − g| < radius`` is the kernel's reach),
    sorted by the 16³ block of ``floor(g)`` (``pkeys`` unique, ``pstarts`` their runs).
    Block ``b`` of ``bkeys`` covers ``G ∈ 16b + [0, 16)³``: every particle of the 27
    blocks around it is tried, in a fixed order, and summed into a local block, so
    blocks run in parallel and the sums do not depend on the thread count.

    Returns (F, 2, 2, 2, len(bkeys), 8, 8, 8) float32: ``[0]`` holds
    ``Σ_p w_p · max(radius² − |G − g_p|², 0)³`` at ``G = 16 b + 2 (i, j, k) + (a, b', c)`` in
    ``[0, a, b', c, block, i, j, k]``. With ``0 < radius2 ≤ radius`` (F = 2), ``[1]`` holds the
    second sum ``Σ_p w2 · max(radius2² − |G − g_p|², 0)³`` (one weight for every particle), in
    the same pass over the particles; ``radius2 ≤ 0``: F = 1. The first sum's arithmetic does
    not depend on the second (the same operations in the same order: bit for bit the same).
    """
    nb = bkeys.shape[0]
    two = radius2 > 0.0
    out = np.empty((2 if two else 1, 2, 2, 2, nb, 8, 8, 8), np.float32)
    R2 = radius * radius
    gap2 = R2 - radius2 * radius2  # base − gap2 = radius2² − ex² − ey²
    npk = pkeys.shape[0]
    mask = (1 << KEY_BITS) - 1
    for bi in prange(nb):
        key0 = bkeys[bi]
        bx = ((key0 >> (2 * KEY_BITS)) & mask) - KEY_OFFSET
        by = ((key0 >> KEY_BITS) & mask) - KEY_OFFSET
        bz = (key0 & mask) - KEY_OFFSET
        acc = np.zeros((16, 16, 16), np.float64)
        acc2 = np.zeros((16, 16, 16) if two else (1, 1, 1), np.float64)
        ex2 = np.empty(16)
        ey2 = np.empty(16)
        for nx in range(-1, 2):
            for ny in range(-1, 2):
                for nz in range(-1, 2):
                    key = pack_key(bx + nx, by + ny, bz + nz)
                    pos = np.searchsorted(pkeys, key)
                    if pos >= npk or pkeys[pos] != key:
                        continue
                    for q in range(pstarts[pos], pstarts[pos + 1]):
                        ux = g[q, 0] - 16 * bx
                        i0 = max(0, int(math.floor(ux - radius)) + 1)
                        i1 = min(16, int(math.ceil(ux + radius)))
                        if i0 >= i1:
                            continue
                        uy = g[q, 1] - 16 * by
                        j0 = max(0, int(math.floor(uy - radius)) + 1)
                        j1 = min(16, int(math.ceil(uy + radius)))
                        if j0 >= j1:
                            continue
                        uz = g[q, 2] - 16 * bz
                        if uz - radius >= 15.0 or uz + radius <= 0.0:
                            continue
                        for i in range(i0, i1):
                            e = i - ux
                            ex2[i] = R2 - e * e
                        for j in range(j0, j1):
                            e = j - uy
                            ey2[j] = e * e
                        wq = w[q]
                        for i in range(i0, i1):
                            for j in range(j0, j1):
                                base = ex2[i] - ey2[j]
                                if base <= 0.0:
                                    continue
                                _row_add(acc[i, j], base, uz, wq)
                                base2 = base - gap2
                                if two and base2 > 0.0:
                                    _row_add(acc2[i, j], base2, uz, w2)
        # stagger-major: each stagger's 8³ block contiguous, so that gathering one
        # stagger reads only its own values (not every other one of each cache line)
        for i in range(16):
            for j in range(16):
                for k in range(16):
                    out[0, i & 1, j & 1, k & 1, bi, i >> 1, j >> 1, k >> 1] = acc[i, j, k]
                    if two:
                        out[1, i & 1, j & 1, k & 1, bi, i >> 1, j >> 1, k >> 1] = acc2[i, j, k]
    return out


def _row_add_py(row, base, uz, wq):  # pragma: no cover - compiled below
    """``row[k] += wq · max(base − (k − uz)², 0)³`` for the 16 points of a row: branch-free, so
    that it vectorises (SLP) when inlined into :func:`_splat_fine_py`."""
    for k in range(16):
        e = k - uz
        d = base - e * e
        d = d if d > 0.0 else 0.0
        row[k] += wq * (d * d * d)


_splat_range = njit(cache=True, nogil=True)(_splat_range_py)
_row_add = njit(inline="always")(_row_add_py)
splat = serialised(njit(cache=True, nogil=True, parallel=True)(_splat_py))
touches = serialised(njit(cache=True, nogil=True, parallel=True)(_touches_py))
# reassociation lets the inner sums vectorise; no other fast-math liberties
_row_sum = njit(inline="always", fastmath={"reassoc", "nsz", "contract"})(_row_sum_py)
density = serialised(njit(cache=True, nogil=True, parallel=True, fastmath={"reassoc", "nsz", "contract"})(_density_py))
splat_fine = serialised(with_slp(njit(cache=True, nogil=True, parallel=True)(_splat_fine_py)))
