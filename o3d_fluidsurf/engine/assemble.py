"""Assembly: the per-tile values become the sparse level set's 8³ blocks, in key order."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.kernels.assembly import block_flags, label_counts, take_blocks
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid, pack_keys

__all__ = ["Assembled", "assemble"]


class Assembled(NamedTuple):
    """The level set's grid (fill ``+band``), how many blocks it keeps, and the pruned node counts."""

    grid: BlockGrid
    blocks: int
    nodes_inside: int
    nodes_outside: int


def assemble(
    tiles: np.ndarray, values: np.ndarray, labels: np.ndarray, band: float, *, compiled: bool | None = None
) -> Assembled:
    """Keep the blocks of ``values`` with a node below ``+band``.

    tiles : (T, 3) int64, tile coordinates; values : (T, E, E, E) float32, φ per tile node
    (E a multiple of 8); labels : (T, E, E, E) int8, the final pruning labels; band : float;
    compiled : the kernels or the numpy reference (None: the kernels' switch, asked here only).
    """
    edge = values.shape[1]
    per = edge // BLOCK
    r = np.arange(per)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    coords = (tiles[:, None, :] * per + rel[None]).reshape(-1, 3)
    if use_compiled() if compiled is None else compiled:
        return _assemble_compiled(values, labels, band, coords, rel, per)
    return _assemble_numpy(tiles, values, labels, band, coords, per)


def _assemble_compiled(
    values: np.ndarray, labels: np.ndarray, band: float, coords: np.ndarray, rel: np.ndarray, per: int
) -> Assembled:
    # the blocks below +band, straight from the tiles into key order (no copy of every
    # tile, no (T, E, E, E) temporaries: fresh memory costs page faults)
    kept = np.flatnonzero(block_flags(values, np.float32(band)).reshape(-1))
    bkeys = pack_keys(coords[kept])
    order = np.argsort(bkeys, kind="stable")
    sel = kept[order]
    data = take_blocks(values, sel // per**3, rel[sel % per**3])
    n_inside, _, n_outside = (int(v) for v in label_counts(labels))
    return Assembled(BlockGrid(bkeys[order], data, band), int(kept.size), n_inside, n_outside)


def _assemble_numpy(
    tiles: np.ndarray, values: np.ndarray, labels: np.ndarray, band: float, coords: np.ndarray, per: int
) -> Assembled:
    """The reference of :func:`_assemble_compiled`."""
    blocks = values.reshape(len(tiles), per, BLOCK, per, BLOCK, per, BLOCK).transpose(0, 1, 3, 5, 2, 4, 6)
    blocks = blocks.reshape(-1, BLOCK, BLOCK, BLOCK)
    kept = np.flatnonzero((blocks < band).any(axis=(1, 2, 3)))
    bkeys = pack_keys(coords[kept])
    order = np.argsort(bkeys, kind="stable")
    data = blocks[kept[order]]  # one gather of the kept blocks in key order
    n_inside = int((labels == pruning.INSIDE).sum())
    n_outside = int((labels == pruning.OUTSIDE).sum())
    return Assembled(BlockGrid(bkeys[order], data, band), int(kept.size), n_inside, n_outside)
