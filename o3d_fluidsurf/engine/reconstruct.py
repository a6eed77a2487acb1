"""The entry point: particles → narrow-band SDF (stages 1–7 in order)."""

from __future__ import annotations

import functools
import itertools
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch

from o3d_fluidsurf._types import Device
from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.engine.features import KERNEL_RADIUS, cell_features, particle_density, stagger_features
from o3d_fluidsurf.errors import InputTypeError, MemoryBudgetError
from o3d_fluidsurf.kernels.memory import small_pages as _small_pages
from o3d_fluidsurf.kernels.runtime import HAVE_NUMBA, kernel_threads, set_thread_count, thread_count
from o3d_fluidsurf.model.checkpoints import load_model
from o3d_fluidsurf.model.inference import prepare_model, resolve_device, resolve_precision, run_dense, torch_threads
from o3d_fluidsurf.model.network import SHRINK, FluidSDFNet, dense_macs, head_rows
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BLOCK, KEY_LIMIT, BlockGrid, column_max, column_min, pack_keys, unpack_keys
from o3d_fluidsurf.structures.particles import (
    as_positions,
    check_voxel_size,
    crop_to_aabb,
    grid_origin,
    suggest_voxel_size,
)
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["reconstruct", "estimate_memory"]

# Peak bytes of the fixed-size temporaries, an upper estimate (not a measurement): the
# numpy splat's batches (16384 × 216 × ~100 B) and one neighbour batch.
_FIXED_BYTES = 600 * 1024**2
# Aligned 2×2×2 blocks of tiles with at least this many needing the network run as one
# region of 16³ nodes, cropped to its nodes to infer (see _crops). Even uncropped, the
# region's box of 23³ cells is smaller than four tiles' boxes of 15³ (12,167 against
# 13,500 cells), and a node in it costs 0.49–0.65× one in a tile (pipelines/bench_regions.py).
# At 1 M particles 4 instead of 6 took 4 % fewer FLOPs and ~8 % less inference time
# (three alternating runs each: 3.65, 3.45, 3.40 s against 3.79, 3.90, 3.78 s); 1 and 2
# were no better, and can run two diagonal tiles in a box 1.8× theirs.
_BLOCK_MIN_TILES = 4
# Margin (fine cells) beyond a node's window within which particles still feed its
# features: the kernel radius R = 3Δx = 6 fine cells.
_FEATURE_REACH_FINE = int(2 * KERNEL_RADIUS)


def estimate_memory(
    n_particles: int, n_tiles: int, params: ReconstructionParams, feature_blocks: int | None = None
) -> int:
    """Upper estimate (bytes) of the peak memory of a reconstruction.

    Counts the per-tile buffers (output values, labels, counts), the feature grid,
    per-particle arrays and fixed temporaries. The feature grid holds all eight
    staggers at once (16³ floats per 8³ block of cells) with doubling: given the
    number of its blocks (``feature_blocks``, known once pruning is done) it is counted
    exactly; before that, as one stagger's input boxes per tile, which underestimates
    scattered particles: :func:`reconstruct` checks the budget again with the count.
    """
    t = params.tile_nodes
    fine = 2 * t if params.doubling else t
    per_tile = fine**3 * (4 + 1) + (2 * t) ** 3 * 4
    if feature_blocks is None:
        features = n_tiles * (t + SHRINK + BLOCK) ** 3 * 4 * 2
    else:
        features = int(feature_blocks) * (2 * BLOCK if params.doubling else BLOCK) ** 3 * 4
    per_particle = 3 * 8 * 6 + 8 * 4
    return int(n_tiles * per_tile + features + n_particles * per_particle + _FIXED_BYTES)


