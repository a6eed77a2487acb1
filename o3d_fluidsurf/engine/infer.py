"""The inference stage: the network's jobs on every stagger, queued without a barrier.

:func:`infer` runs it; with band skipping (``ReconstructionParams.band_skipping``) the
stage is :func:`o3d_fluidsurf.engine.band_skip.infer_band_skipping`, which runs the
coarse stagger first through the same :class:`Inference`.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.engine.features import StaggeredFeatures
from o3d_fluidsurf.engine.jobs import plan_jobs
from o3d_fluidsurf.engine.network_stage import JobCounts, Network, OnePassNetwork, StaggerJobs, run_job
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BlockGrid

__all__ = ["Inference", "Inferred", "Skipped", "infer", "feature_margin", "initial_values", "STAGGERS"]

#: The eight staggers (fine-node parities) in the order they are queued.
STAGGERS: tuple[tuple[int, int, int], ...] = tuple((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1))


class Skipped(NamedTuple):
    """Nodes the band skipping left out of the network (inside, outside) and recomputed by its fallback."""

    inside: int
    outside: int
    fallback: int


class Inferred(NamedTuple):
    """What the inference stage hands on: per-job counts and, with band skipping, what it skipped."""

    counts: list[JobCounts]
    skipped: Skipped | None


@dataclass
class Inference:
    """What every job of a reconstruction's inference shares, and how its jobs are run.

    feats : the :class:`StaggeredFeatures` of all staggers (doubling) or the coarse grid;
    tiles : (T, 3) int64; labels, values : (T, E, E, E) int8 / float32, written in place
    by the jobs; band : the band's half-width (world units); network : the per-stagger
    network, or a one-pass one (:func:`o3d_fluidsurf.engine.one_pass.infer_one_pass` runs
    its jobs); pool : the network's worker threads, or None (jobs run here, one at a
    time, their kernels on all threads).
    """

    feats: StaggeredFeatures | BlockGrid
    tiles: np.ndarray
    labels: np.ndarray
    values: np.ndarray
    band: float
    params: ReconstructionParams
    network: Network | OnePassNetwork
    dx: float
    pool: ThreadPoolExecutor | None

    def stagger_tasks(
        self,
        abc: tuple[int, int, int],
        need: np.ndarray,
        *,
        labels: np.ndarray | None = None,
        values: np.ndarray | None = None,
        band: float | None = None,
    ) -> list[Callable[[], JobCounts]]:
        """The network's jobs on one stagger, to run in any order (each writes its own tiles'
        nodes into ``labels`` and ``values``, by default the stage's own).

        ``need`` (T,) bool, the tiles with a node of this stagger labelled to infer by
        pruning's occupancy rule (the feature rule, applied in the jobs, may prune more).
        """
        p = self.params
        if not isinstance(self.network, Network):
            raise TypeError(f"stagger jobs need a per-stagger Network, got {type(self.network).__name__}")
        labels = self.labels if labels is None else labels
        values = self.values if values is None else values
        todo = np.flatnonzero(need)
        if todo.size == 0:
            return []
        a, b, c = abc
        view = (
            (slice(None), slice(a, None, 2), slice(b, None, 2), slice(c, None, 2)) if p.doubling else (slice(None),) * 4
        )
        feats = self.feats
        ctx = StaggerJobs(
            labels=labels,
            values=values,
            abc=(a, b, c),
            step=2 if p.doubling else 1,
            tile=p.tile_nodes,
            k=feature_margin(p),
            feature_min=p.prune_feature_min,
            grid=feats.stagger(abc) if isinstance(feats, StaggeredFeatures) else feats,
            dx=self.dx,
            band=self.band if band is None else band,
            network=self.network,
            # on the network's worker threads the kernels run on the calling thread
            parallel=self.pool is None,
        )
        jobs = plan_jobs(self.tiles, todo, labels[view], p.tile_nodes, p.batch_tiles)
        return [functools.partial(run_job, ctx, job) for job in jobs]

    def run(self, per_stagger: list[list[Callable[[], JobCounts]]]) -> list[JobCounts]:
        """Run the jobs of several staggers, interleaved by stagger (no barrier between them:
        the jobs of different staggers write different nodes), on the pool when there is one."""
        tasks = [task for group in itertools.zip_longest(*per_stagger) for task in group if task is not None]
        if self.pool is None:
            return [task() for task in tasks]
        return list(self.pool.map(lambda task: task(), tasks))

    def run_staggers(self, staggers: list[tuple[int, int, int]], need: np.ndarray) -> list[JobCounts]:
        """Every job of ``staggers`` in one queue; ``need`` (T, 2, 2, 2) or (T, 1, 1, 1) bool per tile and stagger."""
        return self.run([self.stagger_tasks(abc, need[:, abc[0], abc[1], abc[2]]) for abc in staggers])


def feature_margin(params: ReconstructionParams) -> int:
    """Cells beyond a tile's windows that the feature rule of pruning reads."""
    p = params
    return int(np.ceil(p.prune_margin)) if p.prune == "occupancy" and p.prune_feature_min > 0 else 0


def infer(inference: Inference, infer_any: np.ndarray) -> Inferred:
    """The stage without band skipping: every stagger's jobs in one queue.

    infer_any : (T, 2, 2, 2) bool with doubling (else (T, 1, 1, 1)), the pruning stage's flags.
    """
    staggers = list(STAGGERS) if inference.params.doubling else [(0, 0, 0)]
    return Inferred(inference.run_staggers(staggers, infer_any), None)


def initial_values(labels: np.ndarray, band: float) -> np.ndarray:
    """φ before inference: ``−band`` on inside nodes, ``+band`` elsewhere, (T, E, E, E) float32."""
    return np.where(labels == pruning.INSIDE, np.float32(-band), np.float32(band))
