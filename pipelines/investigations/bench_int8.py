"""What int8 arithmetic would buy the network on this CPU: each layer in float32 against int8.

    python -m pipelines.investigations.bench_int8 [--repeat 7] [--threads 1] [--nodes 16]

The last lever on a CPU without bfloat16 units is 8-bit integer inference. Before any
accuracy study this measures its ceiling: each of the network's products, shaped as
``reconstruct`` runs them on regions of ``nodes³`` nodes, ~16 K nodes per call (the dense form of docs/method.md §4,
channels-last float32 through oneDNN as :func:`o3d_fluidsurf.model.inference.prepare_model`
sets it up), against the same layer as a quantized int8 → int8 operator (ReLU fused)
in each of torch's quantized engines, on the shipped model's shapes. Medians of
``--repeat`` interleaved runs. The int8 figures leave out the conversions a mixed
pipeline would add, so they are an upper bound on the gain.

torch marks its quantized tensors as deprecated; this is a measurement, not a code path.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable

import numpy as np
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.model.inference import torch_threads

ENGINES = ("onednn", "fbgemm", "x86")


def layer_shapes(model: fs.FluidSDFNet, nodes: int) -> list[tuple[str, int, int, int, int]]:
    """(name, C_in, C_out, dilation, input edge) of each product of the dense form on ``nodes³`` nodes."""
    c = [model.conv0.out_channels, model.conv1.out_channels, model.conv2.out_channels, model.conv3.out_channels]
    # edges: nodes + 7 cells → conv0 → conv1 → pool (stride 1) → conv2 (dilation 2) → conv3 (dilation 2)
    return [
        ("conv1", c[0], c[1], 1, nodes + 6),
        ("conv2", c[1], c[2], 2, nodes + 4),
        ("conv3", c[2], c[3], 2, nodes + 2),
    ]


def _median_time(f: Callable[[], object], repeat: int) -> float:
    f()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure(repeat: int, nodes: int, engines: tuple[str, ...] = ENGINES) -> list[dict[str, object]]:
    """One row per layer: float32 seconds, int8 seconds per engine (None where it failed), FLOPs."""
    model = fs.load_model()
    rng = torch.Generator().manual_seed(0)
    engine0 = torch.backends.quantized.engine
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the quantized tensors' deprecation notice
            return [_measure_layer(model, shape, nodes, repeat, engines, rng) for shape in layer_shapes(model, nodes)]
    finally:
        torch.backends.quantized.engine = engine0


def _measure_layer(
    model: fs.FluidSDFNet,
    shape: tuple[str, int, int, int, int],
    nodes: int,
    repeat: int,
    engines: tuple[str, ...],
    rng: torch.Generator,
) -> dict[str, object]:
    import torch.ao.nn.intrinsic.quantized as nniq

    name, cin, cout, dil, edge = shape
    batch = max(1, 16384 // nodes**3)  # the default call size: 32 tiles of 8³
    x = torch.rand((batch, cin, edge, edge, edge), generator=rng).contiguous(memory_format=torch.channels_last_3d)
    conv = torch.nn.Conv3d(cin, cout, 2, dilation=dil).eval().to(memory_format=torch.channels_last_3d)
    conv.load_state_dict(getattr(model, name).state_dict())
    with torch.inference_mode():
        out = conv(x)
        t32 = _median_time(lambda: conv(x), repeat)  # the ReLU is a separate pass in ours
    row: dict[str, object] = {"layer": name, "flops": 2 * out.numel() * cin * 8, "float32_s": t32}
    w = conv.weight.detach()
    scales = (w.abs().amax(dim=(1, 2, 3, 4)).clamp_min(1e-8) / 127.0).double()
    for engine in engines:
        try:
            torch.backends.quantized.engine = engine
            q = nniq.ConvReLU3d(cin, cout, 2, dilation=dil)
            q.set_weight_bias(
                torch.quantize_per_channel(w, scales, torch.zeros(cout, dtype=torch.long), 0, torch.qint8),
                conv.bias.detach(),
            )
            q.scale, q.zero_point = float(out.relu().max()) / 255.0, 0
            qx = torch.quantize_per_tensor(x, float(x.max()) / 255.0, 0, torch.quint8)
            with torch.inference_mode():
                row[engine] = _median_time(lambda q=q, qx=qx: q(qx), repeat)
        except (RuntimeError, NotImplementedError) as exc:  # an engine this build lacks
            row[engine] = None
            row[engine + "_error"] = str(exc).splitlines()[0]
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--nodes", type=int, default=16, help="nodes per edge of the region (reconstruct: 8 or 16)")
    a = ap.parse_args(argv)
    if a.repeat < 1 or a.threads < 1 or a.nodes < 1:
        ap.error("--repeat, --threads and --nodes must be at least 1")
    with torch_threads(a.threads):
        rows = measure(a.repeat, a.nodes)
    per_call = max(1, 16384 // a.nodes**3)
    print(
        f"regions of {a.nodes}³ nodes ({per_call} per call), {a.threads} thread(s), "
        f"median of {a.repeat}; GOP/s (int8 ÷ float32)"
    )
    print(f"{'layer':<8}{'float32':>12}" + "".join(f"{e:>20}" for e in ENGINES))
    for r in rows:
        f = float(r["flops"])  # type: ignore[arg-type]
        t32 = float(r["float32_s"])  # type: ignore[arg-type]
        cells = []
        for e in ENGINES:
            t = r.get(e)
            cells.append(f"{'failed':>20}" if t is None else f"{f / float(t) / 1e9:>12.1f} ({t32 / float(t):.2f}×)")
        print(f"{r['layer']:<8}{f / t32 / 1e9:>12.1f}" + "".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
