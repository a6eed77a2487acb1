"""Memory budget and grid limits: checked before the big arrays of a stage are allocated."""

from __future__ import annotations

import math
import warnings

import numpy as np

from o3d_fluidsurf.engine.features import KERNEL_RADIUS
from o3d_fluidsurf.errors import InputError, InputWarning, MemoryBudgetError
from o3d_fluidsurf.formats.vdb_read import COORD_LIMIT
from o3d_fluidsurf.model.network import SHRINK
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BLOCK, KEY_LIMIT, column_max, column_min

__all__ = [
    "estimate_memory",
    "check_budget",
    "check_extent",
    "check_voxel_range",
    "FEATURE_REACH_FINE",
    "MIN_CELLS_ACROSS",
]

#: Nodes kept clear of OpenVDB's coordinate limit: the band and the tiles reach beyond the particles.
COORD_MARGIN = 1 << 16
#: Fewer Δx cells than this across the particles' extent cannot resolve a surface.
MIN_CELLS_ACROSS = 8

# Peak bytes of the fixed-size temporaries, an upper estimate (not a measurement): the
# numpy splat's batches (16384 × 216 × ~100 B) and one neighbour batch.
_FIXED_BYTES = 600 * 1024**2
#: Margin (fine cells) beyond a node's window within which particles still feed its
#: features: the kernel radius R = 3Δx = 6 fine cells.
FEATURE_REACH_FINE = int(2 * KERNEL_RADIUS)


def estimate_memory(
    n_particles: int,
    n_tiles: int,
    params: ReconstructionParams,
    feature_blocks: int | None = None,
    feature_channels: int = 1,
) -> int:
    """Upper estimate (bytes) of the peak memory of a reconstruction.

    Counts the per-tile buffers (output values, labels, counts), the feature grid,
    per-particle arrays and fixed temporaries. The feature grid holds all eight
    staggers at once (16³ floats per 8³ block of cells) with doubling: given the
    number of its blocks (``feature_blocks``, known once pruning is done) it is counted
    exactly; before that, as one stagger's input boxes per tile, which underestimates
    scattered particles: the neighbours stage checks the budget again with the count.
    ``feature_channels``: 2 for a network that also reads the absolute-density channel
    (issue #25), whose grid is as large as ``m_c``'s.
    """
    t = params.tile_nodes
    fine = 2 * t if params.doubling else t
    per_tile = fine**3 * (4 + 1) + (2 * t) ** 3 * 4
    if feature_blocks is None:
        features = n_tiles * (t + SHRINK + BLOCK) ** 3 * 4 * 2
    else:
        features = int(feature_blocks) * (2 * BLOCK if params.doubling else BLOCK) ** 3 * 4 * int(feature_channels)
    per_particle = 3 * 8 * 6 + 8 * 4
    return int(n_tiles * per_tile + features + n_particles * per_particle + _FIXED_BYTES)


def check_budget(estimate: int, params: ReconstructionParams, dx: float, what: str) -> None:
    """Refuse a reconstruction whose ``estimate`` (bytes) is over ``params.memory_budget_bytes``."""
    if estimate > params.memory_budget_bytes:
        raise MemoryBudgetError(
            f"this reconstruction needs about {estimate / 1024**3:.2f} GiB ({what} at voxel_size={dx:g}), "
            f"over the budget of {params.memory_budget_bytes / 1024**3:.2f} GiB: raise voxel_size or "
            "ReconstructionParams.memory_budget_bytes"
        )


def check_extent(fine_cells: np.ndarray, dx: float) -> None:
    """Refuse particles that span more fine cells along an axis than the block keys can address."""
    extent = column_max(fine_cells) - column_min(fine_cells)
    if int(extent.max()) >= (KEY_LIMIT - 4) * BLOCK:
        raise MemoryBudgetError(_span_message(float(extent.max()), (KEY_LIMIT - 4) * BLOCK, dx, "voxel_size"))


def _span_message(span: float, limit: int, dx: float, name: str) -> str:
    return (
        f"the particles span {span:,.0f} fine cells along one axis at {name}={dx:g}, "
        f"more than the grid's limit of {limit:,}: drop stray particles with a particle domain "
        f"(--particle-aabb-min/--particle-aabb-max, or ReconstructionParams(particle_aabb=...)) or raise {name}"
    )


def check_voxel_range(positions: np.ndarray, dx: float, *, doubling: bool = True, name: str = "voxel_size") -> None:
    """Refuse a ``dx`` the grid cannot hold, warn of one that cannot resolve the fluid.

    All in floating point, before any integer cast (which would overflow silently) and
    before any work: the output node indices ``position / h`` (``h = Δx/2`` with doubling)
    must fit OpenVDB's 32-bit coordinates, and the particles' extent in fine cells the
    block keys. A ``dx`` larger than the particles' extent is refused; fewer than
    :data:`MIN_CELLS_ACROSS` cells across it gives an
    :class:`~o3d_fluidsurf.errors.InputWarning` with the number of cells.

    positions : (N, 3) float64, finite; dx : Δx, positive; name : the argument's name in messages.
    """
    f32 = np.finfo(np.float32)
    lo_dx, hi_dx = float(f32.tiny) * 1e3, float(f32.max) / 1e3  # room for the band (±4Δx) and sums of φ
    if not lo_dx <= dx <= hi_dx:
        raise InputError(
            f"{name}={dx:g} is outside [{lo_dx:.3g}, {hi_dx:.3g}]: the distances are stored as float32 "
            "(change the particles' units)"
        )
    h = dx / 2 if doubling else dx
    with np.errstate(all="ignore"):  # 1e300 / 1e-300: inf, compared below, never cast
        lo = positions.min(axis=0) if len(positions) else np.zeros(3)
        hi = positions.max(axis=0) if len(positions) else np.zeros(3)
        reach = float(np.max(np.maximum(np.abs(lo), np.abs(hi)))) / h
        extent = float(np.max(hi - lo))
        cells = extent / dx
    fine_limit = (KEY_LIMIT - 4) * BLOCK
    if not math.isfinite(reach) or reach >= COORD_LIMIT - COORD_MARGIN:
        far = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
        smallest = far / (COORD_LIMIT - COORD_MARGIN) * (2 if doubling else 1)
        raise InputError(
            f"{name}={dx:g} is too small for these particles: they lie up to {reach:.3g} grid nodes from the origin, "
            f"beyond OpenVDB's coordinate range (±{COORD_LIMIT:,}); use {name} ≥ {smallest:.3g}"
        )
    if extent / h >= fine_limit:
        raise MemoryBudgetError(_span_message(extent / h, fine_limit, dx, name))
    if extent > 0 and cells < 1.0:
        raise InputError(
            f"{name}={dx:g} is larger than the particles' extent ({extent:g}: {cells:.3g} cells across); "
            f"at least {MIN_CELLS_ACROSS} cells are needed to resolve a surface, {name} ≤ {extent / MIN_CELLS_ACROSS:.3g}"
        )
    if extent > 0 and cells < MIN_CELLS_ACROSS * (1 - 1e-9):  # 0.8 / 0.1 is 7.999…
        warnings.warn(
            f"{name}={dx:g} leaves {cells:.3g} cells across the particles' extent ({extent:g}); "
            f"at least {MIN_CELLS_ACROSS} are needed to resolve a surface",
            InputWarning,
            stacklevel=3,
        )
