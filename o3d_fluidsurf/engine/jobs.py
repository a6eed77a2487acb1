"""Job planning: which tiles the network runs on, grouped into regions, cropped and batched.

A reconstruction's inferred nodes lie in tiles of ``tile_nodes³`` coarse nodes. On one
stagger, the tiles with nodes to infer become :class:`Job` s: aligned 2×2×2 blocks of
tiles run as one region where enough of them need the network (the dense form's
7-cell margin is then shared), the rest tile by tile; every box is cropped to the span
of its nodes to infer; boxes of one crop shape share jobs. Measurements behind these
choices: ``docs/performance.md`` ("What was made faster", rows "regions" and "crops").
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from o3d_fluidsurf.engine.features import KERNEL_RADIUS
from o3d_fluidsurf.engine.pruning import INFER
from o3d_fluidsurf.kernels.assembly import stagger_flags as _stagger_flags_compiled
from o3d_fluidsurf.kernels.features import touches
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import BLOCK, pack_keys, unpack_keys

__all__ = ["Job", "plan_jobs", "crops", "feature_blocks", "touch_mask", "stagger_flags"]

#: An aligned 2×2×2 block of tiles runs as one region when at least this many of its
#: tiles need the network (``docs/performance.md``, "What was made faster", row "regions").
BLOCK_MIN_TILES = 4
#: Crops of the boxes are multiples of this many nodes per axis: few shapes (oneDNN
#: builds a primitive per shape), most of the saving.
CROP_QUANTUM = 4


class Job(NamedTuple):
    """S boxes of one crop shape for one network call.

    origins : (S, 3) int64, lowest coarse node of each box's region (tile or 2×2×2 block).
    members : (S, g, g, g) int64, the tiles of each region (−1: absent), g = 1 or 2.
    crop_lo : (S, 3) int64, offset of the crop the network runs on, in nodes of the region.
    crop : (3,) tuple of int, the crop's shape (the same for every box of the job).
    """

    origins: np.ndarray
    members: np.ndarray
    crop_lo: np.ndarray
    crop: tuple[int, int, int]


def crops(infer: np.ndarray, quantum: int = CROP_QUANTUM) -> tuple[np.ndarray, np.ndarray]:
    """Per box, the part of it to run the network on: along each axis the span of the
    nodes to infer, rounded up to a multiple of ``quantum`` (and moved back inside the
    box where the rounding would pass its end). A box with nothing to infer keeps the whole.

    infer : (S, t, t, t) bool (t a multiple of ``quantum``). Returns offsets and shapes,
    (S, 3) int64 each; every node to infer lies in ``lo + [0, shape)``.
    """
    s, t = infer.shape[0], infer.shape[1]
    lo = np.zeros((s, 3), np.int64)
    shape = np.full((s, 3), t, np.int64)
    for axis in range(3):
        other = tuple(a for a in (1, 2, 3) if a != axis + 1)
        line = infer.any(axis=other)  # (S, t)
        has = line.any(axis=1)
        first = np.argmax(line, axis=1)
        last = t - 1 - np.argmax(line[:, ::-1], axis=1)
        size = -(-(last - first + 1) // quantum) * quantum
        lo[has, axis] = np.minimum(first, t - size)[has]
        shape[has, axis] = size[has]
    return lo, shape


def plan_jobs(
    tiles: np.ndarray, todo: np.ndarray, stagger_labels: np.ndarray, tile: int, batch_tiles: int
) -> list[Job]:
    """The jobs of one stagger.

    tiles : (T, 3) int64, tile coordinates; todo : (K,) int64, the tiles with nodes to
    infer on this stagger; stagger_labels : (T, t, t, t) int8, this stagger's occupancy
    labels (the feature rule, applied in the jobs, can only prune more); tile : int,
    coarse nodes per tile edge; batch_tiles : int, about how many tiles' worth of nodes
    one job holds. Regions give the same values as tiles (the dense form is exact).
    """
    t = tile
    jobs: list[Job] = []
    singles = todo
    per_job = max(1, batch_tiles) * t**3  # nodes of one job's boxes before cropping
    if t == 8 and todo.size >= BLOCK_MIN_TILES:
        sup = np.floor_divide(tiles[todo], 2)
        keys, inverse, counts = np.unique(pack_keys(sup), return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        big = counts[inverse] >= BLOCK_MIN_TILES
        if big.any():
            groups = np.flatnonzero(counts >= BLOCK_MIN_TILES)
            slot = np.full(keys.shape[0], -1, np.int64)
            slot[groups] = np.arange(groups.size)
            members = np.full((groups.size, 2, 2, 2), -1, np.int64)
            sub = tiles[todo[big]] - 2 * sup[big]
            members[slot[inverse[big]], sub[:, 0], sub[:, 1], sub[:, 2]] = todo[big]
            origins = unpack_keys(keys[groups]) * (2 * t)
            region = np.zeros((groups.size, 2 * t, 2 * t, 2 * t), np.bool_)
            for i, j, l in itertools.product(range(2), repeat=3):
                m = members[:, i, j, l]
                ok = np.flatnonzero(m >= 0)
                region[ok, i * t : (i + 1) * t, j * t : (j + 1) * t, l * t : (l + 1) * t] = (
                    stagger_labels[m[ok]] == INFER
                )
            lo, shape = crops(region)
            jobs += _batched(origins, members, lo, shape, per_job, batch_tiles)
            singles = todo[~big]
    lo, shape = crops(stagger_labels[singles] == INFER)
    jobs += _batched(tiles[singles] * t, singles[:, None, None, None], lo, shape, per_job, batch_tiles)
    return jobs


def _batched(
    origins: np.ndarray, members: np.ndarray, lo: np.ndarray, shape: np.ndarray, per_job: int, max_boxes: int
) -> list[Job]:
    """Jobs of boxes of one crop shape each, about ``per_job`` nodes of crops per job and
    at most ``max_boxes`` boxes (each job gathers its boxes whole, crop or not)."""
    jobs = []
    for cls in np.unique(shape, axis=0):
        sel = np.flatnonzero((shape == cls).all(axis=1))
        step = max(1, min(int(max_boxes), per_job // int(np.prod(cls))))
        for s in range(0, sel.size, step):
            part = sel[s : s + step]
            jobs.append(Job(origins[part], members[part], lo[part], (int(cls[0]), int(cls[1]), int(cls[2]))))
    return jobs


def feature_blocks(tiles: np.ndarray, tile: int, margin: int) -> np.ndarray:
    """Sorted keys of the feature blocks under the input boxes of ``tiles``: coarse cells
    ``[tile·t − 4 − k, tile·t + tile + 3 + k)`` with ``k = margin`` (the boxes the jobs gather)."""
    t, k = tile, margin
    lo = np.floor_divide(tiles * t - 4 - k, BLOCK)
    hi = np.floor_divide(tiles * t + t + 3 + k - 1, BLOCK)
    span = int((hi - lo).max(initial=0)) + 1
    r = np.arange(span)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    keys: list[np.ndarray] = [np.zeros(0, np.int64)]
    for s in range(0, len(tiles), 8192):
        cand = lo[s : s + 8192, None, :] + rel[None]
        ok = (cand <= hi[s : s + 8192, None, :]).all(axis=-1)
        keys.append(np.unique(pack_keys(cand[ok])))
    return np.unique(np.concatenate(keys))


def touch_mask(u: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Particles whose kernel stencil, on any stagger, meets a block in ``keys``.

    u : (N, 3) float64, particles in cell units; keys : (K,) int64, sorted block keys.
    On stagger ``s ∈ {0, ½}³`` a particle reaches the cells ``floor(u − s − R − ½) + 1 + [0, 2R)``
    (see :func:`o3d_fluidsurf.engine.features.cell_features`); over all staggers that is
    ``[floor(u − R − 1) + 1, floor(u − R − ½) + 2R]`` per axis. Returns (N,) bool.
    """
    lo_off = -KERNEL_RADIUS - 1.0
    hi_off = -KERNEL_RADIUS - 0.5 + (2 * KERNEL_RADIUS - 1)
    if use_compiled():
        return touches(np.ascontiguousarray(u, np.float64), keys, lo_off, hi_off)  # type: ignore[no-any-return]
    return _touch_mask_numpy(u, keys, lo_off, hi_off)


