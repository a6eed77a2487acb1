"""Shared fixtures: small particle sets and a checkpoint made honestly for plumbing tests."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

# "auto" precision means float32 in the tests on every CPU (bfloat16 where the CPU has it
# would change the arithmetic the comparisons are calibrated on); the bfloat16 path has its
# own tests (tests/test_precision.py). ``O3D_FLUIDSURF_PRECISION=bfloat16 make test`` runs
# the suite with "auto" meaning bfloat16 instead. Subprocesses inherit it.
os.environ.setdefault("O3D_FLUIDSURF_PRECISION", "float32")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from o3d_fluidsurf.model.checkpoints import default_model_path  # noqa: E402
from o3d_fluidsurf.model.network import FluidSDFNet  # noqa: E402
from o3d_fluidsurf.surface import FluidSurface  # noqa: E402


def ball_particles(n_target: int, radius: float, centre=(0.0, 0.0, 0.0), seed: int = 0) -> np.ndarray:
    """Uniform random particles in a ball: ``(≈n_target, 3) float64``."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-radius, radius, (int(n_target * 6 / np.pi) + 16, 3))
    p = p[np.linalg.norm(p, axis=1) < radius]
    return p + np.asarray(centre)


def noisy_field(seed: int, shape: tuple[int, int, int], h: float = 0.1, band: float = 0.3) -> FluidSurface:
    """A field of random ±band jumps and exact zeros, a third of its nodes jittered (the clamped
    network output at its worst): ``shape`` nodes ``h`` apart at a random origin, from ``seed``."""
    rng = np.random.default_rng(seed)
    vals = rng.choice([-band, band, 0.0], size=shape, p=[0.45, 0.45, 0.1])
    vals = np.clip(vals + rng.normal(0.0, 0.05, shape) * (rng.random(shape) < 0.3), -band, band)
    return FluidSurface.from_dense(vals, origin=rng.integers(-50, 50, 3) * h, voxel_size=h, band=band)


def tiny_training(**settings: Any) -> dict[str, Any]:
    """Keyword arguments of ``training.train.train`` for a tiny network on a tiny data set
    (lr 3e-3, channels (4, 8, 8, 16), hidden (16, 8), no data generation, no progress bar),
    with ``settings`` added or overriding them."""
    return {
        "lr": 3e-3,
        "channels": (4, 8, 8, 16),
        "hidden": (16, 8),
        "generate_missing": False,
        "progress": False,
        **settings,
    }


def generated_data(spec: Path, tmp_path_factory: Any) -> Path:
    """A data set generated from the spec file ``spec`` (one job, no progress bar) in a fresh temporary folder."""
    from training.dataset import generate

    root: Path = tmp_path_factory.mktemp("data")
    generate(spec, root, jobs=1, progress=False)
    return root


@pytest.fixture(scope="session")
def random_model() -> FluidSDFNet:
    """Random weights: for plumbing tests only — it measures nothing about surfaces."""
    torch.manual_seed(1234)
    return FluidSDFNet().eval()


@pytest.fixture(scope="session")
def shipped_model_path():
    path = default_model_path()
    if not path.is_file():
        pytest.skip("no shipped model yet (training/ produces o3d_fluidsurf/models/default.pt)")
    return path
