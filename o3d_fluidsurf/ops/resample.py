"""Resampling a level set to half its spacing by tricubic interpolation (issue #24, item 4).

The baseline with no training for the one-pass network: reconstruct on the coarse
lattice only (``ReconstructionParams(doubling=False)``, ``h = Δx``) and resample to
``h = Δx/2``, the output lattice of doubling
(:data:`o3d_fluidsurf.baselines.METHODS` ``"ours_tricubic"``).

Fine node ``F`` lies at coarse position ``F/2``. Along each axis, an even fine node
``2i`` takes the coarse value ``c[i]``; an odd one ``2i + 1`` the cubic through the four
nearest coarse nodes, evaluated half way:

    f[2i + 1] = (−c[i − 1] + 9 c[i] + 9 c[i + 1] − c[i + 2]) / 16

(the 4-point Lagrange cubic at the midpoint, which is also Catmull–Rom's / Keys'
``a = −½`` cubic convolution there). The three axes are applied in turn (tensor
product): the result interpolates the coarse values and is exact on every polynomial of
degree ≤ 3 in each coordinate (tested). It is computed in float64, stored in float32
and clamped to ``±band``.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from o3d_fluidsurf.errors import InputTypeError
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid, pack_keys
from o3d_fluidsurf.structures.level_set import LevelSet

__all__ = ["upsample_tricubic", "MIDPOINT_WEIGHTS"]

#: The cubic's weights of ``c[i − 1], c[i], c[i + 1], c[i + 2]`` at ``i + ½``.
MIDPOINT_WEIGHTS = (-1.0 / 16.0, 9.0 / 16.0, 9.0 / 16.0, -1.0 / 16.0)

AnyLevelSet = TypeVar("AnyLevelSet", bound=LevelSet)


def _double_axis(c: np.ndarray, axis: int) -> np.ndarray:
    """One axis of the resampling: ``axis`` of length ``n + 3`` (coarse nodes ``−1 … n + 1``)
    → ``2n`` fine nodes ``0 … 2n − 1`` (float64)."""
    c = np.moveaxis(c, axis, -1)
    n = c.shape[-1] - 3
    out = np.empty(c.shape[:-1] + (2 * n,), np.float64)
    w0, w1, w2, w3 = MIDPOINT_WEIGHTS
    out[..., 0::2] = c[..., 1 : n + 1]
    out[..., 1::2] = w0 * c[..., 0:n] + w1 * c[..., 1 : n + 1] + w2 * c[..., 2 : n + 2] + w3 * c[..., 3 : n + 3]
    return np.moveaxis(out, -1, axis)


def upsample_tricubic(level: AnyLevelSet, *, chunk: int = 4096) -> AnyLevelSet:
    """``level`` resampled to half its spacing by tricubic interpolation (see the module docstring).

    Parameters
    ----------
    level : LevelSet (or FluidSurface), spacing ``h``, 8³ blocks of float32 φ.
    chunk : int, coarse blocks resampled at once (memory: ~60 KB per block).

    Returns
    -------
    The same type, spacing ``h/2``, ``origin_index`` doubled (fine node ``2N`` is coarse
    node ``N``), the same band and a copy of ``stats`` with ``"upsampled": "tricubic"``.
    Every coarse block gives its 2×2×2 fine blocks (those with a value below ``+band``
    are kept); nodes outside the stored blocks are ``+band`` as before (the stencil
    reads them as such).
    """
    if not isinstance(level, LevelSet):
        raise InputTypeError(f"level must be a LevelSet, got {type(level).__name__}")
    grid, band = level.grid, float(level.band)
    if grid.block != BLOCK:
        raise InputTypeError(f"level's grid must have {BLOCK}³ blocks, got {grid.block}³")
    coords = grid.coords
    sub = np.stack(np.meshgrid(*([np.arange(2)] * 3), indexing="ij"), axis=-1).reshape(-1, 3)
    keys, data = [], []
    for s in range(0, len(coords), max(1, int(chunk))):
        part = coords[s : s + chunk]
        boxes = grid.gather_boxes(part * BLOCK - 1, BLOCK + 3).astype(np.float64)  # coarse −1 … 9
        fine = _double_axis(_double_axis(_double_axis(boxes, 1), 2), 3)  # (k, 16, 16, 16)
        fine = np.clip(fine, -band, band).astype(np.float32)
        blocks = fine.reshape(-1, 2, BLOCK, 2, BLOCK, 2, BLOCK).transpose(0, 1, 3, 5, 2, 4, 6)
        blocks = blocks.reshape(-1, BLOCK, BLOCK, BLOCK)
        fine_coords = (2 * part[:, None, :] + sub[None]).reshape(-1, 3)
        kept = (blocks < np.float32(band)).any(axis=(1, 2, 3))
        keys.append(pack_keys(fine_coords[kept]))
        data.append(blocks[kept])
    all_keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    all_data = np.concatenate(data) if data else np.zeros((0, BLOCK, BLOCK, BLOCK), np.float32)
    order = np.argsort(all_keys, kind="stable")
    out = BlockGrid(all_keys[order], np.ascontiguousarray(all_data[order]), grid.fill)
    stats = dict(level.stats)
    stats["upsampled"] = "tricubic"
    return type(level)(out, level.voxel_size / 2, 2 * level.origin_index, band, stats)
