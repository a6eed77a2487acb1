"""Ours against splashsurf on the same particles: wall time, stages, memory, output sizes.

    python -m pipelines.benchmarks.benchmark --particles 100000 300000 [--threads 2] [--repeat 3]
        [--precision auto] [--frames] [--json results.json]
    python -m pipelines.benchmarks.benchmark --write-doc results.json [results2.json ...]
    python -m pipelines.benchmarks.benchmark --network [--threads 2]   # the dense form alone, per precision
    python -m pipelines.benchmarks.benchmark --cli --particles 1000000 [--repeat 3] [--json cli.json]
        # the command lines' whole wall time: o3d-fluidsurf reconstruct against pysplashsurf reconstruct
    python -m pipelines.benchmarks.benchmark --sequence 10 --particles 1000000 [--precision float32]
        # N frames through o3d-fluidsurf sequence and pysplashsurf reconstruct "frame_{}.xyz"
        # against the library's reconstruct + mesh per frame (pipelines/benchmarks/bench_sequence.py)

Each measurement runs in a fresh subprocess (``--worker ours|splashsurf|matmul|network``) that
loads the particles from a ``.npy`` the parent wrote, warms up on a small scene (numba
compilation, oneDNN primitives, page faults of the allocator), then runs the method once
and reports its wall times, its peak RSS and its output sizes as JSON. The two methods
alternate ``ours, splashsurf, splashsurf, ours, …`` (ABBA) ``--repeat`` times, so drift in
the machine's load hits both equally; tables give the median over the repeats.

What is compared (same particles, same output spacing ``h``):

* ours: ``o3d_fluidsurf.reconstruct(points, Δx)`` then ``surface.to_mesh()``, at
  ``h = Δx/2``. Its total is reconstruct + mesh, because splashsurf's pipeline ends at a
  mesh; writing the VDB (``surface.to_vdb``) is reported in its own column, not in it.
* splashsurf: ``pysplashsurf.reconstruction_pipeline`` with ``particle_radius`` = half the
  particle spacing (SPlisHSPlasH's and splashsurf's convention), ``smoothing_length`` 2
  (compact support 4 radii), ``cube_size = h / particle_radius`` (absolute cube edge
  ``h``), iso threshold and everything else at their defaults, positions in float32 (as
  splashsurf's CLI reads them); threads through ``RAYON_NUM_THREADS``.

``--cli`` times the command lines instead, each as a whole process (interpreter start-up,
imports, reading the particles and writing the outputs included), on the dam break written
as a binary float32 ``.xyz`` (which both read): ``o3d-fluidsurf reconstruct FRAME -o
ours.vdb --mesh ours.ply --voxel-size Δx --threads N`` against ``pysplashsurf reconstruct
FRAME -o splashsurf.ply -r R -l 2 -c C -n N`` with the keywords above
(:func:`cli_commands`). One untimed run of each on the warm-up scene comes first (numba's
on-disk cache, the page cache), then ``--repeat`` ABBA pairs; every run's wall time, the
medians, the ratio of the medians and of each pair are printed and stored.

Peak memory: the worker's RSS high-water mark during the measured run (Linux ``VmHWM``,
reset to the current RSS through ``/proc/self/clear_refs`` just before the run, so the
warm-up does not count; ``ru_maxrss`` of the whole process where that is not possible,
marked ``rss_peak_scope: "process"``). It includes what the process already held: the
interpreter, the imports and the particles, reported as ``baseline`` (RSS just before the
run), so ``peak − baseline`` is what the run itself added. Generating the scene happens
in the parent and counts towards neither.

Network throughput: the FLOPs the reconstruction ran (its ``network_flops`` statistic:
the dense form's multiply-adds on the actual boxes of every network call, the head on
the inferred nodes only; :func:`o3d_fluidsurf.model.network.dense_macs`) over the inference
stage's seconds, as a fraction of a square torch matmul's rate (edge ``--matmul-n``,
2048) in the same precision, measured by a worker of the same run with the same threads.
"FLOPs per node" is that count over the nodes computed.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import re
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.kernels.runtime import THREAD_VARS as LIBRARY_THREAD_VARS
from o3d_fluidsurf.kernels.runtime import thread_env

ROOT = Path(__file__).resolve().parents[2]
_COMMAND = "python -m pipelines.benchmarks.benchmark"

__all__ = [
    "dense_flops_per_node",
    "dense_layer_macs",
    "cli_commands",
    "format_cli_scene",
    "format_frames",
    "format_scene",
    "main",
    "matmul_rate",
    "nn_spacing",
    "run_cli",
    "run_cli_scene",
    "run_frames",
    "run_scene",
    "splashsurf_parameters",
    "summarise",
    "summarise_cli",
    "write_doc",
    "write_result",
    "write_xyz_f32",
]

#: Where the real frames are looked for, in order.
FRAME_DIRS = (ROOT.parent / "shared" / "data" / "splashsurf", ROOT / "tests" / "data")
FRAME_SUFFIXES = (".bgeo", ".vtk", ".vtu", ".ply", ".xyz", ".npy", ".npz")
DOC_PATH = ROOT / "docs" / "performance.md"
PLOT_PATH = ROOT / "docs" / "images" / "scaling.png"
PNG_LIMIT = 300_000
#: The generated part of docs/performance.md lies between these lines; the rest of the
#: file (hand-written sections) is kept when the doc is rebuilt.
DOC_BEGIN = "<!-- benchmark.py --write-doc: begin (generated, do not edit) -->"
DOC_END = "<!-- benchmark.py --write-doc: end -->"


def doc_markers(section: str = "") -> tuple[str, str]:
    """The begin and end markers of a generated section of the performance document:
    :data:`DOC_BEGIN` and :data:`DOC_END` for the main one (``section`` empty), else
    named ones, so that results from another machine keep a section of their own."""
    if not section:
        return DOC_BEGIN, DOC_END
    if not section.replace("-", "").replace("_", "").isalnum():
        raise BenchmarkError(f"section must be letters, digits, '-' or '_', got {section!r}")
    return (
        f"<!-- benchmark.py --write-doc --section {section}: begin (generated, do not edit) -->",
        f"<!-- benchmark.py --write-doc --section {section}: end -->",
    )


#: Sizes the issue asks for in the doc (particles requested).
DOC_SIZES = (100_000, 300_000, 1_000_000, 3_000_000)
#: Ours' stages in pipeline order; unknown stage names a newer pipeline reports are kept after them.
STAGES = ("pruning", "neighbours", "features", "inference", "assemble", "mesh")
THREAD_VARS = (*LIBRARY_THREAD_VARS, "RAYON_NUM_THREADS")  # splashsurf runs on rayon
SMOOTHING_LENGTH = 2.0  # splashsurf's, in particle radii
GB = 1e9


class BenchmarkError(RuntimeError):
    """A worker failed or returned something unreadable."""


# --------------------------------------------------------------------------- network FLOPs


def dense_layer_macs(channels: Sequence[int], hidden: Sequence[int], tile_nodes: int) -> dict[str, int]:
    """Multiply-adds of each layer of the dense form on one tile of ``tile_nodes³`` nodes
    (``tile_nodes + 7`` cells per axis; :func:`o3d_fluidsurf.model.network.dense_macs`).

    Raises ValueError for widths or a tile size that make no network.
    """
    from o3d_fluidsurf.errors import ModelError
    from o3d_fluidsurf.model.network import dense_macs

    if isinstance(tile_nodes, bool) or not isinstance(tile_nodes, (int, np.integer)) or tile_nodes < 1:
        raise ValueError(f"tile_nodes must be a positive integer, got {tile_nodes!r}")
    try:
        return dense_macs(channels, hidden, (int(tile_nodes) + 7,) * 3)
    except ModelError as exc:
        raise ValueError(str(exc)) from None


def dense_flops_per_node(channels: Sequence[int], hidden: Sequence[int], tile_nodes: int) -> float:
    """FLOPs (2 per multiply-add) the dense form spends per node, on tiles of ``tile_nodes³`` nodes."""
    return 2.0 * sum(dense_layer_macs(channels, hidden, tile_nodes).values()) / float(tile_nodes) ** 3


def matmul_rate(dtype: str, n: int = 2048, reps: int = 5) -> float:
    """Best FLOP/s of ``(n, n) @ (n, n)`` in ``dtype`` ("float32"/"bfloat16") on torch's current threads."""
    import torch

    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    dt = torch.float32 if dtype == "float32" else torch.bfloat16
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g).to(dt)
    b = torch.randn(n, n, generator=g).to(dt)
    best = math.inf
    with torch.inference_mode():
        for _ in range(2):
            a @ b
        for _ in range(reps):
            t0 = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best


# --------------------------------------------------------------------------- splashsurf set-up


