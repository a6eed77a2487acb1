"""Thin sheets (0.5–1Δx) and filaments (radius ~0.3–1Δx) at 0.5–4 ppc (v2 data).

Both keep the particle count of the fluid they stand for: ``ppc × volume``.

* **Gap.** The outermost particles keep ``gap = min(0.25Δx, thickness/4)`` from the
  analytic surface (thickness: δ for a sheet, the diameter 2r for a filament). For
  structures at least 1Δx thick that is the paper's 0.25Δx; thinner ones keep their
  particles in the middle half, since a 0.25Δx gap on both faces of a 0.5Δx sheet would
  leave no room at all.
* **Sheets**: the shell of thickness δ (uniform in ``sheet_delta``) of a random training
  shape, exact SDF (:class:`~training.shapes.Shell`). Particles fill the middle layer
  ``{φ < −gap}`` at ``ppc·δ/(δ − 2·gap)`` so that the sheet carries ``ppc·δ`` particles
  per unit area.
* **Filaments**: a chain of particles along a circle (torus target) or a segment
  (capped-cylinder target), spacing ``s`` along the centreline (jittered by ±25 %) and
  radial offsets uniform in the disk of radius ``r − gap``. The radius follows from the
  particle count: ``π r² · s · ppc = 1``. ``r`` is drawn uniformly among the radii in
  ``filament_radius`` whose spacing lies in ``filament_spacing``. Thinner filaments at
  the same ppc would have their particles farther apart than ~1Δx: that is the sparse
  configurations' domain, whose target (spheres of radius Δx) says they do not join.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from . import sampling, shapes

__all__ = ["thin_gap", "sample_thin_sheet", "filament_radius_range", "sample_filament"]

SPACING_JITTER = 0.25


def thin_gap(thickness: float) -> float:
    """Gap (Δx) between particles and surface for a structure ``thickness`` thick."""
    return min(sampling.GAP_CELLS, 0.25 * float(thickness))


def sample_thin_sheet(
    rng: np.random.Generator, kind: str, ppc: float, delta_range: tuple[float, float]
) -> tuple[np.ndarray, shapes.Shell, float]:
    """A thin sheet: ``(particles (N, 3), body, gap)`` in cell units."""
    shape = shapes.random_shape(kind, rng, 1.0)
    delta = float(rng.uniform(*delta_range))
    body = shapes.Shell(shape, delta)
    gap = thin_gap(delta)
    fill = ppc * delta / (delta - 2.0 * gap)
    particles = sampling.sample_particles(body, 1.0, fill, rng, gap=gap, method="tiled")
    return particles, body, gap


def filament_radius_range(ppc: float, radius: tuple[float, float], spacing: tuple[float, float]) -> tuple[float, float]:
    """Radii in ``radius`` whose chain spacing ``1/(π r² ppc)`` lies in ``spacing``.

    If none does, the radius of the spacing bound nearest to ``radius`` (one value).
    """
    r_of = lambda s: 1.0 / math.sqrt(math.pi * ppc * s)  # noqa: E731
    lo, hi = max(radius[0], r_of(spacing[1])), min(radius[1], r_of(spacing[0]))
    if lo <= hi:
        return lo, hi
    r = r_of(spacing[1]) if r_of(spacing[1]) > radius[1] else r_of(spacing[0])
    return r, r


def sample_filament(
    rng: np.random.Generator,
    ppc: float,
    radius: tuple[float, float],
    spacing: tuple[float, float],
    centreline: str,
    length_range: tuple[float, float] = (3.0, 15.0),
) -> tuple[np.ndarray, shapes.SolidShape, float]:
    """A filament: ``(particles (N, 3), body, gap)`` in cell units.

    ``centreline`` "torus" (a ring of major radius log-uniform in ``length_range``, ≥ 4r)
    or "capped_cylinder" (half length log-uniform in ``length_range``).
    """
    lo, hi = filament_radius_range(ppc, radius, spacing)
    r = float(rng.uniform(lo, hi)) if hi > lo else lo
    s = 1.0 / (math.pi * r * r * ppc)
    gap = thin_gap(2.0 * r)
    core = r - gap
    rot = Rotation.random(rng=rng).as_matrix()
    centre = rng.random(3)
    size = float(math.exp(rng.uniform(math.log(length_range[0]), math.log(length_range[1]))))
    if centreline == "torus":
        major = max(size, 4.0 * r)
        n = max(3, round(2.0 * math.pi * major / s))
        t = (np.arange(n) + rng.uniform(-SPACING_JITTER, SPACING_JITTER, n)) * (2.0 * math.pi / n) + rng.uniform(
            0, 2 * math.pi
        )
        radial = np.stack([np.cos(t), np.sin(t), np.zeros(n)], -1)
        offs = _disk(rng, n, core)  # (a, b): along the radial direction and along z
        local = radial * (major + offs[:, :1]) + np.array([0.0, 0.0, 1.0]) * offs[:, 1:]
        body: shapes.SolidShape = shapes.Torus(centre, rot, major, r)
    elif centreline == "capped_cylinder":
        half = size
        span = half - gap
        n = max(1, math.floor(2.0 * span / s) + 1)
        z = (np.arange(n) - 0.5 * (n - 1)) * s + rng.uniform(-SPACING_JITTER, SPACING_JITTER, n) * s
        z = np.clip(z, -span, span)
        offs = _disk(rng, n, core)
        local = np.stack([offs[:, 0], offs[:, 1], z], -1)
        body = shapes.CappedCylinder(centre, rot, r, half)
    else:
        raise ValueError(f"unknown filament centreline {centreline!r} (torus, capped_cylinder)")
    return local @ rot.T + centre, body, gap


def _disk(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """(n, 2) points uniform in a disk of ``radius``."""
    a = rng.uniform(0.0, 2.0 * math.pi, n)
    rr = radius * np.sqrt(rng.random(n))
    return np.stack([rr * np.cos(a), rr * np.sin(a)], -1)
