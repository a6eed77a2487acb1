"""Train the SDF network (SPEC §8) on a generated dataset.

``python -m training.train --spec data_specs/cpu_small.yaml [--epochs 5] [--device auto]``

Adam, batch 256, the loss ``‖Φ − Φᵗ‖² + λ ΦᵀKΦ`` on the 27 outputs of the dense form
over 10³ blocks. Per epoch it logs the training and validation loss (both terms
separately) to ``history.json``, saves a resumable state (``state.pt``: weights,
optimiser, epoch, RNG) and redraws ``loss.png``; the final model goes to
``model.pt`` with its widths, the spec's hash and the figures in its metadata.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from o3d_fluidsurf.formats.atomic import atomic_output
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.checkpoints import save_checkpoint

from .dataset import generate, load_spec, load_split
from .loss import SDFLoss

__all__ = ["train", "lr_at", "main"]


def lr_at(step: int, total: int, base: float, schedule: str, warmup: int = 0) -> float:
    """Learning rate at ``step``: ``constant`` (the paper: 2e-5), ``cosine`` or ``step`` (÷10 at 60 % and 85 %)."""
    if warmup and step < warmup:
        return base * (step + 1) / warmup
    if schedule == "constant":
        return base
    frac = step / max(total, 1)
    if schedule == "cosine":
        return base * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
    if schedule == "step":
        return base * (0.1 ** ((frac >= 0.6) + (frac >= 0.85)))
    raise ValueError(f"unknown learning-rate schedule {schedule!r} (constant, cosine, step)")


def _evaluate(net, loss_fn, feats, targs, device, batch=2048):
    net.eval()
    tot_d = tot_r = 0.0
    with torch.no_grad():
        for s in range(0, len(feats), batch):
            x = torch.from_numpy(feats[s : s + batch]).to(device).unsqueeze(1)
            y = torch.from_numpy(targs[s : s + batch]).to(device)
            phi = net.dense(x).reshape(x.shape[0], 27)
            d, r = loss_fn.terms(phi, y)
            tot_d += float(d) * x.shape[0]
            tot_r += float(r) * x.shape[0]
    net.train()
    return tot_d / len(feats), tot_r / len(feats)


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for key, style in (("train_data", "C0-"), ("val_data", "C0--"), ("train_reg", "C1-"), ("val_reg", "C1--")):
        ax.plot(ep, [h[key] for h in history], style, marker="o", label=key.replace("_", " "))
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss per sample (Δx²)")
    ax.set_title("data term ‖Φ−Φᵗ‖² and regulariser ΦᵀKΦ")
    ax.legend()
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def train(
    spec_path: str,
    *,
    data_root: str = "datasets",
    out: str | None = None,
    epochs: int = 5,
    batch: int = 256,
    lr: float = 2e-5,
    schedule: str = "constant",
    warmup: int = 0,
    lam: float = 1.0,
    channels: tuple[int, ...] = (16, 32, 32, 64),
    hidden: tuple[int, ...] = (64, 32),
    seed: int = 0,
    device: str = "auto",
    threads: int | None = None,
    max_steps: int | None = None,
    train_limit: int | None = None,
    generate_missing: bool = True,
    progress: bool = True,
) -> Path:
    """Train (or resume) a model; returns the path of the final ``model.pt``."""
    from tqdm.auto import tqdm

    spec = load_spec(spec_path)
    out_dir = Path(out or f"runs/{spec.name}")
    out_dir.mkdir(parents=True, exist_ok=True)
    if generate_missing:
        generate(spec_path, data_root, jobs=2, progress=progress)
    train_x, train_y = load_split(data_root, spec, "train")
    val_x, val_y = load_split(data_root, spec, "val")
    if train_limit is not None:  # ablations: the first samples of the same data
        train_x, train_y = train_x[:train_limit], train_y[:train_limit]
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device))
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    net = FluidSDFNet(channels, hidden).to(dev)
    loss_fn = SDFLoss(lam).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps_per_epoch = len(train_x) // batch
    total = steps_per_epoch * epochs if max_steps is None else min(max_steps, steps_per_epoch * epochs)
    state_path = out_dir / "state.pt"
    history: list[dict] = []
    start_epoch, step, wall = 0, 0, 0.0
    rng = np.random.default_rng(seed)
    if state_path.exists():
        state = torch.load(state_path, map_location=dev, weights_only=True)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        start_epoch, step, wall = int(state["epoch"]), int(state["step"]), float(state["wall_s"])
        history = json.loads((out_dir / "history.json").read_text())
        if "rng" in state:  # the shuffling stream continues exactly where it stopped
            rng.bit_generator.state = json.loads(state["rng"])
        print(f"resuming {out_dir} at epoch {start_epoch}, step {step}", file=sys.stderr)
    for epoch in range(start_epoch, epochs):
        if step >= total:
            break
        t0 = time.perf_counter()
        perm = rng.permutation(len(train_x))
        sum_d = sum_r = 0.0
        n = 0
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{epochs}", disable=not progress, leave=False)
        for i in bar:
            if step >= total:
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, lr, schedule, warmup)
            idx = perm[i * batch : (i + 1) * batch]
            x = torch.from_numpy(train_x[idx]).to(dev).unsqueeze(1)
            y = torch.from_numpy(train_y[idx]).to(dev)
            phi = net.dense(x).reshape(x.shape[0], 27)
            d, r = loss_fn.terms(phi, y)
            loss = d + lam * r
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sum_d += float(d.detach())
            sum_r += float(r.detach())
            n += 1
            step += 1
            if i % 50 == 0:
                bar.set_postfix(data=f"{sum_d / n:.4f}", reg=f"{sum_r / n:.4f}")
        wall += time.perf_counter() - t0
        vd, vr = _evaluate(net, loss_fn, val_x, val_y, dev)
        rec = {"epoch": epoch + 1, "step": step, "train_data": sum_d / max(n, 1), "train_reg": sum_r / max(n, 1),
               "val_data": vd, "val_reg": vr, "lr": opt.param_groups[0]["lr"], "wall_s": wall}
        history.append(rec)
        print(json.dumps(rec), file=sys.stderr)
        (out_dir / "history.json").write_text(json.dumps(history, indent=1))
        with atomic_output(state_path) as tmp:
            torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "epoch": epoch + 1, "step": step,
                        "wall_s": wall, "rng": json.dumps(rng.bit_generator.state)}, tmp)
        _plot(history, out_dir / "loss.png")
    final = history[-1] if history else {}
    meta = {
        "spec": spec.name,
        "spec_sha256": spec.digest,
        "seed": seed,
        "epochs": len(history),
        "steps": step,
        "batch": batch,
        "lr": lr,
        "schedule": schedule,
        "lambda": lam,
        "train_samples": int(len(train_x)),
        "channels": list(channels),
        "hidden": list(hidden),
        "val_samples": int(len(val_x)),
        "wall_s": wall,
        "hardware": f"{platform.processor() or platform.machine()} ({os.cpu_count()} cpus), torch {torch.__version__}, {dev.type}",
        "final": {k: float(v) for k, v in final.items()},
    }
    return save_checkpoint(net.cpu(), out_dir / "model.pt", meta)


def _widths(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n")[0])
    ap.add_argument("--spec", required=True, help="data_specs/<name>.yaml")
    ap.add_argument("--data", default="datasets", help="dataset root (shards generated there if missing)")
    ap.add_argument("--out", default=None, help="run directory (default runs/<spec name>)")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=2e-5, help="base learning rate (paper: 2e-5, constant)")
    ap.add_argument("--schedule", default="constant", choices=["constant", "cosine", "step"])
    ap.add_argument("--warmup", type=int, default=0, help="linear warm-up steps")
    ap.add_argument("--lam", type=float, default=1.0, help="weight λ of the polynomial regulariser")
    ap.add_argument("--channels", type=_widths, default=(16, 32, 32, 64), help="C0,C1,C2,C3")
    ap.add_argument("--hidden", type=_widths, default=(64, 32), help="H0,H1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--train-limit", type=int, default=None, help="use only the first N training samples")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    path = train(a.spec, data_root=a.data, out=a.out, epochs=a.epochs, batch=a.batch, lr=a.lr, schedule=a.schedule,
                 warmup=a.warmup, lam=a.lam, channels=a.channels, hidden=a.hidden, seed=a.seed, device=a.device,
                 threads=a.threads, max_steps=a.max_steps, train_limit=a.train_limit, progress=not a.no_progress)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
