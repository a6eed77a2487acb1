"""Other surface reconstruction methods behind one interface, for comparisons.

Every method is a callable ``method(positions, *, voxel_size, particle_spacing, **options)
-> FluidSurface``:

positions : (N, 3) array_like or open3d point cloud, particle positions.
voxel_size : float, absolute length, the output spacing ``h`` of φ (every method gives
    φ on nodes ``N · h``, so results are compared at the same resolution; for
    splashsurf, its cube size).
particle_spacing : float, absolute length, the particles' mean spacing ``Δp`` (cube
    root of the volume per particle); methods derive their radii from it.
band : float, half-width of the band in units of ``h`` (default 8, as ours).

The returned :class:`~o3d_fluidsurf.FluidSurface` ``sample()``s and meshes like ours.

Baselines (settings and the choices that are ours are documented in each module):

- ``"zhu_bridson"``: Zhu & Bridson 2005, averaged-position spheres (:mod:`.zhu_bridson`);
- ``"yu_turk"``, ``"pahi"``: anisotropic kernels of Yu & Turk 2013 and the Pahi variant
  with square roots of the singular values (:mod:`.anisotropic`);
- ``"ours_tricubic"``: ours without doubling (the coarse lattice, ``h = Δx``), resampled to
  ``h = Δx/2`` by tricubic interpolation (:func:`o3d_fluidsurf.ops.resample.upsample_tricubic`):
  the baseline with no training that a one-pass model must beat on steadiness (issue #24);
- ``"splashsurf"``, ``"splashsurf_smoothed"``: splashsurf's level-set function, and the
  signed distance to its weighted-Laplacian-smoothed mesh (:mod:`.splashsurf`; needs the
  optional ``pysplashsurf``, extra ``baselines``).

All give φ negative inside, in world units, on nodes ``N · h`` within reach of the
particles (sparse 8³ blocks), clamped to ``±band`` (default ``8h``, ours' ``4Δx``);
``+band`` where no particle reaches.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from o3d_fluidsurf.baselines.anisotropic import pahi, yu_turk
from o3d_fluidsurf.baselines.splashsurf import splashsurf, splashsurf_smoothed
from o3d_fluidsurf.baselines.zhu_bridson import zhu_bridson
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["METHODS", "ours", "ours_tricubic", "pahi", "splashsurf", "splashsurf_smoothed", "yu_turk", "zhu_bridson"]


def ours(positions: np.ndarray, *, voxel_size: float, particle_spacing: float, **kwargs: Any) -> FluidSurface:
    """Our CNN with resolution doubling: feature cells ``Δx = 2h``."""
    from o3d_fluidsurf.engine.reconstruct import reconstruct

    return reconstruct(positions, 2.0 * voxel_size, **kwargs)


def ours_tricubic(positions: np.ndarray, *, voxel_size: float, particle_spacing: float, **kwargs: Any) -> FluidSurface:
    """Our CNN on the coarse lattice only (``doubling=False``, feature cells ``Δx = 2h``, φ at
    spacing Δx), resampled to ``h = Δx/2`` by tricubic interpolation. ``params`` (a
    ReconstructionParams, default ones) is used with ``doubling=False``; the other
    options go to :func:`~o3d_fluidsurf.engine.reconstruct.reconstruct`."""
    from o3d_fluidsurf.engine.reconstruct import reconstruct
    from o3d_fluidsurf.ops.resample import upsample_tricubic
    from o3d_fluidsurf.params import ReconstructionParams

    params = kwargs.pop("params", None) or ReconstructionParams()
    coarse = reconstruct(positions, 2.0 * voxel_size, params=dataclasses.replace(params, doubling=False), **kwargs)
    return upsample_tricubic(coarse)


#: name → method; baselines register themselves here.
METHODS: dict[str, Callable[..., FluidSurface]] = {
    "ours": ours,
    "ours_tricubic": ours_tricubic,
    "zhu_bridson": zhu_bridson,
    "yu_turk": yu_turk,
    "pahi": pahi,
    "splashsurf": splashsurf,
    "splashsurf_smoothed": splashsurf_smoothed,
}
