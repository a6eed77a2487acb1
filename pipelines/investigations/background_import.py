"""Would importing torch and loading the model in a background thread, while the particles
are read, shorten the command line's start? (issue 23, part 1.)

    python -m pipelines.investigations.background_import [--frame F] [--repeat 7]

Each run is a fresh process doing what ``o3d-fluidsurf reconstruct`` does before the
reconstruction: read the particle file and suggest the voxel size (the main thread's
work), and import the engine (torch) and load the default model (the heavy part).
"sequential" does one after the other; "thread" starts the heavy part in a thread
first. The runs alternate (ABAB…); printed: each mode's median wall time and the
main thread's median time to its particles.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
from collections.abc import Sequence

#: The child process: prints "<seconds to the particles> <seconds in all>".
CHILD = """
import sys, threading, time
t0 = time.perf_counter()
def heavy():
    from o3d_fluidsurf.engine.reconstruct import reconstruct  # torch and the engine
    from o3d_fluidsurf.model.checkpoints import load_model
    load_model(None)
thread = threading.Thread(target=heavy) if sys.argv[2] == "thread" else None
if thread is not None:
    thread.start()
from o3d_fluidsurf.formats.particle_files import read_particles
from o3d_fluidsurf.structures.particles import suggest_voxel_size
suggest_voxel_size(read_particles(sys.argv[1]))
t_main = time.perf_counter() - t0
thread.join() if thread is not None else heavy()
print(t_main, time.perf_counter() - t0)
"""


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", default="tests/data/dam_break_frame_23_24389_particles.bgeo")
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args(argv)
    runs: dict[str, list[tuple[float, float]]] = {"sequential": [], "thread": []}
    for _ in range(a.repeat):
        for mode in runs:
            out = subprocess.run(
                [sys.executable, "-c", CHILD, a.frame, mode], capture_output=True, text=True, check=True
            ).stdout.split()
            runs[mode].append((float(out[0]), float(out[1])))
    print(f"{'mode':<12}{'to particles s':>16}{'all s':>8}   (medians of {a.repeat}, alternating)")
    for mode, rows in runs.items():
        print(f"{mode:<12}{statistics.median(r[0] for r in rows):>16.3f}{statistics.median(r[1] for r in rows):>8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
