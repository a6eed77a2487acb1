"""Sparse grids of dense 8³ blocks, the storage of every stage.

Features, fine-cell occupancy and the narrow-band SDF all live in a :class:`BlockGrid`:
a set of dense ``B³`` blocks keyed by integer block coordinates (OpenVDB's leaf size,
``B = 8``), never one array over the bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o3d_fluidsurf.kernels.blocks import KEY_BITS, KEY_OFFSET, gather_channel_boxes, gather_channel_boxes_serial
from o3d_fluidsurf.kernels.runtime import use_compiled

__all__ = ["BLOCK", "BlockGrid", "pack_keys", "unpack_keys", "column_min", "column_max", "bounding_box", "linear_index"]

#: Edge of one block in grid points (OpenVDB leaf nodes are 8³ too).
BLOCK = 8

_MASK = (1 << KEY_BITS) - 1
#: Block coordinates must lie in ``[-KEY_LIMIT, KEY_LIMIT)`` on each axis.
KEY_LIMIT = KEY_OFFSET


def column_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of an (N, 3) array, column by column (~4× faster for N ≫ 3: numpy's
    reduction across rows of three is slow, measured)."""
    a = np.asarray(a)
    return np.array([a[:, i].min() for i in range(a.shape[1])], dtype=a.dtype)


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)``, as :func:`column_min`."""
    a = np.asarray(a)
    return np.array([a[:, i].max() for i in range(a.shape[1])], dtype=a.dtype)


def bounding_box(coords: np.ndarray, pad: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Box of (N ≥ 1, 3) int64 ``coords`` widened by ``pad`` on each side → (lo, dims, cells in it)."""
    lo = column_min(coords) - pad
    dims = column_max(coords) + pad + 1 - lo
    return lo.astype(np.int64), dims.astype(np.int64), int(np.prod(dims.astype(np.float64)))


