"""Time the VDB writer's phases: grouped block copies against one copyFromArray call per leaf.

    python pipelines/bench_vdb.py [--particles 1000000] [--repeat 3]

Reconstructs the benchmark's dam break once, then writes it ``--repeat`` times with each
setting, alternating: the current writer with ``_COPY_GROUP = 1``, one ``copyFromArray``
per 8³ leaf as before grouping, and with the default 4 (4³ leaves per call). Prints the
median of the block copies (``_copy_blocks``: staging the values and the calls), of the
rest of building the grid (sign checks, flood fill, read-back verification) and of
writing the file.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scenes import dam_break_scene  # noqa: E402

import o3d_fluidsurf as fs  # noqa: E402
import o3d_fluidsurf.formats.vdb as vdb_mod

GROUPS = (1, 4)


def measure(surface: fs.FluidSurface, repeat: int, path: Path) -> dict[int, dict[str, list[float]]]:
    """Seconds per phase, per group setting and repeat."""
    vdb = vdb_mod.import_openvdb()
    copy, group0 = vdb_mod._copy_blocks, vdb_mod._COPY_GROUP
    spent = [0.0]

    def timed(*args: Any) -> None:
        t0 = time.perf_counter()
        copy(*args)
        spent[0] += time.perf_counter() - t0

    out: dict[int, dict[str, list[float]]] = {g: {"copies": [], "rest of build": [], "file": []} for g in GROUPS}
    vdb_mod._copy_blocks = timed
    try:
        for _ in range(repeat):
            for g in GROUPS:
                vdb_mod._COPY_GROUP = g
                spent[0] = 0.0
                t0 = time.perf_counter()
                grid = vdb_mod._build_grid(vdb, surface, "surface")
                t1 = time.perf_counter()
                vdb_mod._write_file(vdb, str(path), [grid])
                t2 = time.perf_counter()
                out[g]["copies"].append(spent[0])
                out[g]["rest of build"].append(t1 - t0 - spent[0])
                out[g]["file"].append(t2 - t1)
    finally:
        vdb_mod._copy_blocks, vdb_mod._COPY_GROUP = copy, group0
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    if a.particles < 1000 or a.repeat < 1:
        ap.error("--particles must be at least 1000 and --repeat at least 1")
    points, dx = dam_break_scene(a.particles)
    surface = fs.reconstruct(points, voxel_size=dx)
    with tempfile.TemporaryDirectory() as tmp:
        res = measure(surface, a.repeat, Path(tmp) / "bench.vdb")
    print(f"{len(points):,} particles, {len(surface.grid):,} blocks; median of {a.repeat} alternating writes, s")
    print(f"{'leaves per call':<18}" + "".join(f"{k:>15}" for k in res[GROUPS[0]]) + f"{'total':>10}")
    for g in GROUPS:
        med = {k: float(np.median(v)) for k, v in res[g].items()}
        print(f"{g**3:<18}" + "".join(f"{v:>15.3f}" for v in med.values()) + f"{sum(med.values()):>10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
