"""Train the SDF network (docs/method.md §8) on a generated dataset.

``python -m training.train --spec data_specs/cpu_small.yaml [--epochs 5] [--device auto]``

Adam, batch 256, the loss ``‖Φ − Φᵗ‖² + λ ΦᵀKΦ`` on the 27 outputs of the dense form
over 10³ blocks. Per epoch it logs the training and validation loss (both terms
separately) to ``history.json`` and redraws ``loss.png``; every ``--save-every`` steps
and after each epoch it saves a resumable state (``state.pt``: weights, optimiser,
step, RNG), so rerunning the same command after a kill continues where it stopped; the final model goes to
``model.pt`` with its widths, the spec's hash and the figures in its metadata.

One-pass specs (``one_pass: true``, issue #24) train :class:`OnePassSDFNet` instead:
``--inputs 8`` (every stagger's features) or ``--inputs 1`` (the coarse variant, stagger
(0, 0, 0)), the loss over the 216 fine outputs with ``K`` of ``--k-mode`` (``fine``: the
6³ fine lattice, the default; ``stagger``: each stagger's 3³ nodes; model card,
"One-pass members").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ._pkg import FluidSDFNet, OnePassSDFNet, atomic_output, interleave, load_checkpoint, save_checkpoint
from .dataset import generate, load_spec, load_split, load_tags
from .loss import OnePassLoss, SDFLoss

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


def _inputs(feats: np.ndarray, device) -> torch.Tensor:
    """A batch of blocks as the network's input: (B, 1, 10, 10, 10), or one-pass (B, C, 10, 10, 10) as stored."""
    x = torch.from_numpy(feats).to(device)
    return x.unsqueeze(1) if x.ndim == 4 else x


def outputs(net, x: torch.Tensor) -> torch.Tensor:
    """The outputs the loss sees: the 27 nodes (B, 27) of a FluidSDFNet, or the 216 fine
    values (B, 216, :data:`training.loss.FINE_OFFSETS` order) of an OnePassSDFNet."""
    if isinstance(net, OnePassSDFNet):
        return interleave(net.dense(x)).reshape(x.shape[0], -1)
    return net.dense(x).reshape(x.shape[0], 27)


def _evaluate(net, loss_fn, feats, targs, device, batch=2048):
    net.eval()
    tot_d = tot_r = 0.0
    with torch.no_grad():
        for s in range(0, len(feats), batch):
            x = _inputs(feats[s : s + batch], device)
            y = torch.from_numpy(targs[s : s + batch]).to(device)
            phi = outputs(net, x)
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


