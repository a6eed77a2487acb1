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

from o3d_fluidsurf.engine.pruning import INFER
from o3d_fluidsurf.structures.blocks import pack_keys, unpack_keys

__all__ = ["Job", "plan_jobs", "crops"]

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
