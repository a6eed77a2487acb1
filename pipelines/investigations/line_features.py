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

``--candidates`` (issue #25) measures the same contrast for the candidate input channels
that carry absolute density: the Shepard feature ``m_c`` itself, the un-normalised kernel
sum ``ρ_c·Δx³ = Σ_p W(|x − u_p|, 3Δx)``, a second Poly6 sum of smaller support
``Σ_p W(|x − u_p|, R)`` (not divided by ``ρ_p``) for R = 1, 1.5, 2Δx, and the particle
count of the cell (over random sub-cell offsets of the line against the grid: its mean
at a particle / at a midpoint, and its spread at a particle):

    python -m pipelines.investigations.line_features --candidates --models '' [--md out/candidates.md]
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


#: Candidate channels of issue #25: name → the Poly6 support (Δx) and whether it is divided by ρ_p.
CANDIDATES: dict[str, tuple[float, bool]] = {
    "m_c": (3.0, True),
    "rho_c": (3.0, False),
    "rho_R1": (1.0, False),
    "rho_R1.5": (1.5, False),
    "rho_R2": (2.0, False),
}
CANDIDATE_SPACINGS = (1.5, 2.0, 2.5, 3.0)
#: Random sub-cell offsets of the line for the per-cell particle count.
COUNT_OFFSETS = 64


def _line(s: float) -> np.ndarray:
    u = np.zeros((LINE_PARTICLES, 3))
    u[:, 0] = (np.arange(LINE_PARTICLES) - LINE_PARTICLES // 2) * s + 50.0
    u[:, 1:] = 50.0
    return u


def candidate_profile(name: str, s: float, radii: tuple[float, ...] = RADII) -> tuple[np.ndarray, np.ndarray]:
    """Candidate ``name`` of :data:`CANDIDATES` through a particle and through a midpoint → two ``(len(radii),)`` arrays."""
    from o3d_fluidsurf.engine.features import poly6
    from o3d_fluidsurf.engine.neighbors import particle_density

    support, shepard = CANDIDATES[name]
    u = _line(s)
    weight = 1.0 / particle_density(u) if shepard else np.ones(u.shape[0])
    centre = u[LINE_PARTICLES // 2]

    def f(p: np.ndarray) -> float:
        return float(np.sum(poly6(np.sum((u - p) ** 2, axis=1), support) * weight))

    return np.array([f(centre + [0.0, r, 0.0]) for r in radii]), np.array(
        [f(centre + [0.5 * s, r, 0.0]) for r in radii]
    )


def contrast(a: np.ndarray, b: np.ndarray) -> float:
    """The largest difference between the two profiles over the first (on-axis) value of ``a``."""
    return float(np.max(np.abs(b - a)) / max(float(a[0]), 1e-300))


def count_profile(s: float, offsets: int = COUNT_OFFSETS, seed: int = 0) -> tuple[float, float, float]:
    """The particle count of the unit cell holding a point ½Δx off the axis beside the middle particle /
    beside the midpoint, over ``offsets`` random sub-cell shifts and directions of the line → (mean
    beside a particle, mean beside a midpoint, standard deviation beside a particle)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    at_p, at_m = [], []
    for _ in range(offsets):
        rot = Rotation.random(rng=rng).as_matrix()
        u = (_line(s) - 50.0) @ rot.T + 50.0 + rng.random(3)
        cells = np.floor(u).astype(np.int64)
        centre, side = u[LINE_PARTICLES // 2], 0.5 * rot[:, 1]
        for where, out in ((centre + side, at_p), (0.5 * (centre + u[LINE_PARTICLES // 2 + 1]) + side, at_m)):
            out.append(int(np.all(cells == np.floor(where).astype(np.int64), axis=1).sum()))
    return float(np.mean(at_p)), float(np.mean(at_m)), float(np.std(at_p))


def sampling_steadiness(name: str, trials: int = 256, step: float = 0.01, seed: int = 0) -> tuple[float, float]:
    """How a channel sampled at cell centres follows one particle moving inside its cell.

    Returns (coefficient of variation of the channel's sum over the cells, over ``trials`` random
    sub-cell positions: the kernel's aliasing on the Δx lattice; the largest, over trials, of the largest
    change of a cell under a move of ``step``Δx, relative to the largest cell value: 1 for a step
    function, ~0 for a smooth kernel). ``name`` is a kernel of :data:`CANDIDATES` or ``"count"``.
    """
    from o3d_fluidsurf.engine.features import poly6

    rng = np.random.default_rng(seed)
    cells = np.stack(np.meshgrid(*(np.arange(-4, 5),) * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5

    def field(u: np.ndarray) -> np.ndarray:
        if name == "count":
            return np.all(np.floor(cells) == np.floor(u), axis=1).astype(np.float64)
        support = CANDIDATES[name][0]
        return poly6(np.sum((cells - u) ** 2, axis=1), support)

    sums, jumps = [], []
    for _ in range(trials):
        u = rng.random(3)
        d = rng.standard_normal(3)
        a, b = field(u), field(u + step * d / np.linalg.norm(d))
        sums.append(a.sum())
        jumps.append(np.max(np.abs(b - a)) / max(float(a.max()), 1e-300))
    return float(np.std(sums) / np.mean(sums)), float(np.max(jumps))


def candidates_report() -> str:
    L = ["### Candidate input channels: line-feature contrast (issue #25)\n"]
    L.append(
        "Largest difference between a channel through a particle and through a midpoint of a line "
        f"({LINE_PARTICLES} particles, s apart), over r = {', '.join(f'{r:g}' for r in RADII)}Δx from the axis, "
        "relative to its on-axis value through a particle (the target flips sign at s = 2Δx):\n"
    )
    head = " | ".join(f"s = {s:g}" for s in CANDIDATE_SPACINGS)
    L.append(f"| channel | support | ÷ ρ_p | {head} | aliasing (CV of Σ_c) | jump at a 0.01Δx move |")
    L.append("|---|---|---|" + "|".join("---" for _ in CANDIDATE_SPACINGS) + "|---|---|")
    for name, (support, shepard) in CANDIDATES.items():
        vals = [contrast(*candidate_profile(name, s)) for s in CANDIDATE_SPACINGS]
        cells = " | ".join(f"{v * 100:.1f} %" for v in vals)
        cv, jump = sampling_steadiness(name)
        L.append(
            f"| `{name}` | {support:g}Δx | {'yes' if shepard else 'no'} | {cells} | {cv * 100:.1f} % | {jump * 100:.2f} % |"
        )
    cv, jump = sampling_steadiness("count")
    L.append(
        "| count per cell | 1 cell | no | "
        + " | ".join("see below" for _ in CANDIDATE_SPACINGS)
        + f" | {cv * 100:.1f} % | {jump * 100:.2f} % |"
    )
    L.append("")
    L.append(
        "Aliasing: one particle at random sub-cell positions; the coefficient of variation of the channel's sum "
        "over the cells (a smooth kernel wide against Δx sums to the same at every position). Jump: the largest "
        "change of a cell when the particle moves 0.01Δx, over the largest cell value (the largest of 256 positions).\n"
    )
    L.append(
        f"Particle count of the cell, over {COUNT_OFFSETS} random sub-cell offsets and directions of the line: "
        "cell of a point ½Δx off the axis beside a particle / beside a midpoint, mean (standard deviation beside a particle):\n"
    )
    L.append("| | " + " | ".join(f"s = {s:g}" for s in CANDIDATE_SPACINGS) + " |")
    L.append("|---|" + "|".join("---" for _ in CANDIDATE_SPACINGS) + "|")
    counts = [count_profile(s) for s in CANDIDATE_SPACINGS]
    L.append("| count per cell | " + " | ".join(f"{a:.2f} / {b:.2f} (σ {c:.2f})" for a, b, c in counts) + " |")
    L.append("")
    return "\n".join(L) + "\n"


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
    ap.add_argument("--candidates", action="store_true", help="also the candidate input channels of issue #25")
    a = ap.parse_args(argv)
    text = report([m for m in a.models.split(",") if m])
    if a.candidates:
        text += "\n" + candidates_report()
    return emit_markdown(text, a.md)


if __name__ == "__main__":
    sys.exit(main())
