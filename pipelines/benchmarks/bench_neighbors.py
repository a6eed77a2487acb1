"""Particle densities ρ_p by every neighbour-search back end, on the same particles.

python -m pipelines.benchmarks.bench_neighbors [--particles 200000] [--ppc 2]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from o3d_fluidsurf.engine.neighbors import particle_density


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=200_000)
    ap.add_argument("--ppc", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    u = rng.uniform(0, (a.particles / a.ppc) ** (1 / 3), (a.particles, 3))  # cell units
    particle_density(u[:1000], method="cells")  # compile
    ref = None
    print(f"{a.particles:,} particles at {a.ppc:g} per cell, R = 3Δx (min of {a.repeat} runs)")
    for method in ("cells", "open3d", "scipy"):
        best = float("inf")
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            rho = particle_density(u, method=method)
            best = min(best, time.perf_counter() - t0)
        ref = rho if ref is None else ref
        print(f"{method:<8}{best:8.3f} s   max |Δρ| vs cells {np.abs(rho - ref).max():.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
