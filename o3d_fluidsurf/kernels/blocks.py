"""The block grid's key layout and its compiled box gather (:class:`o3d_fluidsurf.structures.blocks.BlockGrid`)."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.runtime import njit, prange, serial_twin, serialised

#: Block keys pack three coordinates of ``KEY_BITS`` bits each, offset to be non-negative
#: (``structures.blocks.pack_keys``; the kernels use :func:`pack_key`). Defined here once.
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)


def _pack_key_py(x, y, z):  # pragma: no cover - compiled below
    """The block key of coordinates ``(x, y, z)``, as ``structures.blocks.pack_keys`` packs them."""
    return (((x + KEY_OFFSET) << (2 * KEY_BITS)) | ((y + KEY_OFFSET) << KEY_BITS)) | (z + KEY_OFFSET)


#: Inlined into the kernels that look blocks up by key.
pack_key = njit(inline="always")(_pack_key_py)


def _gather_channel_boxes_py(keys, data, fill, lows, size):  # pragma: no cover - compiled below
    """Dense boxes ``[lows[t], lows[t] + size)³`` of ``C`` grids of 8³ blocks that share
    ``keys``, as channels of one box; ``fill`` where a block is absent.

    data : (C, K, 8, 8, 8), channel ``ch``'s blocks ``data[ch]`` (a view of the features of
    all staggers serves: no copy per channel; one grid is ``data[None]``). Returns
    (T, C, size, size, size); each block is looked up once for all channels.
    """
    nt = lows.shape[0]
    nc = data.shape[0]
    out = np.empty((nt, nc, size, size, size), data.dtype)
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
                    for ch in range(nc):
                        for x in range(x0, x1):
                            for y in range(y0, y1):
                                for z in range(z0, z1):
                                    out[t, ch, x - lx, y - ly, z - lz] = (
                                        data[ch, pos, x & 7, y & 7, z & 7] if hit else fill
                                    )
    return out


gather_channel_boxes = serialised(njit(cache=True, nogil=True, parallel=True)(_gather_channel_boxes_py))
gather_channel_boxes_serial = njit(cache=True, nogil=True)(serial_twin(_gather_channel_boxes_py))
