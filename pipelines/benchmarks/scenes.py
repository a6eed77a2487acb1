"""Deterministic synthetic particle scenes for benchmarks and tests."""

from __future__ import annotations

import math

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError

__all__ = ["SPACING", "dam_break_scene"]

#: Lattice spacing of :func:`dam_break_scene` (absolute length): its particle radius,
#: in SPlisHSPlasH's and splashsurf's convention, is half of it.
SPACING = 0.01


def dam_break_scene(n_particles: int, ppc: float = 2.0, seed: int = 0) -> tuple[np.ndarray, float]:
    """A dam-break-like block, a falling sphere and a splash of isolated particles.

    Particles are a jittered lattice (SPH-like) of spacing :data:`SPACING` at ``ppc``
    particles per cell of the returned ``Δx``: 85 % in a 2:1:1 block, 13 % in a sphere
    above it, 2 % scattered.

    Parameters
    ----------
    n_particles : int (>= 100), about how many particles.
    ppc : float (> 0), particles per cell ``Δx³``.
    seed : int, of the jitter and the splash.

    Returns
    -------
    points : (≈n_particles, 3) float64; voxel_size : float, Δx.

    Raises
    ------
    InputError, InputTypeError
        ``n_particles`` below 100 or not an integer; ``ppc`` not a positive number.
    """
    if isinstance(n_particles, bool) or not isinstance(n_particles, (int, np.integer)):
        raise InputTypeError(f"n_particles must be an integer, got {type(n_particles).__name__}")
    if n_particles < 100:
        raise InputError(f"n_particles must be at least 100 (the scene has three parts), got {n_particles}")
    if isinstance(ppc, bool) or not isinstance(ppc, (int, float)) or not (math.isfinite(ppc) and ppc > 0):
        raise InputError(f"ppc must be a positive finite number, got {ppc!r}")
    rng = np.random.default_rng(seed)
    spacing = SPACING
    dx = spacing * ppc ** (1.0 / 3.0)
    n_block = int(0.85 * n_particles)
    side = (n_block / 2.0) ** (1.0 / 3.0)
    nx, ny, nz = int(round(2 * side)), int(round(side)), int(round(side))
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    block = (g + 0.5) * spacing
    r = (0.13 * n_particles * 3 / (4 * np.pi)) ** (1.0 / 3.0)
    m = int(np.ceil(r))
    s = np.stack(np.meshgrid(*(np.arange(-m, m + 1),) * 3, indexing="ij"), -1).reshape(-1, 3)
    s = s[np.linalg.norm(s, axis=1) <= r]
    centre = np.array([0.5 * nx, 0.5 * ny, nz + 1.6 * r])
    sphere = (s + centre) * spacing
    lo = np.array([0.0, 0.0, nz * spacing])
    hi = np.array([nx, ny, nz + 3.5 * r]) * spacing
    splash = rng.uniform(lo, hi, (int(0.02 * n_particles), 3))
    pts = np.concatenate([block, sphere, splash])
    pts[: len(block) + len(sphere)] += rng.uniform(-0.25, 0.25, (len(block) + len(sphere), 3)) * spacing
    return pts, dx
