"""The network stage: run one :class:`~o3d_fluidsurf.engine.jobs.Job` and store its nodes.

A job gathers the feature boxes of its regions, applies the feature rule of pruning,
runs the network on the crops and writes the inferred values and the final labels into
the reconstruction's per-tile arrays. Jobs hold disjoint tiles, so they run on several
threads at once. The compiled path (label gather and store in numba, no GIL between
workers) and the numpy reference give the same values; :meth:`Network.prepare` chooses
once (:func:`~o3d_fluidsurf.kernels.runtime.use_compiled`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from o3d_fluidsurf._types import Precision
from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.engine.jobs import Job
from o3d_fluidsurf.kernels.network_stage import job_labels, job_store
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.model.inference import PreparedNetwork, PreparedOnePass, prepare_network, prepare_one_pass, run_dense
from o3d_fluidsurf.model.network import SHRINK, FluidSDFNet, dense_macs, head_rows
from o3d_fluidsurf.model.one_pass import FEATURES_DEFAULT, HEAD_STAGGER, OnePassSDFNet, one_pass_dense_macs
from o3d_fluidsurf.structures.blocks import BlockGrid

__all__ = ["JobCounts", "Network", "OnePassNetwork", "StaggerJobs", "run_job"]


def _compiled() -> bool:
    """The network stage's one backend choice (both networks' label kernels)."""
    return use_compiled()


class JobCounts(NamedTuple):
    """What one job did: nodes inferred, nodes the network computed (crops), FLOPs."""

    inferred: int
    computed: int
    flops: int


@dataclass
class Network:
    """The prepared model and how to call it on boxes of features; counts FLOPs per crop shape.

    ``compiled``: the jobs' label gather and store run compiled (else their numpy
    reference); chosen once, with the network's head, by :meth:`prepare`.
    """

    prepared: PreparedNetwork
    compiled: bool
    _macs: dict[tuple[int, int, int], tuple[int, int]] = field(default_factory=dict)

    @classmethod
    def prepare(cls, model: FluidSDFNet, precision: Precision, device: torch.device) -> Network:
        """The network stage's one backend choice: compiled kernels and head, or the references."""
        return cls(prepare_network(model, precision, device), _compiled())

    @property
    def net(self) -> FluidSDFNet:
        return self.prepared.net

    @property
    def device(self) -> torch.device:
        return self.prepared.device

    @property
    def head(self) -> str:
        """``"stagger"``: the network runs once per stagger."""
        return HEAD_STAGGER

    @property
    def features(self) -> tuple[str, ...]:
        """The input features: ``("m_c",)``, SPEC §3's (a per-stagger network reads nothing else)."""
        return FEATURES_DEFAULT

    @property
    def precision(self) -> Precision:
        return self.prepared.precision

    @property
    def compiled_conv0(self) -> bool:
        """conv0 and the crops in one compiled pass (CPU, compiled head), else numpy copies and run_dense."""
        return self.prepared.head is not None

    def values(
        self, big: np.ndarray, k: int, edge: int, want: np.ndarray, lo: np.ndarray, crop: tuple[int, int, int]
    ) -> np.ndarray:
        """φ/Δx of the nodes ``want`` (S, edge, edge, edge) bool of the boxes ``big`` (widened by
        ``k`` cells for the feature rule), in the order of the nodes over the whole box.

        The network runs on the nodes ``lo[i] + [0, crop)`` of box ``i`` (every wanted node lies there).
        """
        if self.compiled_conv0:
            # the same values as below (see FluidSDFNet.dense_values_boxes)
            return self.prepared.dense_values_boxes(big, k, lo, want, crop)
        if tuple(crop) == (edge, edge, edge):
            cells = big[:, k : k + edge + SHRINK, k : k + edge + SHRINK, k : k + edge + SHRINK]
            return run_dense(
                self.net, cells, device=self.device, precision=self.precision, mask=want, head=self.prepared.head
            )
        cx, cy, cz = (int(e) for e in crop)
        cells = np.empty((len(big), cx + SHRINK, cy + SHRINK, cz + SHRINK), np.float32)
        sub = np.empty((len(big), cx, cy, cz), np.bool_)
        for i, (x, y, z) in enumerate(lo.tolist()):
            cells[i] = big[i, k + x : k + x + cx + SHRINK, k + y : k + y + cy + SHRINK, k + z : k + z + cz + SHRINK]
            sub[i] = want[i, x : x + cx, y : y + cy, z : z + cz]
        return run_dense(
            self.net, cells, device=self.device, precision=self.precision, mask=sub, head=self.prepared.head
        )

    def flops(self, crop: tuple[int, int, int], regions: int, head_nodes: int) -> int:
        """FLOPs (2 per multiply-add) of one call: ``regions`` boxes of ``crop + 7`` cells, the
        head on ``head_nodes`` nodes (padded, as it runs)."""
        if not regions:
            return 0
        key = (int(crop[0]), int(crop[1]), int(crop[2]))
        got = self._macs.get(key)
        if got is None:
            box = tuple(e + SHRINK for e in key)
            trunk = dense_macs(self.net.channels, self.net.hidden, box, head_nodes=0)
            head = dense_macs(self.net.channels, self.net.hidden, box, head_nodes=1)
            got = self._macs[key] = (sum(trunk.values()), head["linear0"] + head["linear1"] + head["linear2"])
        trunk_macs, per_row = got
        return 2 * (regions * trunk_macs + head_rows(head_nodes) * per_row)


