"""Compiled kernels of the baselines: particle → node splats over 8³ blocks and their neighbour sums.

Each ``*_py`` function is the plain-Python loop; the module-level names without the
suffix are the same loops compiled by numba. :func:`o3d_fluidsurf.baselines.splat_kernels`
picks one set of the two, once, by :func:`~o3d_fluidsurf.kernels.runtime.use_compiled`.
Coordinates are in node units relative to the grid origin (see :mod:`o3d_fluidsurf.baselines`).
"""

from __future__ import annotations

import math

import numpy as np

from o3d_fluidsurf.kernels.blocks import pack_key
from o3d_fluidsurf.kernels.runtime import njit, prange


def span_py(c, r, base):  # pragma: no cover - compiled below
    """The node range ``[lo, hi]`` inside one 8-node block axis at ``base`` within ``r`` of ``c``."""
    return max(int(math.ceil(c - r)) - base, 0), min(int(math.floor(c + r)) - base, 7)


span = njit(cache=True, nogil=True, inline="always")(span_py)


def neighbor_sums_py(x, sorted_keys, order, cell, radius, hs, out):  # pragma: no cover - compiled
    """Per particle, over its neighbours ``j`` closer than ``radius`` (itself included):
    ``out[i] = [Σ w, Σ w d (3), Σ w d dᵀ (xx, xy, xz, yy, yz, zz), count, Σ P(|d| / hs)]``
    with ``d = x_j − x_i``, ``w = 1 − (|d| / radius)³`` and ``P`` the M4 cubic spline.
    A cell list of cell size ``cell >= radius``: the 3×3 cells around, z-runs consecutive."""
    n = x.shape[0]
    r2 = radius * radius
    for i in prange(n):
        gx = int(math.floor(x[i, 0] / cell))
        gy = int(math.floor(x[i, 1] / cell))
        gz = int(math.floor(x[i, 2] / cell))
        acc = np.zeros(13)
        for a in range(-1, 2):
            for b in range(-1, 2):
                k0 = pack_key(gx + a, gy + b, gz - 1)
                start = np.searchsorted(sorted_keys, k0)
                end = np.searchsorted(sorted_keys, k0 + 3)
                for s in range(start, end):
                    j = order[s]
                    dx = x[j, 0] - x[i, 0]
                    dy = x[j, 1] - x[i, 1]
                    dz = x[j, 2] - x[i, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < r2:
                        d = math.sqrt(d2)
                        t = d / radius
                        w = 1.0 - t * t * t
                        acc[0] += w
                        acc[1] += w * dx
                        acc[2] += w * dy
                        acc[3] += w * dz
                        acc[4] += w * dx * dx
                        acc[5] += w * dx * dy
                        acc[6] += w * dx * dz
                        acc[7] += w * dy * dy
                        acc[8] += w * dy * dz
                        acc[9] += w * dz * dz
                        acc[10] += 1.0
                        q = d / hs
                        u2 = max(2.0 - q, 0.0)
                        u1 = max(1.0 - q, 0.0)
                        acc[11] += 0.25 * u2 * u2 * u2 - u1 * u1 * u1
        for c in range(12):
            out[i, c] = acc[c]


def block_ranges_py(u, reach):  # pragma: no cover - compiled below
    """Per particle the inclusive block range its reach box touches, ``(N, 6) int64``."""
    n = u.shape[0]
    out = np.empty((n, 6), np.int64)
    for p in range(n):
        for a in range(3):
            lo = int(math.ceil(u[p, a] - reach[p, a]))
            hi = int(math.floor(u[p, a] + reach[p, a]))
            out[p, a] = lo >> 3
            out[p, 3 + a] = hi >> 3
    return out


def expand_pairs_py(ranges, counts_offsets, out_blocks, out_particles):  # pragma: no cover
    n = ranges.shape[0]
    for p in range(n):
        s = counts_offsets[p]
        for i in range(ranges[p, 0], ranges[p, 3] + 1):
            for j in range(ranges[p, 1], ranges[p, 4] + 1):
                for k in range(ranges[p, 2], ranges[p, 5] + 1):
                    out_blocks[s, 0] = i
                    out_blocks[s, 1] = j
                    out_blocks[s, 2] = k
                    out_particles[s] = p
                    s += 1


def scatter_zb_py(block_coords, offsets, particles, u, radius, acc):  # pragma: no cover
    """Zhu–Bridson sums per node: ``acc[..., 0] = Σ k``, ``acc[..., 1:4] = Σ k (x_p − x)``.

    ``k(s) = max(0, 1 − s²)³``, ``s = |x − x_p| / radius`` (node units).
    """
    nb = block_coords.shape[0]
    r2 = radius * radius
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            i0, i1 = span(px, radius, bx)
            j0, j1 = span(py, radius, by)
            k0, k1 = span(pz, radius, bz)
            for i in range(i0, i1 + 1):
                dx = px - (bx + i)
                for j in range(j0, j1 + 1):
                    dy = py - (by + j)
                    for k in range(k0, k1 + 1):
                        dz = pz - (bz + k)
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < r2:
                            t = 1.0 - d2 / r2
                            w = t * t * t
                            acc[b, i, j, k, 0] += w
                            acc[b, i, j, k, 1] += w * dx
                            acc[b, i, j, k, 2] += w * dy
                            acc[b, i, j, k, 3] += w * dz


def scatter_cubic_py(block_coords, offsets, particles, u, support, weight, acc):  # pragma: no cover
    """``acc[node] += weight_p · W(|x − x_p|)``, splashsurf's cubic spline of compact
    support ``support`` (node units): ``σ = 8 / (π support³)``, ``q = r / support``,
    ``σ (6 (q³ − q²) + 1)`` for ``q <= 1/2``, ``2σ (1 − q)³`` for ``q <= 1``."""
    nb = block_coords.shape[0]
    r2 = support * support
    sigma = 8.0 / (math.pi * support**3)
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            wp = weight[p] * sigma
            i0, i1 = span(px, support, bx)
            j0, j1 = span(py, support, by)
            k0, k1 = span(pz, support, bz)
            for i in range(i0, i1 + 1):
                dx = px - (bx + i)
                for j in range(j0, j1 + 1):
                    dy = py - (by + j)
                    for k in range(k0, k1 + 1):
                        dz = pz - (bz + k)
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < r2:
                            q = math.sqrt(d2) / support
                            if q <= 0.5:
                                w = 6.0 * (q * q * q - q * q) + 1.0
                            else:
                                t = 1.0 - q
                                w = 2.0 * t * t * t
                            acc[b, i, j, k] += wp * w


def scatter_aniso_py(block_coords, offsets, particles, u, g, reach, weight, acc):  # pragma: no cover
    """``acc[node] += weight_p · P(|G_p (x − x_p)|)``, ``P`` the M4 cubic spline (support 2).

    ``g`` is ``(N, 3, 3)`` in inverse node units; ``reach (N, 3)`` bounds the support's box.
    """
    nb = block_coords.shape[0]
    for b in prange(nb):
        bx = block_coords[b, 0] * 8
        by = block_coords[b, 1] * 8
        bz = block_coords[b, 2] * 8
        for s in range(offsets[b], offsets[b + 1]):
            p = particles[s]
            px, py, pz = u[p, 0], u[p, 1], u[p, 2]
            i0, i1 = span(px, reach[p, 0], bx)
            j0, j1 = span(py, reach[p, 1], by)
            k0, k1 = span(pz, reach[p, 2], bz)
            g00, g01, g02 = g[p, 0, 0], g[p, 0, 1], g[p, 0, 2]
            g10, g11, g12 = g[p, 1, 0], g[p, 1, 1], g[p, 1, 2]
            g20, g21, g22 = g[p, 2, 0], g[p, 2, 1], g[p, 2, 2]
            wp = weight[p]
            for i in range(i0, i1 + 1):
                dx = (bx + i) - px
                for j in range(j0, j1 + 1):
                    dy = (by + j) - py
                    for k in range(k0, k1 + 1):
                        dz = (bz + k) - pz
                        a0 = g00 * dx + g01 * dy + g02 * dz
                        a1 = g10 * dx + g11 * dy + g12 * dz
                        a2 = g20 * dx + g21 * dy + g22 * dz
                        q2 = a0 * a0 + a1 * a1 + a2 * a2
                        if q2 < 4.0:
                            q = math.sqrt(q2)
                            t = 2.0 - q
                            w = 0.25 * t * t * t
                            if q < 1.0:
                                t1 = 1.0 - q
                                w -= t1 * t1 * t1
                            acc[b, i, j, k] += wp * w


block_ranges = njit(cache=True, nogil=True)(block_ranges_py)
expand_pairs = njit(cache=True, nogil=True)(expand_pairs_py)
neighbor_sums = njit(cache=True, nogil=True, parallel=True)(neighbor_sums_py)
scatter_zb = njit(cache=True, nogil=True, parallel=True)(scatter_zb_py)
scatter_cubic = njit(cache=True, nogil=True, parallel=True)(scatter_cubic_py)
scatter_aniso = njit(cache=True, nogil=True, parallel=True)(scatter_aniso_py)
