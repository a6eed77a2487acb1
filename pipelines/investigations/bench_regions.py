"""Cost per node of the network's inference form against the size of the region it runs on.

    python -m pipelines.investigations.bench_regions [--repeat 9] [--precision auto]

The dense form shares its 7-cell margin over a region: the bigger the region, the less
of its work is margin. This times :func:`o3d_fluidsurf.model.inference.run_dense` (the path
``reconstruct`` takes, head on a random 73 % of the nodes — the inferred share of the
benchmark scene) on one thread, for cubes of 8³, 16³ and 24³ nodes (1, 2×2×2 and 3×3×3
tiles) at about the same number of nodes per call, interleaving the sizes and taking
medians, and prints the cost per node relative to 8³. ``reconstruct`` runs aligned
2×2×2 blocks of tiles as one region where at least 6 of the 8 need the network.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.model.inference import prepare_network, resolve_precision, run_dense, torch_threads

# (nodes per edge, regions per call): about 16 K nodes per call, the default batch
SIZES = [(8, 32), (16, 4), (24, 2)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--precision", default="auto", choices=["auto", "float32", "bfloat16"])
    a = ap.parse_args(argv)
    with torch_threads(1):
        return _run(a)


def _run(a: argparse.Namespace) -> int:
    device = torch.device("cpu")
    precision = resolve_precision(a.precision, device)
    net = prepare_network(fs.load_model(), precision, device)
    rng = np.random.default_rng(0)
    data = {}
    for edge, count in SIZES:
        L = edge + 7
        cells = rng.uniform(0.0, 1.2, (count, L, L, L)).astype(np.float32)
        mask = rng.uniform(size=(count, edge, edge, edge)) < 0.73
        data[edge] = (cells, mask)
        run_dense(net.net, cells, device=device, precision=precision, mask=mask, head=net.head)  # warm-up
    times: dict[int, list[float]] = {edge: [] for edge, _ in SIZES}
    for _ in range(a.repeat):
        for edge, (cells, mask) in data.items():
            t0 = time.perf_counter()
            run_dense(net.net, cells, device=device, precision=precision, mask=mask, head=net.head)
            times[edge].append((time.perf_counter() - t0) / mask.size)
    base = float(np.median(times[SIZES[0][0]]))
    print(f"inference form, {precision}, one thread, median of {a.repeat}")
    print(f"{'region':<12}{'nodes/call':>12}{'ns/node':>10}{'vs 8³':>8}")
    for edge, count in SIZES:
        med = float(np.median(times[edge]))
        print(f"{f'{edge}³':<12}{count * edge**3:>12,}{med * 1e9:>10.0f}{med / base:>8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