def reconstruct(
    points: Any,
    voxel_size: float | None = None,
    *,
    params: ReconstructionParams | None = None,
    model: FluidSDFNet | str | os.PathLike[str] | None = None,
    device: Device = "auto",
    threads: int | None = None,
    progress: bool = False,
) -> FluidSurface:
    """Reconstruct the fluid surface of particles as a narrow-band SDF.

    Parameters
    ----------
    points : open3d.geometry.PointCloud, open3d.t.geometry.PointCloud or (N, 3) array
        Particle positions sampling the fluid volume.
    voxel_size : float or None, absolute length
        Feature cell size ``Δx``. None: :func:`suggest_voxel_size` (~2 particles/cell).
    params : ReconstructionParams or None (defaults).
    model : FluidSDFNet, path to a model file, or None for the shipped model.
    device : "auto", "cpu" or "cuda".
    threads : int or None, CPU threads for the network (None: torch's default).
    progress : bool, show a progress bar over the stages (tqdm, on stderr).

    Returns
    -------
    FluidSurface
        φ on nodes of spacing ``h = Δx/2`` (``Δx`` without doubling), with ``stats``
        holding timings (s) per stage and node counts.
    """
    t_start = time.perf_counter()
    params = ReconstructionParams() if params is None else params
    if not isinstance(params, ReconstructionParams):
        raise InputTypeError(f"params must be a ReconstructionParams, got {type(params).__name__}")
    dropped = 0  # particles outside params.particle_aabb, dropped before anything else
    if params.particle_aabb is not None:
        points, dropped = crop_to_aabb(points, *params.particle_aabb)
    positions = as_positions(points)
    dx = suggest_voxel_size(positions) if voxel_size is None else check_voxel_size(voxel_size)
    torch_device = resolve_device(device)
    precision = resolve_precision(params.precision, torch_device)
    # The network's batches are small (~10 ms each): on the CPU they run one per thread,
    # each op on one core, instead of every op split over all cores, which keeps the
    # cores busy between ops and does not stall when another process takes a core.
    workers = (threads or torch.get_num_threads()) if torch_device.type == "cpu" else 1
    with torch_threads(threads), kernel_threads(threads), _small_pages():
        net = prepare_model(load_model(model), precision, torch_device)
        rec = _Reconstruction(positions, dx, params, net, torch_device, precision, progress, t_start)
        if workers <= 1:
            surface = rec.run()
            surface.stats["particles_dropped"] = dropped
            return surface
        # numba's thread count is per thread: the workers inherit the caller's limit here
        limit = thread_count()
        with (
            torch_threads(1),
            ThreadPoolExecutor(
                workers, thread_name_prefix="o3d_fluidsurf", initializer=set_thread_count, initargs=(limit,)
            ) as pool,
        ):
            rec.pool = pool
            surface = rec.run()
            surface.stats["particles_dropped"] = dropped
            return surface


