"""Memory budget and grid limits: checked before the big arrays of a stage are allocated."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.engine.features import KERNEL_RADIUS
from o3d_fluidsurf.errors import MemoryBudgetError
from o3d_fluidsurf.model.network import SHRINK
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.structures.blocks import BLOCK, KEY_LIMIT, column_max, column_min

__all__ = ["estimate_memory", "check_budget", "check_extent", "FEATURE_REACH_FINE"]

# Peak bytes of the fixed-size temporaries, an upper estimate (not a measurement): the
# numpy splat's batches (16384 × 216 × ~100 B) and one neighbour batch.
_FIXED_BYTES = 600 * 1024**2
#: Margin (fine cells) beyond a node's window within which particles still feed its
#: features: the kernel radius R = 3Δx = 6 fine cells.
FEATURE_REACH_FINE = int(2 * KERNEL_RADIUS)


def estimate_memory(
    n_particles: int, n_tiles: int, params: ReconstructionParams, feature_blocks: int | None = None
) -> int:
    """Upper estimate (bytes) of the peak memory of a reconstruction.

    Counts the per-tile buffers (output values, labels, counts), the feature grid,
    per-particle arrays and fixed temporaries. The feature grid holds all eight
    staggers at once (16³ floats per 8³ block of cells) with doubling: given the
    number of its blocks (``feature_blocks``, known once pruning is done) it is counted
    exactly; before that, as one stagger's input boxes per tile, which underestimates
    scattered particles: the neighbours stage checks the budget again with the count.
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
        raise MemoryBudgetError(
            f"the particles span {int(extent.max()):,} fine cells along one axis at voxel_size={dx:g}, "
            f"more than the grid's limit of {(KEY_LIMIT - 4) * BLOCK:,}: drop stray particles with a particle domain "
            "(--particle-aabb-min/--particle-aabb-max, or ReconstructionParams(particle_aabb=...)) or raise voxel_size"
        )
