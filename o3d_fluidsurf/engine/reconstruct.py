"""The entry point: particles → narrow-band SDF, as the list of its stages (``STAGES``).

Each stage is a function from a named input to a named output, timed by one scope:
pruning (:func:`o3d_fluidsurf.engine.pruning.prune` → ``PrunedTiles``), neighbours
(:func:`o3d_fluidsurf.engine.neighbors.densities` → ``1/ρ``), features (``StaggeredFeatures``),
inference (:func:`o3d_fluidsurf.engine.infer.infer` or band skipping's → ``Inferred``),
assemble (:func:`o3d_fluidsurf.engine.assemble.assemble` → the level set's blocks).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch

from o3d_fluidsurf._types import Device
from o3d_fluidsurf.engine import band_skip, pruning
from o3d_fluidsurf.engine.assemble import Assembled, assemble
from o3d_fluidsurf.engine.budget import check_budget, check_voxel_range, estimate_memory
from o3d_fluidsurf.engine.features import StaggeredFeatures, cell_features, stagger_features
from o3d_fluidsurf.engine.infer import Inference, Inferred, feature_margin, infer, initial_values
from o3d_fluidsurf.engine.neighbors import densities, feature_blocks
from o3d_fluidsurf.engine.network_stage import Network, OnePassNetwork
from o3d_fluidsurf.engine.one_pass import infer_one_pass, prepare_engine_network
from o3d_fluidsurf.errors import InputTypeError
from o3d_fluidsurf.kernels.memory import small_pages
from o3d_fluidsurf.kernels.runtime import kernel_threads, set_thread_count, thread_count
from o3d_fluidsurf.model.inference import resolve_device, resolve_precision, torch_threads
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.one_pass import FEATURE_DENSITY, OnePassSDFNet
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BlockGrid, unpack_keys
from o3d_fluidsurf.structures.particles import as_positions, check_voxel_size, crop_to_aabb, suggest_voxel_size
from o3d_fluidsurf.structures.timings import Profile
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["reconstruct", "estimate_memory", "STAGES"]

#: The stages of a reconstruction, in order: the keys of ``stats["timings_s"]``.
STAGES = ("pruning", "neighbours", "features", "inference", "assemble")


def reconstruct(
    points: Any,
    voxel_size: float | None = None,
    *,
    params: ReconstructionParams | None = None,
    model: FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None = None,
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
    model : FluidSDFNet or OnePassSDFNet, a shipped model's name ("fast", "reference", "v1"), a
        file's path, or None (default). The model's head (a checkpoint's metadata) picks the
        inference path: per stagger, or one pass per coarse node
        (:mod:`o3d_fluidsurf.engine.one_pass`; band skipping does not apply there).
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
    check_voxel_range(positions, dx, doubling=params.doubling)
    torch_device = resolve_device(device)
    precision = resolve_precision(params.precision, torch_device)
    with torch_threads(threads), kernel_threads(threads), small_pages():
        network = prepare_engine_network(model, params, precision, torch_device)
        with _network_pool(threads, torch_device) as pool, _Stages(progress, t_start) as stages:
            surface = run_stages(positions, dx, params, network, pool, stages)
    surface.stats["particles_dropped"] = dropped
    return surface


@contextlib.contextmanager
def _network_pool(threads: int | None, device: torch.device) -> Iterator[ThreadPoolExecutor | None]:
    """The network's worker threads (None: one worker, the caller's thread).

    The network's batches are small (~10 ms each): on the CPU they run one per thread,
    each op on one core, instead of every op split over all cores, which keeps the cores
    busy between ops and does not stall when another process takes a core.
    """
    workers = (threads or torch.get_num_threads()) if device.type == "cpu" else 1
    if workers <= 1:
        yield None
        return
    limit = thread_count()  # numba's thread count is per thread: the workers inherit the caller's
    with (
        torch_threads(1),
        ThreadPoolExecutor(
            workers, thread_name_prefix="o3d_fluidsurf", initializer=set_thread_count, initargs=(limit,)
        ) as pool,
    ):
        yield pool


class _Stages:
    """Times each stage by one scope (the time since the previous stage ended, the first
    from ``t_start``: argument checks and model loading count to pruning) and shows the
    running stage on a progress bar."""

    def __init__(self, progress: bool, t_start: float) -> None:
        self.profile = Profile()
        self.t_last = t_start
        self.bar: Any = None
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(STAGES), desc="reconstruct", unit="stage", leave=False)

    def __enter__(self) -> _Stages:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if self.bar is not None:
            self.bar.set_postfix_str(name)
        try:
            yield
        finally:
            now = time.perf_counter()
            self.profile.seconds[name] = self.profile.seconds.get(name, 0.0) + now - self.t_last
            self.t_last = now
            if self.bar is not None:
                self.bar.update(1)


def run_stages(
    positions: np.ndarray,
    dx: float,
    params: ReconstructionParams,
    network: Network | OnePassNetwork,
    pool: ThreadPoolExecutor | None,
    stages: _Stages,
) -> FluidSurface:
    """The stages in order, each a function of the previous ones' outputs.

    ``network`` is :func:`~o3d_fluidsurf.engine.one_pass.prepare_engine_network`'s choice:
    a one-pass network takes the features of all staggers (or, coarse variant, the coarse
    cells only) and :func:`~o3d_fluidsurf.engine.one_pass.infer_one_pass`.
    """
    p = params
    compiled = network.compiled  # the kernels' one backend choice, made with the network's
    one_pass = isinstance(network, OnePassNetwork)
    coarse_only = not p.doubling or (isinstance(network, OnePassNetwork) and network.inputs == 1)
    # issue #25: the absolute-density channel, for the one-pass networks that read it
    density = isinstance(network, OnePassNetwork) and FEATURE_DENSITY in network.features
    with stages.stage("pruning"):
        pruned = pruning.prune(positions, dx, p, compiled=compiled)
    with stages.stage("neighbours"):
        # only particles that reach a feature cell some inferred node looks at need a density
        active = pruned.infer_any.reshape(len(pruned.tiles), -1).any(axis=1)
        keys = feature_blocks(pruned.tiles[active], p.tile_nodes, feature_margin(p))
        check_budget(
            estimate_memory(
                len(pruned.u), len(pruned.tiles), p, feature_blocks=len(keys), feature_channels=1 + density
            ),
            p,
            dx,
            f"{len(keys):,} feature blocks for {len(pruned.tiles):,} tiles and {len(pruned.u):,} particles",
        )
        inv_rho = densities(pruned.u, keys, method=p.neighbor_method, compiled=compiled)
    with stages.stage("features"):
        blocks = unpack_keys(keys)
        feats: StaggeredFeatures | BlockGrid = (
            stagger_features(pruned.u, inv_rho, blocks=blocks, compiled=compiled, density=density)
            if not coarse_only  # the features of all eight staggers in one pass over the particles
            else cell_features(pruned.u, inv_rho, blocks=blocks, compiled=compiled)
        )
    with stages.stage("inference"):
        band = p.band * dx
        labels = pruned.labels if p.doubling else pruned.labels[:, ::2, ::2, ::2]
        inference = Inference(feats, pruned.tiles, labels, initial_values(labels, band), band, p, network, dx, pool)
        run = infer_one_pass if one_pass else band_skip.infer_band_skipping if p.doubling and p.band_skipping else infer
        inferred = run(inference, pruned.infer_any)
    with stages.stage("assemble"):
        out = assemble(pruned.tiles, inference.values, inference.labels, band, compiled=compiled)
        surface = FluidSurface(
            out.grid,
            dx / 2 if p.doubling else dx,
            pruned.origin * (2 if p.doubling else 1),
            band,
            _stats(positions, dx, p, network, pruned, inferred, out, stages),
        )
    return surface


def _stats(
    positions: np.ndarray,
    dx: float,
    p: ReconstructionParams,
    network: Network | OnePassNetwork,
    pruned: pruning.PrunedTiles,
    inferred: Inferred,
    out: Assembled,
    stages: _Stages,
) -> dict[str, Any]:
    """``FluidSurface.stats``: node counts, FLOPs, the parameters and the per-stage timings."""
    skip = inferred.skipped
    stats: dict[str, Any] = {
        "particles": int(len(positions)),
        "feature_voxel_size": dx,
        "tiles": int(len(pruned.tiles)),
        "nodes_inferred": int(sum(c.inferred for c in inferred.counts)),
        "nodes_computed": int(sum(c.computed for c in inferred.counts)),
        "network_flops": int(sum(c.flops for c in inferred.counts)),
        "nodes_pruned_inside": out.nodes_inside - (skip.inside if skip else 0),
        "nodes_pruned_outside": out.nodes_outside - (skip.outside if skip else 0),
        "blocks": out.blocks,
        "timings_s": stages.profile.seconds,  # the assemble stage's time still lands here
        "params": p.as_dict(),
        "precision": network.precision,
        "head": network.head,
        "features": list(network.features),
    }
    if skip is not None and p.doubling and p.band_skipping:
        stats["nodes_band_skipped"] = skip.inside + skip.outside
        stats["nodes_band_fallback"] = skip.fallback
    return stats