def widened_state(start: torch.nn.Module, net: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``start``'s weights for ``net``; a one-pass ``start`` on m_c (8 inputs) into a ``net`` on
    ``("m_c", "rho_R1.5")`` (16 inputs, issue #25): conv0's m_c channels copied, its new
    channels' weights zero, so the fine-tuning starts from ``start``'s outputs exactly."""
    state = {k: v.clone() for k, v in start.state_dict().items()}
    want = net.state_dict()["conv0.weight"]
    have = state["conv0.weight"]
    if have.shape != want.shape:
        if not (
            isinstance(start, OnePassSDFNet)
            and isinstance(net, OnePassSDFNet)
            and net.features[: len(start.features)] == start.features
            and have.shape[1] == start.inputs < want.shape[1]
        ):
            raise ValueError(
                f"--init has conv0 {tuple(have.shape)} on features {getattr(start, 'features', ('m_c',))}, "
                f"this run {tuple(want.shape)}: only an 8-input one-pass model widens to the density channels"
            )
        wide = torch.zeros_like(want)
        wide[:, : have.shape[1]] = have
        state["conv0.weight"] = wide
    return state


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
    save_every: int = 200,
    stop_after: int | None = None,
    init: str | None = None,
    oversample: dict[str, int] | None = None,
    inputs: int = 8,
    k_mode: str = "fine",
) -> Path | None:
    """Train (or resume) a model; returns the path of the final ``model.pt``.

    The state (weights, optimiser, step, the shuffling RNG, the epoch's partial loss
    sums) is saved atomically to ``state.pt`` every ``save_every`` steps and after each
    epoch; a run killed at any moment resumes from the last save and ends with the same
    weights as an uninterrupted one (CPU, fixed ``threads``). ``stop_after``: save and
    return ``None`` once that many steps are done in all (a time-boxed stop). ``init``: a
    checkpoint whose weights start the run (fine-tuning); its widths must equal
    ``channels`` / ``hidden``. ``oversample``: ``{tag prefix: k}`` — samples whose tag
    starts with the prefix (``sparse``, ``isolated``, ``torus/thin``…) appear k times in
    each epoch's permutation. ``inputs`` and ``k_mode``: one-pass specs only (8 or 1
    input channels; ``"fine"`` or ``"stagger"``, :func:`training.loss.fine_K`).
    """
    from tqdm.auto import tqdm

    spec = load_spec(spec_path)
    out_dir = Path(out or f"runs/{spec.name}")
    out_dir.mkdir(parents=True, exist_ok=True)
    if generate_missing:
        generate(spec_path, data_root, jobs=2, progress=progress)
    one_pass = spec.one_pass
    keep = int(inputs) if one_pass else None
    features = spec.features if one_pass and int(inputs) == 8 * len(spec.features) else ("m_c",)
    train_x, train_y = load_split(data_root, spec, "train", keep)
    val_x, val_y = load_split(data_root, spec, "val", keep)
    if train_limit is not None:  # ablations: the first samples of the same data
        train_x, train_y = train_x[:train_limit], train_y[:train_limit]
    order = np.arange(len(train_x))  # the sample indices one epoch permutes
    if oversample:
        tags = load_tags(data_root, spec, "train")[: len(train_x)]
        extra = []
        for prefix, k in sorted(oversample.items()):
            if k < 1:
                raise ValueError(f"oversample {prefix!r}: the factor must be a whole number ≥ 1, got {k}")
            hit = np.flatnonzero(np.char.startswith(tags, prefix))
            if len(hit) == 0:
                raise ValueError(f"oversample {prefix!r}: no training sample has a tag starting with it")
            extra += [hit] * (k - 1)
        order = np.concatenate([order, *extra])
    dev = torch.device(
        "cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device)
    )
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    net: FluidSDFNet | OnePassSDFNet = (
        OnePassSDFNet(inputs, channels, hidden, features) if one_pass else FluidSDFNet(channels, hidden)
    ).to(dev)
    init_sha = ""
    if init is not None:
        start, _ = load_checkpoint(init, net.head if isinstance(net, OnePassSDFNet) else "stagger")
        if tuple(start.channels) != tuple(channels) or tuple(start.hidden) != tuple(hidden):
            raise ValueError(
                f"--init {init} has widths {list(start.channels)} / {list(start.hidden)}, "
                f"this run {list(channels)} / {list(hidden)}: pass the same --channels and --hidden"
            )
        net.load_state_dict(widened_state(start, net))
        net.train()
        init_sha = hashlib.sha256(Path(init).read_bytes()).hexdigest()
    loss_fn = (OnePassLoss(lam, k_mode) if one_pass else SDFLoss(lam)).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps_per_epoch = len(order) // batch
    total = steps_per_epoch * epochs if max_steps is None else min(max_steps, steps_per_epoch * epochs)
    state_path = out_dir / "state.pt"
    history: list[dict] = []
    start_epoch, step, wall = 0, 0, 0.0
    start_i, sums = 0, (0.0, 0.0, 0)
    rng = np.random.default_rng(seed)
    epoch_rng: str | None = None
    # what a resumed run must share with the run that saved the state (more epochs or
    # another learning rate are allowed: that is continuing a run deliberately)
    recipe = json.dumps(
        {
            "spec_sha256": spec.digest,
            "channels": list(channels),
            "hidden": list(hidden),
            "batch": batch,
            "seed": seed,
            "train_samples": int(len(train_x)),
            **({"init_sha256": init_sha} if init_sha else {}),
            **({"oversample": dict(sorted(oversample.items()))} if oversample else {}),
            **({"inputs": int(inputs), "k_mode": k_mode} if one_pass else {}),
        },
        sort_keys=True,
    )
    if state_path.exists():
        state = torch.load(state_path, map_location=dev, weights_only=True)
        saved = state.get("recipe")
        if saved is not None and saved != recipe:
            raise ValueError(
                f"{state_path} was saved by a different run ({saved}); this run is {recipe}. "
                f"Use another --out directory, or delete {state_path} to start afresh."
            )
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        start_epoch, step, wall = int(state["epoch"]), int(state["step"]), float(state["wall_s"])
        history = json.loads((out_dir / "history.json").read_text()) if (out_dir / "history.json").exists() else []
        if "rng" in state:  # the shuffling stream continues exactly where it stopped
            rng.bit_generator.state = json.loads(state["rng"])
        if int(state.get("in_epoch", 0)) > 0:  # stopped inside an epoch: replay its permutation
            start_i = int(state["in_epoch"])
            epoch_rng = str(state["epoch_rng"])
            sums = (float(state["sum_d"]), float(state["sum_r"]), int(state["n"]))
        if "torch_rng" in state:
            torch.set_rng_state(state["torch_rng"].cpu())
        print(f"resuming {out_dir} at epoch {start_epoch}, step {step}", file=sys.stderr)

    def save_state(
        epoch_done: int, in_epoch: int, ep_rng: str | None, sd: float, sr: float, nn: int, wall_s: float
    ) -> None:
        with atomic_output(state_path) as tmp:
            torch.save(
                {
                    "model": net.state_dict(),
                    "optim": opt.state_dict(),
                    "epoch": epoch_done,
                    "step": step,
                    "wall_s": wall_s,
                    "rng": json.dumps(rng.bit_generator.state),
                    "in_epoch": in_epoch,
                    "epoch_rng": ep_rng or "",
                    "sum_d": sd,
                    "sum_r": sr,
                    "n": nn,
                    "torch_rng": torch.get_rng_state(),
                    "recipe": recipe,
                },
                tmp,
            )

    for epoch in range(start_epoch, epochs):
        if step >= total and epoch_rng is None:  # (a run stopped inside its last epoch still logs it)
            break
        t0 = time.perf_counter()
        if epoch_rng is not None:  # resumed mid-epoch: the same permutation as before the stop
            rng.bit_generator.state = json.loads(epoch_rng)
        ep_rng = json.dumps(rng.bit_generator.state)
        perm = order[rng.permutation(len(order))]
        sum_d, sum_r, n = sums
        first = start_i
        epoch_rng, start_i, sums = None, 0, (0.0, 0.0, 0)
        bar = tqdm(range(first, steps_per_epoch), desc=f"epoch {epoch + 1}/{epochs}", disable=not progress, leave=False)
        for i in bar:
            if step >= total:
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, lr, schedule, warmup)
            idx = perm[i * batch : (i + 1) * batch]
            x = _inputs(train_x[idx], dev)
            y = torch.from_numpy(train_y[idx]).to(dev)
            phi = outputs(net, x)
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
            if save_every and step % save_every == 0 and i + 1 < steps_per_epoch and step < total:
                save_state(epoch, i + 1, ep_rng, sum_d, sum_r, n, wall + time.perf_counter() - t0)
            if stop_after is not None and step >= stop_after:
                # a deliberate stop (tests, time-boxed sessions): as if killed right after a save
                save_state(epoch, i + 1, ep_rng, sum_d, sum_r, n, wall + time.perf_counter() - t0)
                bar.close()
                return None
        wall += time.perf_counter() - t0
        vd, vr = _evaluate(net, loss_fn, val_x, val_y, dev)
        rec = {
            "epoch": epoch + 1,
            "step": step,
            "train_data": sum_d / max(n, 1),
            "train_reg": sum_r / max(n, 1),
            "val_data": vd,
            "val_reg": vr,
            "lr": opt.param_groups[0]["lr"],
            "wall_s": wall,
        }
        history.append(rec)
        print(json.dumps(rec), file=sys.stderr)
        with atomic_output(out_dir / "history.json") as tmp:
            Path(tmp).write_text(json.dumps(history, indent=1))
        save_state(epoch + 1, 0, None, 0.0, 0.0, 0, wall)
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
        **({"init": Path(init).name, "init_sha256": init_sha} if init is not None else {}),
        **({"oversample": [f"{k}={v}" for k, v in sorted(oversample.items())]} if oversample else {}),
        **(
            {
                "head": net.head,
                "inputs": int(inputs),
                "features": list(net.features),
                "k_mode": k_mode,
                "fine_outputs": int(train_y.shape[1]),
            }
            if isinstance(net, OnePassSDFNet)
            else {}
        ),
    }
    return save_checkpoint(net.cpu(), out_dir / "model.pt", meta)


def _widths(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def _oversample(text: str) -> dict[str, int]:
    out = {}
    for part in text.split(","):
        prefix, _, k = part.partition("=")
        if not prefix or not k.isdigit():
            raise argparse.ArgumentTypeError(f"expected PREFIX=K (K a whole number), got {part!r}")
        out[prefix] = int(k)
    return out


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
    ap.add_argument("--save-every", type=int, default=200, help="save a resumable state every N steps (and each epoch)")
    ap.add_argument("--init", default=None, help="start from this checkpoint's weights (fine-tuning; same widths)")
    ap.add_argument(
        "--oversample",
        type=_oversample,
        default=None,
        help="PREFIX=K[,PREFIX=K]: samples whose tag starts with PREFIX appear K times an epoch",
    )
    ap.add_argument("--no-generate", action="store_true", help="fail if shards are missing instead of generating them")
    ap.add_argument(
        "--inputs",
        type=int,
        default=8,
        choices=[1, 8, 16],
        help="one-pass specs: staggers as input channels (16: m_c and rho_R1.5 of a spec with both features)",
    )
    ap.add_argument(
        "--k-mode",
        default="fine",
        choices=["fine", "stagger"],
        help="one-pass specs: K on the 6³ lattice or per stagger",
    )
    a = ap.parse_args(argv)
    path = train(
        a.spec,
        data_root=a.data,
        out=a.out,
        epochs=a.epochs,
        batch=a.batch,
        lr=a.lr,
        schedule=a.schedule,
        warmup=a.warmup,
        lam=a.lam,
        channels=a.channels,
        hidden=a.hidden,
        seed=a.seed,
        device=a.device,
        threads=a.threads,
        max_steps=a.max_steps,
        train_limit=a.train_limit,
        progress=not a.no_progress,
        save_every=a.save_every,
        generate_missing=not a.no_generate,
        init=a.init,
        oversample=a.oversample,
        inputs=a.inputs,
        k_mode=a.k_mode,
    )
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
