"""The command line's wall time on a small frame, warm caches, checkouts side by side (issue 23, part 1).

    python -m pipelines.investigations.startup [--frame F] [--repeat 3] [--tree DIR ...] [--mesh-ext .ply]

For each checkout (``--tree``, default: this one; each tree's numba cache must be warm,
``o3d-fluidsurf warmup``), ``python -m o3d_fluidsurf reconstruct FRAME -o f.vdb --mesh
f.ply --no-progress`` and ``python -m o3d_fluidsurf --help`` run as fresh processes in
that tree (its folder the working directory and ``PYTHONPATH``), one untimed run each first, then ``--repeat`` rounds
with the trees alternating. Printed per tree: the wall times, their median, the in-process
seconds the command reports, the peak RSS, and the median ``--help`` time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path


def timed(cmd: Sequence[str], env: dict[str, str], cwd: Path) -> tuple[float, int, str]:
    """(wall seconds, peak RSS bytes, stdout) of one run (``wait4``'s rusage); raises if it fails."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=out, stderr=err, text=True)
        _pid, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {err.read().strip()[-500:]}")
        return wall, int(usage.ru_maxrss) * 1024, out.read()


def run_tree(tree: Path, frame: Path, out: Path, mesh_ext: str) -> tuple[float, float, int, float]:
    """(wall s, in-process s, peak RSS bytes, --help s) of one reconstruct and one --help in ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "o3d_fluidsurf", "reconstruct", str(frame), "-o", str(out / "f.vdb")]
    cmd += ["--mesh", str(out / f"f{mesh_ext}"), "--no-progress"]
    wall, rss, text = timed(cmd, env, tree)  # cwd too: ``-m`` puts it before PYTHONPATH
    own = next(float(w.split()[-2]) for w in text.splitlines() if w.endswith(" s") and "particles" in w)
    help_s, _, _ = timed([sys.executable, "-m", "o3d_fluidsurf", "--help"], env, tree)
    return wall, own, rss, help_s


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", type=Path, default=Path("tests/data/dam_break_frame_23_24389_particles.bgeo"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tree", type=Path, nargs="+", default=[Path.cwd()])
    ap.add_argument("--mesh-ext", default=".ply")
    a = ap.parse_args(argv)
    rows: dict[Path, list[tuple[float, float, int, float]]] = {t: [] for t in a.tree}
    with tempfile.TemporaryDirectory(prefix="o3dfs-startup-") as d:
        out = Path(d)
        for tree in a.tree:  # untimed: page cache, numba's cache index
            run_tree(tree.resolve(), a.frame.resolve(), out, a.mesh_ext)
        for _ in range(a.repeat):
            for tree in a.tree:
                rows[tree].append(run_tree(tree.resolve(), a.frame.resolve(), out, a.mesh_ext))
    print(f"{a.frame.name}, VDB + {a.mesh_ext} mesh; medians of {a.repeat}, trees alternating")
    for tree, r in rows.items():
        walls = ", ".join(f"{x[0]:.2f}" for x in r)
        print(
            f"{str(tree):<28} wall {statistics.median(x[0] for x in r):.2f} s ({walls}); "
            f"in-process {statistics.median(x[1] for x in r):.2f} s; peak RSS {max(x[2] for x in r) / 1e6:.0f} MB; "
            f"--help {statistics.median(x[3] for x in r):.3f} s"
        )
    try:
        print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f}")
    except OSError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
