"""Zhu & Bridson 2005, "Animating sand as a fluid" (§ surface reconstruction):
averaged-position spheres.

    φ(x) = |x − x̄(x)| − r̄(x),   x̄ = Σ w_i x_i / Σ w_i,   r̄ = Σ w_i r_i / Σ w_i,
    w_i = k(|x − x_i| / R),       k(s) = max(0, 1 − s²)³.

Settings. All particles share one radius, so ``r̄ = r`` wherever a particle is within
``R``. We take ``r = Δp`` and ``R = 2Δp`` (Δp the mean particle spacing), the values of
PhysBAM's implementation of this method (``SURFACE_RECONSTRUCTION_ZHU_AND_BRIDSON``,
C. Jiang 2013: ``particle_radii = Δp``, ``radius_of_neighborhood = 2Δp``; PhysBAM is the public
simulation library of Fedkiw's group). Zhao et al. (§4, docs/method.md §10) name the baseline but
give no settings, and Zhu & Bridson's own text is not in this repository. Both are options (``radius_factor``, ``neighborhood_factor``). The
optional grid smoothing passes of Zhu & Bridson are not applied (φ is the raw field).

φ is negative inside, in world units (it is a distance-like function: ``|∇φ| ≈ 1``
where the neighbourhood is one-sided), ``≈ −r`` deep inside, and ``+band`` at nodes
with no particle within ``R``; all values are clamped to ``±band``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from o3d_fluidsurf.baselines._common import (
    DEFAULT_BAND_H,
    check_inputs,
    make_scatter,
    splat_kernels,
    surface_from_blocks,
)
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["zhu_bridson"]


def zhu_bridson(
    positions: Any,
    *,
    voxel_size: float,
    particle_spacing: float,
    radius_factor: float = 1.0,
    neighborhood_factor: float = 2.0,
    band: float = DEFAULT_BAND_H,
) -> FluidSurface:
    """Zhu & Bridson's averaged-sphere field on the nodes within ``R`` of a particle.

    Parameters
    ----------
    positions, voxel_size, particle_spacing, band : as every baseline takes them (:mod:`o3d_fluidsurf.baselines`).
    radius_factor : float, particle radius ``r`` in units of Δp (default 1).
    neighborhood_factor : float, kernel radius ``R`` in units of Δp (default 2).

    Returns
    -------
    FluidSurface; ``stats`` holds the parameters and timings.
    """
    t0 = time.perf_counter()
    p, h, dp, band_w = check_inputs(positions, voxel_size, particle_spacing, band)
    r = dp * _positive(radius_factor, "radius_factor")
    big_r = dp * _positive(neighborhood_factor, "neighborhood_factor")
    sc = make_scatter(p, h, big_r)
    acc = np.zeros((sc.n_blocks, 8, 8, 8, 4), np.float64)
    splat_kernels().scatter_zb(sc.block_coords, sc.offsets, sc.particles, sc.u, big_r / h, acc)
    sw = acc[..., 0]
    has = sw > 0.0
    # acc[..., 1:] / Σw is x̄ − x in node units
    dist = np.linalg.norm(acc[..., 1:], axis=-1) / np.where(has, sw, 1.0)
    phi = np.where(has, dist * h - r, band_w)
    stats = {
        "method": "zhu_bridson",
        "radius": r,
        "neighborhood_radius": big_r,
        "band": band_w,
        "seconds": time.perf_counter() - t0,
    }
    return surface_from_blocks(sc, phi, h, band_w, stats)


def _positive(value: Any, name: str) -> float:
    from o3d_fluidsurf.structures.particles import check_voxel_size

    return check_voxel_size(value, name=name)
