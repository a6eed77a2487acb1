"""Where the VDB writer's time goes: ``to_vdb`` of one reconstruction, split by the writer's parts.

    python -m pipelines.benchmarks.bench_vdb [--particles 1000000] [--threads 2] [--repeat 3]

One reconstruction of the synthetic dam break (:mod:`pipelines.benchmarks.scenes`), then
``--repeat`` writes of its VDB with the parts of :mod:`o3d_fluidsurf.formats.vdb` timed
(``_sign_violations``, ``_copy_blocks``, ``_check_grid`` and the bindings' ``write``; "rest" is
the clip and finiteness check of the data, the flood fill, prune, fsync and rename). The
table gives the fastest of the repeats, each part's seconds and share in it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: The writer's functions timed, in the order they run.
PARTS = ("_sign_violations", "_copy_blocks", "_check_grid", "openvdb.write")
_FUNCTIONS = PARTS[:3]  # the writer's own functions; the last part is the bindings' write


@contextmanager
def timed_parts(seconds: dict[str, float]) -> Iterator[None]:
    """Within the block, every call of a :data:`PARTS` function adds its seconds to ``seconds[name]``."""
    from o3d_fluidsurf.formats import vdb as V

    originals = {name: getattr(V, name) for name in (*_FUNCTIONS, "import_openvdb")}

    def wrap(name: str, f: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0

        return timed

    try:
        for name in _FUNCTIONS:
            setattr(V, name, wrap(name, originals[name]))
        bindings = originals["import_openvdb"]()
        timed_write = wrap("openvdb.write", bindings.write)

        class Timed:  # the bindings with a timed ``write``
            def __getattr__(self, attr: str) -> Any:
                return timed_write if attr == "write" else getattr(bindings, attr)

        V.import_openvdb = lambda: Timed()
        yield
    finally:
        for name, f in originals.items():
            setattr(V, name, f)


def time_write(surface: Any, path: Path, repeat: int = 3) -> dict[str, float]:
    """The fastest of ``repeat`` writes of ``surface`` to ``path``: its seconds per part, "rest" and "total"."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    best: dict[str, float] = {}
    for _ in range(repeat):
        parts: dict[str, float] = {}
        with timed_parts(parts):
            t0 = time.perf_counter()
            surface.to_vdb(path)
            total = time.perf_counter() - t0
        row = {**{name: parts.get(name, 0.0) for name in PARTS}, "rest": total - sum(parts.values()), "total": total}
        if not best or row["total"] < best["total"]:
            best = row
    return best


def main(argv: Sequence[str] | None = None) -> int:
    import o3d_fluidsurf as fs
    from pipelines.benchmarks.scenes import dam_break_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    if a.particles < 100 or a.repeat < 1:
        ap.error("--particles must be at least 100 and --repeat at least 1")
    points, dx = dam_break_scene(a.particles)
    t0 = time.perf_counter()
    surface = fs.reconstruct(points, dx, threads=a.threads)
    print(f"{len(points):,} particles: reconstruct {time.perf_counter() - t0:.2f} s, {len(surface.grid):,} blocks")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.vdb"
        surface.to_vdb(path)  # untimed: first-call costs
        size = path.stat().st_size
        row = time_write(surface, path, a.repeat)
    print(f"to_vdb: {row['total']:.3f} s for {size:,} bytes (the fastest of {a.repeat})")
    print(f"{'part':<20}{'s':>8}{'share':>8}")
    for name in (*PARTS, "rest"):
        print(f"{name:<20}{row[name]:>8.3f}{100 * row[name] / row['total']:>7.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