def nn_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (absolute length) over up to ``sample`` particles.

    On a lattice this is its spacing; on a settled SPH fluid it is somewhat below the
    mean spacing ``n^(-1/3)`` (neighbours crowd closer than the average).
    """
    from scipy.spatial import cKDTree

    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < 2:
        raise ValueError(f"points must be (N >= 2, 3), got shape {x.shape}")
    rng = np.random.default_rng(seed)
    q = x if len(x) <= sample else x[rng.choice(len(x), sample, replace=False)]
    d, _ = cKDTree(x).query(q, k=2)
    s = float(np.median(d[:, 1]))
    if not s > 0:
        raise ValueError("particles coincide: no nearest-neighbour spacing")
    return s


def splashsurf_parameters(spacing: float, h: float) -> dict[str, float]:
    """``reconstruction_pipeline`` keywords for particles of ``spacing`` at output spacing ``h``.

    ``particle_radius = spacing/2``; ``smoothing_length`` and ``cube_size`` are in
    multiples of it (pysplashsurf's convention), so the absolute marching-cubes cube edge
    is ``cube_size · particle_radius = h``.
    """
    for name, v in (("spacing", spacing), ("h", h)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    r = 0.5 * float(spacing)
    return {"particle_radius": r, "smoothing_length": SMOOTHING_LENGTH, "cube_size": float(h) / r}


# --------------------------------------------------------------------------- workers


def _rss_now() -> int:
    """Resident set size of this process now (bytes)."""
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except ImportError:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return -1


def _rss_process_peak() -> int:
    """Peak resident set size of this process over its life (bytes; ``ru_maxrss`` is KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _vm_hwm() -> int | None:
    """Linux's high-water mark of this process's RSS (bytes), None where there is no /proc."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Reset the RSS high-water mark to the current RSS (Linux ``clear_refs`` 5), so the warm-up does not count.

    Returns whether it worked; if not, peaks are ``ru_maxrss`` over the whole process.
    """
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    hwm = _vm_hwm()
    return hwm is not None and hwm <= _rss_now() + (1 << 20)


def _measured(run: Any, *args: Any) -> tuple[Any, dict[str, Any]]:
    """``run(*args)`` with the RSS before it, the peak during it and the process's lifetime peak."""
    scoped = _reset_peak()
    base = _rss_now()
    out = run(*args)
    hwm = _vm_hwm() if scoped else None
    process_peak = _rss_process_peak()
    return out, {
        "rss_baseline_bytes": base,
        "rss_peak_bytes": hwm if hwm is not None else process_peak,
        "rss_peak_scope": "run" if hwm is not None else "process",
        "rss_process_peak_bytes": process_peak,
    }


def _worker_ours(spec: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    import o3d_fluidsurf as fs

    threads = int(spec["threads"])
    torch.set_num_threads(threads)
    params = fs.ReconstructionParams(precision=spec["precision"])
    model = fs.load_model(spec.get("model"), None)  # any head (issue #24): the engine follows it
    out: dict[str, Any] = {"cases": []}

    def one(points: np.ndarray, dx: float, vdb_dir: str) -> dict[str, Any]:
        t0 = time.perf_counter()
        s = fs.reconstruct(points, dx, params=params, threads=threads, model=spec.get("model"))
        t1 = time.perf_counter()
        mesh = s.to_mesh()
        t2 = time.perf_counter()
        row: dict[str, Any] = {"vdb_s": None, "vdb_bytes": None, "vdb_error": None}
        path = Path(vdb_dir) / "bench.vdb"
        try:
            s.to_vdb(path)
            row["vdb_s"] = time.perf_counter() - t2
            row["vdb_bytes"] = path.stat().st_size
            path.unlink()
        except fs.VDBError as exc:
            row["vdb_error"] = str(exc)
        st = s.stats
        tile = int(st["params"]["tile_nodes"])
        inference_s = float(st["timings_s"].get("inference", math.nan))
        computed = st.get("nodes_computed")
        flops = st.get("network_flops")
        # the reconstruction counts what it ran (regions of several tiles share their
        # margins, the head runs on the inferred nodes only); older versions did not
        fpn = flops / computed if flops and computed else dense_flops_per_node(model.channels, model.hidden, tile)
        row.update(
            reconstruct_s=t1 - t0,
            mesh_s=t2 - t1,
            total_s=t2 - t0,
            stages_s={**{k: float(v) for k, v in st["timings_s"].items()}, "mesh": t2 - t1},
            precision=st["precision"],
            tile_nodes=tile,
            nodes_inferred=int(st["nodes_inferred"]),
            nodes_computed=None if computed is None else int(computed),
            flops_per_node=fpn,
            network_flops=None if flops is None else int(flops),
            network_flop_rate=int(computed) * fpn / inference_s if computed is not None and inference_s > 0 else None,
            blocks=int(st["blocks"]),
            mesh_vertices=len(mesh.vertices),
            mesh_triangles=len(mesh.triangles),
        )
        return row

    with tempfile.TemporaryDirectory() as d:
        out["warmup"] = _warmup(spec, lambda p, dx: one(p, dx, d))
        for case in spec["cases"]:
            points = np.load(case["points"])
            row, mem = _measured(one, points, float(case["voxel_size"]), d)
            row.update(mem, particles=len(points))
            out["cases"].append(row)
            del points
    return out


def _worker_splashsurf(spec: Mapping[str, Any]) -> dict[str, Any]:
    import pysplashsurf

    out: dict[str, Any] = {"cases": []}

    def one(points: np.ndarray, kw: Mapping[str, float]) -> dict[str, Any]:
        t0 = time.perf_counter()
        mesh_with_data, _ = pysplashsurf.reconstruction_pipeline(
            points,
            particle_radius=kw["particle_radius"],
            smoothing_length=kw["smoothing_length"],
            cube_size=kw["cube_size"],
        )
        total = time.perf_counter() - t0
        mesh: Any = mesh_with_data.mesh  # a triangle mesh: generate_quads is off
        return {"total_s": total, "mesh_vertices": len(mesh.vertices), "mesh_triangles": len(mesh.triangles)}

    def warm(points: np.ndarray, dx: float) -> dict[str, Any]:
        return one(points, splashsurf_parameters(float(spec["warmup_spacing"]), dx / 2.0))

    out["warmup"] = _warmup(spec, warm, dtype=np.float32)
    for case in spec["cases"]:
        # float32 is splashsurf's CLI default; its f64 path is slower.
        points = np.load(case["points"]).astype(np.float32)
        row, mem = _measured(one, points, case["splashsurf"])
        row.update(mem, particles=len(points))
        out["cases"].append(row)
        del points
    return out


def _warmup(spec: Mapping[str, Any], run: Any, dtype: Any = np.float64) -> dict[str, Any] | None:
    """Run once on the warm-up scene (first-call costs: JIT compilation, kernel caches); its seconds."""
    if not spec.get("warmup_points"):
        return None
    t0 = time.perf_counter()
    run(np.load(spec["warmup_points"]).astype(dtype), float(spec["warmup_voxel_size"]))
    return {"seconds": time.perf_counter() - t0}


def _worker_matmul(spec: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    from o3d_fluidsurf.model.inference import cpu_has_native_bf16

    torch.set_num_threads(int(spec["threads"]))
    n = int(spec.get("matmul_n", 2048))
    # without bfloat16 units oneDNN emulates it (minutes per product, and no network runs
    # in it by default): its rate is then not measured (None)
    bf16 = matmul_rate("bfloat16", n) if cpu_has_native_bf16() else None
    return {"matmul_flop_rate": {"float32": matmul_rate("float32", n), "bfloat16": bf16}, "matmul_n": n}


def _gflops(rate: float | None) -> str:
    """A FLOP rate as GFLOP/s for the printouts; "not measured" for None."""
    return "not measured (no bfloat16 units)" if rate is None else f"{rate / 1e9:.1f} GFLOP/s"


def network_rates(tiles: int = 32, tile: int = 8, reps: int = 5) -> dict[str, float]:
    """FLOP/s of the shipped model's dense form on ``tiles`` random tiles, per arithmetic and layout.

    Variants: float32 (``dense``, the reference); float32 as
    :func:`o3d_fluidsurf.model.inference.prepare_network` gives it (channels-last, compiled head,
    ``dense_values``); and where the CPU has bfloat16 units, bfloat16 in the default
    layout and prepared (channels-last, compiled head). Best of ``reps`` calls after one
    warm-up call, on torch's current threads; FLOPs from :func:`dense_flops_per_node`.
    """
    import copy

    import torch

    import o3d_fluidsurf as fs
    from o3d_fluidsurf.model.inference import cpu_has_native_bf16, prepare_network

    cpu = torch.device("cpu")
    model = fs.load_model().eval()
    L = tile + 7
    x = torch.rand(tiles, 1, L, L, L, generator=torch.Generator().manual_seed(0))
    xc = x.contiguous(memory_format=torch.channels_last_3d)
    variants = {
        "float32": functools.partial(model.dense, x),
        "float32 prepared": functools.partial(prepare_network(model, "float32", cpu).dense_values, xc),
    }
    if cpu_has_native_bf16():
        xb = x.to(torch.bfloat16)
        variants["bfloat16"] = functools.partial(copy.deepcopy(model).to(torch.bfloat16).dense, xb)
        variants["bfloat16 prepared"] = functools.partial(
            prepare_network(model, "bfloat16", cpu).dense_values, xb.contiguous(memory_format=torch.channels_last_3d)
        )
    flops = tiles * tile**3 * dense_flops_per_node(model.channels, model.hidden, tile)
    out = {}
    with torch.inference_mode():
        for name, call in variants.items():
            call()
            best = math.inf
            for _ in range(reps):
                t0 = time.perf_counter()
                call()
                best = min(best, time.perf_counter() - t0)
            out[name] = flops / best
    return out


def _worker_network(spec: Mapping[str, Any]) -> dict[str, Any]:
    import o3d_fluidsurf as fs

    out = _worker_matmul(spec)
    tile = fs.ReconstructionParams().tile_nodes
    batch = fs.ReconstructionParams().batch_tiles
    out.update(network_flop_rate=network_rates(tiles=batch, tile=tile), tile_nodes=tile, batch_tiles=batch)
    return out


WORKERS = {
    "ours": _worker_ours,
    "splashsurf": _worker_splashsurf,
    "matmul": _worker_matmul,
    "network": _worker_network,
}


def _worker_main(kind: str, spec_path: str, out_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    result = WORKERS[kind](spec)
    Path(out_path).write_text(json.dumps(result))
    return 0


def _thread_env(threads: int) -> dict[str, str]:
    return {**os.environ, **thread_env(threads), "RAYON_NUM_THREADS": str(int(threads))}


def run_worker(kind: str, spec: Mapping[str, Any], workdir: Path, timeout: float | None = None) -> dict[str, Any]:
    """Run one worker subprocess on ``spec`` with its thread variables set; its JSON result.

    A failing worker does not raise: the result is ``{"error": "<last lines of stderr>"}``.
    """
    if kind not in WORKERS:
        raise ValueError(f"kind must be one of {tuple(WORKERS)}, got {kind!r}")
    fd, spec_path = tempfile.mkstemp(prefix=f"{kind}-", suffix=".json", dir=workdir)
    os.close(fd)
    Path(spec_path).write_text(json.dumps(spec))
    out_path = spec_path[:-5] + ".out.json"
    cmd = [sys.executable, "-m", "pipelines.benchmarks.benchmark"]  # run from the repository root
    cmd += ["--worker", kind, "--spec", spec_path, "--out", out_path]
    try:
        proc = subprocess.run(
            cmd,
            check=False,
            env=_thread_env(int(spec["threads"])),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"{kind} worker ran over {timeout} s"}
    if proc.returncode != 0 or not Path(out_path).is_file():
        tail = "\n".join(proc.stderr.strip().splitlines()[-3:])
        return {"error": f"{kind} worker exited with {proc.returncode}: {tail}"}
    return json.loads(Path(out_path).read_text())


def _have_splashsurf() -> str | None:
    """pysplashsurf's version, or None where it is not installed."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("pysplashsurf")
    except PackageNotFoundError:
        return None


# --------------------------------------------------------------------------- runs


def _save_points(points: np.ndarray, workdir: Path, name: str) -> str:
    path = workdir / f"{name}.npy"
    np.save(path, np.ascontiguousarray(points, dtype=np.float64))
    return str(path)


def _base_spec(a: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    from pipelines.benchmarks.scenes import SPACING, dam_break_scene

    spec: dict[str, Any] = {"threads": a.threads, "precision": a.precision, "model": a.model, "warmup_points": None}
    if a.warmup > 0:
        wp, wdx = dam_break_scene(a.warmup)
        spec.update(warmup_points=_save_points(wp, workdir, "warmup"), warmup_voxel_size=wdx, warmup_spacing=SPACING)
    return spec


def _alternate(
    cases: list[dict[str, Any]], base: Mapping[str, Any], repeat: int, workdir: Path, splashsurf: bool, log: Any
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """ABBA-alternated worker runs over ``cases``: (ours' results, splashsurf's results) per repeat."""
    ours: list[dict[str, Any]] = []
    theirs: list[dict[str, Any]] = []
    spec = {**base, "cases": cases}
    for k in range(repeat):
        order = ["ours", "splashsurf"] if k % 2 == 0 else ["splashsurf", "ours"]
        for kind in order:
            if kind == "splashsurf" and not splashsurf:
                continue
            t0 = time.perf_counter()
            r = run_worker(kind, spec, workdir)
            log(
                f"  repeat {k + 1}/{repeat} {kind}: {time.perf_counter() - t0:.1f} s in the worker"
                + (f" — {r['error']}" if "error" in r else "")
            )
            (ours if kind == "ours" else theirs).append(r)
    return ours, theirs


def run_scene(n_particles: int, a: argparse.Namespace, workdir: Path, log: Any = print) -> dict[str, Any]:
    """Both methods on the synthetic dam break of about ``n_particles``; the scene's result entry."""
    from pipelines.benchmarks.scenes import SPACING, dam_break_scene

    points, dx = dam_break_scene(n_particles)
    h = dx / 2.0
    kw = splashsurf_parameters(SPACING, h)
    log(f"dam break {n_particles:,} → {len(points):,} particles, Δx = {dx:.5f}, h = {h:.5f}")
    case = {"points": _save_points(points, workdir, f"scene_{n_particles}"), "voxel_size": dx, "splashsurf": kw}
    ours, theirs = _alternate([case], _base_spec(a, workdir), a.repeat, workdir, a.splashsurf_version is not None, log)
    entry = {
        "scene": "dam_break",
        "particles_requested": n_particles,
        "particles": len(points),
        "voxel_size": dx,
        "h": h,
        "spacing": SPACING,
        "spacing_source": "lattice spacing of pipelines/benchmarks/scenes.py",
        "splashsurf_params": kw,
        "ours": [_case(r, 0) for r in ours],
        "splashsurf": [_case(r, 0) for r in theirs],
    }
    entry["summary"] = summarise(entry, a.matmul)
    return entry


def _case(worker_result: Mapping[str, Any], i: int) -> dict[str, Any]:
    if "error" in worker_result:
        return {"error": worker_result["error"]}
    row = dict(worker_result["cases"][i])
    row["warmup_s"] = (worker_result.get("warmup") or {}).get("seconds")
    return row


def frame_files(directory: Path | None = None) -> list[Path]:
    """Particle files of the real frames: ``directory``, else the first of :data:`FRAME_DIRS` that exists."""
    dirs = [directory] if directory is not None else list(FRAME_DIRS)
    for d in dirs:
        if d.is_dir():
            files = sorted(p for p in d.iterdir() if p.is_file() and p.name.endswith(FRAME_SUFFIXES))
            if files:
                return files
    raise FileNotFoundError(f"no particle files in {', '.join(str(d) for d in dirs)}")


def run_frames(a: argparse.Namespace, workdir: Path, log: Any = print) -> list[dict[str, Any]]:
    """Both methods on every real frame, at ``suggest_voxel_size`` (one worker per method and repeat for all frames)."""
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    cases: list[dict[str, Any]] = []
    meta: list[dict[str, Any]] = []
    files = frame_files(a.frames_dir)
    for i, path in enumerate(files):
        x = read_particles(path)
        dx = fs.suggest_voxel_size(x)
        spacing = 2.0 * a.frame_radius if a.frame_radius else nn_spacing(x)
        kw = splashsurf_parameters(spacing, dx / 2.0)
        cases.append({"points": _save_points(x, workdir, f"frame_{i}"), "voxel_size": dx, "splashsurf": kw})
        meta.append(
            {
                "frame": path.name,
                "particles": len(x),
                "voxel_size": dx,
                "h": dx / 2.0,
                "spacing": spacing,
                "spacing_source": "2 × --frame-radius" if a.frame_radius else "median nearest-neighbour distance",
                "splashsurf_params": kw,
            }
        )
    log(f"{len(cases)} real frames from {files[0].parent}")
    ours, theirs = _alternate(cases, _base_spec(a, workdir), a.repeat, workdir, a.splashsurf_version is not None, log)
    out = []
    for i, m in enumerate(meta):
        entry = {**m, "ours": [_case(r, i) for r in ours], "splashsurf": [_case(r, i) for r in theirs]}
        entry["summary"] = summarise(entry, a.matmul)
        out.append(entry)
    return out


# --------------------------------------------------------------------------- summaries and tables


def _median(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    vals = [float(r[key]) for r in rows if r.get(key) is not None and "error" not in r]
    return statistics.median(vals) if vals else None


def summarise(entry: Mapping[str, Any], matmul: Mapping[str, float] | None) -> dict[str, Any]:
    """Medians over the repeats of one scene or frame, the ratio ours/splashsurf and the network's rate.

    Parameters
    ----------
    entry : one scene/frame result, with lists ``ours`` and ``splashsurf`` of per-repeat rows.
    matmul : {"float32": FLOP/s, "bfloat16": FLOP/s} measured in the same run, or None.
    """
    ours = [r for r in entry["ours"] if "error" not in r]
    theirs = [r for r in entry["splashsurf"] if "error" not in r]
    s: dict[str, Any] = {"repeats_ours": len(ours), "repeats_splashsurf": len(theirs)}
    errors = [r["error"] for r in list(entry["ours"]) + list(entry["splashsurf"]) if "error" in r]
    if errors:
        s["errors"] = errors
    stage_names = list(STAGES) + sorted({k for r in ours for k in r["stages_s"]} - set(STAGES))
    s["stages_s"] = {
        k: statistics.median(r["stages_s"][k] for r in ours)
        for k in stage_names
        if ours and all(k in r["stages_s"] for r in ours)
    }
    for key in (
        "reconstruct_s",
        "mesh_s",
        "total_s",
        "vdb_s",
        "vdb_bytes",
        "mesh_vertices",
        "mesh_triangles",
        "network_flop_rate",
        "warmup_s",
    ):
        s[f"ours_{key}"] = _median(ours, key)
    for key in ("total_s", "mesh_vertices", "mesh_triangles", "warmup_s"):
        s[f"splashsurf_{key}"] = _median(theirs, key)
    s["ours_total_min_s"] = min((r["total_s"] for r in ours), default=None)
    s["splashsurf_total_min_s"] = min((r["total_s"] for r in theirs), default=None)
    for who, rows in (("ours", ours), ("splashsurf", theirs)):
        s[f"{who}_rss_peak_bytes"] = max((r["rss_peak_bytes"] for r in rows), default=None)
        s[f"{who}_rss_baseline_bytes"] = _median(rows, "rss_baseline_bytes")
        scopes = {r.get("rss_peak_scope", "process") for r in rows}
        s[f"{who}_rss_peak_scope"] = None if not rows else "run" if scopes == {"run"} else "process"
    ot, st = s["ours_total_s"], s["splashsurf_total_s"]
    s["ratio"] = ot / st if ot is not None and st else None
    if ours:
        s["precision"] = ours[0]["precision"]
        s["nodes_computed"] = ours[0]["nodes_computed"]
        s["nodes_inferred"] = ours[0]["nodes_inferred"]
        s["flops_per_node"] = ours[0]["flops_per_node"]
        s["tile_nodes"] = ours[0]["tile_nodes"]
        rate, ref = s["ours_network_flop_rate"], (matmul or {}).get(s["precision"])
        s["matmul_flop_rate"] = ref
        s["network_matmul_fraction"] = rate / ref if rate is not None and ref else None
    return s


def _fmt_s(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}" if v < 10 else f"{v:.1f}"


def _fmt_b(v: float | None) -> str:
    return "—" if v is None else f"{v / GB:.2f} GB"


def _fmt_n(v: float | None) -> str:
    return "—" if v is None else f"{int(v):,}"


def _fmt_mb(v: float | None) -> str:
    return "—" if v is None else f"{v / 1e6:.1f}"


def _fmt_x(v: float | None) -> str:
    return "—" if v is None else f"{v:.2f}×"


def format_scene(entry: Mapping[str, Any]) -> str:
    """The text table of one scene: stages (ours), totals, ratio, RSS, output sizes, network rate."""
    s = entry["summary"]
    kw = entry["splashsurf_params"]
    name = entry.get("frame") or f"dam break, {entry['particles_requested']:,} requested"

    def row(label: str, fmt: Any, key: str, both: bool = True) -> str:
        theirs = fmt(s[f"splashsurf_{key}"]) if both else ""
        return f"{label:<34}{fmt(s[f'ours_{key}']):>14}{theirs:>14}"

    lines = [
        (
            f"{name}: {entry['particles']:,} particles, Δx = {entry['voxel_size']:.5f}, h = {entry['h']:.5f}; "
            f"splashsurf radius {kw['particle_radius']:.5f}, cube {kw['cube_size']:.3f} r; "
            f"median of {s['repeats_ours']} / {s['repeats_splashsurf']} repeats"
        ),
        f"{'':<34}{'ours':>14}{'splashsurf':>14}",
        *(f"  {k:<32}{_fmt_s(v):>14}" for k, v in s["stages_s"].items()),
        row("total (reconstruct + mesh) s", _fmt_s, "total_s"),
        row("  min over repeats s", _fmt_s, "total_min_s"),
        f"{'ratio ours / splashsurf':<34}{_fmt_x(s['ratio']):>14}",
        row("VDB write s (not in total)", _fmt_s, "vdb_s", both=False),
        row("peak RSS", _fmt_b, "rss_peak_bytes"),
        row("  RSS before the run", _fmt_b, "rss_baseline_bytes"),
        row("mesh vertices", _fmt_n, "mesh_vertices"),
        row("mesh triangles", _fmt_n, "mesh_triangles"),
        row("VDB bytes", _fmt_n, "vdb_bytes", both=False),
        row("warm-up s (first call, not timed)", _fmt_s, "warmup_s"),
    ]
    rate, ref, frac = s.get("ours_network_flop_rate"), s.get("matmul_flop_rate"), s.get("network_matmul_fraction")
    if s.get("flops_per_node") and rate:
        line = (
            f"network ({s['precision']}): {_fmt_n(s['nodes_computed'])} nodes computed × "
            f"{s['flops_per_node'] / 1e3:.1f} kFLOP / inference s = {rate / 1e9:.1f} GFLOP/s"
        )
        if frac and ref:
            line += f" = {100 * frac:.1f} % of the {s['precision']} matmul rate ({ref / 1e9:.1f} GFLOP/s)"
        lines.append(line)
    lines += [f"error: {e}" for e in s.get("errors", [])]
    return "\n".join(line.rstrip() for line in lines)


def format_frames(frames: Sequence[Mapping[str, Any]]) -> str:
    """One line per real frame: totals of both, ratio, triangles of both."""
    head = (
        f"{'frame':<50}{'particles':>10}{'ours s':>9}{'splash s':>10}{'ratio':>8}{'ours tris':>11}{'splash tris':>12}"
    )
    lines = [head]
    for f in frames:
        s = f["summary"]
        lines.append(
            f"{f['frame']:<50}{f['particles']:>10,}{_fmt_s(s['ours_total_s']):>9}{_fmt_s(s['splashsurf_total_s']):>10}"
            f"{_fmt_x(s['ratio']):>8}{_fmt_n(s['ours_mesh_triangles']):>11}{_fmt_n(s['splashsurf_mesh_triangles']):>12}"
        )
    return "\n".join(lines)


def machine_info(threads: int) -> dict[str, Any]:
    """CPU model and cores, library versions, date: where and how the numbers were taken."""
    import torch

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "threads": threads,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "pysplashsurf": _have_splashsurf(),
        "load_average_1min_at_start": load,
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
    }


# --------------------------------------------------------------------------- docs/performance.md


def _merge_results(paths: Sequence[Path]) -> dict[str, Any]:
    """Results files → one: scenes by requested size (a later file wins); frames, machine of the last having them."""
    scenes: dict[int, dict[str, Any]] = {}
    merged: dict[str, Any] = {
        "machine": None,
        "commands": [],
        "frames": [],
        "matmul_flop_rate": {},
        "warmup_particles": None,
    }
    for p in paths:
        r = json.loads(Path(p).read_text())
        for sc in r.get("scenes", []):
            scenes[int(sc["particles_requested"])] = {**sc, "matmul_flop_rate": r.get("matmul_flop_rate")}
        if r.get("frames"):
            merged["frames"] = r["frames"]
        merged["machine"] = r.get("machine") or merged["machine"]
        merged["warmup_particles"] = r.get("warmup_particles", merged["warmup_particles"])
        merged["matmul_n"] = r.get("matmul_n", merged.get("matmul_n"))
        merged["matmul_flop_rate"] = r.get("matmul_flop_rate") or merged["matmul_flop_rate"]
        if r.get("command"):  # results stored before pipelines/ became a package: today's spelling
            merged["commands"].append(r["command"].replace("python pipelines/benchmark.py", _COMMAND, 1))
    merged["scenes"] = [scenes[k] for k in sorted(scenes)]
    return merged


def _scene_by_size(scenes: Sequence[Mapping[str, Any]], n: int) -> Mapping[str, Any] | None:
    return next((s for s in scenes if int(s["particles_requested"]) == n), None)


def _growth(scenes: Sequence[Mapping[str, Any]], lo: int, hi: int, key: str) -> str:
    a, b = _scene_by_size(scenes, lo), _scene_by_size(scenes, hi)
    if a is None or b is None or a["summary"].get(key) is None or b["summary"].get(key) is None:
        return f"not measured (needs both the {lo:,} and the {hi:,} runs)"
    f = b["summary"][key] / a["summary"][key]
    n = b["particles"] / a["particles"]
    return f"{f:.2f}× for {n:.2f}× the particles"


def plot_scaling(scenes: Sequence[Mapping[str, Any]], path: Path, title: str | None = None) -> Path:
    """Log-log time and peak RSS against particles for both methods, as a PNG under :data:`PNG_LIMIT` bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from o3d_fluidsurf.formats.atomic import atomic_output

    n = np.array([s["particles"] for s in scenes], dtype=float)
    get = lambda key: np.array([np.nan if s["summary"].get(key) is None else s["summary"][key] for s in scenes], float)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.6))
    ax.loglog(n, get("ours_total_s"), "o-", label="ours (reconstruct + mesh)")
    ax.loglog(n, get("ours_reconstruct_s"), "o--", color="C0", alpha=0.5, label="ours (reconstruct only)")
    ax.loglog(n, get("splashsurf_total_s"), "s-", color="C1", label="splashsurf")
    t0 = get("ours_total_s")
    if np.isfinite(t0).any():
        i = int(np.nanargmin(n))
        ax.loglog(n, t0[i] * n / n[i], ":", color="gray", label="∝ particles")
    ax.set_xlabel("particles")
    ax.set_ylabel("wall time (s, median)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    bx.loglog(n, get("ours_rss_peak_bytes") / GB, "o-", label="ours")
    bx.loglog(n, get("splashsurf_rss_peak_bytes") / GB, "s-", color="C1", label="splashsurf")
    bx.set_xlabel("particles")
    bx.set_ylabel("peak RSS (GB)")
    bx.grid(True, which="both", alpha=0.3)
    bx.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
    finally:
        plt.close(fig)
    if path.stat().st_size > PNG_LIMIT:
        raise BenchmarkError(f"{path} is {path.stat().st_size:,} bytes, over the {PNG_LIMIT:,} limit")
    return path


def _doc_section(r: Mapping[str, Any], plot_rel: str, title: str = "Ours against splashsurf") -> str:
    m = r["machine"] or {}
    scenes = r["scenes"]
    L: list[str] = [
        f"## {title}",
        "",
        f"Generated by `pipelines/benchmarks/benchmark.py --write-doc` from stored results. Machine: {m.get('cpu', '?')}, "
        f"{m.get('cores', '?')} cores, {m.get('threads', '?')} threads for both methods; {m.get('platform', '?')}; "
        f"Python {m.get('python', '?')}, torch {m.get('torch', '?')}, numpy {m.get('numpy', '?')}, "
        f"pysplashsurf {m.get('pysplashsurf') or 'not installed'}; {m.get('date', '?')}"
        + (
            f" (1-minute load average {m['load_average_1min_at_start']:.2f} at the start)"
            if m.get("load_average_1min_at_start") is not None
            else ""
        )
        + ".",
        "",
        "Commands:",
        "",
        "```bash",
        *r["commands"],
        "```",
        "",
        (
            "Same particles and the same output spacing for both: ours is `reconstruct(points, Δx)` + `to_mesh()` at "
            "h = Δx/2; splashsurf is `pysplashsurf.reconstruction_pipeline` with particle radius = half the particle "
            "spacing, smoothing length 2 radii, cube size h (as multiples of the radius: h/r), iso threshold and the "
            f"rest at defaults, positions in float32. Each run is a fresh process that first warms up on a "
            f"{_fmt_n(r.get('warmup_particles'))}-particle dam break (compilation and kernel caches are not timed); "
            f"{m.get('threads', '?')} threads (`--threads`: torch, OpenMP, numba and rayon); the methods alternate "
            "ABBA; figures are medians over "
            "the repeats. Ours' total is reconstruct + mesh (splashsurf ends at a mesh); writing the VDB is its own "
            "column and not in the total. Peak RSS is the worker process's RSS high-water mark during the measured run "
            "(Linux `VmHWM`, reset after the warm-up), which includes the interpreter, the imports and the particles; "
            '"before" is its RSS just before the run, so their difference is what the run added. Scene generation '
            "happens in the parent process and counts for neither."
        ),
        "",
        (
            "The synthetic scene is `pipelines/benchmarks/scenes.py`'s dam break (a jittered lattice of spacing "
            f"{scenes[0]['spacing']:g} in a 2:1:1 block, a sphere above it and 2 % scattered splash particles), at 2 particles "
            "per cell Δx, so splashsurf's particle radius is half the lattice spacing."
        ),
        "",
        f"![time and peak memory against particles]({plot_rel})",
        "",
        (
            "| particles | ours s | splashsurf s | ours / splashsurf | VDB s | ours peak RSS (before) | "
            "splashsurf peak RSS (before) | ours triangles | splashsurf triangles | VDB MB |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sc in scenes:
        s = sc["summary"]
        L.append(
            f"| {sc['particles']:,} | {_fmt_s(s['ours_total_s'])} | {_fmt_s(s['splashsurf_total_s'])} | "
            f"{_fmt_x(s['ratio'])} | {_fmt_s(s['ours_vdb_s'])} | {_fmt_b(s['ours_rss_peak_bytes'])} "
            f"({_fmt_b(s['ours_rss_baseline_bytes'])}) | {_fmt_b(s['splashsurf_rss_peak_bytes'])} "
            f"({_fmt_b(s['splashsurf_rss_baseline_bytes'])}) | {_fmt_n(s['ours_mesh_triangles'])} | "
            f"{_fmt_n(s['splashsurf_mesh_triangles'])} | "
            f"{_fmt_mb(s['ours_vdb_bytes'])} |"
        )
    stage_names = list(dict.fromkeys(k for sc in scenes for k in sc["summary"]["stages_s"]))
    precisions = ", ".join(sorted({sc["summary"]["precision"] for sc in scenes if sc["summary"].get("precision")}))
    L += [
        "",
        f"Ours per stage (seconds, median; network arithmetic: {precisions or '—'}):",
        "",
        "| particles | " + " | ".join(stage_names) + " | total | nodes computed | network GFLOP/s | of matmul |",
        "|---|" + "---|" * (len(stage_names) + 4),
    ]
    for sc in scenes:
        s = sc["summary"]
        rate = s.get("ours_network_flop_rate")
        frac = s.get("network_matmul_fraction")
        L.append(
            f"| {sc['particles']:,} | "
            + " | ".join(_fmt_s(s["stages_s"].get(k)) for k in stage_names)
            + f" | {_fmt_s(s['ours_total_s'])} | {_fmt_n(s.get('nodes_computed'))} | "
            f"{'—' if rate is None else f'{rate / 1e9:.1f}'} | {'—' if frac is None else f'{100 * frac:.1f} %'} |"
        )
    # the acceptance figures of the performance issue
    one_m = _scene_by_size(scenes, 1_000_000)
    mm = (one_m or scenes[-1]).get("matmul_flop_rate") or {}
    L += ["", "### Acceptance figures", ""]
    if one_m is None:
        L.append("- 1 M particles: not in these results.")
    else:
        s = one_m["summary"]
        peak = s["ours_rss_peak_bytes"]
        L.append(
            f"- 1 M particles ({one_m['particles']:,}): ours {_fmt_s(s['ours_total_s'])} s, splashsurf "
            f"{_fmt_s(s['splashsurf_total_s'])} s, ratio ours/splashsurf **{_fmt_x(s['ratio'])}** (stages above)."
        )
        L.append(
            f"- Peak memory at 1 M: ours {_fmt_b(peak)} "
            + ("(≤ 3 GB: met)." if peak is not None and peak <= 3e9 else "(over 3 GB: not met)." if peak else ".")
        )
        frac = s.get("network_matmul_fraction")
        if frac is not None:
            L.append(
                f"- Network stage at 1 M: {s['nodes_computed']:,} nodes computed × {s['flops_per_node'] / 1e3:.1f} kFLOP "
                "(the average the reconstruction counted) / "
                f"{_fmt_s(s['stages_s'].get('inference'))} s = {s['ours_network_flop_rate'] / 1e9:.1f} GFLOP/s, "
                f"**{100 * frac:.1f} %** of the {s['precision']} matmul rate "
                f"({(s.get('matmul_flop_rate') or math.nan) / 1e9:.1f} GFLOP/s, "
                f"{r.get('matmul_n') or '?'}² square matrices, "
                "same run, same threads)."
            )
    L.append(
        f"- Growth from 300 K to 3 M: ours {_growth(scenes, 300_000, 3_000_000, 'ours_total_s')}; "
        f"splashsurf {_growth(scenes, 300_000, 3_000_000, 'splashsurf_total_s')}."
    )
    if mm:
        L.append(
            f"- Matmul rates measured in the same run: float32 {_gflops(mm.get('float32'))}, "
            f"bfloat16 {_gflops(mm.get('bfloat16'))}. The inference stage's seconds include "
            "gathering the feature boxes and the feature-pruning rule, so the fraction is a lower bound on the "
            "network's own efficiency."
        )
    missing = [n for n in DOC_SIZES if _scene_by_size(scenes, n) is None]
    if missing:
        L.append(f"- Sizes not in these results: {', '.join(f'{n:,}' for n in missing)}.")
    if r["frames"]:
        f0 = r["frames"][0]
        L += [
            "",
            "### Real frames",
            "",
            (
                "SPlisHSPlasH frames (`../shared/data/splashsurf/`) at our `suggest_voxel_size` (about 2 particles "
                "per cell), h = Δx/2; splashsurf's particle radius from the particle spacing "
                f"({f0['spacing_source']}; on the "
                "lattice-initialised frames this gives SPlisHSPlasH's 0.025 exactly, on settled frames somewhat less). "
                "One process per method runs all frames; its peak RSS is reset before each."
            ),
            "",
            (
                "| frame | particles | Δx | splashsurf radius | ours s | splashsurf s | ours / splashsurf | "
                "ours peak RSS | splashsurf peak RSS | ours triangles | splashsurf triangles |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for f in r["frames"]:
            s = f["summary"]
            L.append(
                f"| {f['frame']} | {f['particles']:,} | {f['voxel_size']:.4f} | "
                f"{f['splashsurf_params']['particle_radius']:.4f} | {_fmt_s(s['ours_total_s'])} | "
                f"{_fmt_s(s['splashsurf_total_s'])} | {_fmt_x(s['ratio'])} | {_fmt_b(s['ours_rss_peak_bytes'])} | "
                f"{_fmt_b(s['splashsurf_rss_peak_bytes'])} | {_fmt_n(s['ours_mesh_triangles'])} | "
                f"{_fmt_n(s['splashsurf_mesh_triangles'])} |"
            )
    return "\n".join(L)


def write_doc(
    result_paths: Sequence[Path],
    doc: Path = DOC_PATH,
    plot: Path = PLOT_PATH,
    command: str | None = None,
    section: str = "",
    title: str | None = None,
) -> Path:
    """Build the benchmark section of ``doc`` and the scaling plot from stored results JSON.

    The section replaces what lies between its markers (:func:`doc_markers` of
    ``section``: :data:`DOC_BEGIN` and :data:`DOC_END` for the main one); the rest of an
    existing file is kept (a file without the markers gets the section appended).
    ``title`` is its heading (default "Ours against splashsurf", with the section's
    name in parentheses for a named one).
    """
    begin, end = doc_markers(section)
    if title is None:
        title = "Ours against splashsurf" + (f" ({section})" if section else "")
    from o3d_fluidsurf.formats.atomic import atomic_output

    r = _merge_results(result_paths)
    if command:
        r["commands"].append(command)
    if not r["scenes"]:
        raise BenchmarkError(f"no scene results in {', '.join(map(str, result_paths))}")
    m = r["machine"] or {}
    plot_scaling(r["scenes"], plot, title=f"{m.get('cpu', '?')}, {m.get('threads', '?')} threads")
    rel = os.path.relpath(plot, doc.parent)
    block = f"{begin}\n{_doc_section(r, rel, title)}\n{end}\n"
    old = doc.read_text() if doc.is_file() else "# Performance\n\n"
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        text = head + block + tail
    else:
        text = old.rstrip("\n") + "\n\n" + block
    doc.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(doc) as tmp:
        tmp.write_text(text)
    return doc


# --------------------------------------------------------------------------- the command lines


#: What each CLI's mesh is written as, and its input (binary float32 x y z triples: both read it).
CLI_MESH_SUFFIX = ".ply"
CLI_INPUT_SUFFIX = ".xyz"


def write_xyz_f32(points: np.ndarray, path: Path) -> Path:
    """``points`` as binary little-endian float32 ``x y z`` triples (splashsurf's ``.xyz``; ours reads it too)."""
    x = np.asarray(points)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"points must be (N >= 1, 3), got shape {x.shape}")
    path.write_bytes(np.ascontiguousarray(x, dtype="<f4").tobytes())
    return path


def cli_executable(name: str) -> str | None:
    """The console script ``name`` beside this interpreter (the venv's), else on ``PATH``; None if neither."""
    import shutil

    here = Path(sys.executable).parent / name
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    return shutil.which(name)


def cli_commands(
    xyz: Path,
    out_dir: Path,
    voxel_size: float,
    splashsurf: Mapping[str, float],
    threads: int,
    model: str | None = None,
) -> dict[str, list[str]]:
    """The two command lines of the CLI comparison, doing the job of the library comparison.

    ours: ``o3d-fluidsurf reconstruct XYZ -o ours.vdb --mesh ours.ply --voxel-size Δx
    --threads N --no-progress`` (the VDB and the mesh written); splashsurf:
    ``pysplashsurf reconstruct XYZ -o splashsurf.ply -r R -l 2 -c C -n N -q`` with
    ``splashsurf``'s keywords (:func:`splashsurf_parameters`; surface threshold, float32 and
    everything else at the CLI's defaults, which are the library's). Raises
    BenchmarkError where an executable is missing.
    """
    ours, theirs = cli_executable("o3d-fluidsurf"), cli_executable("pysplashsurf")
    if ours is None or theirs is None:
        missing = [n for n, p in (("o3d-fluidsurf", ours), ("pysplashsurf", theirs)) if p is None]
        raise BenchmarkError(f"not installed: {', '.join(missing)} (pip install -e '.[bench]')")
    n = str(int(threads))
    return {
        "ours": [
            ours,
            "reconstruct",
            str(xyz),
            "-o",
            str(out_dir / "ours.vdb"),
            "--mesh",
            str(out_dir / f"ours{CLI_MESH_SUFFIX}"),
            "--voxel-size",
            repr(float(voxel_size)),
            "--threads",
            n,
            "--no-progress",
            *(["--model", str(model)] if model is not None else []),
        ],
        "splashsurf": [
            theirs,
            "reconstruct",
            str(xyz),
            "-o",
            str(out_dir / f"splashsurf{CLI_MESH_SUFFIX}"),
            "-r",
            repr(float(splashsurf["particle_radius"])),
            "-l",
            repr(float(splashsurf["smoothing_length"])),
            "-c",
            repr(float(splashsurf["cube_size"])),
            "-n",
            n,
            "-q",
        ],
    }


def ply_counts(path: Path) -> dict[str, int]:
    """The element counts of a PLY file's header (``{"vertex": …, "face": …}``), from its first bytes only."""
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise BenchmarkError(f"{path} is not a PLY file")
        for _ in range(256):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            parts = line.split()
            if len(parts) == 3 and parts[0] == b"element":
                counts[parts[1].decode()] = int(parts[2])
    return counts


def run_cli(cmd: Sequence[str], threads: int, outputs: Sequence[Path], timeout: float | None = None) -> dict[str, Any]:
    """Run one command line with the benchmark's thread variables; its whole wall time and what it wrote.

    The row: ``wall_s`` (start of the process to its exit, interpreter start-up and
    imports included), ``cpu_s`` (user + system of the child), ``rss_peak_bytes`` (the
    child's own ``ru_maxrss`` from ``wait4``), ``returncode``, the bytes of each of
    ``outputs`` (then deleted) and the mesh's vertex/face counts where it is a PLY.
    A failed run has ``error`` (the last lines of its stderr) instead of outputs.
    """
    for p in outputs:
        p.unlink(missing_ok=True)
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(list(cmd), env=_thread_env(threads), cwd=ROOT, stdout=out, stderr=err)
        try:
            _, status, ru = os.wait4(proc.pid, 0) if timeout is None else _wait4_timeout(proc, timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return {"error": f"{Path(cmd[0]).name} ran over {timeout} s"}
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        out.seek(0)
        stderr = err.read().decode(errors="replace")
        stdout = out.read().decode(errors="replace")
    scale = 1 if sys.platform == "darwin" else 1024
    row: dict[str, Any] = {
        "wall_s": wall,
        "cpu_s": ru.ru_utime + ru.ru_stime,
        "rss_peak_bytes": int(ru.ru_maxrss * scale),
        "returncode": proc.returncode,
        "stdout_tail": "\n".join(stdout.strip().splitlines()[-3:]),
    }
    missing = [str(p) for p in outputs if not p.is_file()]
    if proc.returncode != 0 or missing:
        tail = "\n".join(stderr.strip().splitlines()[-3:])
        row["error"] = f"{Path(cmd[0]).name} exited with {proc.returncode}" + (
            f", did not write {', '.join(missing)}" if missing else ""
        )
        row["error"] += f": {tail}" if tail else ""
        return row
    row["output_bytes"] = {p.name: p.stat().st_size for p in outputs}
    # o3d-fluidsurf's summary line ("… blocks, 12.34 s") gives its own seconds, reading to files written
    own = re.search(r" blocks, ([0-9]+(?:\.[0-9]*)?) s$", stdout, flags=re.MULTILINE)
    row["self_reported_s"] = float(own.group(1)) if own else None
    mesh = next((p for p in outputs if p.suffix == CLI_MESH_SUFFIX), None)
    if mesh is not None:
        c = ply_counts(mesh)
        row.update(mesh_vertices=c.get("vertex"), mesh_triangles=c.get("face"))
    for p in outputs:
        p.unlink()
    return row


def _wait4_timeout(proc: subprocess.Popen[bytes], timeout: float) -> tuple[int, int, Any]:
    """``os.wait4`` of ``proc`` polled until ``timeout`` seconds; TimeoutExpired past it."""
    deadline = time.monotonic() + timeout
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            return pid, status, ru
        if time.monotonic() > deadline:
            raise subprocess.TimeoutExpired(proc.args, timeout)
        time.sleep(0.01)


def _cli_outputs(cmds: Mapping[str, Sequence[str]]) -> dict[str, list[Path]]:
    """The files each command line writes (the values after ``-o`` and ``--mesh``)."""
    out: dict[str, list[Path]] = {}
    for who, cmd in cmds.items():
        out[who] = [Path(cmd[i + 1]) for i, arg in enumerate(cmd) if arg in ("-o", "--mesh")]
    return out


def _cli_display(cmd: Sequence[str], workdir: Path) -> list[str]:
    """A command line as the doc shows it: the executable by name, files in ``workdir`` relative to it."""
    prefix = str(workdir) + os.sep
    return [Path(cmd[0]).name, *(c[len(prefix) :] if c.startswith(prefix) else c for c in cmd[1:])]


def summarise_cli(entry: Mapping[str, Any]) -> dict[str, Any]:
    """Medians and minima of the CLI runs, the ratio ours/splashsurf of the medians and of each ABBA pair."""
    ours = [r for r in entry["ours"] if "error" not in r]
    theirs = [r for r in entry["splashsurf"] if "error" not in r]
    s: dict[str, Any] = {"repeats_ours": len(ours), "repeats_splashsurf": len(theirs)}
    errors = [r["error"] for r in [*entry["ours"], *entry["splashsurf"]] if "error" in r]
    if errors:
        s["errors"] = errors
    for who, rows in (("ours", ours), ("splashsurf", theirs)):
        s[f"{who}_wall_s_runs"] = [r["wall_s"] for r in rows]
        for key in ("wall_s", "cpu_s", "mesh_vertices", "mesh_triangles"):
            s[f"{who}_{key}"] = _median(rows, key)
        s[f"{who}_wall_min_s"] = min((r["wall_s"] for r in rows), default=None)
        s[f"{who}_rss_peak_bytes"] = max((r["rss_peak_bytes"] for r in rows), default=None)
        s[f"{who}_warmup_s"] = (entry.get("warmup") or {}).get(who, {}).get("wall_s")
    ot, st = s["ours_wall_s"], s["splashsurf_wall_s"]
    s["ratio"] = ot / st if ot is not None and st else None
    om, sm = s["ours_wall_min_s"], s["splashsurf_wall_min_s"]
    s["ratio_min"] = om / sm if om is not None and sm else None
    # repeat k's two runs are adjacent in time (ABBA), so their ratio sees the same load
    pairs = zip(entry["ours"], entry["splashsurf"], strict=False)
    s["ratio_per_repeat"] = [None if "error" in a or "error" in b else a["wall_s"] / b["wall_s"] for a, b in pairs]
    own = [r["self_reported_s"] for r in ours if r.get("self_reported_s") is not None]
    s["ours_self_reported_s"] = statistics.median(own) if own else None
    vdb = [r["output_bytes"].get("ours.vdb") for r in ours]
    s["ours_vdb_bytes"] = vdb[0] if vdb else None
    return s


def run_cli_scene(n_particles: int, a: argparse.Namespace, workdir: Path, log: Any = print) -> dict[str, Any]:
    """Both command lines on the synthetic dam break of about ``n_particles`` written as a
    binary float32 ``.xyz``, ABBA ``a.repeat`` times after one untimed run of each on the
    warm-up scene (``a.warmup`` particles: fills numba's on-disk cache and the page cache)."""
    from pipelines.benchmarks.scenes import SPACING, dam_break_scene

    points, dx = dam_break_scene(n_particles)
    h = dx / 2.0
    kw = splashsurf_parameters(SPACING, h)
    xyz = write_xyz_f32(points, workdir / f"cli_scene_{n_particles}{CLI_INPUT_SUFFIX}")
    out_dir = workdir / f"cli_out_{n_particles}"
    out_dir.mkdir(exist_ok=True)
    cmds = cli_commands(xyz, out_dir, dx, kw, a.threads, model=a.model)
    outputs = _cli_outputs(cmds)
    log(f"CLI, dam break {n_particles:,} → {len(points):,} particles in {xyz.name} ({xyz.stat().st_size:,} bytes)")
    del points
    entry: dict[str, Any] = {
        "scene": "dam_break",
        "particles_requested": n_particles,
        "particles": int(xyz.stat().st_size // 12),
        "voxel_size": dx,
        "h": h,
        "spacing": SPACING,
        "splashsurf_params": kw,
        "input_format": "binary little-endian float32 x y z (.xyz)",
        "input_bytes": xyz.stat().st_size,
        "commands": {who: shlex.join(_cli_display(cmd, workdir)) for who, cmd in cmds.items()},
        "warmup": None,
        "ours": [],
        "splashsurf": [],
    }
    if a.warmup > 0:
        wp, wdx = dam_break_scene(a.warmup)
        wxyz = write_xyz_f32(wp, workdir / f"cli_warmup{CLI_INPUT_SUFFIX}")
        wcmds = cli_commands(wxyz, out_dir, wdx, splashsurf_parameters(SPACING, wdx / 2.0), a.threads, model=a.model)
        entry["warmup"] = {}
        for who in ("ours", "splashsurf"):
            r = run_cli(wcmds[who], a.threads, outputs[who])
            entry["warmup"][who] = r
            log(f"  warm-up {who}: {r['wall_s']:.2f} s" + (f" — {r['error']}" if "error" in r else ""))
    for k in range(a.repeat):
        for who in ("ours", "splashsurf") if k % 2 == 0 else ("splashsurf", "ours"):
            r = run_cli(cmds[who], a.threads, outputs[who])
            entry[who].append(r)
            log(
                f"  repeat {k + 1}/{a.repeat} {who}: {r['wall_s']:.2f} s wall, {r['cpu_s']:.1f} s CPU"
                + (f" — {r['error']}" if "error" in r else "")
            )
    entry["summary"] = summarise_cli(entry)
    return entry


def format_cli_scene(entry: Mapping[str, Any]) -> str:
    """The text table of one CLI comparison: every run's wall time, medians, minima, ratios, RSS, outputs."""
    s = entry["summary"]
    kw = entry["splashsurf_params"]

    def row(label: str, fmt: Any, key: str) -> str:
        return f"{label:<34}{fmt(s[f'ours_{key}']):>14}{fmt(s[f'splashsurf_{key}']):>14}"

    def cell(label: str, text: str) -> str:
        return f"{label:<34}{text:>14}"

    def runs(who: str) -> str:
        return ", ".join(_fmt_s(v) for v in s[f"{who}_wall_s_runs"]) or "—"

    own = s.get("ours_self_reported_s")

    lines = [
        (
            f"CLI, dam break {entry['particles_requested']:,} requested: {entry['particles']:,} particles "
            f"({entry['input_bytes'] / 1e6:.1f} MB .xyz f32), Δx = {entry['voxel_size']:.5f}, h = {entry['h']:.5f}; "
            f"splashsurf radius {kw['particle_radius']:.5f}, cube {kw['cube_size']:.3f} r; "
            f"{s['repeats_ours']} / {s['repeats_splashsurf']} runs, ABBA"
        ),
        f"  ours:       {entry['commands']['ours']}",
        f"  splashsurf: {entry['commands']['splashsurf']}",
        f"{'':<34}{'ours':>14}{'splashsurf':>14}",
        f"wall s, each run (in run order): ours {runs('ours')}; splashsurf {runs('splashsurf')}",
        row("wall s, median", _fmt_s, "wall_s"),
        row("wall s, min", _fmt_s, "wall_min_s"),
        cell("ratio ours / splashsurf (median)", _fmt_x(s["ratio"])),
        cell("  (min)", _fmt_x(s["ratio_min"])),
        f"ratio of each ABBA pair: {', '.join(_fmt_x(v) for v in s['ratio_per_repeat'])}",
        cell("ours in-process s (its own report)", _fmt_s(own)),
        row("CPU s (user + sys), median", _fmt_s, "cpu_s"),
        row("peak RSS (whole process)", _fmt_b, "rss_peak_bytes"),
        row("mesh vertices", _fmt_n, "mesh_vertices"),
        row("mesh triangles", _fmt_n, "mesh_triangles"),
        cell("VDB bytes", _fmt_n(s["ours_vdb_bytes"])),
        row("warm-up run s (not timed)", _fmt_s, "warmup_s"),
    ]
    lines += [f"error: {e}" for e in s.get("errors", [])]
    return "\n".join(line.rstrip() for line in lines)


def _run_header(a: argparse.Namespace, argv: Sequence[str], mode: str) -> dict[str, Any]:
    return {
        "command": _COMMAND + " " + " ".join(argv),
        "mode": mode,
        "machine": machine_info(a.threads),
        "threads": a.threads,
        "repeat": a.repeat,
    }


def _write_with_load(result: dict[str, Any], path: Path | None) -> int:
    """:func:`write_result` with the 1-minute load average at the end added."""
    try:
        result["load_average_1min_at_end"] = os.getloadavg()[0]
    except OSError:
        result["load_average_1min_at_end"] = None
    return write_result(result, path)


def _cli_main(a: argparse.Namespace, argv: Sequence[str]) -> int:
    result = {**_run_header(a, argv, "cli"), "warmup_particles": a.warmup, "cli_scenes": []}
    with tempfile.TemporaryDirectory(prefix="o3dfs-bench-cli-") as d:
        for n in a.particles:
            entry = run_cli_scene(n, a, Path(d))
            result["cli_scenes"].append(entry)
            print("\n" + format_cli_scene(entry) + "\n")
    return _write_with_load(result, a.json)


def _sequence_main(a: argparse.Namespace, argv: Sequence[str]) -> int:
    from pipelines.benchmarks.bench_sequence import format_sequence, run_sequence_benchmark

    result = _run_header(a, argv, "sequence")
    with tempfile.TemporaryDirectory(prefix="o3dfs-bench-seq-") as d:
        result["sequence"] = run_sequence_benchmark(a, Path(d))
    print("\n" + format_sequence(result["sequence"]) + "\n")
    return _write_with_load(result, a.json)


def write_result(result: Mapping[str, Any], path: Path | None) -> int:
    """Write a run's ``result`` as JSON to ``path`` (atomically, its folder made) unless None; exit status 0."""
    if path is not None:
        from o3d_fluidsurf.formats.atomic import atomic_output

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path) as tmp:
            tmp.write_text(json.dumps(result, indent=1))
        print(f"\nwrote {path}")
    return 0


# --------------------------------------------------------------------------- command line


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--particles",
        type=_positive_int,
        nargs="+",
        default=None,
        help="synthetic dam-break sizes (default 1000000 unless only --frames is given)",
    )
    ap.add_argument("--threads", type=_positive_int, default=os.cpu_count() or 1, help="threads for both methods")
    ap.add_argument("--repeat", type=_positive_int, default=3, help="A/B alternations")
    ap.add_argument("--precision", choices=("auto", "float32", "bfloat16"), default="auto")
    ap.add_argument("--model", default=None, help="ours: a shipped model's name or a model file (default: the default)")
    ap.add_argument("--frames", action="store_true", help="also the real frames")
    ap.add_argument("--frames-dir", type=Path, default=None, help=f"default: {FRAME_DIRS[0]}")
    ap.add_argument(
        "--frame-radius",
        type=float,
        default=None,
        help="splashsurf particle radius of the frames (default: half the median nearest-neighbour distance)",
    )
    ap.add_argument("--warmup", type=int, default=20000, help="particles of the untimed warm-up scene (0: none)")
    ap.add_argument("--matmul-n", type=_positive_int, default=2048, help="matrix edge of the matmul-rate reference")
    ap.add_argument("--no-splashsurf", action="store_true", help="ours only")
    ap.add_argument(
        "--network",
        action="store_true",
        help="only the dense form's FLOP rate per precision/layout against the matmul rates",
    )
    ap.add_argument(
        "--cli",
        action="store_true",
        help="only the command lines' whole wall time: o3d-fluidsurf reconstruct (VDB and mesh written) against "
        "pysplashsurf reconstruct (mesh written), ABBA, on the dam break written as a binary float32 .xyz",
    )
    ap.add_argument(
        "--sequence",
        type=_positive_int,
        default=None,
        metavar="N",
        help="only a sequence of N frames of --particles (its first size) through both CLIs' sequence commands, "
        "ABBA, against the library's reconstruct + mesh per frame (pipelines/benchmarks/bench_sequence.py)",
    )
    ap.add_argument("--with-sequential", action="store_true", help="with --sequence: also ours with --no-pipeline")
    ap.add_argument("--jobs-too", action="store_true", help="with --sequence: also ours with --jobs 2")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument(
        "--write-doc",
        type=Path,
        nargs="+",
        default=None,
        metavar="RESULTS_JSON",
        help="build docs/performance.md and docs/images/scaling.png from results files",
    )
    ap.add_argument(
        "--section",
        default="",
        help="with --write-doc: a named section of its own (e.g. results from another machine), beside the main one",
    )
    ap.add_argument("--title", default=None, help="with --write-doc: the section's heading")
    ap.add_argument("--doc", type=Path, default=DOC_PATH)
    ap.add_argument("--plot", type=Path, default=PLOT_PATH)
    ap.add_argument("--worker", choices=tuple(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    return ap


def _network_main(a: argparse.Namespace, argv: Sequence[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="o3dfs-bench-") as d:
        r = run_worker("network", {"threads": a.threads, "matmul_n": a.matmul_n}, Path(d))
    if "error" in r:
        raise BenchmarkError(r["error"])
    mm = r["matmul_flop_rate"]
    print(f"dense form on {r['batch_tiles']} tiles of {r['tile_nodes']}³ nodes, {a.threads} threads")
    print(f"{'variant':<26}{'GFLOP/s':>10}{'of matmul':>11}")
    for name, rate in r["network_flop_rate"].items():
        ref = mm.get(name.split()[0])
        frac = f"{100 * rate / ref:>10.1f}%" if ref else f"{'—':>11}"
        print(f"{name:<26}{rate / 1e9:>10.1f}{frac}")
    print(f"matmul {r['matmul_n']}²: float32 {_gflops(mm['float32'])}, bfloat16 {_gflops(mm['bfloat16'])}")
    if a.json is not None:
        from o3d_fluidsurf.formats.atomic import atomic_output

        r.update(command=_COMMAND + " " + " ".join(argv), machine=machine_info(a.threads))
        with atomic_output(a.json) as tmp:
            tmp.write_text(json.dumps(r, indent=1))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = _parser()
    a = ap.parse_args(argv)
    if a.worker:
        return _worker_main(a.worker, a.spec, a.out)
    if (a.section or a.title is not None) and not a.write_doc:
        ap.error("--section and --title go with --write-doc")
    if a.write_doc:
        try:
            doc_markers(a.section)
        except BenchmarkError as e:
            ap.error(f"--section: {e}")
        for p in a.write_doc:
            if not p.is_file():
                ap.error(f"--write-doc: no such results file: {p}")
        doc = write_doc(
            a.write_doc,
            a.doc,
            a.plot,
            command=_COMMAND + " " + shlex.join(argv),
            section=a.section,
            title=a.title,
        )
        print(f"wrote {doc} and {a.plot}")
        return 0
    if a.network:
        return _network_main(a, argv)
    if a.warmup and a.warmup < 100:
        ap.error(f"--warmup must be 0 or at least 100 particles, got {a.warmup}")
    if a.frame_radius is not None and not (math.isfinite(a.frame_radius) and a.frame_radius > 0):
        ap.error(f"--frame-radius must be a positive number, got {a.frame_radius}")
    if a.particles is None:
        a.particles = [] if a.frames else [1_000_000]
    if min(a.particles, default=100) < 100:
        ap.error("--particles must be at least 100")
    if a.sequence is not None:
        return _sequence_main(a, argv)
    if a.cli:
        if a.frames or a.no_splashsurf:
            ap.error("--cli compares both command lines on the synthetic scene: not with --frames or --no-splashsurf")
        return _cli_main(a, argv)
    a.splashsurf_version = None if a.no_splashsurf else _have_splashsurf()
    if not a.no_splashsurf and a.splashsurf_version is None:
        print("pysplashsurf is not installed (pip install -e '.[bench]'): ours only", file=sys.stderr)
    command = _COMMAND + " " + " ".join(argv)
    result: dict[str, Any] = {
        "command": command,
        "machine": machine_info(a.threads),
        "threads": a.threads,
        "repeat": a.repeat,
        "precision_requested": a.precision,
        "model": a.model or "default",
        "warmup_particles": a.warmup,
        "scenes": [],
        "frames": [],
    }
    with tempfile.TemporaryDirectory(prefix="o3dfs-bench-") as d:
        workdir = Path(d)
        mm = run_worker("matmul", {"threads": a.threads, "matmul_n": a.matmul_n}, workdir)
        if "error" in mm:
            raise BenchmarkError(mm["error"])
        a.matmul = mm["matmul_flop_rate"]
        result["matmul_flop_rate"] = a.matmul
        result["matmul_n"] = mm["matmul_n"]
        print(
            f"matmul {mm['matmul_n']}²: float32 {_gflops(a.matmul['float32'])}, "
            f"bfloat16 {_gflops(a.matmul['bfloat16'])} ({a.threads} threads)"
        )
        for n in a.particles:
            entry = run_scene(n, a, workdir)
            result["scenes"].append(entry)
            print("\n" + format_scene(entry) + "\n")
        if a.frames:
            result["frames"] = run_frames(a, workdir)
            print("\n" + format_frames(result["frames"]))
    return write_result(result, a.json)


if __name__ == "__main__":
    sys.exit(main())
