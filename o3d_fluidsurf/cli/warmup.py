"""Fill numba's on-disk cache ahead of the first reconstruction (``o3d-fluidsurf warmup``).

Every compiled kernel is built with ``cache=True``: the first call in a fresh install
compiles it (about a minute for all of them) and stores the build next to the module
(``__pycache__/*.nbi, *.nbc``), later processes load it in milliseconds. This module
runs tiny reconstructions that reach every such kernel with the argument types
production uses (both thread paths, doubling on and off, both pruning modes, the
default precision — bfloat16 where the CPU has it — and float32, mesh, mesh options and the VDB writer), so that the first real ``reconstruct`` — and every fresh process of the same
install, such as a Dask worker — only loads. ``scripts/setup_env.sh`` runs it last.

Where the build lands. numba writes next to the sources when their ``__pycache__`` is
writable (an editable install, a virtual environment); otherwise it falls back to the
per-user cache (``~/.cache/numba``, or ``$NUMBA_CACHE_DIR`` when set, which then takes
precedence everywhere). So for an install into a read-only site-packages, run this
module as the user who reconstructs, or point every process at one writable
``NUMBA_CACHE_DIR`` and run it once there. A build is keyed by the source file's
timestamp and by the CPU (name and features): editing a kernel module, or moving to
another CPU model, compiles again once.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from o3d_fluidsurf.params import ReconstructionParams

__all__ = ["cached_kernels", "compile_report", "warm_up"]


def kernel_modules() -> list[str]:
    """The modules that can hold ``cache=True`` kernels: every module of ``o3d_fluidsurf.kernels``."""
    import pkgutil

    import o3d_fluidsurf.kernels as kernels

    return sorted(f"{kernels.__name__}.{m.name}" for m in pkgutil.iter_modules(kernels.__path__))


def _dispatcher(obj: Any) -> Any:
    """The numba dispatcher under a kernel (through the launch wrappers of kernels.runtime), or None."""
    import numba.core.registry

    seen = 0
    while obj is not None and seen < 4:
        if isinstance(obj, numba.core.registry.CPUDispatcher):
            return obj
        obj = getattr(obj, "dispatcher", None) or getattr(obj, "__wrapped__", None)
        seen += 1
    return None


def cached_kernels() -> dict[str, Any]:
    """``{"module.name": dispatcher}`` of every compiled kernel with an on-disk cache."""
    import importlib

    out: dict[str, Any] = {}
    for name in kernel_modules():
        module: ModuleType = importlib.import_module(name)
        for attr, obj in vars(module).items():
            d = _dispatcher(obj)
            if d is None or type(getattr(d, "_cache", None)).__name__ == "NullCache":
                continue
            out[f"{name.rsplit('.', 1)[1]}.{attr}"] = d
    return out


def compile_report() -> dict[str, dict[str, int]]:
    """Per cached kernel of this process: signatures loaded from the cache (hits) and compiled (misses)."""
    report = {}
    for name, d in cached_kernels().items():
        stats = d.stats
        report[name] = {"hits": int(sum(stats.cache_hits.values())), "misses": int(sum(stats.cache_misses.values()))}
    return report


def scene(seed: int = 0) -> np.ndarray:
    """A small fluid: a jittered block, a ball above it and a few scattered drops (Δx = 1)."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.25, 10.0, 0.7)
    block = np.stack(np.meshgrid(g, g[: len(g) // 2], g, indexing="ij"), -1).reshape(-1, 3)
    ball = rng.normal(size=(600, 3))
    ball = ball / np.linalg.norm(ball, axis=1, keepdims=True) * rng.uniform(0, 2.5, (600, 1)) ** 1 + [5.0, 10.0, 5.0]
    drops = rng.uniform([-20, 0, -20], [30, 40, 30], (24, 3))
    pts = np.concatenate([block, ball, drops]) + rng.normal(scale=0.05, size=(len(block) + 600 + 24, 3))
    return pts.astype(np.float64)


def _variants() -> Iterator[tuple[str, ReconstructionParams, int]]:
    defaults = ReconstructionParams()
    base = {"precision": "float32"}
    for threads in (1, 2):
        yield "default", defaults, threads
        yield "float32", ReconstructionParams(**base), threads  # type: ignore[arg-type]
        yield "no pruning", ReconstructionParams(prune="none", **base), threads  # type: ignore[arg-type]
        yield "no doubling", ReconstructionParams(doubling=False, **base), threads  # type: ignore[arg-type]
        yield "no feature rule", ReconstructionParams(prune_feature_min=0.0, **base), threads  # type: ignore[arg-type]


def warm_up(verbose: bool = True) -> dict[str, dict[str, int]]:
    """Run the tiny reconstructions, meshes and VDB writes; returns :func:`compile_report`.

    Each step that fails (an optional package missing, a precision this machine's torch
    refuses) is reported and skipped: whatever it would have compiled then compiles on
    its first use instead.
    """
    from o3d_fluidsurf.engine.reconstruct import reconstruct
    from o3d_fluidsurf.kernels.runtime import use_compiled

    if not use_compiled():
        if verbose:
            print("warmup: compiled kernels are off (numba missing or O3D_FLUIDSURF_KERNELS=reference): nothing to do")
        return {}

    def say(msg: str) -> None:
        if verbose:
            print(f"warmup: {msg}", flush=True)

    points = scene()
    t0 = time.perf_counter()
    surface = None
    for what, params, threads in _variants():
        t = time.perf_counter()
        try:
            s = reconstruct(points, 1.0, params=params, threads=threads)
        except Exception as exc:  # noqa: BLE001 - best effort: the kernel then compiles on first use
            say(f"{what}, {threads} thread(s): skipped ({type(exc).__name__}: {exc})")
            continue
        say(f"{what}, {threads} thread(s): {time.perf_counter() - t:.1f} s")
        if what == "default":
            surface = s
    if surface is not None:
        t = time.perf_counter()
        try:
            surface.to_mesh()
            from o3d_fluidsurf.ops.mesh_options import MeshOptions

            surface.to_mesh(options=MeshOptions(normals=True, smooth_iters=1, check=True))
        except Exception as exc:  # noqa: BLE001
            say(f"mesh: skipped ({type(exc).__name__}: {exc})")
        say(f"mesh: {time.perf_counter() - t:.1f} s")
        t = time.perf_counter()
        try:
            with tempfile.TemporaryDirectory() as tmp:
                surface.to_vdb(Path(tmp) / "warmup.vdb")
            say(f"VDB: {time.perf_counter() - t:.1f} s")
        except Exception as exc:  # noqa: BLE001
            say(f"VDB: skipped ({type(exc).__name__}: {exc})")
    report = compile_report()
    # helpers (leading underscore) are compiled into their callers: a cached caller never calls them
    unreached = sorted(k for k, v in report.items() if v["hits"] + v["misses"] == 0 and "._" not in k)
    compiled = sum(v["misses"] for v in report.values())
    loaded = sum(v["hits"] for v in report.values())
    say(
        f"{len(report)} cached kernels: {compiled} signature(s) compiled, {loaded} loaded from the cache, "
        f"{time.perf_counter() - t0:.1f} s in all"
    )
    if unreached:
        say("not reached (they compile on first use): " + ", ".join(unreached))
    return report
