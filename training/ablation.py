"""Ablations: λ = 0 against λ = 1, and two width settings, on the same data and budget.

    python -m training.ablation --spec data_specs/cpu_small.yaml [--train-limit 65536] [--epochs 4]

Each variant trains with the project's own recipe on the first ``--train-limit``
samples, then reconstructs spheres (r = 0.25, Δx = 0.02, seed 99) at 2 and 4 ppc;
the table gives validation losses and the sphere's mean and RMS (Δx units).
Writes ``runs/ablation/results.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._pkg import load_checkpoint
from .evaluate import sphere_table
from .train import train

VARIANTS = {
    "λ=1, widths 16-32-32-64 / 64-32": dict(lam=1.0, channels=(16, 32, 32, 64), hidden=(64, 32)),
    "λ=0, widths 16-32-32-64 / 64-32": dict(lam=0.0, channels=(16, 32, 32, 64), hidden=(64, 32)),
    "λ=1, widths 8-16-16-32 / 32-16": dict(lam=1.0, channels=(8, 16, 16, 32), hidden=(32, 16)),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="data_specs/cpu_small.yaml")
    ap.add_argument("--train-limit", type=int, default=65536)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--out", type=Path, default=Path("runs/ablation"))
    a = ap.parse_args(argv)
    results = []
    for i, (name, kw) in enumerate(VARIANTS.items()):
        path = train(
            a.spec,
            out=str(a.out / f"v{i}"),
            epochs=a.epochs,
            lr=a.lr,
            schedule="cosine",
            warmup=200,
            train_limit=a.train_limit,
            generate_missing=False,
            progress=False,
            **kw,
        )
        model, meta = load_checkpoint(path)
        spheres = sphere_table(model, 99, (2, 4))
        results.append(
            {
                "variant": name,
                "val_data": meta["final"]["val_data"],
                "val_reg": meta["final"]["val_reg"],
                "spheres": spheres,
                "params": model.num_parameters(),
            }
        )
        (a.out / "results.json").write_text(json.dumps(results, indent=1))
    print("| variant | params | val ‖Φ−Φᵗ‖² | val ΦᵀKΦ | sphere 2 ppc mean / RMS | sphere 4 ppc mean / RMS |")
    print("|---|---|---|---|---|---|")
    for r in results:
        s2, s4 = r["spheres"]
        print(
            f"| {r['variant']} | {r['params']:,} | {r['val_data']:.4f} | {r['val_reg']:.4f} | "
            f"{s2['mean']:+.3f} / {s2['rms']:.3f} | {s4['mean']:+.3f} / {s4['rms']:.3f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
