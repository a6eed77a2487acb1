"""Thread-CPU time of each piece of the network stage, inside a real reconstruction.

    python pipelines/profile_network.py --particles 1000000 --threads 2

Wall time of a layer cannot be read off a run in which two workers share the cores, so
each piece is timed by the CPU time of the thread that runs it (``time.thread_time``),
summed over both workers, and divided by the nodes the network computed. The pieces:
the whole job's network call, conv0 (compiled from the boxes, or oneDNN's), conv1–conv3
(oneDNN), the compiled pooling and head, the box gathers, the feature rule and the
compiled label gather and store. The scene is ``scenes.dam_break_scene`` (the
benchmark's), after an untimed warm-up on 20,000 particles.

The timers wrap the package's functions for the duration of the run and are removed
after it; they add a few microseconds per call (~1,000 calls at 1 M particles).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import importlib
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scenes import dam_break_scene  # noqa: E402

import o3d_fluidsurf as fs  # noqa: E402

#: The conv layers told apart by their weights' (out, in) channels, for the default widths.
_CONV_NAMES = {(16, 1): "conv0 (oneDNN)", (32, 16): "conv1", (32, 32): "conv2", (64, 32): "conv3"}


class Timers:
    """Thread-CPU seconds and call counts per name, safe to add to from several threads."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self.calls: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            self.seconds[name] += seconds
            self.calls[name] += 1

    def wrap(self, name: str, func: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            try:
                return func(*args, **kwargs)
            finally:
                self.add(name, time.thread_time() - t0)

        return timed


@contextlib.contextmanager
def instrumented(timers: Timers) -> Iterator[None]:
    """Wrap the network stage's pieces with ``timers`` inside the block (restored after)."""
    import torch.nn.functional as F

    import o3d_fluidsurf.kernels.assembly as _kernels
    import o3d_fluidsurf.model.head as head
    import o3d_fluidsurf.model.network as network
    from o3d_fluidsurf.engine import pruning
    from o3d_fluidsurf.structures import blocks

    rec = importlib.import_module("o3d_fluidsurf.engine.reconstruct")
    conv3d = F.conv3d

    def conv(x: Any, w: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time()
        try:
            return conv3d(x, w, *args, **kwargs)
        finally:
            timers.add(_CONV_NAMES.get((int(w.shape[0]), int(w.shape[1])), "other conv"), time.thread_time() - t0)

    targets: list[tuple[Any, str, str]] = [
        (rec._Reconstruction, "_network", "network call (all below but gathers, rule, labels)"),
        (head.CompiledHead, "conv0", "conv0 (compiled, with crops)"),
        (head.CompiledHead, "__call__", "head (compiled)"),
        (network, "_relu_max_pool_compiled", "pool (compiled)"),
        (blocks.BlockGrid, "gather_boxes", "box gathers"),
        (pruning, "feature_inside", "feature rule"),
        (_kernels, "job_labels", "label gather"),
        (_kernels, "job_store", "label and value store"),
    ]
    saved = [(obj, attr, getattr(obj, attr)) for obj, attr, _ in targets]
    try:
        for obj, attr, name in targets:
            setattr(obj, attr, timers.wrap(name, getattr(obj, attr)))
        F.conv3d = conv
        yield
    finally:
        F.conv3d = conv3d
        for obj, attr, func in saved:
            setattr(obj, attr, func)


def profile(particles: int, threads: int, warmup: int = 20_000) -> dict[str, Any]:
    """Reconstruct the benchmark's dam break of ``particles`` under the timers → figures."""
    pts, dx = dam_break_scene(particles)
    if warmup:
        w, wdx = dam_break_scene(warmup)
        fs.reconstruct(w, wdx, threads=threads)
    timers = Timers()
    with instrumented(timers):
        t0 = time.perf_counter()
        surf = fs.reconstruct(pts, dx, threads=threads)
        wall = time.perf_counter() - t0
    st = surf.stats
    return {
        "particles": len(pts),
        "threads": threads,
        "precision": st["precision"],
        "wall_s": wall,
        "inference_s": st["timings_s"]["inference"],
        "nodes_computed": st["nodes_computed"],
        "nodes_inferred": st["nodes_inferred"],
        "thread_seconds": dict(timers.seconds),
        "calls": dict(timers.calls),
    }


def format_profile(r: dict[str, Any]) -> str:
    nodes = max(1, int(r["nodes_computed"]))
    lines = [
        f"{r['particles']:,} particles, {r['threads']} threads, {r['precision']}: reconstruct {r['wall_s']:.2f} s, "
        f"inference stage {r['inference_s']:.2f} s; {r['nodes_computed']:,} nodes computed, "
        f"{r['nodes_inferred']:,} inferred",
        f"{'piece':<52}{'thread s':>9}{'ns/node':>9}{'calls':>7}",
    ]
    for name, sec in sorted(r["thread_seconds"].items(), key=lambda kv: -kv[1]):
        lines.append(f"{name:<52}{sec:>9.2f}{sec / nodes * 1e9:>9.1f}{r['calls'].get(name, 0):>7}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=20_000, help="particles of the untimed warm-up (0: none)")
    a = ap.parse_args(argv)
    if a.particles < 100 or a.threads < 1 or a.warmup < 0:
        ap.error("--particles must be at least 100, --threads at least 1 and --warmup not negative")
    print(format_profile(profile(a.particles, a.threads, a.warmup)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