def _touch_mask(u: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Particles whose kernel stencil, on any stagger, meets a block in ``keys``.

    On stagger ``s ∈ {0, ½}³`` a particle reaches the cells ``floor(u − s − R − ½) + 1 + [0, 2R)``
    (see :func:`o3d_fluidsurf.engine.features.cell_features`); over all staggers that is
    ``[floor(u − R − 1) + 1, floor(u − R − ½) + 2R]`` per axis.
    """
    from o3d_fluidsurf.kernels.features import touches
    from o3d_fluidsurf.kernels.runtime import HAVE_NUMBA

    lo_off = -KERNEL_RADIUS - 1.0
    hi_off = -KERNEL_RADIUS - 0.5 + (2 * KERNEL_RADIUS - 1)
    if HAVE_NUMBA:
        return touches(np.ascontiguousarray(u, np.float64), keys, lo_off, hi_off)
    lo = np.floor_divide(np.floor(u + lo_off).astype(np.int64) + 1, BLOCK)  # pragma: no cover
    hi = np.floor_divide(np.floor(u + hi_off).astype(np.int64) + 1, BLOCK)  # pragma: no cover
    out = np.zeros(len(u), bool)  # pragma: no cover
    for corner in np.ndindex(2, 2, 2):  # pragma: no cover - spans ≤ 2 blocks per axis
        b = np.where(np.asarray(corner) == 1, hi, lo)
        out |= np.isin(pack_keys(b), keys)
    return out


def _stagger_flags(labels: np.ndarray, value: int) -> np.ndarray:
    """(T, 2, 2, 2) bool: whether tile ``t`` of ``labels`` (T, E, E, E) has a node of each
    parity (stagger) labelled ``value``: compiled, or numpy (the reference)."""
    from o3d_fluidsurf.kernels.assembly import stagger_flags
    from o3d_fluidsurf.kernels.runtime import HAVE_NUMBA

    if HAVE_NUMBA:
        return stagger_flags(np.ascontiguousarray(labels), np.int8(value))
    t, e = labels.shape[0], labels.shape[1]
    return (labels == value).reshape(t, e // 2, 2, e // 2, 2, e // 2, 2).any(axis=(1, 3, 5))


#: Crops of the boxes the network runs on are multiples of this many nodes per axis: a
#: few shapes (oneDNN builds a primitive per shape), most of the saving.
_CROP_QUANTUM = 4


def _crops(infer: np.ndarray, quantum: int = _CROP_QUANTUM) -> tuple[np.ndarray, np.ndarray]:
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


class _Reconstruction:
    """One run of the pipeline; keeps the per-stage timings."""

    def __init__(self, positions, dx, params, net, device, precision, progress, t_start):
        self.positions = positions
        self.precision = precision
        self.dx = dx
        self.params = params
        self.net = net
        self.device = device
        self.timings: dict[str, float] = {}
        self.pool: ThreadPoolExecutor | None = None  # runs the network's batches, when set
        # the per-job label gather and store compiled (numba) or in numpy (the reference)
        self.compiled_jobs = HAVE_NUMBA
        # on the CPU with the compiled head (bfloat16 or float32): conv0 and the crops compiled
        # (else numpy copies and run_dense, the reference)
        self.compiled_conv0 = HAVE_NUMBA and device.type == "cpu" and getattr(net, "compiled_head", None) is not None
        self.computed = 0  # nodes the network evaluated (boxes cropped, see _crops), ≥ nodes inferred
        self.flops = 0  # multiply-adds × 2 of those evaluations (network_flops in the stats)
        self._macs_cache: dict[tuple[int, int, int], tuple[int, int]] = {}
        self.t_last = t_start
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            staggers = 8 if params.doubling else 1
            self.bar = tqdm(total=3 + staggers, desc="reconstruct", unit="stage", leave=False)

    def _tick(self, stage: str, advance: bool = True) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.t_last
        self.t_last = now
        if advance and self.bar is not None:
            self.bar.set_postfix_str(stage)
            self.bar.update(1)

    def run(self) -> FluidSurface:
        p, dx = self.params, self.dx
        try:
            origin = grid_origin(self.positions, dx)
            # Relative to a whole-cell origin: far-away data keeps its precision.
            u = (self.positions - origin * dx) / dx
            fine_cells = np.floor(2.0 * u).astype(np.int64)
            self._check_extent(fine_cells)
            tile = p.tile_nodes
            tile2 = 2 * tile  # fine nodes per tile edge (all staggers)
            occ = pruning.occupancy_grid(fine_cells)
            margin = pruning.WINDOW_FINE // 2 + (0 if p.prune == "occupancy" else _FEATURE_REACH_FINE)
            tiles = pruning.candidate_tiles(occ, tile2, margin)
            self._check_budget(
                estimate_memory(len(u), len(tiles), p),
                f"{len(tiles):,} tiles of {tile2}³ nodes for {len(u):,} particles",
            )
            labels2 = self._labels(occ, tiles, tile2)
            self._tick("pruning")

            # Only particles that reach a feature cell some inferred node looks at need a
            # density; deep inside and far outside, the features are never read.
            # per tile and stagger (fine node parity): does any node need the network
            t_ = len(tiles)
            if p.doubling:
                infer_any = _stagger_flags(labels2, pruning.INFER)
            else:  # only the coarse nodes (even fine nodes) are inferred
                infer_any = (labels2[:, ::2, ::2, ::2] == pruning.INFER).reshape(t_, 1, 1, 1, -1).any(axis=-1)
            active = infer_any.reshape(t_, -1).any(axis=1)
            keys = self._feature_blocks(tiles[active])
            self._check_budget(
                estimate_memory(len(u), len(tiles), p, feature_blocks=len(keys)),
                f"{len(keys):,} feature blocks for {len(tiles):,} tiles and {len(u):,} particles",
            )
            need = _touch_mask(u, keys)
            rho = particle_density(u, method=p.neighbor_method, mask=need)
            inv_rho = np.divide(1.0, rho, out=np.zeros_like(rho), where=need)
            self._tick("neighbours")
            if p.doubling:
                # the features of all eight staggers in one pass over the particles
                feats = stagger_features(u, inv_rho, blocks=unpack_keys(keys))
            else:
                feats = cell_features(u, inv_rho, blocks=unpack_keys(keys))
            self._tick("features", advance=False)

            band = p.band * dx
            labels = labels2 if p.doubling else labels2[:, ::2, ::2, ::2]
            values = np.where(labels == pruning.INSIDE, np.float32(-band), np.float32(band))
            staggers = list(itertools.product((0, 1), repeat=3)) if p.doubling else [(0, 0, 0)]
            # every stagger's jobs in one queue: no barrier between staggers (the jobs
            # of different staggers write different nodes), interleaved by stagger
            per_stagger = [
                self._stagger_jobs(feats, abc, tiles, labels, values, band, infer_any[:, abc[0], abc[1], abc[2]])
                for abc in staggers
            ]
            tasks = [task for group in itertools.zip_longest(*per_stagger) for task in group if task is not None]
            if self.pool is None:
                counts = [task() for task in tasks]
            else:
                counts = list(self.pool.map(lambda task: task(), tasks))
            inferred = sum(c[0] for c in counts)
            self.computed += sum(c[1] for c in counts)
            self.flops += sum(c[2] for c in counts)
            self._tick("inference", advance=False)
            if self.bar is not None:
                self.bar.update(len(staggers))
            surface = self._assemble(tiles, values, band, origin, inferred, labels)
            self._tick("assemble")
            return surface
        finally:
            if self.bar is not None:
                self.bar.close()

    def _check_budget(self, estimate: int, what: str) -> None:
        p = self.params
        if estimate > p.memory_budget_bytes:
            raise MemoryBudgetError(
                f"this reconstruction needs about {estimate / 1024**3:.2f} GiB ({what} at voxel_size={self.dx:g}), "
                f"over the budget of {p.memory_budget_bytes / 1024**3:.2f} GiB: raise voxel_size or "
                "ReconstructionParams.memory_budget_bytes"
            )

    def _check_extent(self, fine_cells: np.ndarray) -> None:
        extent = column_max(fine_cells) - column_min(fine_cells)
        if int(extent.max()) >= (KEY_LIMIT - 4) * BLOCK:
            raise MemoryBudgetError(
                f"the particles span {int(extent.max()):,} fine cells along one axis at voxel_size={self.dx:g}, "
                f"more than the grid's limit of {(KEY_LIMIT - 4) * BLOCK:,}: drop stray particles with a particle domain "
                "(--particle-aabb-min/--particle-aabb-max, or ReconstructionParams(particle_aabb=...)) or raise voxel_size"
            )

    def _labels(self, occ: BlockGrid, tiles: np.ndarray, tile2: int) -> np.ndarray:
        p = self.params
        if p.prune == "none":
            return np.zeros((len(tiles), tile2, tile2, tile2), np.int8)
        margin = int(np.ceil(2.0 * p.prune_margin))  # Δx → fine nodes
        # the compiled kernel keeps one tile's temporaries at a time: all tiles at once
        step = len(tiles) if HAVE_NUMBA else 32
        out = np.empty((len(tiles), tile2, tile2, tile2), np.int8)
        for s in range(0, len(tiles), max(step, 1)):
            out[s : s + step] = pruning.label_tiles(occ, tiles[s : s + step], tile2, p.prune_inside_fraction, margin)
        return out

    def _feature_margin(self) -> int:
        """Cells beyond a tile's windows that the feature rule of pruning reads."""
        p = self.params
        return int(np.ceil(p.prune_margin)) if p.prune == "occupancy" and p.prune_feature_min > 0 else 0

    def _feature_blocks(self, tiles: np.ndarray) -> np.ndarray:
        """Sorted keys of the feature blocks under the input boxes of ``tiles`` (coarse cells
        ``[tile·t − 4 − k, tile·t + tile + 3 + k)``, the boxes :meth:`_stagger_jobs` gathers)."""
        t = self.params.tile_nodes
        k = self._feature_margin()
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

    def _stagger_jobs(self, feats, abc, tiles, labels, values, band, need) -> list[Callable[[], tuple[int, int, int]]]:
        """The network's jobs on one stagger, to run in any order: each writes its nodes
        into ``labels`` and ``values`` and returns (nodes inferred, nodes computed, FLOPs).

        ``feats`` is the :class:`~o3d_fluidsurf.engine.features.StaggeredFeatures` of
        :func:`stagger_features` (doubling) or the grid of :func:`cell_features`;
        ``need`` (T,) bool, the tiles with a node of this stagger labelled to infer by
        pruning's occupancy rule (the feature rule, applied in the jobs, may prune more).
        """
        p = self.params
        tile = p.tile_nodes
        a, b, c = abc
        view = (
            (slice(None), slice(a, None, 2), slice(b, None, 2), slice(c, None, 2)) if p.doubling else (slice(None),) * 4
        )
        todo = np.flatnonzero(need)
        if todo.size == 0:
            return []
        k = self._feature_margin()
        lv, vv = labels[view], values[view]  # this stagger's nodes, tile by tile (views)
        grid = feats.stagger(abc) if p.doubling else feats
        jobs = self._jobs(tiles, todo, lv)
        step = 2 if p.doubling else 1

        def one(job: tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]) -> tuple[int, int, int]:
            # A job is S regions of g³ tiles (g = 1, or 2 for a block of 8 tiles), each
            # region given by its lowest coarse node and its member tiles (−1: absent),
            # and the part of each region the network runs on (offsets, one shape).
            # Coarse nodes [o, o + E) need the cells [o − 4, o + E + 3), k more on each
            # side for the feature rule's margin.
            org, mem, crop_lo, crop = job
            g = mem.shape[1]
            edge = g * tile
            lows = org - 4 - k
            # on the network's worker threads the kernels run on the calling thread
            par = self.pool is None
            big = grid.gather_boxes(lows, edge + SHRINK + 2 * k, parallel=par)
            deep = pruning.feature_inside(big, edge, p.prune_feature_min, parallel=par) if k else None
            if self.compiled_jobs:
                # label gather and store compiled: no GIL held between the two workers
                from o3d_fluidsurf.kernels.assembly import job_labels, job_store

                empty = np.zeros((0, 1, 1, 1), np.bool_)
                sub_labels = job_labels(labels, mem, tile, a, b, c, step, empty if deep is None else deep)
                infer = sub_labels == pruning.INFER
                run = np.flatnonzero(infer.reshape(len(org), -1).any(axis=1))
                phi = np.zeros(0, np.float32)
                if run.size:
                    phi = self._network(
                        big if run.size == len(org) else big[run], k, edge, infer[run], crop_lo[run], crop
                    )
                n = job_store(
                    labels, values, mem, tile, a, b, c, step, sub_labels, phi, np.float32(self.dx), np.float32(band)
                )
                return int(n), int(run.size) * int(np.prod(crop)), self._flops(crop, run.size, int(n))
            # the numpy twin (the reference of the compiled pair above)
            sub_labels = np.full((len(org), edge, edge, edge), pruning.OUTSIDE, np.int8)
            sub_values = np.zeros((len(org), edge, edge, edge), np.float32)
            parts = []
            for i, j, l in itertools.product(range(g), repeat=3):
                m = mem[:, i, j, l]
                ok = np.flatnonzero(m >= 0)
                part = (
                    ok,
                    slice(i * tile, (i + 1) * tile),
                    slice(j * tile, (j + 1) * tile),
                    slice(l * tile, (l + 1) * tile),
                )
                sub_labels[part] = lv[m[ok]]
                sub_values[part] = vv[m[ok]]
                parts.append((m[ok], part))
            if deep is not None:
                sub_labels[deep & (sub_labels == pruning.INFER)] = pruning.INSIDE
            infer = sub_labels == pruning.INFER
            sub_values[sub_labels == pruning.INSIDE] = -band
            run = np.flatnonzero(infer.reshape(len(org), -1).any(axis=1))
            if run.size:
                phi = self._network(big[run], k, edge, infer[run], crop_lo[run], crop)
                sub_run = sub_values[run]
                sub_run[infer[run]] = np.clip(phi * np.float32(self.dx), -band, band)
                sub_values[run] = sub_run
            # jobs hold disjoint tiles: concurrent writes never overlap
            for members, part in parts:
                labels[(members,) + view[1:]] = sub_labels[part]
                values[(members,) + view[1:]] = sub_values[part]
            n = int(infer.sum())
            return n, int(run.size) * int(np.prod(crop)), self._flops(crop, run.size, n)

        return [functools.partial(one, job) for job in jobs]

    def _flops(self, crop: tuple[int, int, int], regions: int, head_nodes: int) -> int:
        """FLOPs (2 per multiply-add) of one job's network call: ``regions`` boxes of
        ``crop + 7`` cells, the head on ``head_nodes`` nodes (padded, as it runs)."""
        if not regions:
            return 0
        trunk, per_row = self._macs(tuple(int(e) for e in crop))
        return 2 * (regions * trunk + head_rows(head_nodes) * per_row)

    def _macs(self, crop: tuple[int, int, int]) -> tuple[int, int]:
        """Multiply-adds of the trunk on one box of ``crop + 7`` cells, and of the head per row
        (kept per crop shape: a reconstruction has a few)."""
        got = self._macs_cache.get(crop)
        if got is None:
            box = tuple(e + SHRINK for e in crop)
            trunk = dense_macs(self.net.channels, self.net.hidden, box, head_nodes=0)
            head = dense_macs(self.net.channels, self.net.hidden, box, head_nodes=1)
            got = self._macs_cache[crop] = (sum(trunk.values()), head["linear0"] + head["linear1"] + head["linear2"])
        return got

    def _network(
        self, big: np.ndarray, k: int, edge: int, want: np.ndarray, lo: np.ndarray, crop: tuple[int, int, int]
    ) -> np.ndarray:
        """φ/Δx of the nodes ``want`` of the boxes ``big`` (widened by ``k`` cells for the feature rule).

        The network runs on the nodes ``lo[i] + [0, crop)`` of box ``i`` (every wanted
        node lies there): the values come in the same order as over the whole box.
        """
        if self.compiled_conv0:
            # conv0 from the float32 boxes, with the crops cut, in one compiled pass
            # (see FluidSDFNet.dense_values_boxes): the same values as below
            return self.net.dense_values_boxes(big, k, lo, want, crop)
        if tuple(crop) == (edge, edge, edge):
            cells = big[:, k : k + edge + SHRINK, k : k + edge + SHRINK, k : k + edge + SHRINK]
            return run_dense(self.net, cells, device=self.device, precision=self.precision, mask=want)
        cx, cy, cz = (int(e) for e in crop)
        cells = np.empty((len(big), cx + SHRINK, cy + SHRINK, cz + SHRINK), np.float32)
        sub = np.empty((len(big), cx, cy, cz), np.bool_)
        for i, (x, y, z) in enumerate(lo.tolist()):
            cells[i] = big[i, k + x : k + x + cx + SHRINK, k + y : k + y + cy + SHRINK, k + z : k + z + cz + SHRINK]
            sub[i] = want[i, x : x + cx, y : y + cy, z : z + cz]
        return run_dense(self.net, cells, device=self.device, precision=self.precision, mask=sub)

    def _jobs(
        self, tiles: np.ndarray, todo: np.ndarray, stagger_labels: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]]:
        """Batches of the tiles ``todo`` for the network, as (lowest coarse nodes, member
        tiles, crop offsets, crop shape).

        The dense form's cost per node falls with the region's size (its 7-cell margin
        is shared): on 16³ nodes it is 0.49–0.65× that on 8³ (measured,
        ``docs/performance.md``; 24³ gains nothing more). So aligned 2×2×2 blocks of tiles of which at least
        :data:`_BLOCK_MIN_TILES` need the network run as one region; the rest run tile
        by tile. The regions give the same values (the dense form is exact).

        Each box (region or tile) runs the network on the span of its nodes to infer
        only, per axis, rounded up to a multiple of :data:`_CROP_QUANTUM` (by the
        occupancy labels of this stagger, ``stagger_labels``, (T, t, t, t); the feature
        rule can only prune more): the dense form's cost follows its box, and the boxes
        cut by the fluid's surface or the band's edges are partly empty (at 1 M
        particles the nodes computed fell from 10.37 M with half tiles only to
        10.07 M). Boxes of one crop shape share jobs of about ``batch_tiles`` tiles'
        worth of nodes.
        """
        p = self.params
        t = p.tile_nodes
        jobs: list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]] = []
        singles = todo
        per_job = max(1, p.batch_tiles) * t**3  # nodes of one job's boxes before cropping
        if t == 8 and todo.size >= _BLOCK_MIN_TILES:
            sup = np.floor_divide(tiles[todo], 2)
            keys, inverse, counts = np.unique(pack_keys(sup), return_inverse=True, return_counts=True)
            inverse = inverse.reshape(-1)
            big = counts[inverse] >= _BLOCK_MIN_TILES
            if big.any():
                groups = np.flatnonzero(counts >= _BLOCK_MIN_TILES)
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
                        stagger_labels[m[ok]] == pruning.INFER
                    )
                lo, shape = _crops(region)
                jobs += self._batched(origins, members, lo, shape, per_job, p.batch_tiles)
                singles = todo[~big]
        lo, shape = _crops(stagger_labels[singles] == pruning.INFER)
        jobs += self._batched(tiles[singles] * t, singles[:, None, None, None], lo, shape, per_job, p.batch_tiles)
        return jobs

    @staticmethod
    def _batched(
        origins: np.ndarray, members: np.ndarray, lo: np.ndarray, shape: np.ndarray, per_job: int, max_boxes: int
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]]:
        """Jobs of boxes of one crop shape each, about ``per_job`` nodes of crops per job and
        at most ``max_boxes`` boxes (each job gathers its boxes whole, crop or not)."""
        jobs = []
        for cls in np.unique(shape, axis=0):
            sel = np.flatnonzero((shape == cls).all(axis=1))
            step = max(1, min(int(max_boxes), per_job // int(np.prod(cls))))
            for s in range(0, sel.size, step):
                part = sel[s : s + step]
                jobs.append((origins[part], members[part], lo[part], tuple(int(v) for v in cls)))
        return jobs

    def _assemble(self, tiles, values, band, origin, inferred, labels) -> FluidSurface:
        p = self.params
        edge = values.shape[1]
        per = edge // BLOCK
        r = np.arange(per)
        rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        coords = (tiles[:, None, :] * per + rel[None]).reshape(-1, 3)
        if HAVE_NUMBA:
            from o3d_fluidsurf.kernels.assembly import block_flags, label_counts, take_blocks

            # the blocks below +band, straight from the tiles into key order (no copy of
            # every tile, no (T, E, E, E) temporaries: fresh memory costs page faults)
            kept = np.flatnonzero(block_flags(values, np.float32(band)).reshape(-1))
            bkeys = pack_keys(coords[kept])
            order = np.argsort(bkeys, kind="stable")
            sel = kept[order]
            data = take_blocks(values, sel // per**3, rel[sel % per**3])
            n_inside, _, n_outside = (int(v) for v in label_counts(labels))
        else:
            blocks = values.reshape(len(tiles), per, BLOCK, per, BLOCK, per, BLOCK).transpose(0, 1, 3, 5, 2, 4, 6)
            blocks = blocks.reshape(-1, BLOCK, BLOCK, BLOCK)
            kept = np.flatnonzero((blocks < band).any(axis=(1, 2, 3)))
            bkeys = pack_keys(coords[kept])
            order = np.argsort(bkeys, kind="stable")
            data = blocks[kept[order]]  # one gather of the kept blocks in key order
            n_inside = int((labels == pruning.INSIDE).sum())
            n_outside = int((labels == pruning.OUTSIDE).sum())
        grid = BlockGrid(bkeys[order], data, band)  # BlockGrid keeps its keys sorted
        keep = kept
        h = self.dx / 2 if p.doubling else self.dx
        origin_index = origin * (2 if p.doubling else 1)
        stats = {
            "particles": int(len(self.positions)),
            "feature_voxel_size": self.dx,
            "tiles": int(len(tiles)),
            "nodes_inferred": int(inferred),
            "nodes_computed": int(self.computed),
            "network_flops": int(self.flops),
            "nodes_pruned_inside": n_inside,
            "nodes_pruned_outside": n_outside,
            "blocks": int(keep.size),
            "timings_s": self.timings,  # the final tick still lands here
            "params": p.as_dict(),
            "precision": self.precision,
        }
        return FluidSurface(grid, h, origin_index, band, stats)
