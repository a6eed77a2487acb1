"""A frame sequence through both command lines' sequence commands (issue 23, part 4).

    python -m pipelines.benchmarks.benchmark --sequence 10 --particles 1000000 [--threads 2]
        [--repeat 2] [--precision float32|bfloat16] [--with-sequential] [--jobs-too] [--json seq.json]

Writes N frames of the synthetic dam break (:func:`pipelines.benchmarks.scenes.dam_break_scene`,
one jitter seed a frame, so every frame differs) as binary float32 ``frame_{k}.xyz`` and
runs, each as a whole process timed from its start to its exit:

* **ours**: ``o3d-fluidsurf sequence frame_{}.xyz -o ours_{}.vdb --mesh ours_{}.ply
  --voxel-size Δx --threads T --no-progress --force`` (the pipelined default);
* **splashsurf**: ``pysplashsurf reconstruct frame_{}.xyz -o splashsurf_{}.ply -r R -l 2 -c C
  -n T -q -s 1 -e N`` (its ``{}`` sequence pattern and frame range; keywords as in
  :func:`pipelines.benchmarks.benchmark.splashsurf_parameters`);
* **library**: a worker process that reads each frame (not timed), then times
  ``o3d_fluidsurf.reconstruct`` + ``surface.to_mesh()`` per frame — the library's own
  work, with no file written — after one untimed warm-up frame;
* optionally ``ours --no-pipeline`` (the sequential path) and ``ours --jobs 2``.

One untimed run of each command on frame 1 comes first (numba's cache, the page cache;
the library's worker warms up on frame 1 itself), then the
participants alternate in ABBA order ``--repeat`` times. Reported: per-frame wall time
(whole wall / N), the library's reconstruct+mesh time per frame from the same run, the
ratios ours / library and ours / splashsurf, and the peak RSS of our sequence against a
single frame's (``o3d-fluidsurf reconstruct frame_1.xyz`` with the same outputs; both
``ru_maxrss`` of the whole process). The network's precision is pinned for our
processes with ``O3D_FLUIDSURF_PRECISION`` (``--precision``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["format_sequence", "run_sequence_benchmark", "sequence_commands", "summarise_sequence"]

PRECISION_ENV = "O3D_FLUIDSURF_PRECISION"


def sequence_commands(
    frames_dir: Path, out_dir: Path, n_frames: int, voxel_size: float, splashsurf: Mapping[str, float], threads: int
) -> dict[str, list[str]]:
    """The command lines of the comparison: ``ours``, ``ours_sequential``, ``ours_jobs2``,
    ``splashsurf`` and ``single`` (our one-frame ``reconstruct``, for the RSS reference)."""
    from pipelines.benchmarks.benchmark import cli_commands

    n = str(int(threads))
    pattern = str(frames_dir / "frame_{}.xyz")
    one = cli_commands(frames_dir / "frame_1.xyz", out_dir, voxel_size, splashsurf, threads)  # raises if missing
    splash = [pattern if c == str(frames_dir / "frame_1.xyz") else c for c in one["splashsurf"]]
    splash[splash.index("-o") + 1] = str(out_dir / "splashsurf_{}.ply")
    seq = [one["ours"][0], "sequence", pattern, "-o", str(out_dir / "ours_{}.vdb"), "--mesh",
           str(out_dir / "ours_{}.ply"), "--voxel-size", repr(float(voxel_size)), "--no-progress", "--force"]  # fmt: skip
    return {
        "ours": [*seq, "--threads", n],
        "ours_sequential": [*seq, "--threads", n, "--no-pipeline"],
        "ours_jobs2": [*seq, "--jobs", "2"],
        "splashsurf": [*splash, "-s", "1", "-e", str(int(n_frames))],
        "single": one["ours"],  # o3d-fluidsurf reconstruct frame_1.xyz -o ours.vdb --mesh ours.ply ...
    }


def _outputs(who: str, out_dir: Path, n_frames: int) -> list[Path]:
    if who == "single":
        return [out_dir / "ours.vdb", out_dir / "ours.ply"]
    if who == "splashsurf":
        return [out_dir / f"splashsurf_{k}.ply" for k in range(1, n_frames + 1)]
    return [out_dir / f"ours_{k}.{ext}" for k in range(1, n_frames + 1) for ext in ("vdb", "ply")]


def _library_worker(spec_path: str, out_path: str) -> int:
    """In a fresh process: reconstruct + mesh of each frame, timed; one untimed warm-up frame first."""
    import numpy as np

    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    spec = json.loads(Path(spec_path).read_text())
    dx, threads = float(spec["voxel_size"]), int(spec["threads"])
    frames = [Path(p) for p in spec["frames"]]

    def one(points: np.ndarray) -> tuple[float, float, int]:
        t0 = time.perf_counter()
        surface = fs.reconstruct(points, dx, threads=threads)
        t1 = time.perf_counter()
        mesh = surface.to_mesh()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, len(mesh.triangles)

    one(read_particles(frames[0]))  # warm-up: kernels loaded, oneDNN primitives, allocator
    rows = []
    for p in frames:
        points = read_particles(p)
        rec, mesh_s, tris = one(points)
        rows.append({"reconstruct_s": rec, "mesh_s": mesh_s, "triangles": tris, "particles": len(points)})
        del points
    import resource

    Path(out_path).write_text(
        json.dumps({"frames": rows, "rss_peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024})
    )
    return 0


def _run_library(
    frames: Sequence[Path], dx: float, threads: int, workdir: Path, env: Mapping[str, str]
) -> dict[str, Any]:
    spec, out = workdir / "library_spec.json", workdir / "library_out.json"
    spec.write_text(json.dumps({"frames": [str(p) for p in frames], "voxel_size": dx, "threads": threads}))
    out.unlink(missing_ok=True)
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "pipelines.benchmarks.bench_sequence", "--library-worker", str(spec), str(out)],
        env=dict(env),
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0 or not out.is_file():
        return {"error": f"library worker exited with {r.returncode}: {r.stderr.strip()[-400:]}"}
    got = json.loads(out.read_text())
    per = [f["reconstruct_s"] + f["mesh_s"] for f in got["frames"]]
    return {"wall_s": wall, "per_frame_s": per, **got}


def run_sequence_benchmark(a: argparse.Namespace, workdir: Path, log: Any = print) -> dict[str, Any]:
    """The whole comparison for ``a.sequence`` frames of about ``a.particles[0]`` particles."""
    from o3d_fluidsurf.kernels.runtime import thread_env
    from pipelines.benchmarks.benchmark import (
        run_cli,
        splashsurf_parameters,
        write_xyz_f32,
    )
    from pipelines.benchmarks.scenes import SPACING, dam_break_scene

    n_frames, n = int(a.sequence), int(a.particles[0])
    frames_dir, out_dir = workdir / "frames", workdir / "out"
    frames_dir.mkdir(exist_ok=True)
    out_dir.mkdir(exist_ok=True)
    frames, dx, count = [], 0.0, 0
    for k in range(1, n_frames + 1):
        points, dx = dam_break_scene(n, seed=k)
        frames.append(write_xyz_f32(points, frames_dir / f"frame_{k}.xyz"))
        count = len(points)
    kw = splashsurf_parameters(SPACING, dx / 2.0)
    cmds = sequence_commands(frames_dir, out_dir, n_frames, dx, kw, a.threads)
    if a.precision != "auto":
        os.environ[PRECISION_ENV] = a.precision  # run_cli passes os.environ on
    env = {**os.environ, **thread_env(a.threads)}
    who = ["ours", "splashsurf", "library"] + (["ours_sequential"] if a.with_sequential else [])
    who += ["ours_jobs2"] if a.jobs_too else []
    entry: dict[str, Any] = {
        "frames": n_frames,
        "particles_per_frame": count,
        "voxel_size": dx,
        "splashsurf_params": kw,
        "precision": a.precision,
        "threads": a.threads,
        "commands": {
            k: shlex.join([Path(c[0]).name, *(x.replace(str(workdir) + os.sep, "") for x in c[1:])])
            for k, c in cmds.items()
        },  # fmt: skip
        "runs": {w: [] for w in [*who, "single"]},
    }
    log(
        f"sequence of {n_frames} frames × {count:,} particles, Δx = {dx:.5f}, {a.threads} threads, precision {a.precision}"
    )

    def run(name: str) -> dict[str, Any]:
        if name == "library":
            return _run_library(frames, dx, a.threads, workdir, env)
        return run_cli(cmds[name], a.threads, _outputs(name, out_dir, n_frames))

    for name in [n for n in who if n != "library"] + ["single"]:  # untimed warm-up, on frame 1 only
        if name == "single":
            r = run(name)
        elif name == "splashsurf":
            r = run_cli(cmds[name][:-1] + ["1"], a.threads, _outputs(name, out_dir, 1))
        else:
            r = run_cli([*cmds[name], "-e", "1"], a.threads, _outputs(name, out_dir, 1))
        log(f"  warm-up {name}: {r.get('wall_s', float('nan')):.1f} s" + (f" — {r['error']}" if "error" in r else ""))
    for k in range(a.repeat):
        for name in who if k % 2 == 0 else who[::-1]:
            r = run(name)
            entry["runs"][name].append(r)
            log(f"  repeat {k + 1}/{a.repeat} {name}: {r.get('wall_s', float('nan')):.1f} s"
                + (f" — {r['error']}" if "error" in r else ""))  # fmt: skip
        entry["runs"]["single"].append(run("single"))
    entry["summary"] = summarise_sequence(entry)
    return entry


def _med(values: Sequence[float]) -> float | None:
    return statistics.median(values) if values else None


def summarise_sequence(entry: Mapping[str, Any]) -> dict[str, Any]:
    """Per-frame medians, the ratios, and the RSS of the sequence against one frame."""
    n = entry["frames"]
    s: dict[str, Any] = {}
    for name, rows in entry["runs"].items():
        ok = [r for r in rows if "error" not in r]
        k = 1 if name == "single" else n  # "single" is one frame's reconstruct
        s[f"{name}_wall_s"] = _med([r["wall_s"] for r in ok])
        s[f"{name}_per_frame_s"] = None if s[f"{name}_wall_s"] is None else s[f"{name}_wall_s"] / k
        # the library's process also starts up and warms up: its per-frame figure is its own timing
        s[f"{name}_per_frame_runs_s"] = [
            statistics.fmean(r["per_frame_s"]) if name == "library" else r["wall_s"] / k for r in ok
        ]
        s[f"{name}_rss_peak_bytes"] = max((r["rss_peak_bytes"] for r in ok), default=None)
        s[f"{name}_errors"] = [r["error"] for r in rows if "error" in r]
    lib = [f for r in entry["runs"].get("library", []) if "error" not in r for f in r["per_frame_s"]]
    s["library_reconstruct_mesh_per_frame_s"] = _med(lib)
    s["library_reconstruct_mesh_mean_s"] = statistics.fmean(lib) if lib else None
    s["library_per_frame_s"] = s["library_reconstruct_mesh_mean_s"]
    ours, theirs, library = (
        s.get("ours_per_frame_s"),
        s.get("splashsurf_per_frame_s"),
        s["library_reconstruct_mesh_mean_s"],
    )
    s["ratio_ours_library"] = ours / library if ours and library else None
    s["ratio_ours_splashsurf"] = ours / theirs if ours and theirs else None
    # repeat k's runs are adjacent in time (ABBA): their ratio sees the same load
    pairs = zip(entry["runs"].get("ours", []), entry["runs"].get("library", []), strict=False)
    s["ratio_ours_library_per_repeat"] = [
        None if "error" in o or "error" in b else o["wall_s"] / n / statistics.fmean(b["per_frame_s"]) for o, b in pairs
    ]
    seq_rss, one_rss = s.get("ours_rss_peak_bytes"), s.get("single_rss_peak_bytes")
    s["rss_sequence_over_single"] = seq_rss / one_rss if seq_rss and one_rss else None
    if s.get("ours_sequential_per_frame_s") and ours:
        s["ratio_sequential_pipelined"] = s["ours_sequential_per_frame_s"] / ours
    return s


def format_sequence(entry: Mapping[str, Any]) -> str:
    """The text table of one sequence comparison."""
    s = entry["summary"]

    def f(v: float | None, unit: str = " s") -> str:
        return "—" if v is None else f"{v:.2f}{unit}"

    lines = [
        f"sequence: {entry['frames']} frames × {entry['particles_per_frame']:,} particles (.xyz f32), "
        f"Δx = {entry['voxel_size']:.5f}, {entry['threads']} threads, precision {entry['precision']}, ABBA",
        *(f"  {k}: {c}" for k, c in entry["commands"].items()),
        f"{'':<44}{'per frame':>12}{'whole run':>12}{'peak RSS':>12}  (medians; library per frame: its own"
        " reconstruct+mesh mean; single: one frame)",
    ]
    for name in entry["runs"]:
        rss = s[f"{name}_rss_peak_bytes"]
        lines.append(
            f"{name:<44}{f(s[f'{name}_per_frame_s']):>12}{f(s[f'{name}_wall_s']):>12}"
            f"{'—' if rss is None else f'{rss / 1e6:.0f} MB':>12}"
        )
        runs = ", ".join(f"{v:.2f}" for v in s[f"{name}_per_frame_runs_s"])
        lines.append(f"  per-frame wall of each run: {runs or '—'}")
        lines += [f"  error: {e}" for e in s[f"{name}_errors"]]
    lines += [
        f"library reconstruct + mesh per frame (same run): median {f(s['library_reconstruct_mesh_per_frame_s'])}, "
        f"mean {f(s['library_reconstruct_mesh_mean_s'])}",
        f"ratio ours sequence per frame / library reconstruct+mesh (mean): {f(s['ratio_ours_library'], '×')}",
        "  of each ABBA repeat: " + ", ".join(f(v, "×") for v in s.get("ratio_ours_library_per_repeat", [])),
        f"ratio ours / splashsurf, per frame: {f(s['ratio_ours_splashsurf'], '×')}",
        f"peak RSS, our sequence / one frame (reconstruct): {f(s['rss_sequence_over_single'], '×')}",
    ]
    if "ratio_sequential_pipelined" in s:
        lines.append(f"ratio --no-pipeline / pipelined, per frame: {f(s['ratio_sequential_pipelined'], '×')}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``--library-worker SPEC OUT`` (what the benchmark starts), or ``--report RESULTS_JSON``:
    the table of a stored run, summarised again."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) == 3 and argv[0] == "--library-worker":
        return _library_worker(argv[1], argv[2])
    if len(argv) == 2 and argv[0] == "--report":
        entry = json.loads(Path(argv[1]).read_text())["sequence"]
        entry["summary"] = summarise_sequence(entry)
        print(format_sequence(entry))
        return 0
    raise SystemExit("run it through: python -m pipelines.benchmarks.benchmark --sequence N ...")


if __name__ == "__main__":
    sys.exit(main())
