"""Training samples from analytic shapes (SPEC §9), generated with the engine's own features.

``python -m training.dataset --spec data_specs/cpu_small.yaml [--out datasets] [--jobs 2]``

A sample is a 10³ block of cell features centred on a node ``j`` with ``|φ(j)| ≤ 2Δx``
and the 27 targets ``φ/Δx`` at ``j + {−1, 0, 1}³`` (order of :data:`training.loss.OFFSETS`).
Everything is in cell units (``Δx = 1``): the features are unit-free (see
:mod:`o3d_fluidsurf.engine.features`), so one dataset serves every voxel size.

Shards are seeded by ``(spec seed, split, shard index)`` — the same spec always gives
the same bytes — and written atomically, so a killed run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from o3d_fluidsurf.engine.features import cell_features, particle_density
from o3d_fluidsurf.formats.atomic import atomic_output

from .loss import OFFSETS

__all__ = ["DatasetSpec", "load_spec", "generate_shard", "generate", "load_split", "BLOCK_CELLS"]

#: Cells per axis of a training block: 8-cell windows of the 3×3×3 nodes around j.
BLOCK_CELLS = 10
#: Nodes whose φ lies within this many Δx of zero are sample centres.
CENTRE_BAND = 2.0
#: Inverted bodies: a block's cells must be this far (Δx) from the box walls so that no
#: window sees the missing particles beyond the walls: half a block (5) + kernel R (3).
WALL_CLEARANCE = 8.0
_SPLITS = {"train": 0, "val": 1}


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset's composition, read from ``data_specs/*.yaml``."""

    name: str
    seed: int
    samples: dict[str, int]
    shard_size: int
    samples_per_body: int
    shapes: tuple[str, ...]
    strategies: dict[str, dict[str, Any]]
    isolated: dict[str, Any]
    thin_sheet_delta: tuple[float, float]
    digest: str

    def shards(self, split: str) -> int:
        return -(-self.samples[split] // self.shard_size)


def load_spec(path: str | os.PathLike[str]) -> DatasetSpec:
    """Read and validate a dataset spec; ``digest`` is the SHA-256 of the file."""
    raw = Path(path).read_bytes()
    d = yaml.safe_load(raw)
    required = ("name", "seed", "samples", "shard_size", "samples_per_body", "shapes", "strategies", "isolated")
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    for split in ("train", "val"):
        if int(d["samples"].get(split, 0)) < 1:
            raise ValueError(f"{path}: samples.{split} must be a positive integer")
    for name, s in d["strategies"].items():
        if name not in ("regular", "inverted", "thin_sheet"):
            raise ValueError(f"{path}: unknown strategy {name!r}")
        if not s.get("ppc"):
            raise ValueError(f"{path}: strategy {name!r} needs a ppc table")
    return DatasetSpec(
        name=str(d["name"]),
        seed=int(d["seed"]),
        samples={k: int(v) for k, v in d["samples"].items()},
        shard_size=int(d["shard_size"]),
        samples_per_body=int(d["samples_per_body"]),
        shapes=tuple(d["shapes"]),
        strategies={k: {"weight": float(v.get("weight", 1.0)), "ppc": {float(p): float(w) for p, w in v["ppc"].items()}} for k, v in d["strategies"].items()},
        isolated={"fraction": float(d["isolated"].get("fraction", 0.0)), "count": tuple(d["isolated"].get("count", (1, 4)))},
        thin_sheet_delta=tuple(float(x) for x in d.get("thin_sheet_delta", (1.0, 3.0))),
        digest=hashlib.sha256(raw).hexdigest(),
    )


def _pick(rng: np.random.Generator, table: dict[Any, float]) -> Any:
    keys = list(table)
    w = np.asarray([table[k] for k in keys], dtype=np.float64)
    return keys[int(rng.choice(len(keys), p=w / w.sum()))]


def _body(spec: DatasetSpec, rng: np.random.Generator):
    """One sampled body → (particles (N,3) cell units, target sdf, valid-centre mask fn, tag)."""
    from . import sampling, shapes

    if rng.random() < spec.isolated["fraction"]:
        lo, hi = spec.isolated["count"]
        count = int(rng.integers(int(lo), int(hi) + 1))
        particles, body = sampling.sample_isolated(rng, 1.0, count)
        return particles, body.sdf, None, "isolated"
    kind = spec.shapes[int(rng.integers(len(spec.shapes)))]
    strategy = _pick(rng, {k: v["weight"] for k, v in spec.strategies.items()})
    ppc = _pick(rng, spec.strategies[strategy]["ppc"])
    shape = shapes.random_shape(kind, rng, 1.0)
    valid = None
    if strategy == "inverted":
        lo, hi = shape.bounding_box()
        pad = WALL_CLEARANCE + 3.0  # surface nodes of the shape stay ≥ 8Δx from the walls
        body = shapes.Inverted(shape, lo - pad, hi + pad)
        valid = lambda x: body.wall_distance(x) >= WALL_CLEARANCE  # noqa: E731
    elif strategy == "thin_sheet":
        body = shapes.Shell(shape, float(rng.uniform(*spec.thin_sheet_delta)))
    else:
        body = shape
    # blocks on nodes |φ| ≤ 2Δx never see particles deeper than ~13Δx (sampling.py)
    # "tiled": cached periodic Poisson-disk tiles under a random rotation and shift, then
    # fresh jitter — ~6–75× faster than growing each body (sampling.py measures it)
    particles = sampling.sample_particles(body, 1.0, ppc, rng, max_depth=16.0, method="tiled")
    return particles, body.sdf, valid, f"{kind}/{strategy}/{ppc:g}"


def _samples_from_body(spec, rng, particles, sdf, valid, limit):
    if particles.shape[0] == 0:
        return None
    feats = cell_features(particles, 1.0 / particle_density(particles))
    lo = np.floor(particles.min(axis=0)).astype(np.int64) - 3
    hi = np.ceil(particles.max(axis=0)).astype(np.int64) + 4
    axes = [np.arange(a, b) for a, b in zip(lo, hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    phi = sdf(nodes.astype(np.float64))
    ok = np.abs(phi) <= CENTRE_BAND
    if valid is not None:
        ok &= valid(nodes.astype(np.float64))
    centres = nodes[ok]
    if centres.shape[0] == 0:
        return None
    take = rng.choice(centres.shape[0], size=min(limit, centres.shape[0]), replace=False)
    centres = centres[take]
    blocks = feats.gather_boxes(centres - BLOCK_CELLS // 2, BLOCK_CELLS)
    targets = sdf((centres[:, None, :] + OFFSETS[None]).reshape(-1, 3)).reshape(-1, 27)
    return blocks.astype(np.float32), targets.astype(np.float32)


def generate_shard(spec: DatasetSpec, split: str, index: int) -> dict[str, np.ndarray]:
    """Generate shard ``index`` of ``split`` deterministically.

    Returns
    -------
    dict with ``features (S, 10, 10, 10) float32``, ``targets (S, 27) float32`` (Δx
    units) and ``tags (S,) <U`` (shape/strategy/ppc of each sample's body).
    """
    rng = np.random.default_rng([spec.seed, _SPLITS[split], index])
    want = min(spec.shard_size, spec.samples[split] - index * spec.shard_size)
    feats, targs, tags = [], [], []
    have = 0
    while have < want:
        particles, sdf, valid, tag = _body(spec, rng)
        got = _samples_from_body(spec, rng, particles, sdf, valid, min(spec.samples_per_body, want - have))
        if got is None:
            continue
        feats.append(got[0])
        targs.append(got[1])
        tags.extend([tag] * got[0].shape[0])
        have += got[0].shape[0]
    return {"features": np.concatenate(feats), "targets": np.concatenate(targs), "tags": np.asarray(tags)}


def shard_path(root: Path, spec: DatasetSpec, split: str, index: int) -> Path:
    return root / spec.name / split / f"shard_{index:05d}.npz"


def _valid_shard(path: Path) -> bool:
    try:
        with np.load(path) as z:
            return z["features"].shape[0] == z["targets"].shape[0] > 0
    except Exception:
        return False


def _write_shard(job: tuple[str, str, str, int]) -> str:
    spec_path, root, split, index = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    spec = load_spec(spec_path)
    path = shard_path(Path(root), spec, split, index)
    if path.exists() and _valid_shard(path):
        return "skipped"
    data = generate_shard(spec, split, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        np.savez(tmp, **data)
    return "written"


def generate(spec_path: str | os.PathLike[str], root: str | os.PathLike[str] = "datasets", jobs: int = 2, progress: bool = True) -> Path:
    """Generate every missing shard of a spec (resumable), in ``jobs`` processes."""
    import multiprocessing as mp

    from tqdm.auto import tqdm

    spec = load_spec(spec_path)
    work = [(str(spec_path), str(root), split, i) for split in ("val", "train") for i in range(spec.shards(split))]
    out = Path(root) / spec.name
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps({"spec": str(spec_path), "sha256": spec.digest}, indent=1))
    t0 = time.perf_counter()
    bar = tqdm(total=len(work), desc=f"dataset {spec.name}", unit="shard", disable=not progress)
    if jobs <= 1:
        for job in work:
            _write_shard(job)
            bar.update(1)
    else:
        with mp.get_context("spawn").Pool(jobs) as pool:
            for _ in pool.imap_unordered(_write_shard, work):
                bar.update(1)
    bar.close()
    print(f"dataset {spec.name}: {len(work)} shards in {time.perf_counter() - t0:.1f} s under {out}", file=sys.stderr)
    return out


def load_split(root: str | os.PathLike[str], spec: DatasetSpec, split: str) -> tuple[np.ndarray, np.ndarray]:
    """All shards of a split → ``(features (S,10,10,10) float32, targets (S,27) float32)``."""
    paths = [shard_path(Path(root), spec, split, i) for i in range(spec.shards(split))]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} shard(s) missing, e.g. {missing[0]}: run python -m training.dataset --spec ...")
    f, t = [], []
    for p in paths:
        with np.load(p) as z:
            f.append(z["features"])
            t.append(z["targets"])
    return np.concatenate(f), np.concatenate(t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.dataset", description=__doc__.split("\n")[0])
    ap.add_argument("--spec", required=True)
    ap.add_argument("--out", default="datasets")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    generate(args.spec, args.out, args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
