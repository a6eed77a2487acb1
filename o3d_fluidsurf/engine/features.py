"""The features stage: cell features ``m_c`` (docs/method.md §3) in sparse blocks.

Everything here works in *cell units*: positions are divided by ``Δx`` and taken
relative to a world-aligned origin. ``m_c`` is a ratio of two kernel sums, so the
kernel's ``1/Δx³`` normalisation cancels and the features do not depend on the unit.

The absolute-density channel of issue #25, ``rho_R1.5``: ``ρ_c·Δx³ = Σ_p W(|x_c − u_p|, R')``
with the smaller support ``R' = 1.5Δx`` (:data:`DENSITY_RADIUS`) and *not* divided by
``ρ_p``. In cell units it is the particle number density in particles per cell: deep
inside fluid sampled uniformly at ``n`` particles per cell it is ``≈ n`` (it scales
linearly with the density, where ``m_c`` stays ≈ 1), at an isolated particle's own
position ``W(0, R') = 315/(64π·1.5³) ≈ 0.464``, and 0 farther than ``R'`` from every
particle. Along a line of particles it tells a 2Δx spacing from a 1.5Δx one, which
``m_c`` cannot (training/MODEL_CARD.md, issue #25's ablation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.kernels.blocks import gather_channel_boxes, gather_channel_boxes_serial
from o3d_fluidsurf.kernels.features import splat_fine
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import BlockGrid, pack_keys, run_starts, unpack_keys

__all__ = [
    "KERNEL_RADIUS",
    "poly6",
    "cell_features",
    "stagger_features",
    "StaggeredFeatures",
    "FINE_BLOCK",
    "DENSITY_RADIUS",
]

#: Fine-lattice points per axis of one 8³ coarse block of all eight staggers.
FINE_BLOCK = 16

#: Kernel support ``R`` in units of Δx (docs/method.md §3). The network is trained for this value.
KERNEL_RADIUS = 3.0

# Cell offsets a particle can reach: centres (c + ½) within R of u need
# c ∈ (u − R − ½, u + R − ½), i.e. 2R = 6 integers from floor(u − R − ½) + 1.
_REACH = int(2 * KERNEL_RADIUS)


def _stencil(reach: int) -> np.ndarray:
    """(reach³, 3) int64: the cell offsets ``[0, reach)³``."""
    return np.stack(np.meshgrid(*(np.arange(reach),) * 3, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.int64)


_STENCIL = _stencil(_REACH)

#: Support ``R'`` (Δx) of the absolute-density channel ``rho_R1.5`` (issue #25; see the module docstring).
DENSITY_RADIUS = 1.5

#: Particles per batch when splatting (bounds the (P, 216) temporaries to ~100 MB).
_SPLAT_CHUNK = 16_384


def poly6(r2: np.ndarray, radius: float = KERNEL_RADIUS) -> np.ndarray:
    """Poly6 kernel ``W(r, R) = 315/(64 π R⁹) (R² − r²)³`` for ``r < R``, else 0.

    Parameters
    ----------
    r2 : array of float64, squared distances ``r²``.
    radius : float, support ``R`` (same unit as ``r``).

    Returns
    -------
    W : array like ``r2``; integrates to 1 over R³.
    """
    r2 = np.asarray(r2, dtype=np.float64)
    R2 = radius * radius
    c = 315.0 / (64.0 * math.pi * radius**9)
    d = np.maximum(R2 - r2, 0.0)
    return c * d * d * d


def _compiled(choice: bool | None) -> bool:
    """The features stage's one backend choice: ``choice``, or the kernels' switch when None."""
    return use_compiled() if choice is None else choice


def cell_features(
    u: np.ndarray, inv_rho: np.ndarray, *, blocks: np.ndarray | None = None, compiled: bool | None = None
) -> BlockGrid:
    """Splat particles into the sparse feature grid ``m_c = Σ_p W(|x_c − u_p|) / ρ_p``.

    Cell ``c`` has its centre at ``c + ½`` (cell units, relative to the origin that
    ``u`` is taken from; a stagger is applied by shifting ``u``).

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    inv_rho : (N,) float64, ``1 / ρ_p`` (may be 0 for particles that reach no block
        of ``blocks``).
    blocks : (K, 3) int64 block coordinates or None. Only these 8³ blocks are
        computed (exactly: every particle that reaches them is summed); None: every
        block within R of a particle.

    Returns
    -------
    features : BlockGrid of float32 8³ blocks, fill 0; with ``blocks=None`` it holds
        every cell within R of a particle (and only blocks touching one), else the
        blocks asked for (all of them, zeros included).

    ``compiled``: the compiled splat or the numpy reference (None: the kernels' switch).
    """
    if _compiled(compiled):
        return _cell_features_compiled(u, inv_rho, blocks)
    return _cell_features_numpy(u, inv_rho, blocks)


def _cell_features_numpy(
    u: np.ndarray, inv_rho: np.ndarray, blocks: np.ndarray | None, radius: float = KERNEL_RADIUS
) -> BlockGrid:
    """The reference of :func:`cell_features`: a vectorised numpy splat (the same values up to summation order).

    ``radius``: the kernel's support (cells); :data:`DENSITY_RADIUS` with ``inv_rho`` all ones
    is the reference of the ``rho_R1.5`` channel."""
    keys_parts: list[np.ndarray] = []
    sums_parts: list[np.ndarray] = []
    reach = math.ceil(2 * radius)
    stencil = _STENCIL if reach == _REACH else _stencil(reach)
    base_all = np.floor(u - (radius + 0.5)).astype(np.int64) + 1
    # Spatially sorted batches touch compact sets of cells, so per-batch sums shrink.
    order = np.argsort(pack_keys(np.floor_divide(base_all, 8)), kind="stable")
    for start in range(0, u.shape[0], _SPLAT_CHUNK):
        sel = order[start : start + _SPLAT_CHUNK]
        cells = base_all[sel][:, None, :] + stencil[None, :, :]
        d = (cells + 0.5) - u[sel][:, None, :]
        w = poly6((d * d).sum(axis=-1), radius) * inv_rho[sel][:, None]
        live = w > 0.0
        k = pack_keys(cells[live])
        uk, inv = np.unique(k, return_inverse=True)
        keys_parts.append(uk)
        sums_parts.append(np.bincount(inv, weights=w[live]))
    keys = np.concatenate(keys_parts) if keys_parts else np.zeros(0, np.int64)
    sums = np.concatenate(sums_parts) if sums_parts else np.zeros(0)
    uk, inv = np.unique(keys, return_inverse=True)
    total = np.bincount(inv, weights=sums)
    grid = BlockGrid.from_points(unpack_keys(uk), total, fill=0.0, dtype=np.float32)
    if blocks is None:
        return grid
    want = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    idx = grid.lookup(unpack_keys(want))
    data = np.zeros((want.shape[0], 8, 8, 8), np.float32)
    data[idx >= 0] = grid.data[idx[idx >= 0]]
    return BlockGrid(want, data, 0.0)


def _cell_features_compiled(u: np.ndarray, inv_rho: np.ndarray, blocks: np.ndarray | None) -> BlockGrid:
    from o3d_fluidsurf.kernels.features import splat

    if u.shape[0] == 0 and blocks is None:
        return BlockGrid.empty(0.0)
    base = np.floor(u - (KERNEL_RADIUS + 0.5)).astype(np.int64) + 1
    start_blocks = np.floor_divide(base, 8)
    if blocks is None:
        # A particle's 6-cell stencil starts in block b = floor(base/8) and spans b or
        # b+1 per axis: the unique start blocks, each with its 8 neighbours, cover every
        # touched block (a few untouched ones are dropped below).
        starts = unpack_keys(np.unique(pack_keys(start_blocks)))
        corners = np.array(list(np.ndindex(2, 2, 2)), np.int64)
        keys = np.unique(pack_keys((starts[:, None, :] + corners[None]).reshape(-1, 3)))
    else:
        keys = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    data = np.zeros((keys.shape[0], 8, 8, 8), np.float64)
    if u.shape[0]:
        sx = start_blocks[:, 0]
        order = np.argsort(sx, kind="stable")
        lo = int(sx.min())
        slab_starts = np.searchsorted(sx[order], np.arange(lo, int(sx.max()) + 2)).astype(np.int64)
        splat(
            np.ascontiguousarray(u, np.float64),
            np.ascontiguousarray(inv_rho, np.float64),
            keys,
            data,
            KERNEL_RADIUS,
            slab_starts,
            order,
        )
    if blocks is None:
        live = data.reshape(len(keys), -1).any(axis=1)
        return BlockGrid(keys[live], data[live].astype(np.float32), 0.0)
    return BlockGrid(keys, data.astype(np.float32), 0.0)


@dataclass(frozen=True)
class StaggeredFeatures:
    """The cell features of all eight staggers (docs/method.md §5), block by block.

    Attributes
    ----------
    keys : (K,) int64, sorted packed coordinates (:func:`~o3d_fluidsurf.structures.blocks.pack_keys`)
        of 8³ blocks of coarse cells.
    data : (2, 2, 2, K, 8, 8, 8) float32, ``data[a, b, c, k]`` the features of block
        ``keys[k]`` on stagger ``(a, b, c)``: each stagger's blocks are contiguous.
    fill : float, the features of every cell outside the stored blocks (0).
    density : None, or (2, 2, 2, K, 8, 8, 8) float32: the absolute-density channel
        ``rho_R1.5`` of every stagger (issue #25; the module docstring), laid out as ``data``.
    """

    keys: np.ndarray
    data: np.ndarray
    fill: float = 0.0
    density: np.ndarray | None = None

    @property
    def channels(self) -> int:
        """Channels of :meth:`gather_channels`: 8 (``m_c`` of each stagger), 16 with ``density``."""
        return 8 if self.density is None else 16

    def _by_channel(self) -> np.ndarray:
        """(channels, K, 8, 8, 8): ``data``'s staggers, then ``density``'s; a view when the two
        are the halves of one buffer (as :func:`stagger_features` makes them), else a copy."""
        first = self.data.reshape((8,) + self.data.shape[3:])
        if self.density is None:
            return first
        second = self.density.reshape(first.shape)
        if (
            first.flags.c_contiguous
            and second.flags.c_contiguous
            and first.dtype == second.dtype
            and second.ctypes.data == first.ctypes.data + first.nbytes
        ):
            return np.lib.stride_tricks.as_strided(
                first, (16,) + first.shape[1:], (first.nbytes // 8,) + first.strides[1:]
            )
        return np.concatenate([first, second])

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @property
    def coords(self) -> np.ndarray:
        """(K, 3) int64 block coordinates."""
        return unpack_keys(self.keys)

    def stagger(self, abc: tuple[int, int, int]) -> BlockGrid:
        """The features of stagger ``abc`` ∈ {0, 1}³ as a grid of 8³ blocks (a view, no copy)."""
        a, b, c = (int(v) for v in abc)
        if not all(v in (0, 1) for v in (a, b, c)):
            raise InputError(f"abc must be a stagger in {{0, 1}}³, got {abc!r}")
        return BlockGrid(self.keys, self.data[a, b, c], self.fill)

    def gather_channels(
        self, lows: np.ndarray, size: int, *, parallel: bool = True, compiled: bool | None = None
    ) -> np.ndarray:
        """Every stagger's box as one channel: what a one-pass network reads (issue #24).

        Parameters
        ----------
        lows : (T, 3) int64, each box's lowest cell (the same cells on every stagger);
        size : int, cells per axis. parallel : the kernel on all kernel threads or the
        calling one; compiled : as in :func:`cell_features`.

        Returns
        -------
        (T, C, size, size, size) float32, C = :attr:`channels`: channel ``4a + 2b + c`` is, bit
        for bit, ``self.stagger((a, b, c)).gather_boxes(lows, size)``, the box the staggered path
        gives stagger ``(a, b, c)``; with ``density``, channel ``8 + 4a + 2b + c`` is that
        stagger's ``rho_R1.5`` box. The compiled kernel reads the staggers' blocks through one
        view of ``data`` (no copy per stagger) and looks each block up once.
        """
        lows = np.ascontiguousarray(np.asarray(lows, np.int64).reshape(-1, 3))
        size = int(size)
        if size < 1:
            raise InputError(f"size must be a positive number of cells, got {size}")
        if _compiled(compiled) and len(self) > 0:
            kernel = gather_channel_boxes if parallel else gather_channel_boxes_serial
            return kernel(self.keys, self._by_channel(), np.float32(self.fill), lows, size)  # type: ignore[no-any-return]
        out = np.empty((lows.shape[0], self.channels, size, size, size), np.float32)
        for k in range(8):
            abc = (k >> 2, (k >> 1) & 1, k & 1)
            out[:, k] = self.stagger(abc).gather_boxes(lows, size, parallel=parallel)
            if self.density is not None:
                grid = BlockGrid(self.keys, self.density[abc], self.fill)
                out[:, 8 + k] = grid.gather_boxes(lows, size, parallel=parallel)
        return out


def stagger_features(
    u: np.ndarray,
    inv_rho: np.ndarray,
    *,
    blocks: np.ndarray | None = None,
    compiled: bool | None = None,
    density: bool = False,
) -> StaggeredFeatures:
    """The features of all eight staggers (docs/method.md §5) in one pass over the particles.

    Stagger ``(a, b, c)`` holds :func:`cell_features` of the particles shifted by
    ``−(a, b, c)/2`` cells: its cell ``c`` is centred at ``c + ½ + (a, b, c)/2``.

    Parameters
    ----------
    u : (N, 3) float64, particle positions in cell units.
    inv_rho : (N,) float64, ``1 / ρ_p`` (0 for particles that need not be summed).
    blocks : (K, 3) int64 or None, coordinates of the 8³ coarse blocks to compute (on
        every stagger). None: every block within reach of a particle.
    density : also the ``rho_R1.5`` channel of every stagger (issue #25), in the same splat
        over the particles (the compiled kernel; the reference splats it separately). The
        particles with ``inv_rho == 0`` are left out of it too. ``m_c`` is bit for bit the
        same with and without it.

    Returns
    -------
    StaggeredFeatures with the blocks asked for (all of them, zeros included) or, with
    ``blocks=None``, the blocks non-zero on some stagger. ``compiled`` as in :func:`cell_features`.
    """
    u = np.asarray(u, np.float64)
    inv_rho = np.asarray(inv_rho, np.float64)
    live = inv_rho > 0.0
    g = 2.0 * u[live] - 1.0  # the fine frame: point G at G + 1 half-cells
    if blocks is None:
        if g.shape[0] == 0:
            empty = np.zeros((2, 2, 2, 0, 8, 8, 8), np.float32)
            return StaggeredFeatures(np.zeros(0, np.int64), empty, density=empty.copy() if density else None)
        starts = unpack_keys(np.unique(pack_keys(np.floor_divide(np.floor(g).astype(np.int64), FINE_BLOCK))))
        around = np.array(list(np.ndindex(3, 3, 3)), np.int64) - 1
        keys = np.unique(pack_keys((starts[:, None, :] + around[None]).reshape(-1, 3)))
    else:
        keys = np.unique(pack_keys(np.asarray(blocks, np.int64).reshape(-1, 3)))
    if _compiled(compiled):
        both = _stagger_splat_compiled(g, inv_rho[live], keys, density)
    else:  # the reference: eight numpy splats per channel, one per stagger
        both = np.zeros((2 if density else 1, 2, 2, 2, keys.shape[0], 8, 8, 8), np.float32)
        ones = live.astype(np.float64)
        for abc in np.ndindex(2, 2, 2):
            shifted = u - 0.5 * np.asarray(abc, np.float64)
            both[(0, *abc)] = _cell_features_numpy(shifted, inv_rho, unpack_keys(keys)).data
            if density:
                both[(1, *abc)] = _cell_features_numpy(shifted, ones, unpack_keys(keys), DENSITY_RADIUS).data
    if blocks is None:
        nonzero = both[0].reshape(8, len(keys), -1).any(axis=(0, 2))
        both = np.ascontiguousarray(both[:, :, :, :, nonzero])
        keys = keys[nonzero]
    return StaggeredFeatures(keys, both[0], density=both[1] if density else None)


def _stagger_splat_compiled(g: np.ndarray, inv_rho: np.ndarray, keys: np.ndarray, density: bool) -> np.ndarray:
    """All eight staggers' blocks ``keys`` in one compiled splat on the fine lattice.

    g : (N, 3) float64, particles in half-cells (fine frame); inv_rho : (N,) float64 > 0.
    Returns (F, 2, 2, 2, K, 8, 8, 8) float32: ``[0]`` m_c, ``[1]`` (``density``: F = 2) rho_R1.5.
    """
    pkeys_all = pack_keys(np.floor_divide(np.floor(g).astype(np.int64), FINE_BLOCK))
    order = np.argsort(pkeys_all, kind="stable")
    pk = pkeys_all[order]
    pstarts = run_starts(pk)
    radius = 2.0 * KERNEL_RADIUS  # in half-cells
    # W in cell units: (R² − r²)³ = ((2R)² − (2r)²)³ / 64
    w = inv_rho[order] * (315.0 / (64.0 * math.pi * KERNEL_RADIUS**9) / 64.0)
    w2 = 315.0 / (64.0 * math.pi * DENSITY_RADIUS**9) / 64.0
    radius2 = 2.0 * DENSITY_RADIUS if density else 0.0
    return splat_fine(  # type: ignore[no-any-return]
        np.ascontiguousarray(g[order]), np.ascontiguousarray(w), pk[pstarts[:-1]], pstarts, keys, radius, w2, radius2
    )
