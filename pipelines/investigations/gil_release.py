"""Does OpenVDB's write release the GIL? (issue 23: overlap the VDB write with meshing only if it does.)

    python -m pipelines.investigations.gil_release [--cells 320]

A level set of a sphere (``--cells``³ nodes, h = 0.01, band 4h) is written with the
bindings' ``pyopenvdb.write`` and with :meth:`o3d_fluidsurf.FluidSurface.to_vdb`, each
once alone and once in a thread while the main thread counts in a Python loop. A call
that releases the GIL leaves the loop near its speed alone; one that holds it stops the
loop. Prints each call's seconds and the loop's speed during it, in % of its speed alone.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path


def loop_speed_during(call: Callable[[], object]) -> tuple[float, float, float]:
    """(seconds alone, seconds in a thread, the main thread's loop speed meanwhile in % of alone)."""
    t0 = time.perf_counter()
    call()
    alone = time.perf_counter() - t0
    worker = threading.Thread(target=call)
    count = 0
    t0 = time.perf_counter()
    worker.start()
    while worker.is_alive():
        count += 1
    threaded = time.perf_counter() - t0
    free = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < threaded:
        worker.is_alive()  # the same loop body, nothing running beside it
        free += 1
    return alone, threaded, 100.0 * count / max(free, 1)


def main(argv: Sequence[str] | None = None) -> int:
    import numpy as np

    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.vdb_read import import_openvdb

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=320)
    a = ap.parse_args(argv)
    vdb = import_openvdb()
    h, band = 0.01, 0.04
    x = np.arange(a.cells) * h
    c = x[-1] / 2
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    phi = np.clip(np.sqrt((X - c) ** 2 + (Y - c) ** 2 + (Z - c) ** 2) - 0.8 * c, -band, band)
    surface = fs.FluidSurface.from_dense(phi, (0.0, 0.0, 0.0), h, band=band)
    with tempfile.TemporaryDirectory() as d:
        surface.to_vdb(Path(d) / "warm.vdb")  # first-call costs
        grid = vdb.read(str(Path(d) / "warm.vdb"), "surface")
        print(f"{len(surface.grid):,} blocks, {grid.leafCount():,} leaves, {grid.activeVoxelCount():,} active voxels")
        calls = {
            "pyopenvdb.write": lambda: vdb.write(str(Path(d) / "raw.vdb"), [grid]),
            "FluidSurface.to_vdb": lambda: surface.to_vdb(Path(d) / "ours.vdb"),
        }
        print(f"{'call':<22}{'alone s':>9}{'thread s':>10}{'loop speed meanwhile':>22}")
        for name, call in calls.items():
            alone, threaded, speed = loop_speed_during(call)
            print(f"{name:<22}{alone:>9.3f}{threaded:>10.3f}{speed:>21.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
