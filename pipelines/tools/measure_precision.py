"""The bfloat16 path against the float32 one and against the numpy references, measured.

    python -m pipelines.tools.measure_precision [--json docs/performance/bf16_paths.json]

Three seeds of a 24 K-particle ball with 40 stray particles, with and without doubling:
the largest |Δφ| (Δx) between compiled and reference kernels in each precision, and
between bfloat16 and float32. tests/test_precision.py takes its tolerances from this table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import o3d_fluidsurf as fs
from o3d_fluidsurf.kernels.runtime import reference_kernels


def ball_particles(n_target: int, radius: float, seed: int) -> np.ndarray:
    """Uniform random particles in a ball of ``radius`` at the origin (as tests/conftest.py)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-radius, radius, (int(n_target * 6 / np.pi) + 16, 3))
    return p[np.linalg.norm(p, axis=1) < radius]


def measure(seeds: int = 3, dx: float = 0.03) -> list[dict]:
    model = fs.load_model(None)
    rows = []
    for seed in range(seeds):
        rng = np.random.default_rng(12 + seed)
        pts = np.concatenate([ball_particles(24000, 0.45, seed=2 + seed), rng.uniform(-0.8, 0.8, (40, 3))])
        for doubling in (True, False):
            t = time.time()
            r = {}
            for prec in ("float32", "bfloat16"):
                p = fs.ReconstructionParams(doubling=doubling, precision=prec)
                a = fs.reconstruct(pts, dx, params=p, model=model, threads=1)
                with reference_kernels():
                    b = fs.reconstruct(pts, dx, params=p, model=model, threads=1)
                r[prec] = (a, b)
            f, bf = r["float32"][0].grid.data, r["bfloat16"][0].grid.data
            near = np.abs(f) < 0.5 * r["float32"][0].band
            rows.append(
                {
                    "seed": seed,
                    "doubling": doubling,
                    "bf16_compiled_vs_reference": float(np.abs(bf - r["bfloat16"][1].grid.data).max()) / dx,
                    "f32_compiled_vs_reference": float(np.abs(f - r["float32"][1].grid.data).max()) / dx,
                    "bf16_vs_f32": float(np.abs(bf - f).max()) / dx,
                    "bf16_vs_f32_in_half_band": float(np.abs(bf - f)[near].max()) / dx,
                    "s": time.time() - t,
                }
            )
            print(rows[-1], flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args(argv)
    rows = measure(a.seeds)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
