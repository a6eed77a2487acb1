"""Compiled inner loops (numba). Optional: every kernel has a numpy twin in the
module that calls it, and tests compare the two."""

from __future__ import annotations

import math

import numpy as np

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency, but keep working without it
    numba = None
    HAVE_NUMBA = False

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


def _splat_py(u, inv_rho, keys, data, radius):  # pragma: no cover - compiled below
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    reach = int(2 * radius)
    n = u.shape[0]
    idx = np.empty((2, 2, 2), np.int64)
    for p in range(n):
        bx = int(math.floor(u[p, 0] - radius - 0.5)) + 1
        by = int(math.floor(u[p, 1] - radius - 0.5)) + 1
        bz = int(math.floor(u[p, 2] - radius - 0.5)) + 1
        b0x, b0y, b0z = bx >> 3, by >> 3, bz >> 3
        # the stencil spans at most two blocks per axis: look the 8 up once
        for i in range(2):
            for j in range(2):
                for k in range(2):
                    key = (((b0x + i + _OFFSET) << (2 * _BITS)) | ((b0y + j + _OFFSET) << _BITS)) | (b0z + k + _OFFSET)
                    pos = np.searchsorted(keys, key)
                    idx[i, j, k] = pos if pos < keys.shape[0] and keys[pos] == key else -1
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
                        d = R2 - r2
                        b = idx[(cx >> 3) - b0x, (cy >> 3) - b0y, (cz >> 3) - b0z]
                        data[b, cx & 7, cy & 7, cz & 7] += wp * d * d * d


splat = numba.njit(cache=True, nogil=True)(_splat_py) if HAVE_NUMBA else None


def _density_py(u, sorted_keys, order, radius, m):  # pragma: no cover - compiled below
    """ρ_p = Σ_q W(|u_p − u_q|) over a cell list of cell size ``radius / m``."""
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    n = u.shape[0]
    rho = np.zeros(n, np.float64)
    for p in range(n):
        h = radius / m
        gx = int(math.floor(u[p, 0] / h))
        gy = int(math.floor(u[p, 1] / h))
        gz = int(math.floor(u[p, 2] / h))
        acc = 0.0
        for i in range(-m, m + 1):
            for j in range(-m, m + 1):
                # the z-neighbours are consecutive keys: one range per (i, j)
                k0 = (((gx + i + _OFFSET) << (2 * _BITS)) | ((gy + j + _OFFSET) << _BITS)) | (gz - m + _OFFSET)
                start = np.searchsorted(sorted_keys, k0)
                end = np.searchsorted(sorted_keys, k0 + 2 * m + 1)
                for s in range(start, end):
                    q = order[s]
                    dx = u[p, 0] - u[q, 0]
                    dy = u[p, 1] - u[q, 1]
                    dz = u[p, 2] - u[q, 2]
                    r2 = dx * dx + dy * dy + dz * dz
                    if r2 < R2:
                        d = R2 - r2
                        acc += d * d * d
        rho[p] = c * acc
    return rho


density = numba.njit(cache=True, nogil=True)(_density_py) if HAVE_NUMBA else None
