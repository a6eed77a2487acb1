"""Cost of the absolute-density channel (issue #25) in the features stage: ``stagger_features`` with and without it.

Uniform random particles at 2 ppc in a cube, their densities, then the eight staggers' splat
(best of ``--repeats``, one kernel thread), without and with ``density=True``. Run it once per
version to compare, e.g. ``PYTHONPATH=<main checkout>`` against this branch.

    python -m pipelines.investigations.bench_density_splat [--particles 200000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def best_time(particles: int, repeats: int, density: bool, seed: int = 0) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``stagger_features`` (1 thread)."""
    from o3d_fluidsurf.engine.features import stagger_features
    from o3d_fluidsurf.engine.neighbors import particle_density
    from o3d_fluidsurf.kernels.runtime import set_thread_count

    set_thread_count(1)
    u = np.random.default_rng(seed).uniform(0.0, (particles / 2.0) ** (1.0 / 3.0), (particles, 3))
    inv_rho = 1.0 / particle_density(u)
    kw = {"density": True} if density else {}
    stagger_features(u[:2000], inv_rho[:2000], **kw)  # compiled kernels loaded, not timed
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        stagger_features(u, inv_rho, **kw)
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--particles", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-density", action="store_true", help="only the m_c splat (a version without the channel)")
    a = ap.parse_args(argv)
    for density in (False,) if a.no_density else (False, True):
        t = best_time(a.particles, a.repeats, density)
        print(f"{a.particles:,} particles, density={density}: best of {a.repeats} {t:.3f} s (1 thread)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
