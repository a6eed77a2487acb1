"""A short real particle sequence for the tests: a small SPlisHSPlasH dam break, 26 frames.

    python -m pipelines.tools.make_sequence [--out tests/data] [--frames 26] [--fps 25]

Runs SPlisHSPlasH (``pip install pysplishsplash``; DFSPH, particle radius 0.025 m,
a 0.7 × 0.9 × 0.6 m water column at one end of a 2 × 1.5 × 0.7 m tank) without GUI
and keeps its own Partio export unchanged: gzipped classic BGEO V5 with the point
attributes ``id`` (int), ``velocity`` (vector 3) and ``density`` (float), one file per
frame, copied to ``<out>/sequence_dam_break_<N>_particles/fluid_<frame>.bgeo``
(frames numbered 1, 2, …, unpadded, as SPlisHSPlasH numbers them) with a README.

Each frame is checked against SPlisHSPlasH's VTK export of the same step (same
float32 positions, ids, velocities, densities) after reading it with the package's
own BGEO reader. Do not list ``id`` in ``particleAttributes``: SPlisHSPlasH always
exports it, and naming it again makes pysplishsplash 2.19.0 write the id into the x
word of P (seen while making this script).

The simulator needs ``LD_PRELOAD=libGLdispatch.so.0`` (its wheel links GL) and runs
very slowly with more than one OpenMP thread on this machine; the script re-runs
itself in a child process with both set.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import struct
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
GL_DISPATCH_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib/aarch64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib64/libGLdispatch.so.0",
    "/usr/lib/libGLdispatch.so.0",
)
PARTICLE_RADIUS = 0.025  # metres


def scene(model_dir: Path, stop_at: float, fps: float) -> dict:
    """The SPlisHSPlasH scene: DamBreakModel.json from the wheel, smaller and with both exports."""
    return {
        "Configuration": {
            "particleRadius": PARTICLE_RADIUS,
            "numberOfStepsPerRenderUpdate": 4,
            "simulationMethod": 4,  # DFSPH
            "gravitation": [0, -9.81, 0],
            "timeStepSize": 0.005,
            "cflMethod": 1,
            "cflFactor": 1,
            "cflMaxTimeStepSize": 0.005,
            "enablePartioExport": True,
            "enableVTKExport": True,
            "dataExportFPS": fps,
            "particleAttributes": "velocity;density",  # id is always exported
            "stopAt": stop_at,
            "boundaryHandlingMethod": 2,
            "DFSPH": {
                "minIterations": 2,
                "maxIterations": 100,
                "maxError": 0.05,
                "maxIterationsV": 100,
                "maxErrorV": 0.1,
                "enableDivergenceSolver": True,
            },
        },
        "Materials": [
            {"id": "Fluid", "density0": 1000, "viscosityMethod": 1, "Standard viscosity": {"viscosity": 0.01}}
        ],
        "RigidBodies": [
            {
                "geometryFile": str(model_dir / "UnitBox.obj"),
                "translation": [0, 0.75, 0],
                "rotationAxis": [1, 0, 0],
                "rotationAngle": 0,
                "scale": [2, 1.5, 0.7],
                "color": [0.1, 0.4, 0.6, 1.0],
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                "mapResolution": [40, 30, 15],
            }
        ],
        "FluidBlocks": [
            {
                "denseMode": 0,
                "start": [-0.35, 0.0, -0.3],
                "end": [0.35, 0.9, 0.3],
                "translation": [-0.6, 0.03, 0.0],
                "scale": [1, 1, 1],
            }
        ],
    }


def _gl_dispatch() -> str:
    for cand in GL_DISPATCH_CANDIDATES:
        if os.path.exists(cand):
            return cand
    raise SystemExit("make_sequence: libGLdispatch.so.0 not found (apt-get install libglvnd0)")


def simulate(work: Path, frames: int, fps: float) -> Path:
    """Run SPlisHSPlasH in a child process; returns its output directory."""
    data = Path(sysconfig.get_path("scripts")) / "data" / "models"
    if not (data / "UnitBox.obj").is_file():
        raise SystemExit(f"make_sequence: {data / 'UnitBox.obj'} missing: pip install pysplishsplash")
    # Frame 1 is t = 0, so frame k is written at t = (k - 1)/fps; stop just after the last.
    stop_at = (frames - 1) / fps + 0.5 / fps
    scene_file = work / "scene.json"
    scene_file.write_text(json.dumps(scene(data, stop_at, fps), indent=1))
    out = work / "sim"
    code = (
        "import pysplishsplash as sph\n"
        "base = sph.Exec.SimulatorBase()\n"
        f"base.init(['sim', '--no-gui', '--output-dir', {str(out)!r}, '--stopAt', {str(stop_at)!r}, "
        f"{str(scene_file)!r}], 'make_sequence')\n"
        "base.run()\n"
    )
    env = dict(os.environ, LD_PRELOAD=_gl_dispatch(), OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    with open(work / "simulator.log", "w") as log:
        subprocess.run([sys.executable, "-c", code], env=env, stdout=log, stderr=subprocess.STDOUT, check=True)
    print(f"SPlisHSPlasH: {time.perf_counter() - t0:.1f} s (log: {work / 'simulator.log'})")
    return out


def _bgeo_layout(raw: bytes) -> tuple[int, int, int]:
    """(points, offset of the point table, 32-bit words per point) of a Partio BGEO V5."""
    if raw[:5] != b"BgeoV" or struct.unpack_from(">i", raw, 5)[0] != 5:
        raise ValueError("not a classic BGEO V5 file")
    n_points, _prims, _pg, _rg, n_attr = struct.unpack_from(">5i", raw, 9)
    offset, words = 41, 4
    for _ in range(n_attr):
        (name_len,) = struct.unpack_from(">H", raw, offset)
        offset += 2 + name_len
        size, _kind = struct.unpack_from(">Hi", raw, offset)
        offset += 6 + 4 * size
        words += size
    return n_points, offset, words


def check_frame(bgeo: Path, vtk: Path) -> int:
    """Compare SPlisHSPlasH's BGEO of one frame with its VTK export; returns the particle count."""
    import meshio

    from o3d_fluidsurf.formats.particle_files import read_particles

    raw = gzip.decompress(bgeo.read_bytes())
    n, offset, words = _bgeo_layout(raw)
    if words != 9:
        raise ValueError(f"{bgeo}: expected P(4) + id(1) + velocity(3) + density(1) words, got {words}")
    table = np.frombuffer(raw, dtype=">f4", count=n * words, offset=offset).reshape(n, words)
    mesh = meshio.vtk.read(os.fspath(vtk))
    checks = {
        "positions (read_particles)": (read_particles(bgeo), np.asarray(mesh.points, np.float64)),
        "P.w = 1": (table[:, 3], np.ones(n, np.float32)),
        "id": (table[:, 4:5].view(">u4").reshape(-1), np.asarray(mesh.point_data["id"]).reshape(-1)),
        "velocity": (table[:, 5:8], np.asarray(mesh.point_data["velocity"])),
        "density": (table[:, 8], np.asarray(mesh.point_data["density"]).reshape(-1)),
    }
    for what, (got, want) in checks.items():
        if got.shape != want.shape or not np.array_equal(got, want):
            raise ValueError(f"{bgeo}: {what} differ from SPlisHSPlasH's VTK export {vtk.name}")
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "tests" / "data", help="parent of the sequence folder")
    ap.add_argument("--frames", type=int, default=26)
    ap.add_argument("--fps", type=float, default=25.0, help="frames per simulated second")
    ap.add_argument("--work", type=Path, default=None, help="keep SPlisHSPlasH's own output here")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="make_sequence.") as tmp:
        work = a.work if a.work is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        sim = simulate(work, a.frames, a.fps)
        n_particles = None
        for k in range(1, a.frames + 1):
            n = check_frame(
                sim / "partio" / f"ParticleData_Fluid_{k}.bgeo", sim / "vtk" / f"ParticleData_Fluid_{k}.vtk"
            )
            if n_particles not in (None, n):
                raise ValueError(f"frame {k} has {n} particles, frame 1 has {n_particles}")
            n_particles = n
        folder = a.out / f"sequence_dam_break_{n_particles}_particles"
        folder.mkdir(parents=True, exist_ok=True)
        total = 0
        for k in range(1, a.frames + 1):
            data = (sim / "partio" / f"ParticleData_Fluid_{k}.bgeo").read_bytes()
            (folder / f"fluid_{k}.bgeo").write_bytes(data)
            total += len(data)
        (folder / "README.md").write_text(
            f"# SPlisHSPlasH dam break, {a.frames} frames, {n_particles} particles\n\n"
            f"Made by `python -m pipelines.tools.make_sequence` (pysplishsplash, DFSPH, particle radius "
            f"{PARTICLE_RADIUS} m, {a.fps:g} frames per second, frame 1 at t = 0): SPlisHSPlasH's own Partio "
            "export, unchanged (gzipped classic BGEO V5; point attributes id, velocity, density), checked against "
            "its VTK export of the same frames. Units: metres, m/s, kg/m³; y is up. Licence: as the repository.\n"
        )
        print(f"{a.frames} frames, {n_particles} particles, {total / 1e6:.2f} MB → {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
