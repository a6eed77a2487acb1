"""Deterministic synthetic particle scenes for benchmarks and tests."""

from __future__ import annotations

import numpy as np

__all__ = ["dam_break_scene"]


def dam_break_scene(n_particles: int, ppc: float = 2.0, seed: int = 0) -> tuple[np.ndarray, float]:
    """A dam-break-like block, a falling sphere and a splash of isolated particles.

    Particles are a jittered lattice (SPH-like) at ``ppc`` particles per cell of the
    returned ``Δx``: 85 % in a 2:1:1 block, 13 % in a sphere above it, 2 % scattered.

    Returns
    -------
    points : (≈n_particles, 3) float64; voxel_size : float, Δx.
    """
    rng = np.random.default_rng(seed)
    spacing = 1.0 / 100.0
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
