"""Time each stage of a reconstruction on a synthetic scene and print a table.

    python -m pipelines.benchmarks.bench_stages [--particles 1000000] [--threads 2] [--repeat 1]

Stages: neighbours (particle densities), features (8 staggers), pruning, inference,
assemble, mesh, VDB. Also the per-node network against the dense form on the same
nodes (the dense form's speed-up).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.model.checkpoints import default_model_path
from pipelines.benchmarks.scenes import dam_break_scene


def network_forms(model: fs.FluidSDFNet, tiles: int = 8, tile: int = 8) -> tuple[float, float, int]:
    """Seconds for the per-node and the dense form on the same ``tiles·tile³`` nodes."""
    L = tile + 7
    x = torch.rand(tiles, 1, L, L, L)
    with torch.inference_mode():
        model.dense(x[:1])
        t0 = time.perf_counter()
        dense = model.dense(x)
        t_dense = time.perf_counter() - t0
        windows = x.unfold(2, 8, 1).unfold(3, 8, 1).unfold(4, 8, 1)  # (B,1,t,t,t,8,8,8)
        windows = windows.permute(0, 2, 3, 4, 1, 5, 6, 7).reshape(-1, 1, 8, 8, 8)
        t0 = time.perf_counter()
        per_node = torch.cat([model(w) for w in windows.split(4096)])
        t_node = time.perf_counter() - t0
    err = float((per_node.reshape(tiles, tile, tile, tile) - dense[:, 0]).abs().max())
    if err > 1e-4:
        raise SystemExit(f"dense and per-node forms disagree by {err}")
    return t_node, t_dense, windows.shape[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--no-mesh", action="store_true")
    a = ap.parse_args(argv)
    points, dx = dam_break_scene(a.particles)
    model = fs.load_model() if default_model_path().is_file() else fs.FluidSDFNet()
    print(
        f"scene: {len(points):,} particles, Δx = {dx:.5f} (h = {dx / 2:.5f}), torch threads {a.threads or torch.get_num_threads()}"
    )
    rows: dict[str, list[float]] = {}
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        s = fs.reconstruct(points, dx, model=model, threads=a.threads)
        total = time.perf_counter() - t0
        for k, v in s.stats["timings_s"].items():
            rows.setdefault(k, []).append(v)
        if not a.no_mesh:
            t0 = time.perf_counter()
            mesh = s.to_mesh()
            rows.setdefault("mesh", []).append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            try:
                s.to_vdb(Path(d) / "b.vdb")
                rows.setdefault("vdb", []).append(time.perf_counter() - t0)
            except fs.VDBError as exc:
                print(f"vdb skipped: {exc}")
        rows.setdefault("reconstruct total", []).append(total)
    print(f"\n{'stage':<20}{'seconds (min of repeats)':>26}")
    for k, v in rows.items():
        print(f"{k:<20}{min(v):>26.3f}")
    st = s.stats
    print(
        f"\ntiles {st['tiles']:,}, nodes inferred {st['nodes_inferred']:,}, pruned inside {st['nodes_pruned_inside']:,},"
        f" outside {st['nodes_pruned_outside']:,}, blocks {st['blocks']:,}"
    )
    if not a.no_mesh:
        print(f"mesh: {len(mesh.vertices):,} vertices, {len(mesh.triangles):,} triangles")
    t_node, t_dense, n = network_forms(model)
    print(
        f"\nnetwork on {n:,} nodes: per-node form {t_node:.3f} s, dense form {t_dense:.3f} s, speed-up {t_node / t_dense:.1f}×"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
