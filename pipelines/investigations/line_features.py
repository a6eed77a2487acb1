"""What the network can see of a line of particles: features and outputs against spacing.

Issue #16 asks the line of the merging experiment to join at 2.0 ± 0.3Δx, the spacing
where the union-of-spheres target (radius Δx) joins. This measures, for a straight line
of particles ``s`` apart (``s`` in Δx):

* the feature field ``m(x) = Σ_p W(|x − u_p|) / ρ_p`` (docs/method.md §3: Poly6,
  ``R = 3Δx``, the library's own :func:`poly6` and :func:`particle_density`) on the
  plane through a particle and on the plane through the midpoint of two particles, at
  distances ``r`` from the line's axis — the cell features are samples of this field;
* each model's φ at that midpoint (a real ``reconstruct``; the line turned off the grid
  axes like the merging experiment's) against the target ``s/2 − 1`` (Δx).

    python -m pipelines.investigations.line_features [--models v1,v2-w12] [--md out/line_features.md]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pipelines.investigations.output import emit_markdown

SPACINGS = (1.5, 2.0, 2.3, 2.5, 3.0, 3.5, 4.0)
RADII = (0.0, 0.5, 1.0, 1.5, 2.0)
LINE_PARTICLES = 41


def feature_profile(s: float, radii: tuple[float, ...] = RADII) -> tuple[np.ndarray, np.ndarray]:
    """``m`` through a particle and through a midpoint at each radius → two ``(len(radii),)`` arrays."""
    from o3d_fluidsurf.engine.features import poly6
    from o3d_fluidsurf.engine.neighbors import particle_density

    n = LINE_PARTICLES
    u = np.zeros((n, 3))
    u[:, 0] = (np.arange(n) - n // 2) * s + 50.0
    u[:, 1:] = 50.0
    inv_rho = 1.0 / particle_density(u)
    centre = u[n // 2]

    def m(p: np.ndarray) -> float:
        return float(np.sum(poly6(np.sum((u - p) ** 2, axis=1)) * inv_rho))

    through_particle = np.array([m(centre + [0.0, r, 0.0]) for r in radii])
    through_mid = np.array([m(centre + [0.5 * s, r, 0.0]) for r in radii])
    return through_particle, through_mid


def midpoint_phi(model: str, s: float, dx: float = 0.02) -> float:
    """φ / Δx of ``model`` at the midpoint of the line's two middle particles."""
    import o3d_fluidsurf as fs
    from pipelines.evaluation.merging import FRAME

    n = 16
    x = ((np.arange(n) - 0.5 * (n - 1)) * s * dx)[:, None] * FRAME[:, 0][None, :] + 0.5 + 0.0031
    surface = fs.reconstruct(x, voxel_size=dx, model=model)
    return float(surface.sample((0.5 * (x[n // 2 - 1] + x[n // 2]))[None])[0]) / dx


def report(models: list[str]) -> str:
    L = ["### Features of a line of particles (Δx units)\n"]
    L.append("`m` through a particle / through a midpoint, at distance r from the line's axis:\n")
    L.append("| s / Δx | " + " | ".join(f"r = {r:g}" for r in RADII) + " | largest relative difference |")
    L.append("|---|" + "|".join("---" for _ in RADII) + "|---|")
    for s in SPACINGS:
        a, b = feature_profile(s)
        rel = np.max(np.abs(b - a)) / max(float(a[0]), 1e-12)
        L.append(f"| {s:g} | " + " | ".join(f"{x:.3f} / {y:.3f}" for x, y in zip(a, b)) + f" | {rel * 100:.1f} % |")
    L.append("")
    if models:
        L.append("φ / Δx at the midpoint of two particles of the line (target: the union of radius-Δx spheres):\n")
        L.append("| s / Δx | target | " + " | ".join(models) + " |")
        L.append("|---|---|" + "|".join("---" for _ in models) + "|")
        for s in SPACINGS:
            L.append(f"| {s:g} | {s / 2 - 1:+.2f} | " + " | ".join(f"{midpoint_phi(m, s):+.3f}" for m in models) + " |")
        L.append("")
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--models", default="v1", help="comma-separated shipped names or model files ('' for none)")
    ap.add_argument("--md", type=Path, default=None, help="also write the tables here")
    a = ap.parse_args(argv)
    text = report([m for m in a.models.split(",") if m])
    return emit_markdown(text, a.md)


if __name__ == "__main__":
    sys.exit(main())