@dataclass
class OnePassNetwork:
    """A prepared one-pass model in the engine: the network on 8- (or 1-) channel boxes, FLOPs per crop.

    ``compiled``: the jobs' label gather and store run compiled (else their numpy
    reference), chosen once by :meth:`prepare`; the network itself runs in torch
    (:class:`~o3d_fluidsurf.model.inference.PreparedOnePass`).
    """

    prepared: PreparedOnePass
    compiled: bool
    _macs: dict[tuple[int, int, int], tuple[int, int]] = field(default_factory=dict)

    @classmethod
    def prepare(cls, model: OnePassSDFNet, precision: Precision, device: torch.device) -> OnePassNetwork:
        """The one-pass network stage's backend choice: compiled label kernels, or the references."""
        return cls(prepare_one_pass(model, precision, device), _compiled())

    @property
    def head(self) -> str:
        return self.prepared.net.head

    @property
    def inputs(self) -> int:
        return self.prepared.net.inputs

    @property
    def features(self) -> tuple[str, ...]:
        """The input features the network reads (``("m_c",)`` or ``("m_c", "rho_R1.5")``)."""
        return self.prepared.net.features

    @property
    def precision(self) -> Precision:
        return self.prepared.precision

    def values(
        self, big: np.ndarray, k: int, edge: int, want: np.ndarray, lo: np.ndarray, crop: tuple[int, int, int]
    ) -> np.ndarray:
        """``(want.sum(), 8)`` float32 ``φ/Δx`` of the coarse nodes ``want`` (S, edge, edge, edge) bool
        of the boxes ``big`` (S, inputs, edge + 7 + 2k, …), in ``np.nonzero(want)`` order; the
        network runs on the nodes ``lo[i] + [0, crop)`` of box ``i``."""
        cx, cy, cz = (int(e) for e in crop)
        if (cx, cy, cz) == (edge, edge, edge):
            cells = big[:, :, k : k + edge + SHRINK, k : k + edge + SHRINK, k : k + edge + SHRINK]
            return self.prepared.values(cells, want)
        cells = np.empty((len(big), big.shape[1], cx + SHRINK, cy + SHRINK, cz + SHRINK), np.float32)
        sub = np.empty((len(big), cx, cy, cz), np.bool_)
        for i, (x, y, z) in enumerate(lo.tolist()):
            cells[i] = big[i, :, k + x : k + x + cx + SHRINK, k + y : k + y + cy + SHRINK, k + z : k + z + cz + SHRINK]
            sub[i] = want[i, x : x + cx, y : y + cy, z : z + cz]
        return self.prepared.values(cells, sub)

    def flops(self, crop: tuple[int, int, int], regions: int, head_nodes: int) -> int:
        """FLOPs (2 per multiply-add) of one call: ``regions`` boxes of ``crop + 7`` cells, the head
        on ``head_nodes`` coarse nodes (padded, as it runs)."""
        if not regions:
            return 0
        key = (int(crop[0]), int(crop[1]), int(crop[2]))
        got = self._macs.get(key)
        if got is None:
            net = self.prepared.net
            box = tuple(e + SHRINK for e in key)
            macs = one_pass_dense_macs(net.inputs, net.channels, net.hidden, box)
            nodes = int(np.prod(key))
            per_row = -(-(macs["linear0"] + macs["linear1"] + macs["linear2"]) // nodes)
            trunk = macs["conv0"] + macs["conv1"] + macs["conv2"] + macs["conv3"]
            got = self._macs[key] = (trunk, per_row)
        trunk_macs, per_row = got
        return 2 * (regions * trunk_macs + head_rows(head_nodes) * per_row)


@dataclass
class StaggerJobs:
    """What every job of one stagger shares.

    labels, values : (T, E, E, E) int8 / float32, the reconstruction's per-tile labels and
    values on all staggers (written in place); abc : the stagger; step : 2 with doubling
    (fine nodes of one parity), else 1; tile : coarse nodes per tile edge; k : cells of the
    feature rule's margin (0: no feature rule); feature_min : its threshold; grid : this
    stagger's features; dx, band : Δx and the band's half-width (world units); parallel :
    the kernels on all threads (True: jobs run one at a time) or on the calling one.
    """

    labels: np.ndarray
    values: np.ndarray
    abc: tuple[int, int, int]
    step: int
    tile: int
    k: int
    feature_min: float
    grid: BlockGrid
    dx: float
    band: float
    network: Network
    parallel: bool


def run_job(ctx: StaggerJobs, job: Job) -> JobCounts:
    """Run ``job`` and store its nodes into ``ctx.labels`` / ``ctx.values``."""
    edge = job.members.shape[1] * ctx.tile
    # Coarse nodes [o, o + E) need the cells [o − 4, o + E + 3), k more on each side.
    big = ctx.grid.gather_boxes(job.origins - 4 - ctx.k, edge + SHRINK + 2 * ctx.k, parallel=ctx.parallel)
    deep = (
        pruning.feature_inside(big, edge, ctx.feature_min, parallel=ctx.parallel, compiled=ctx.network.compiled)
        if ctx.k
        else None
    )
    if ctx.network.compiled:
        return _run_job_compiled(ctx, job, big, deep, edge)
    return _run_job_numpy(ctx, job, big, deep, edge)


def _run_job_compiled(ctx: StaggerJobs, job: Job, big: np.ndarray, deep: np.ndarray | None, edge: int) -> JobCounts:
    a, b, c = ctx.abc
    empty = np.zeros((0, 1, 1, 1), np.bool_)
    sub_labels = job_labels(ctx.labels, job.members, ctx.tile, a, b, c, ctx.step, empty if deep is None else deep)
    infer = sub_labels == pruning.INFER
    run = np.flatnonzero(infer.reshape(len(job.origins), -1).any(axis=1))
    phi = np.zeros(0, np.float32)
    if run.size:
        boxes = big if run.size == len(job.origins) else big[run]
        phi = ctx.network.values(boxes, ctx.k, edge, infer[run], job.crop_lo[run], job.crop)
    n = int(
        job_store(
            ctx.labels, ctx.values, job.members, ctx.tile, a, b, c, ctx.step, sub_labels, phi,
            np.float32(ctx.dx), np.float32(ctx.band),
        )
    )  # fmt: skip
    return JobCounts(n, int(run.size) * int(np.prod(job.crop)), ctx.network.flops(job.crop, run.size, n))


def _run_job_numpy(ctx: StaggerJobs, job: Job, big: np.ndarray, deep: np.ndarray | None, edge: int) -> JobCounts:
    """The reference of :func:`_run_job_compiled`."""
    a, b, c = ctx.abc
    tile, band, mem = ctx.tile, ctx.band, job.members
    view = (
        (slice(None), slice(a, None, 2), slice(b, None, 2), slice(c, None, 2)) if ctx.step == 2 else (slice(None),) * 4
    )
    lv, vv = ctx.labels[view], ctx.values[view]  # this stagger's nodes, tile by tile (views)
    g = mem.shape[1]
    n_boxes = len(job.origins)
    sub_labels = np.full((n_boxes, edge, edge, edge), pruning.OUTSIDE, np.int8)
    sub_values = np.zeros((n_boxes, edge, edge, edge), np.float32)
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
    run = np.flatnonzero(infer.reshape(n_boxes, -1).any(axis=1))
    if run.size:
        phi = ctx.network.values(big[run], ctx.k, edge, infer[run], job.crop_lo[run], job.crop)
        sub_run = sub_values[run]
        sub_run[infer[run]] = np.clip(phi * np.float32(ctx.dx), -band, band)
        sub_values[run] = sub_run
    # jobs hold disjoint tiles: concurrent writes never overlap
    for members, part in parts:
        ctx.labels[(members,) + view[1:]] = sub_labels[part]
        ctx.values[(members,) + view[1:]] = sub_values[part]
    n = int(infer.sum())
    return JobCounts(n, int(run.size) * int(np.prod(job.crop)), ctx.network.flops(job.crop, run.size, n))
