"""The entry point: particles → narrow-band SDF, the stages in order (see ``STAGES``) and their timings."""

from __future__ import annotations

import functools
import itertools
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
import torch

from o3d_fluidsurf._types import Device
from o3d_fluidsurf.engine import band_skip, pruning
from o3d_fluidsurf.engine.assemble import assemble
from o3d_fluidsurf.engine.features import (
    KERNEL_RADIUS,
    StaggeredFeatures,
    cell_features,
    particle_density,
    stagger_features,
)
from o3d_fluidsurf.engine.jobs import feature_blocks, plan_jobs, stagger_flags, touch_mask
from o3d_fluidsurf.engine.network_stage import JobCounts, Network, StaggerJobs, run_job
from o3d_fluidsurf.errors import InputTypeError, MemoryBudgetError
from o3d_fluidsurf.kernels.memory import small_pages as _small_pages
from o3d_fluidsurf.kernels.runtime import kernel_threads, set_thread_count, thread_count, use_compiled
from o3d_fluidsurf.model.checkpoints import load_model
from o3d_fluidsurf.model.inference import prepare_model, resolve_device, resolve_precision, torch_threads
from o3d_fluidsurf.model.network import SHRINK, FluidSDFNet
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BLOCK, KEY_LIMIT, BlockGrid, column_max, column_min, unpack_keys
from o3d_fluidsurf.structures.particles import (
    as_positions,
    check_voxel_size,
    crop_to_aabb,
    grid_origin,
    suggest_voxel_size,
)
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["reconstruct", "estimate_memory", "STAGES"]

#: The stages of a reconstruction, in order: the keys of ``stats["timings_s"]``.
STAGES = ("pruning", "neighbours", "features", "inference", "assemble")

# Peak bytes of the fixed-size temporaries, an upper estimate (not a measurement): the
# numpy splat's batches (16384 × 216 × ~100 B) and one neighbour batch.
_FIXED_BYTES = 600 * 1024**2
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
    model : FluidSDFNet, a shipped model's name ("fast", "reference", "v1"), a file's path, or None (default).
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


#: At most this many rounds of the band skipping's fallback (each recomputes the suspects
#: and checks their neighbours again).
_FALLBACK_ROUNDS = 8


class _Skipped(NamedTuple):
    """Nodes the band skipping left out of the network (inside, outside) and recomputed by its fallback."""

    inside: int
    outside: int
    fallback: int


