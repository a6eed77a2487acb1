"""Compiled inner loops (numba). Optional: every kernel has a numpy twin in the
module that calls it, and tests compare the two."""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
import threading
import types
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

# numba's workqueue threads sleep between kernels. Its OpenMP threads spin after each
# parallel loop and made torch's float32 convolutions 3.5× slower here (measured); the
# Debian TBB is too old for numba (a warning). workqueue does not allow concurrent
# launches from several threads, so launches are serialised by `_LAUNCH` below.
# When numba is already imported, the environment is left alone and only its config is
# set: numba reloads its whole config from the environment at the next compile when a
# NUMBA_* variable has changed, which would undo settings made in code (the SLP switch
# below, a thread count).
_LAYER = os.environ.get("NUMBA_THREADING_LAYER", "workqueue")
if "numba" not in sys.modules:
    os.environ.setdefault("NUMBA_THREADING_LAYER", _LAYER)
try:
    import numba

    HAVE_NUMBA = True
    numba.config.THREADING_LAYER = _LAYER  # if numba was imported before us
except ImportError:  # pragma: no cover - numba is a dependency, but keep working without it
    numba = None
    HAVE_NUMBA = False

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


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
        for s2 in numba.prange((n_slabs - colour + 1) // 2):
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
                    key = (((b0x + i + _OFFSET) << (2 * _BITS)) | ((b0y + j + _OFFSET) << _BITS)) | (b0z + k + _OFFSET)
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
    for p in numba.prange(n):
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
                    key = (((i + _OFFSET) << (2 * _BITS)) | ((j + _OFFSET) << _BITS)) | (k + _OFFSET)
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
    for g in numba.prange(ng):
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
                    k0 = (((gx + i + _OFFSET) << (2 * _BITS)) | ((gy + j + _OFFSET) << _BITS)) | (gz - m + _OFFSET)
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


def _splat_fine_py(g, w, pkeys, pstarts, bkeys, radius):  # pragma: no cover - compiled below
    """Kernel sums on the fine lattice of all eight staggers at once, per 16³ block.

    Fine point ``G`` (integer, per axis) sits at ``G + 1`` half-cells from the origin:
    it is cell ``(G − a)/2`` of stagger ``a = G mod 2``. ``g`` holds the particles in
    the same frame (``2u − 1``, so that ``|G − g| < radius`` is the kernel's reach),
    sorted by the 16³ block of ``floor(g)`` (``pkeys`` unique, ``pstarts`` their runs).
    Block ``b`` of ``bkeys`` covers ``G ∈ 16b + [0, 16)³``: every particle of the 27
    blocks around it is tried, in a fixed order, and summed into a local block, so
    blocks run in parallel and the sums do not depend on the thread count.

    Returns (2, 2, 2, len(bkeys), 8, 8, 8) float32 of ``Σ_p w_p · max(radius² − |G − g_p|², 0)³``
    at ``G = 16 b + 2 (i, j, k) + (a, b', c)`` in ``[a, b', c, block, i, j, k]``.
    """
    nb = bkeys.shape[0]
    out = np.empty((2, 2, 2, nb, 8, 8, 8), np.float32)
    R2 = radius * radius
    npk = pkeys.shape[0]
    mask = (1 << _BITS) - 1
    for bi in numba.prange(nb):
        key0 = bkeys[bi]
        bx = ((key0 >> (2 * _BITS)) & mask) - _OFFSET
        by = ((key0 >> _BITS) & mask) - _OFFSET
        bz = (key0 & mask) - _OFFSET
        acc = np.zeros((16, 16, 16), np.float64)
        ex2 = np.empty(16)
        ey2 = np.empty(16)
        for nx in range(-1, 2):
            for ny in range(-1, 2):
                for nz in range(-1, 2):
                    key = (((bx + nx + _OFFSET) << (2 * _BITS)) | ((by + ny + _OFFSET) << _BITS)) | (bz + nz + _OFFSET)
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
                                row = acc[i, j]
                                # a whole row of 16, branch-free: vectorised (SLP)
                                for k in range(16):
                                    e = k - uz
                                    d = base - e * e
                                    d = d if d > 0.0 else 0.0
                                    row[k] += wq * (d * d * d)
        # stagger-major: each stagger's 8³ block contiguous, so that gathering one
        # stagger reads only its own values (not every other one of each cache line)
        for i in range(16):
            for j in range(16):
                for k in range(16):
                    out[i & 1, j & 1, k & 1, bi, i >> 1, j >> 1, k >> 1] = acc[i, j, k]
    return out


def _gather_strided_py(keys, data, fill, lows, size, stride):  # pragma: no cover - compiled below
    """Boxes ``lows[t] + stride·[0, size)³`` of a grid of 16³ blocks ``(keys, data)``, ``fill`` elsewhere."""
    nt = lows.shape[0]
    out = np.empty((nt, size, size, size), data.dtype)
    nk = keys.shape[0]
    span = stride * (size - 1)
    for t in numba.prange(nt):
        lx, ly, lz = lows[t, 0], lows[t, 1], lows[t, 2]
        for bx in range(lx >> 4, ((lx + span) >> 4) + 1):
            # outputs x with lx + stride·x in [16 bx, 16 bx + 16)
            x0 = max(0, -((lx - 16 * bx) // stride))
            x1 = min(size, -((lx - 16 * bx - 16) // stride))
            for by in range(ly >> 4, ((ly + span) >> 4) + 1):
                y0 = max(0, -((ly - 16 * by) // stride))
                y1 = min(size, -((ly - 16 * by - 16) // stride))
                for bz in range(lz >> 4, ((lz + span) >> 4) + 1):
                    z0 = max(0, -((lz - 16 * bz) // stride))
                    z1 = min(size, -((lz - 16 * bz - 16) // stride))
                    key = (((bx + _OFFSET) << (2 * _BITS)) | ((by + _OFFSET) << _BITS)) | (bz + _OFFSET)
                    pos = np.searchsorted(keys, key)
                    if pos < nk and keys[pos] == key:
                        gz0 = lz - 16 * bz
                        for x in range(x0, x1):
                            gx = lx + stride * x - 16 * bx
                            for y in range(y0, y1):
                                gy = ly + stride * y - 16 * by
                                for z in range(z0, z1):
                                    out[t, x, y, z] = data[pos, gx, gy, gz0 + stride * z]
                    else:
                        for x in range(x0, x1):
                            for y in range(y0, y1):
                                for z in range(z0, z1):
                                    out[t, x, y, z] = fill
    return out


_LAUNCH = threading.Lock()


def _serialised(kernel: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(kernel)
    def launch(*args: Any) -> Any:
        with _LAUNCH:
            return kernel(*args)

    return launch


def _serial_twin(func: Callable[..., Any]) -> Callable[..., Any]:
    """A copy of ``func`` under its own name, to compile without ``parallel``.

    numba's on-disk cache is keyed by the function's name, not by its ``parallel``
    flag: compiled from the same function, a serial twin could load the parallel
    build from the cache and launch threads from the network's workers (the
    workqueue layer then aborts the process).
    """
    twin = types.FunctionType(func.__code__, func.__globals__, func.__name__ + "_serial", func.__defaults__, func.__closure__)
    twin.__qualname__ = func.__qualname__ + "_serial"
    twin.__doc__ = func.__doc__
    return twin


_SLP_LOCK = threading.Lock()


def _with_slp(kernel: Callable[..., Any]) -> Callable[..., Any]:
    """Compile ``kernel`` (lazily, on its first call) with LLVM's SLP vectoriser on.

    numba leaves it off by default; the fine splat's unrolled 16-wide rows only
    vectorise with it (4.5× on the row loop, measured). The setting is read when a
    function is compiled, so it is switched on around the first call (under a lock:
    the network's workers call some of these kernels concurrently) and restored. If a
    NUMBA_* environment variable changed since numba last read them, its compiler
    reloads the config and the build is made without SLP: slower, the same values.
    """

    @functools.wraps(kernel, assigned=("__name__", "__qualname__", "__doc__", "__module__"), updated=())
    def launch(*args: Any) -> Any:
        if kernel.signatures:  # compiled, or loaded from numba's cache, already
            return kernel(*args)
        with _SLP_LOCK:
            before = numba.config.SLP_VECTORIZE
            numba.config.SLP_VECTORIZE = 1
            try:
                return kernel(*args)
            finally:
                numba.config.SLP_VECTORIZE = before

    launch.dispatcher = kernel  # type: ignore[attr-defined]
    return launch


if HAVE_NUMBA:
    _splat_range = numba.njit(cache=True, nogil=True)(_splat_range_py)
    splat = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_splat_py))
    touches = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_touches_py))
    # reassociation lets the inner sums vectorise; no other fast-math liberties
    _row_sum = numba.njit(inline="always", fastmath={"reassoc", "nsz", "contract"})(_row_sum_py)
    density = _serialised(
        numba.njit(cache=True, nogil=True, parallel=True, fastmath={"reassoc", "nsz", "contract"})(_density_py)
    )
    splat_fine = _serialised(_with_slp(numba.njit(cache=True, nogil=True, parallel=True)(_splat_fine_py)))
    gather_strided = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_gather_strided_py))
    # one-thread twins for callers that already run in parallel threads (the network's
    # workers): no launch lock, no oversubscription
    gather_strided_serial = numba.njit(cache=True, nogil=True)(_serial_twin(_gather_strided_py))
else:  # pragma: no cover
    splat = touches = density = splat_fine = gather_strided = gather_strided_serial = None


def thread_count() -> int:
    """Threads the compiled kernels use when launched from the calling thread."""
    return numba.get_num_threads() if HAVE_NUMBA else 1


def set_thread_count(threads: int) -> None:
    """Set :func:`thread_count` for the calling thread (numba's setting is per thread)."""
    if HAVE_NUMBA:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


@contextlib.contextmanager
def kernel_threads(threads: int | None) -> Iterator[None]:
    """Run the compiled kernels on ``threads`` threads inside the block (None: leave as is)."""
    if not HAVE_NUMBA or threads is None:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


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
    """Prune labels of whole tiles in one pass (see :func:`o3d_fluidsurf.pruning.label_tiles`).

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
    for t in numba.prange(nt):
        box = np.zeros((size, size, size), np.int16)
        lx, ly, lz = lows[t, 0], lows[t, 1], lows[t, 2]
        b0x, b0y, b0z = lx >> 3, ly >> 3, lz >> 3
        b1x, b1y, b1z = (lx + size - 1) >> 3, (ly + size - 1) >> 3, (lz + size - 1) >> 3
        for bx in range(b0x, b1x + 1):
            for by in range(b0y, b1y + 1):
                for bz in range(b0z, b1z + 1):
                    key = (((bx + _OFFSET) << (2 * _BITS)) | ((by + _OFFSET) << _BITS)) | (bz + _OFFSET)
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


if HAVE_NUMBA:
    _window_sums = numba.njit(inline="always")(_window_sums_py)
    tile_labels = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_tile_labels_py))
else:  # pragma: no cover
    tile_labels = None


def _gather_boxes_py(keys, data, fill, lows, size):  # pragma: no cover - compiled below
    """Dense boxes ``[lows[t], lows[t] + size)³`` of 8³ blocks ``(keys, data)``, ``fill`` elsewhere."""
    nt = lows.shape[0]
    out = np.empty((nt, size, size, size), data.dtype)
    nk = keys.shape[0]
    for t in numba.prange(nt):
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
                    key = (((bx + _OFFSET) << (2 * _BITS)) | ((by + _OFFSET) << _BITS)) | (bz + _OFFSET)
                    pos = np.searchsorted(keys, key)
                    hit = pos < nk and keys[pos] == key
                    for x in range(x0, x1):
                        for y in range(y0, y1):
                            for z in range(z0, z1):
                                out[t, x - lx, y - ly, z - lz] = data[pos, x & 7, y & 7, z & 7] if hit else fill
    return out


if HAVE_NUMBA:
    gather_boxes = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_gather_boxes_py))
    gather_boxes_serial = numba.njit(cache=True, nogil=True)(_serial_twin(_gather_boxes_py))
else:  # pragma: no cover
    gather_boxes = gather_boxes_serial = None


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
    for t in numba.prange(nt):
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


if HAVE_NUMBA:
    window_min = _serialised(_with_slp(numba.njit(cache=True, nogil=True, parallel=True)(_window_min_py)))
    window_min_serial = _with_slp(numba.njit(cache=True, nogil=True)(_serial_twin(_window_min_py)))
else:  # pragma: no cover
    window_min = window_min_serial = None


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


if HAVE_NUMBA:
    # called from the network's worker threads: one thread each, no launch lock
    job_labels = numba.njit(cache=True, nogil=True)(_job_labels_py)
    job_store = numba.njit(cache=True, nogil=True)(_job_store_py)
else:  # pragma: no cover
    job_labels = job_store = None


def _block_flags_py(values, band):  # pragma: no cover - compiled below
    """``out[t, i, j, k]``: whether 8³ block ``(i, j, k)`` of tile ``t`` of ``values``
    (T, E, E, E) float32, ``E = 8·n``, holds a value below ``band`` → (T, n, n, n) bool."""
    nt, e = values.shape[0], values.shape[1]
    n = e // 8
    out = np.zeros((nt, n, n, n), np.bool_)
    for t in numba.prange(nt):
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
    for q in numba.prange(m):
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


if HAVE_NUMBA:
    block_flags = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_block_flags_py))
    take_blocks = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_take_blocks_py))
    label_counts = numba.njit(cache=True, nogil=True)(_label_counts_py)
else:  # pragma: no cover
    block_flags = take_blocks = label_counts = None


# --- the network's elementwise stages (stage 5), on one worker thread each -------------
#
# torch runs each of these as separate passes over memory (the max-pool as three
# pairwise maxima, the head's bias, tanh and bfloat16 conversions each on their own);
# here each is one pass over data that stays in the core's cache. Activations come as
# integer views of bfloat16 (int16) or float32 (int32) tensors in channels-last order.

# Rational approximation of tanh on [-c, c] (odd degree-13 over even degree-6, the
# minimax fit Eigen uses for float32); |error| < 4e-7 against float64 tanh, tested.
_TANH_CLAMP = np.float32(7.90531110763549805)
_TA1, _TA3, _TA5, _TA7, _TA9, _TA11, _TA13 = (
    np.float32(v)
    for v in (
        4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
        -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16,
    )
)
_TB0, _TB2, _TB4, _TB6 = (
    np.float32(v) for v in (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06)
)


def _tanh32_py(x):  # pragma: no cover - compiled below
    """tanh of a float32 by a rational approximation (branch-free: it vectorises)."""
    x = min(max(x, -_TANH_CLAMP), _TANH_CLAMP)
    x2 = x * x
    p = x2 * _TA13 + _TA11
    p = x2 * p + _TA9
    p = x2 * p + _TA7
    p = x2 * p + _TA5
    p = x2 * p + _TA3
    p = x2 * p + _TA1
    q = x2 * _TB6 + _TB4
    q = x2 * q + _TB2
    q = x2 * q + _TB0
    return x * p / q


def _tanh32_array_py(x, out):  # pragma: no cover - compiled below
    """:func:`_tanh32_py` over a float32 array (for the tests)."""
    for i in range(x.shape[0]):
        out[i] = _tanh32(x[i])
    return out


def _bf16_to_f32_py(v):  # pragma: no cover - compiled below
    return np.int32(np.int32(v) << 16).view(np.float32)


def _f32_to_bf16_py(x):  # pragma: no cover - compiled below
    # round to nearest, ties to even (what torch's conversion does; no NaN here)
    b = np.float32(x).view(np.int32)
    b = b + (np.int32(0x7FFF) + ((b >> 16) & 1))
    return np.int16(b >> 16)


def _relu_max_pool_py(a, out):  # pragma: no cover - compiled below
    """``out = max(0, max of the 2×2×2 cells at stride 1)`` on integer views.

    a : (T, X, Y, Z, C) int16/int32, out : (T, X−1, Y−1, Z−1, C). Exact for the
    floats behind the integers (see ``network._relu_max_pool_2_stride_1``).
    """
    T, X, Y, Z, C = a.shape
    zero = a.dtype.type(0)
    tmp = np.empty((Z, C), a.dtype)
    for t in range(T):
        for i in range(X - 1):
            for j in range(Y - 1):
                for k in range(Z):
                    r0 = a[t, i, j, k]
                    r1 = a[t, i + 1, j, k]
                    r2 = a[t, i, j + 1, k]
                    r3 = a[t, i + 1, j + 1, k]
                    tr = tmp[k]
                    for c in range(C):
                        tr[c] = max(max(r0[c], r1[c]), max(r2[c], r3[c]))
                for k in range(Z - 1):
                    o = out[t, i, j, k]
                    t0 = tmp[k]
                    t1 = tmp[k + 1]
                    for c in range(C):
                        o[c] = max(max(t0[c], t1[c]), zero)
    return out


def _relu_rows_py(src, mask, out):  # pragma: no cover - compiled below
    """Pack the rows of ``src`` (M, C) that ``mask`` (M,) bool selects, ReLU'd, into ``out``
    (P, C) in order; ``out``'s rows past their count are zeroed. Integer views (as in
    :func:`_relu_max_pool_py`). An empty ``mask`` (shape (0,)) selects every row. → count."""
    m, c = src.shape
    every = mask.shape[0] == 0
    r = 0
    for i in range(m):
        if every or mask[i]:
            s = src[i]
            d = out[r]
            for k in range(c):
                v = s[k]
                d[k] = v if v > 0 else 0
            r += 1
    for i in range(r, out.shape[0]):
        d = out[i]
        for k in range(c):
            d[k] = 0
    return r


def _conv0_tap_relu_py(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c):  # pragma: no cover - compiled below
    """``relu(Σ_t v_t w[t, c] + bias[c])`` for conv0's eight taps (float32, summed in tap order)."""
    a = v0 * w[0, c]
    a += v1 * w[1, c]
    a += v2 * w[2, c]
    a += v3 * w[3, c]
    a += v4 * w[4, c]
    a += v5 * w[5, c]
    a += v6 * w[6, c]
    a += v7 * w[7, c]
    a += bias[c]
    return a if a > 0 else np.float32(0.0)


def _crop_mask_py(want, lo, s, mask):  # pragma: no cover - compiled below
    """``mask[s] = want[s]`` from offset ``lo[s]``: the crop's nodes to infer."""
    mx, my, mz = mask.shape[1], mask.shape[2], mask.shape[3]
    for x in range(mx):
        for y in range(my):
            src = want[s, lo[s, 0] + x, lo[s, 1] + y]
            dst = mask[s, x, y]
            for z in range(mz):
                dst[z] = src[lo[s, 2] + z]


def _conv0_relu_bf16_py(big, k, lo, want, w, bias, out, mask):  # pragma: no cover - compiled below
    """The network's first layer, ``relu(conv0)``, on crops of the feature boxes, in bfloat16.

    big : (S, E, E, E) float32 feature boxes; box ``s``'s crop starts at cell ``k + lo[s]``.
    want : (S, e, e, e) bool, the nodes to infer of each whole box.
    w : (8, C) float32, conv0's bfloat16 weights, taps in (dx, dy, dz) order; bias (C,) float32.
    out : (S, X, Y, Z, C) int16, bfloat16 bits channels-last (X = crop + 6: the crop's
        cells less one); mask : (S, X − 6, Y − 6, Z − 6) bool, the crop of ``want``.

    As oneDNN computes it: inputs rounded to bfloat16, products and sums in float32
    (here in tap order), the result rounded to bfloat16 (to nearest even). One pass
    instead of torch's conversion, oneDNN's convolution (1 input channel: a poor fit
    for AMX) and a ReLU pass.
    """
    ns = out.shape[0]
    X, Y, Z, C = out.shape[1], out.shape[2], out.shape[3], out.shape[4]
    row = np.empty((4, Z + 1), np.float32)
    for s in range(ns):
        x0, y0, z0 = k + lo[s, 0], k + lo[s, 1], k + lo[s, 2]
        for x in range(X):
            for y in range(Y):
                for q in range(4):
                    src = big[s, x0 + x + (q >> 1), y0 + y + (q & 1)]
                    dst = row[q]
                    for z in range(Z + 1):
                        dst[z] = _bf16_to_f32(_f32_to_bf16(src[z0 + z]))
                for z in range(Z):
                    v0, v1 = row[0, z], row[0, z + 1]
                    v2, v3 = row[1, z], row[1, z + 1]
                    v4, v5 = row[2, z], row[2, z + 1]
                    v6, v7 = row[3, z], row[3, z + 1]
                    o = out[s, x, y, z]
                    for c in range(C):
                        o[c] = _f32_to_bf16(_conv0_tap_relu(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c))
        _crop_mask(want, lo, s, mask)
    return out


def _bias_tanh_bf16_py(h, bias, out):  # pragma: no cover - compiled below
    """``out = bf16(tanh(h + bias))``: h, out (n, C) int16 views of bfloat16, bias (C,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        dst = out[t]
        for c in range(C):
            dst[c] = _f32_to_bf16(_tanh32(_bf16_to_f32(src[c]) + bias[c]))
    return out


def _bias_tanh_dot_bf16_py(h, bias, w, b2, out):  # pragma: no cover - compiled below
    """``out = b2 + Σ_c w[c] tanh(h[:, c] + bias[c])``: h (n, C) int16 view of bfloat16, out (n,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        acc = np.float32(0.0)
        for c in range(C):
            acc += w[c] * _tanh32(_bf16_to_f32(src[c]) + bias[c])
        out[t] = acc + b2
    return out


def _conv0_relu_f32_py(big, k, lo, want, w, bias, out, mask):  # pragma: no cover - compiled below
    """:func:`_conv0_relu_bf16_py` in float32: the same crops and layout, ``out`` (S, X, Y, Z, C)
    float32 channels-last; products and sums in float32, in tap order."""
    ns = out.shape[0]
    X, Y, Z, C = out.shape[1], out.shape[2], out.shape[3], out.shape[4]
    for s in range(ns):
        x0, y0, z0 = k + lo[s, 0], k + lo[s, 1], k + lo[s, 2]
        for x in range(X):
            for y in range(Y):
                r0 = big[s, x0 + x, y0 + y]
                r1 = big[s, x0 + x, y0 + y + 1]
                r2 = big[s, x0 + x + 1, y0 + y]
                r3 = big[s, x0 + x + 1, y0 + y + 1]
                for z in range(Z):
                    v0, v1 = r0[z0 + z], r0[z0 + z + 1]
                    v2, v3 = r1[z0 + z], r1[z0 + z + 1]
                    v4, v5 = r2[z0 + z], r2[z0 + z + 1]
                    v6, v7 = r3[z0 + z], r3[z0 + z + 1]
                    o = out[s, x, y, z]
                    for c in range(C):
                        o[c] = _conv0_tap_relu(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c)
        _crop_mask(want, lo, s, mask)
    return out


def _bias_tanh_f32_py(h, bias, out):  # pragma: no cover - compiled below
    """``out = tanh(h + bias)``: h, out (n, C) float32, bias (C,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        dst = out[t]
        for c in range(C):
            dst[c] = _tanh32(src[c] + bias[c])
    return out


def _bias_tanh_dot_f32_py(h, bias, w, b2, out):  # pragma: no cover - compiled below
    """``out = b2 + Σ_c w[c] tanh(h[:, c] + bias[c])``: h (n, C) float32, out (n,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        acc = np.float32(0.0)
        for c in range(C):
            acc += w[c] * _tanh32(src[c] + bias[c])
        out[t] = acc + b2
    return out


if HAVE_NUMBA:
    # error_model="numpy": no zero-division checks, which would keep the loops scalar;
    # "contract": the polynomial's multiply-adds as FMAs (the loops are bound by the
    # number of vector operations: ~0.4× the time)
    _tanh32 = numba.njit(inline="always", error_model="numpy", fastmath={"contract"})(_tanh32_py)
    _bf16_to_f32 = numba.njit(inline="always")(_bf16_to_f32_py)
    _f32_to_bf16 = numba.njit(inline="always")(_f32_to_bf16_py)
    # inlined as numba IR: each caller's fastmath flags apply (FMA in float32, none in bfloat16)
    _conv0_tap_relu = numba.njit(inline="always")(_conv0_tap_relu_py)
    _crop_mask = numba.njit(inline="always")(_crop_mask_py)
    tanh32_array = numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(_tanh32_array_py)
    relu_max_pool = numba.njit(cache=True, nogil=True, error_model="numpy")(_relu_max_pool_py)
    relu_rows = numba.njit(cache=True, nogil=True, error_model="numpy")(_relu_rows_py)
    # no "contract": the products and sums rounded one by one, as in the AMX tiles
    conv0_relu_bf16 = numba.njit(cache=True, nogil=True, error_model="numpy")(_conv0_relu_bf16_py)
    bias_tanh_bf16 = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_bias_tanh_bf16_py)
    # reassociation lets the dot product vectorise (its order is fixed by the build)
    bias_tanh_dot_bf16 = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})(
        _bias_tanh_dot_bf16_py
    )
    conv0_relu_f32 = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_conv0_relu_f32_py)
    bias_tanh_f32 = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_bias_tanh_f32_py)
    bias_tanh_dot_f32 = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})(
        _bias_tanh_dot_f32_py
    )
else:  # pragma: no cover
    tanh32_array = relu_max_pool = relu_rows = conv0_relu_bf16 = bias_tanh_bf16 = bias_tanh_dot_bf16 = None
    conv0_relu_f32 = bias_tanh_f32 = bias_tanh_dot_f32 = None


def _stagger_flags_py(labels, value):  # pragma: no cover - compiled below
    """``out[t, a, b, c]``: whether tile ``t`` has a node ``(x, y, z)`` of parity ``(a, b, c)``
    labelled ``value``. labels (T, E, E, E) int8 → (T, 2, 2, 2) bool (one pass; numpy's
    reduction over the strided parity axes is ~20× slower, measured)."""
    nt, ex, ey, ez = labels.shape
    out = np.zeros((nt, 2, 2, 2), np.bool_)
    for t in numba.prange(nt):
        for x in range(ex):
            for y in range(ey):
                row = labels[t, x, y]
                for z in range(ez):
                    if row[z] == value:
                        out[t, x & 1, y & 1, z & 1] = True
    return out


if HAVE_NUMBA:
    stagger_flags = _serialised(numba.njit(cache=True, nogil=True, parallel=True)(_stagger_flags_py))
else:  # pragma: no cover
    stagger_flags = None
