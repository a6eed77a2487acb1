"""The inference stage of a one-pass model (issue #24): one trunk pass per coarse node, eight fine values.

The checkpoint's head (``metadata["head"]``, format version 2; version 1 means
``"stagger"``) chooses the engine's path in one place, :func:`prepare_engine_network`:

- ``"stagger"`` (``v1``, ``v2-*``): :class:`~o3d_fluidsurf.engine.network_stage.Network`,
  the network once per stagger (:mod:`o3d_fluidsurf.engine.infer`, band skipping), unchanged;
- ``"one_pass"``: :class:`OnePassNetwork`. The features stage computes all eight staggers
  (as for doubling); each job gathers them as the 8 channels of one coarse-lattice box
  (:meth:`~o3d_fluidsurf.engine.features.StaggeredFeatures.gather_channels`: channel
  ``4a + 2b + c`` is bit for bit the box the staggered path gives stagger ``(a, b, c)``);
  a network on ``("m_c", "rho_R1.5")`` (issue #25) has 16 channels, channel ``8 + k`` stagger
  ``k``'s absolute-density channel, computed by the same splat (``stagger_features(density=True)``);
- ``"one_pass_coarse"``: the features once on the coarse lattice (:func:`cell_features`,
  bit for bit stagger (0, 0, 0) of the staggered features), one channel.

Per coarse node ``n`` the trunk runs once when any of its fine nodes ``2n + (a, b, c)``
is labelled to infer, and the head's output ``k`` is stored at fine node
``2n + STAGGERS[k]`` of the same (T, 2t, 2t, 2t) per-tile arrays that the staggered path
fills, so assembly and the output (``h = Δx/2``) are those of doubling. Pruning is the
staggered path's, fine node by fine node: occupancy labels, then the feature rule on
each stagger's own channel (the coarse variant has stagger (0, 0, 0)'s only, and applies
its rule to all eight fine nodes of a coarse node). Tiles, regions, crops and batches
are planned by :func:`~o3d_fluidsurf.engine.jobs.plan_jobs` on the coarse nodes.

**Band skipping does not apply** to a one-pass model: it skips fine nodes from the
coarse stagger's values, and a one-pass model computes all eight fine values of a node
in the same pass. ``ReconstructionParams.band_skipping`` is ignored for one-pass models
(``stats["nodes_band_skipped"]`` is absent). Doubling is the one-pass model's output:
``doubling=False`` asks for the coarse path, which runs the ``"stagger"`` head only, and
is refused with one :class:`~o3d_fluidsurf.errors.ModelError` naming both heads.
"""

from __future__ import annotations

import functools
import itertools
import os
from dataclasses import dataclass

import numpy as np
import torch

from o3d_fluidsurf._types import Precision
from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.engine.features import StaggeredFeatures
from o3d_fluidsurf.engine.infer import Inference, Inferred, feature_margin
from o3d_fluidsurf.engine.jobs import Job, plan_jobs
from o3d_fluidsurf.engine.network_stage import JobCounts, Network, OnePassNetwork
from o3d_fluidsurf.kernels.network_stage import job_labels, job_store
from o3d_fluidsurf.model.checkpoints import load_model
from o3d_fluidsurf.model.network import SHRINK, FluidSDFNet
from o3d_fluidsurf.model.one_pass import HEAD_STAGGER, HEADS, STAGGERS, OnePassSDFNet
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BlockGrid

__all__ = ["OnePassJobs", "engine_heads", "prepare_engine_network", "infer_one_pass", "run_one_pass_job"]


def engine_heads(params: ReconstructionParams) -> tuple[str, ...]:
    """The heads the engine runs with ``params``: every head with doubling, ``"stagger"`` without."""
    return HEADS if params.doubling else (HEAD_STAGGER,)