class _Reconstruction:
    """One run of the pipeline: the stage order and the per-stage timings."""

    def __init__(self, positions, dx, params, net, device, precision, progress, t_start):
        self.positions = positions
        self.dx = dx
        self.params = params
        self.network = Network(net, device, precision)
        self.timings: dict[str, float] = {}
        self.pool: ThreadPoolExecutor | None = None  # runs the network's jobs, when set
        self.t_last = t_start
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(STAGES), desc="reconstruct", unit="stage", leave=False)

    def _begin(self, stage: str) -> None:
        """The progress bar names the stage that runs now."""
        if self.bar is not None:
            self.bar.set_postfix_str(stage)

    def _tick(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.t_last
        self.t_last = now
        if self.bar is not None:
            self.bar.update(1)

    def run(self) -> FluidSurface:
        p, dx = self.params, self.dx
        try:
            self._begin("pruning")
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
            # per tile and stagger (fine node parity): does any node need the network
            t_ = len(tiles)
            if p.doubling:
                infer_any = stagger_flags(labels2, pruning.INFER)
            else:  # only the coarse nodes (even fine nodes) are inferred
                infer_any = (labels2[:, ::2, ::2, ::2] == pruning.INFER).reshape(t_, 1, 1, 1, -1).any(axis=-1)
            self._tick("pruning")

            self._begin("neighbours")
            # Only particles that reach a feature cell some inferred node looks at need a
            # density; deep inside and far outside, the features are never read.
            active = infer_any.reshape(t_, -1).any(axis=1)
            keys = feature_blocks(tiles[active], tile, self._feature_margin())
            self._check_budget(
                estimate_memory(len(u), len(tiles), p, feature_blocks=len(keys)),
                f"{len(keys):,} feature blocks for {len(tiles):,} tiles and {len(u):,} particles",
            )
            need = touch_mask(u, keys)
            rho = particle_density(u, method=p.neighbor_method, mask=need)
            inv_rho = np.divide(1.0, rho, out=np.zeros_like(rho), where=need)
            self._tick("neighbours")

            self._begin("features")
            if p.doubling:  # the features of all eight staggers in one pass over the particles
                feats: StaggeredFeatures | BlockGrid = stagger_features(u, inv_rho, blocks=unpack_keys(keys))
            else:
                feats = cell_features(u, inv_rho, blocks=unpack_keys(keys))
            self._tick("features")

            self._begin("inference")
            band = p.band * dx
            labels = labels2 if p.doubling else labels2[:, ::2, ::2, ::2]
            values = np.where(labels == pruning.INSIDE, np.float32(-band), np.float32(band))
            staggers = list(itertools.product((0, 1), repeat=3)) if p.doubling else [(0, 0, 0)]
            # every stagger's jobs in one queue: no barrier between staggers (the jobs
            # of different staggers write different nodes), interleaved by stagger
            skip = None
            if p.doubling and p.band_skipping:
                counts, skip = self._infer_band_skipping(feats, tiles, labels, values, band, infer_any)
            else:
                per_stagger = [
                    self._stagger_tasks(feats, abc, tiles, labels, values, band, infer_any[:, abc[0], abc[1], abc[2]])
                    for abc in staggers
                ]
                counts = self._run_tasks(per_stagger)
            inferred = sum(c.inferred for c in counts)
            computed = sum(c.computed for c in counts)
            flops = sum(c.flops for c in counts)
            self._tick("inference")

            self._begin("assemble")
            out = assemble(tiles, values, labels, band)
            h = dx / 2 if p.doubling else dx
            origin_index = origin * (2 if p.doubling else 1)
            stats = {
                "particles": int(len(self.positions)),
                "feature_voxel_size": dx,
                "tiles": int(len(tiles)),
                "nodes_inferred": int(inferred),
                "nodes_computed": int(computed),
                "network_flops": int(flops),
                "nodes_pruned_inside": out.nodes_inside - (skip.inside if skip else 0),
                "nodes_pruned_outside": out.nodes_outside - (skip.outside if skip else 0),
                "blocks": out.blocks,
                "timings_s": self.timings,  # the final tick still lands here
                "params": p.as_dict(),
                "precision": self.network.precision,
            }
            if skip is not None:
                stats["nodes_band_skipped"] = skip.inside + skip.outside
                stats["nodes_band_fallback"] = skip.fallback
            surface = FluidSurface(out.grid, h, origin_index, band, stats)
            self._tick("assemble")
            return surface
        finally:
            if self.bar is not None:
                self.bar.close()

    def _run_tasks(self, per_stagger: list[list[Callable[[], JobCounts]]]) -> list[JobCounts]:
        """Run the jobs of several staggers, interleaved by stagger (no barrier between them:
        the jobs of different staggers write different nodes), on the pool when there is one."""
        tasks = [task for group in itertools.zip_longest(*per_stagger) for task in group if task is not None]
        if self.pool is None:
            return [task() for task in tasks]
        return list(self.pool.map(lambda task: task(), tasks))

    def _infer_band_skipping(self, feats, tiles, labels, values, band, infer_any) -> tuple[list[JobCounts], _Skipped]:
        """The inference stage with band skipping (:mod:`o3d_fluidsurf.engine.band_skip`).

        Stagger (0, 0, 0) first, clamped to a wider band so that its values tell how far
        beyond the band they are; then the other seven staggers without the nodes whose
        coarse corners are all beyond ``band + L·d``; then the coarse values are clamped to
        the band (the same values as clamping them at once); last, the fallback: skipped
        nodes that an inferred neighbour's value puts possibly inside the band are
        recomputed, until none is left.
        """
        p, dx = self.params, self.dx
        lip = p.band_skip_lipschitz
        wide = np.float32(band + lip * dx)  # ≥ every stagger's threshold
        coarse = (0, 0, 0)
        counts = self._run_tasks(
            [self._stagger_tasks(feats, coarse, tiles, labels, values, float(wide), infer_any[:, 0, 0, 0])]
        )
        others: list[tuple[int, int, int]] = [(a, b, c) for a, b, c in itertools.product((0, 1), repeat=3)][1:]
        cv = values[:, ::2, ::2, ::2]
        nearest = min(band_skip.threshold(abc, band, lip, dx) for abc in others)
        if not (np.abs(cv) >= np.float32(nearest)).any():
            # no coarse value reaches a threshold (the usual case at the default band):
            # nothing can be skipped, so the other staggers run as without band skipping
            np.clip(cv, np.float32(-band), np.float32(band), out=cv)
            counts += self._run_tasks(
                [
                    self._stagger_tasks(feats, abc, tiles, labels, values, band, infer_any[:, abc[0], abc[1], abc[2]])
                    for abc in others
                ]
            )
            return counts, _Skipped(0, 0, 0)
        halo = band_skip.coarse_halo(tiles, values, labels)
        skipped = np.zeros(labels.shape, np.bool_)
        inside = outside = 0
        for abc in others:
            out_, in_ = band_skip.skip_stagger(halo, abc, labels, values, band, band_skip.threshold(abc, band, lip, dx))
            a, b, c = abc
            skipped[:, a::2, b::2, c::2] = out_ | in_
            outside += int(out_.sum())
            inside += int(in_.sum())
        del halo
        need = stagger_flags(labels, pruning.INFER)
        counts += self._run_tasks(
            [
                self._stagger_tasks(feats, abc, tiles, labels, values, band, need[:, abc[0], abc[1], abc[2]])
                for abc in others
            ]
        )
        np.clip(cv, np.float32(-band), np.float32(band), out=cv)
        fallback = 0
        limit = float(np.float32(band) - np.float32(lip * 0.5 * dx))
        for _ in range(_FALLBACK_ROUNDS):
            redo = band_skip.suspects(values, labels, skipped, limit)
            n_redo = int(redo.sum())
            if n_redo == 0:
                break
            fallback += n_redo
            n_out = int((redo & (labels == pruning.OUTSIDE)).sum())
            outside -= n_out
            inside -= n_redo - n_out
            fb_labels = np.where(redo, np.int8(pruning.INFER), np.int8(pruning.OUTSIDE))
            fb_values = np.full(values.shape, np.float32(band))
            fb_need = stagger_flags(fb_labels, pruning.INFER)
            counts += self._run_tasks(
                [
                    self._stagger_tasks(
                        feats, abc, tiles, fb_labels, fb_values, band, fb_need[:, abc[0], abc[1], abc[2]]
                    )
                    for abc in others
                ]
            )
            labels[redo] = fb_labels[redo]
            values[redo] = fb_values[redo]
            skipped &= ~redo
        return counts, _Skipped(inside, outside, fallback)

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
        step = len(tiles) if use_compiled() else 32
        out = np.empty((len(tiles), tile2, tile2, tile2), np.int8)
        for s in range(0, len(tiles), max(step, 1)):
            out[s : s + step] = pruning.label_tiles(occ, tiles[s : s + step], tile2, p.prune_inside_fraction, margin)
        return out

    def _feature_margin(self) -> int:
        """Cells beyond a tile's windows that the feature rule of pruning reads."""
        p = self.params
        return int(np.ceil(p.prune_margin)) if p.prune == "occupancy" and p.prune_feature_min > 0 else 0

    def _stagger_tasks(self, feats, abc, tiles, labels, values, band, need) -> list[Callable[[], JobCounts]]:
        """The network's jobs on one stagger, to run in any order (each writes its own tiles'
        nodes into ``labels`` and ``values``).

        ``feats`` is the :class:`~o3d_fluidsurf.engine.features.StaggeredFeatures` of
        :func:`stagger_features` (doubling) or the grid of :func:`cell_features`;
        ``need`` (T,) bool, the tiles with a node of this stagger labelled to infer by
        pruning's occupancy rule (the feature rule, applied in the jobs, may prune more).
        """
        p = self.params
        todo = np.flatnonzero(need)
        if todo.size == 0:
            return []
        a, b, c = abc
        view = (
            (slice(None), slice(a, None, 2), slice(b, None, 2), slice(c, None, 2)) if p.doubling else (slice(None),) * 4
        )
        ctx = StaggerJobs(
            labels=labels,
            values=values,
            abc=(a, b, c),
            step=2 if p.doubling else 1,
            tile=p.tile_nodes,
            k=self._feature_margin(),
            feature_min=p.prune_feature_min,
            grid=feats.stagger(abc) if p.doubling else feats,
            dx=self.dx,
            band=band,
            network=self.network,
            # on the network's worker threads the kernels run on the calling thread
            parallel=self.pool is None,
        )
        jobs = plan_jobs(tiles, todo, labels[view], p.tile_nodes, p.batch_tiles)
        return [functools.partial(run_job, ctx, job) for job in jobs]
