"""Wall time of two versions of o3d_fluidsurf on the same scene, alternating fresh processes.

    python -m pipelines.tools.ab_versions --before eb83e1f [--particles 1000000] [--pairs 6] [--threads 2]

On this project's noisy machines one run of each version says little: this runs the
package at git revision ``--before`` (checked out into a temporary worktree) and the
working tree alternately (before, after, before, after, …), each in a fresh process
(``PYTHONPATH`` set to that tree's root; the scenes are made once, here, and handed over
as ``.npy`` files) that reconstructs a small warm-up scene and then the synthetic dam break of
``--particles`` once (reconstruct + mesh, the benchmark's total), and prints every run,
the medians, and the median of the pairwise ratios after / before.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

_WORKER = r"""
import sys, json, time
import numpy as np
import o3d_fluidsurf as fs
pts, dx, warm, warm_dx, threads = np.load(sys.argv[1]), float(sys.argv[2]), np.load(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
fs.reconstruct(warm, warm_dx, threads=threads).to_mesh()
t0 = time.perf_counter()
s = fs.reconstruct(pts, dx, threads=threads)
t1 = time.perf_counter()
s.to_mesh()
t2 = time.perf_counter()
print(json.dumps({"total_s": t2 - t0, "reconstruct_s": t1 - t0, "mesh_s": t2 - t1,
                  "stages_s": {k: float(v) for k, v in s.stats["timings_s"].items()}}))
"""


def write_scenes(folder: Path, particles: int) -> list[str]:
    """The dam break of ``particles`` and the 20,000-particle warm-up as ``.npy``: the worker's arguments."""
    from pipelines.benchmarks.scenes import dam_break_scene

    args: list[str] = []
    for name, n in (("scene", particles), ("warmup", 20_000)):
        pts, dx = dam_break_scene(n)
        path = folder / f"{name}.npy"
        np.save(path, np.ascontiguousarray(pts, dtype=np.float64))
        args += [str(path), repr(float(dx))]
    return args


def _run(package_root: Path, scene_args: list[str], threads: int) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(package_root))
    out = subprocess.run(
        [sys.executable, "-c", _WORKER, *scene_args, str(threads)],
        check=True,
        env=env,
        cwd=str(package_root),
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def summarise(before: Sequence[float], after: Sequence[float]) -> dict[str, float]:
    """Medians of each version's totals and of the pairwise ratios ``after[i] / before[i]``.

    Raises ValueError for empty or unequal lists, or non-positive times.
    """
    if not before or len(before) != len(after):
        raise ValueError(f"need as many runs of each version (at least one), got {len(before)} and {len(after)}")
    if min(before) <= 0 or min(after) <= 0:
        raise ValueError("times must be positive")
    return {
        "before_median_s": statistics.median(before),
        "after_median_s": statistics.median(after),
        "ratio_of_medians": statistics.median(after) / statistics.median(before),
        "median_pair_ratio": statistics.median(b / a for a, b in zip(before, after)),
    }


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="git revision of the reference version")
    ap.add_argument("--particles", type=_positive_int, default=1_000_000)
    ap.add_argument("--pairs", type=_positive_int, default=6, help="alternations (one run of each version per pair)")
    ap.add_argument("--threads", type=_positive_int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="o3dfs-ab-") as tmp:
        wt = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(wt), a.before], check=True)
        try:
            scene_args = write_scenes(Path(tmp), a.particles)
            for i in range(a.pairs):
                for name, root in (("before", wt), ("after", ROOT)):
                    r = _run(root, scene_args, a.threads)
                    runs[name].append(r)
                    stages = ", ".join(f"{k} {v:.2f}" for k, v in r["stages_s"].items())
                    print(
                        f"pair {i + 1}/{a.pairs} {name:6s} total {r['total_s']:.2f} s ({stages}, mesh {r['mesh_s']:.2f})",
                        flush=True,
                    )
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=False)
    summary = summarise([r["total_s"] for r in runs["before"]], [r["total_s"] for r in runs["after"]])
    print(
        f"\nmedian total: before ({a.before}) {summary['before_median_s']:.2f} s, after {summary['after_median_s']:.2f} s; "
        f"ratio of medians {summary['ratio_of_medians']:.3f}, median pair ratio {summary['median_pair_ratio']:.3f}"
    )
    if a.json:
        a.json.write_text(
            json.dumps({"before": a.before, "particles": a.particles, "runs": runs, "summary": summary}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