def linear_index(coords: np.ndarray, lo: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Index of each (N, 3) coordinate in the box ``lo + [0, dims)``, z fastest: the order
    of :func:`pack_keys`. (N,) int64."""
    rel = coords - lo
    return (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """Pack ``(M, 3) int64`` coordinates in ``[-2²⁰, 2²⁰)`` into ``(M,) int64`` keys.

    The order of keys is the lexicographic order of ``(x, y, z)``.
    """
    c = np.asarray(coords, dtype=np.int64) + KEY_OFFSET
    return (c[:, 0] << (2 * KEY_BITS)) | (c[:, 1] << KEY_BITS) | c[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`: ``(M,) int64`` → ``(M, 3) int64``."""
    keys = np.asarray(keys, dtype=np.int64)
    out = np.empty((keys.shape[0], 3), dtype=np.int64)
    out[:, 0] = (keys >> (2 * KEY_BITS)) & _MASK
    out[:, 1] = (keys >> KEY_BITS) & _MASK
    out[:, 2] = keys & _MASK
    return out - KEY_OFFSET


@dataclass
class BlockGrid:
    """A sparse grid: dense ``B³`` blocks at integer block coordinates.

    Attributes
    ----------
    keys : (K,) int64, sorted, the packed block coordinates (:func:`pack_keys`).
    data : (K, B, B, B), the values; grid point ``g`` lives in block ``g // B`` at
        local index ``g % B``.
    fill : float, the value of every grid point outside the stored blocks.
    """

    keys: np.ndarray
    data: np.ndarray
    fill: float

    @property
    def block(self) -> int:
        return int(self.data.shape[1])

    @property
    def coords(self) -> np.ndarray:
        """(K, 3) int64 block coordinates."""
        return unpack_keys(self.keys)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.data.nbytes + self.keys.nbytes)

    @classmethod
    def empty(cls, fill: float, dtype: np.dtype | type = np.float32, block: int = BLOCK) -> "BlockGrid":
        return cls(np.zeros(0, np.int64), np.zeros((0, block, block, block), dtype), fill)

    @classmethod
    def from_points(
        cls,
        indices: np.ndarray,
        values: np.ndarray,
        *,
        fill: float,
        dtype: np.dtype | type = np.float32,
        block: int = BLOCK,
    ) -> "BlockGrid":
        """Build from grid points ``indices (M, 3) int64`` holding ``values (M,)``.

        Indices must be unique; every other point of a touched block gets ``fill``.
        """
        indices = np.asarray(indices, dtype=np.int64)
        if indices.shape[0] == 0:
            return cls.empty(fill, dtype, block)
        bcoords = np.floor_divide(indices, block)
        local = indices - bcoords * block
        bkeys = pack_keys(bcoords)
        keys, inverse = np.unique(bkeys, return_inverse=True)
        data = np.full((keys.shape[0], block, block, block), fill, dtype=dtype)
        data[inverse, local[:, 0], local[:, 1], local[:, 2]] = values
        return cls(keys, data, fill)

    @classmethod
    def from_blocks(cls, coords: np.ndarray, data: np.ndarray, *, fill: float) -> "BlockGrid":
        """Build from block coordinates ``(K, 3)`` and their data ``(K, B, B, B)`` (unique coords)."""
        keys = pack_keys(coords)
        order = np.argsort(keys, kind="stable")
        return cls(keys[order], np.ascontiguousarray(data[order]), fill)

    def lookup(self, block_coords: np.ndarray) -> np.ndarray:
        """Index into :attr:`data` of each block coordinate ``(M, 3)``, ``-1`` where absent."""
        q = pack_keys(np.asarray(block_coords, dtype=np.int64).reshape(-1, 3))
        if len(self) == 0:
            return np.full(q.shape[0], -1, dtype=np.int64)
        pos = np.searchsorted(self.keys, q)
        pos_c = np.minimum(pos, len(self) - 1)
        return np.where(self.keys[pos_c] == q, pos_c, -1)

    def values_at(self, indices: np.ndarray) -> np.ndarray:
        """Values at grid points ``indices (M, 3) int64`` → ``(M,)`` (``fill`` outside)."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1, 3)
        b = self.block
        bcoords = np.floor_divide(indices, b)
        local = indices - bcoords * b
        idx = self.lookup(bcoords)
        out = np.full(indices.shape[0], self.fill, dtype=self.data.dtype)
        hit = idx >= 0
        out[hit] = self.data[idx[hit], local[hit, 0], local[hit, 1], local[hit, 2]]
        return out

    def gather_boxes(self, lows: np.ndarray, size: int, *, parallel: bool = True) -> np.ndarray:
        """Dense boxes of the grid → ``(T, size, size, size)``: box ``t`` holds the points
        ``lows[t] + (x, y, z)`` for ``x, y, z`` in ``[0, size)``.

        Parameters
        ----------
        lows : (T, 3) int64, lower corner of each box in grid points.
        size : int, edge of the boxes (in samples).
        parallel : bool, the compiled kernel on all kernel threads (True) or on the
            calling thread only, for callers that already run in parallel threads.

        The compiled kernel (8³ blocks) or the numpy reference, by
        :func:`o3d_fluidsurf.kernels.runtime.use_compiled`; the same values.
        """
        lows = np.asarray(lows, dtype=np.int64).reshape(-1, 3)
        b = self.block
        if use_compiled() and len(self) > 0 and b == 8:
            kernel = gather_channel_boxes if parallel else gather_channel_boxes_serial
            fill = self.data.dtype.type(self.fill)
            # one grid as the single channel of the channel kernel: a view in, a view out
            return kernel(self.keys, self.data[None], fill, np.ascontiguousarray(lows), int(size))[:, 0]  # type: ignore[no-any-return]
        return self._gather_boxes_numpy(lows, size)

    def _gather_boxes_numpy(self, lows: np.ndarray, size: int) -> np.ndarray:
        """The reference of :meth:`gather_boxes` (any block size)."""
        b = self.block
        nb = (size + 2 * b - 2) // b  # blocks per axis that always cover the box
        b0 = np.floor_divide(lows, b)
        offs = lows - b0 * b
        rng = np.arange(nb)
        rel = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
        want = (b0[:, None, :] + rel[None, :, :]).reshape(-1, 3)
        idx = self.lookup(want)
        if len(self) == 0:
            blocks = np.full((idx.shape[0], b, b, b), self.fill, self.data.dtype)
        else:
            # gather, then overwrite the absent ones (no copy of the whole grid per call)
            blocks = self.data[np.maximum(idx, 0)]
            blocks[idx < 0] = self.fill
        blocks = blocks.reshape(lows.shape[0], nb, nb, nb, b, b, b)
        dense = blocks.transpose(0, 1, 4, 2, 5, 3, 6).reshape(lows.shape[0], nb * b, nb * b, nb * b)
        out = np.empty((lows.shape[0], size, size, size), dtype=self.data.dtype)
        for t, (ox, oy, oz) in enumerate(offs):
            out[t] = dense[t, ox : ox + size, oy : oy + size, oz : oz + size]
        return out

    def bounds_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Inclusive lower and exclusive upper grid-point corner of the stored blocks."""
        if len(self) == 0:
            z = np.zeros(3, np.int64)
            return z, z
        c = self.coords
        return c.min(axis=0) * self.block, (c.max(axis=0) + 1) * self.block


def run_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """Starts of the runs of equal values in ``sorted_keys``, and its length at the end:
    run ``i`` is ``[starts[i], starts[i + 1])``. (R + 1,) int64."""
    n = sorted_keys.shape[0]
    heads = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) if n else np.zeros(0, np.int64)
    return np.append(heads, n).astype(np.int64)