def prepare_engine_network(
    model: FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None,
    params: ReconstructionParams,
    precision: Precision,
    device: torch.device,
) -> Network | OnePassNetwork:
    """The one place the model's head chooses the engine's path (see the module docstring).

    ``model`` as :func:`~o3d_fluidsurf.model.checkpoints.load_model` takes it. A head the
    engine does not run with ``params`` (:func:`engine_heads`) raises one ModelError naming both.
    """
    net = load_model(model, engine_heads(params))
    if isinstance(net, OnePassSDFNet):
        return OnePassNetwork.prepare(net, precision, device)
    return Network.prepare(net, precision, device)


@dataclass
class OnePassJobs:
    """What every one-pass job shares: the per-tile fine ``labels`` / ``values`` (T, 2t, 2t, 2t)
    (written in place), ``tile`` coarse nodes per tile edge, the feature rule's margin ``k``
    and threshold, the features (all staggers, or the coarse grid), Δx, the band, the network
    and whether the kernels run on all threads (``parallel``)."""

    labels: np.ndarray
    values: np.ndarray
    tile: int
    k: int
    feature_min: float
    feats: StaggeredFeatures | BlockGrid
    dx: float
    band: float
    network: OnePassNetwork
    parallel: bool


def infer_one_pass(inference: Inference, infer_any: np.ndarray) -> Inferred:
    """The inference stage of a one-pass model: one job list over the coarse nodes.

    infer_any : (T, 2, 2, 2) bool, the pruning stage's flags per tile and stagger.
    """
    inf, p = inference, inference.params
    net = inf.network
    if not isinstance(net, OnePassNetwork):
        raise TypeError(f"infer_one_pass needs a OnePassNetwork, got {type(net).__name__}")
    n, e = inf.labels.shape[0], inf.labels.shape[1]
    t = e // 2
    fine = (inf.labels == pruning.INFER).reshape(n, t, 2, t, 2, t, 2)
    coarse = np.where(fine.any(axis=(2, 4, 6)), np.int8(pruning.INFER), np.int8(pruning.OUTSIDE))
    todo = np.flatnonzero(infer_any.reshape(n, -1).any(axis=1))
    ctx = OnePassJobs(
        labels=inf.labels,
        values=inf.values,
        tile=p.tile_nodes,
        k=feature_margin(p),
        feature_min=p.prune_feature_min,
        feats=inf.feats,
        dx=inf.dx,
        band=inf.band,
        network=net,
        parallel=inf.pool is None,
    )
    jobs = plan_jobs(inf.tiles, todo, coarse, p.tile_nodes, p.batch_tiles) if todo.size else []
    return Inferred(inf.run([[functools.partial(run_one_pass_job, ctx, job) for job in jobs]]), None)


def run_one_pass_job(ctx: OnePassJobs, job: Job) -> JobCounts:
    """Run one job of coarse-node boxes and store the eight fine values of each inferred node."""
    edge = job.members.shape[1] * ctx.tile
    lows, size = job.origins - 4 - ctx.k, edge + SHRINK + 2 * ctx.k
    if isinstance(ctx.feats, StaggeredFeatures):
        big = ctx.feats.gather_channels(lows, size, parallel=ctx.parallel, compiled=ctx.network.compiled)
    else:  # the coarse variant: one channel (a view)
        big = ctx.feats.gather_boxes(lows, size, parallel=ctx.parallel)[:, None]
    staggers = 1 if big.shape[1] == 1 else 8  # the m_c channels; rho_R1.5's (8 more) are not pruned on
    deep: list[np.ndarray | None] = [None] * staggers
    if ctx.k:
        deep = [
            pruning.feature_inside(
                big[:, ch], edge, ctx.feature_min, parallel=ctx.parallel, compiled=ctx.network.compiled
            )
            for ch in range(staggers)
        ]
    subs = [_load(ctx, job, abc, deep[i if staggers == 8 else 0]) for i, abc in enumerate(STAGGERS)]
    infer = np.stack([s == pruning.INFER for s in subs])  # (8, S, e, e, e): per stagger
    nodes = infer.any(axis=0)  # the coarse nodes the trunk runs on
    run = np.flatnonzero(nodes.reshape(len(job.origins), -1).any(axis=1))
    out = np.zeros((0, 8), np.float32)
    if run.size:
        boxes = big if run.size == len(job.origins) else big[run]
        out = ctx.network.values(boxes, ctx.k, edge, nodes[run], job.crop_lo[run], job.crop)
    stored = 0
    full = np.zeros((run.size, edge, edge, edge), np.float32)
    for i, abc in enumerate(STAGGERS):
        phi = np.zeros(0, np.float32)
        if run.size:
            full[nodes[run]] = out[:, i]
            phi = full[infer[i][run]]  # this stagger's inferred nodes in np.nonzero order
        stored += _store(ctx, job, abc, subs[i], phi)
    computed = int(run.size) * int(np.prod(job.crop))
    return JobCounts(stored, computed, ctx.network.flops(job.crop, run.size, int(nodes[run].sum())))