def _touch_mask_numpy(u: np.ndarray, keys: np.ndarray, lo_off: float, hi_off: float) -> np.ndarray:
    """The reference of :func:`touch_mask` (a stencil spans at most 2 blocks per axis)."""
    lo = np.floor_divide(np.floor(u + lo_off).astype(np.int64) + 1, BLOCK)
    hi = np.floor_divide(np.floor(u + hi_off).astype(np.int64) + 1, BLOCK)
    out = np.zeros(len(u), bool)
    for corner in np.ndindex(2, 2, 2):
        b = np.where(np.asarray(corner) == 1, hi, lo)
        out |= np.isin(pack_keys(b), keys)
    return out


def stagger_flags(labels: np.ndarray, value: int) -> np.ndarray:
    """(T, 2, 2, 2) bool: whether tile ``t`` of ``labels`` (T, E, E, E) int8 has a node of
    each parity (stagger) labelled ``value``."""
    if use_compiled():
        return _stagger_flags_compiled(np.ascontiguousarray(labels), np.int8(value))  # type: ignore[no-any-return]
    t, e = labels.shape[0], labels.shape[1]
    return (labels == value).reshape(t, e // 2, 2, e // 2, 2, e // 2, 2).any(axis=(1, 3, 5))  # type: ignore[no-any-return]
