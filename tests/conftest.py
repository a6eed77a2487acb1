"""Shared fixtures: small particle sets and a checkpoint made honestly for plumbing tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from o3d_fluidsurf.model.checkpoints import default_model_path
from o3d_fluidsurf.model.network import FluidSDFNet


def ball_particles(n_target: int, radius: float, centre=(0.0, 0.0, 0.0), seed: int = 0) -> np.ndarray:
    """Uniform random particles in a ball: ``(≈n_target, 3) float64``."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-radius, radius, (int(n_target * 6 / np.pi) + 16, 3))
    p = p[np.linalg.norm(p, axis=1) < radius]
    return p + np.asarray(centre)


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