def _load(ctx: OnePassJobs, job: Job, abc: tuple[int, int, int], deep: np.ndarray | None) -> np.ndarray:
    """Stagger ``abc``'s labels of the job's regions, (S, e, e, e) int8, the feature rule ``deep`` applied."""
    a, b, c = abc
    if ctx.network.compiled:
        empty = np.zeros((0, 1, 1, 1), np.bool_)
        return job_labels(ctx.labels, job.members, ctx.tile, a, b, c, 2, empty if deep is None else deep)  # type: ignore[no-any-return]
    lv = ctx.labels[:, a::2, b::2, c::2]
    g, t = job.members.shape[1], ctx.tile
    out = np.full((len(job.members), g * t, g * t, g * t), pruning.OUTSIDE, np.int8)
    for i, j, l in itertools.product(range(g), repeat=3):
        m = job.members[:, i, j, l]
        ok = np.flatnonzero(m >= 0)
        out[ok, i * t : (i + 1) * t, j * t : (j + 1) * t, l * t : (l + 1) * t] = lv[m[ok]]
    if deep is not None:
        out[deep & (out == pruning.INFER)] = pruning.INSIDE
    return out


def _store(ctx: OnePassJobs, job: Job, abc: tuple[int, int, int], sub: np.ndarray, phi: np.ndarray) -> int:
    """Write stagger ``abc``'s labels ``sub`` and values (``phi`` ``φ/Δx`` of its infer nodes in
    ``np.nonzero`` order, scaled and clamped; inside nodes ``−band``) back into the tiles."""
    a, b, c = abc
    dx, band = np.float32(ctx.dx), np.float32(ctx.band)
    if ctx.network.compiled:
        return int(job_store(ctx.labels, ctx.values, job.members, ctx.tile, a, b, c, 2, sub, phi, dx, band))
    lv, vv = ctx.labels[:, a::2, b::2, c::2], ctx.values[:, a::2, b::2, c::2]
    g, t = job.members.shape[1], ctx.tile
    vals = np.zeros(sub.shape, np.float32)
    for i, j, l in itertools.product(range(g), repeat=3):  # the values they had, for outside nodes
        m = job.members[:, i, j, l]
        ok = np.flatnonzero(m >= 0)
        vals[ok, i * t : (i + 1) * t, j * t : (j + 1) * t, l * t : (l + 1) * t] = vv[m[ok]]
    infer = sub == pruning.INFER
    vals[sub == pruning.INSIDE] = -band
    vals[infer] = np.clip(phi * dx, -band, band)
    for i, j, l in itertools.product(range(g), repeat=3):  # jobs hold disjoint tiles
        m = job.members[:, i, j, l]
        ok = np.flatnonzero(m >= 0)
        part = (ok, slice(i * t, (i + 1) * t), slice(j * t, (j + 1) * t), slice(l * t, (l + 1) * t))
        lv[m[ok]] = sub[part]
        vv[m[ok]] = vals[part]
    return int(infer.sum())
