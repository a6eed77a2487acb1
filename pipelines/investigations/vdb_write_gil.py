"""Does OpenVDB's ``write`` release the GIL? (issue 23: the sequence pipeline writes a frame
while the next one reconstructs in another thread.)

    python -m pipelines.investigations.vdb_write_gil [--particles 200000] [--repeat 3]

Reconstructs the benchmark's dam break once, then writes its VDB ``--repeat`` times
through the package (``surface.to_vdb``) while a pure-Python counter runs in a second
thread. OpenVDB's own ``write`` call is timed by wrapping the bindings' function; the
counter's rate inside that window, against its rate with the main thread asleep, says
whether the GIL was free: a write that held it would freeze the counter (0 %).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from typing import Any

import o3d_fluidsurf as fs
from o3d_fluidsurf.formats.vdb_read import import_openvdb
from pipelines.benchmarks.scenes import dam_break_scene


def _count(stop: threading.Event, marks: list[tuple[float, int]]) -> None:
    n = 0
    while not stop.is_set():
        n += 1
        if n % 1000 == 0:
            marks.append((time.perf_counter(), n))


def _rate(marks: list[tuple[float, int]], a: float = float("-inf"), b: float = float("inf")) -> float:
    inside = [(t, n) for t, n in marks if a <= t <= b]
    if len(inside) < 2:
        return 0.0
    return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    points, dx = dam_break_scene(a.particles)
    surface = fs.reconstruct(points, dx)
    vdb: Any = import_openvdb()
    write = vdb.write
    window: list[float] = []

    def timed(*args: Any, **kwargs: Any) -> Any:
        window[:] = [time.perf_counter()]
        try:
            return write(*args, **kwargs)
        finally:
            window.append(time.perf_counter())

    vdb.write = timed
    stop, marks = threading.Event(), []
    t = threading.Thread(target=_count, args=(stop, marks))
    t.start()
    time.sleep(1.0)
    stop.set()
    t.join()
    alone = _rate(marks)
    print(f"{len(points):,} particles, Δx = {dx:.5f}; Python counter alone {alone / 1e6:.2f} M/s")
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeat):
            stop, marks = threading.Event(), []
            t = threading.Thread(target=_count, args=(stop, marks))
            t.start()
            path = os.path.join(d, f"w{k}.vdb")
            surface.to_vdb(path)
            stop.set()
            t.join()
            during = _rate(marks, *window)
            print(
                f"openvdb.write {window[1] - window[0]:.3f} s ({os.path.getsize(path) / 1e6:.1f} MB): counter "
                f"{during / 1e6:.2f} M/s during it ({100 * during / alone:.0f} % of alone)"
            )
    vdb.write = write
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
