"""Tricubic resampling to half the spacing (issue #24, item 4): exact on cubics, interpolating, and the baseline."""

from __future__ import annotations

import numpy as np
import pytest

from o3d_fluidsurf.baselines import METHODS
from o3d_fluidsurf.errors import InputTypeError
from o3d_fluidsurf.ops.resample import upsample_tricubic
from o3d_fluidsurf.structures.level_set import LevelSet
from tests.conftest import ball_particles


def _cubic(x, y, z):
    return 0.3 + 0.2 * x - 0.1 * y * y + 0.05 * x * y * z + 0.02 * x**3 - 0.03 * y**2 * z + 0.01 * z**3 * x**2 * y


def test_exact_on_cubic_polynomials():
    h = 0.1
    n = 24
    idx = np.arange(n)
    X, Y, Z = np.meshgrid(idx * h, idx * h, idx * h, indexing="ij")
    coarse = LevelSet.from_dense(_cubic(X, Y, Z), (0.0, 0.0, 0.0), h, band=100.0)
    fine = upsample_tricubic(coarse)
    assert fine.voxel_size == pytest.approx(h / 2) and np.array_equal(fine.origin_index, 2 * coarse.origin_index)
    origin, spacing, values = fine.to_dense()
    assert spacing == pytest.approx(h / 2) and np.allclose(origin, 0.0)
    # fine nodes whose stencils stay inside the sampled box: coarse 1 … n − 3
    f = np.arange(2, 2 * (n - 2) - 1)
    FX, FY, FZ = np.meshgrid(f * h / 2, f * h / 2, f * h / 2, indexing="ij")
    got = values[np.ix_(f, f, f)]
    np.testing.assert_allclose(got, _cubic(FX, FY, FZ), atol=2e-5)  # float32 storage


def test_interpolates_the_coarse_nodes_and_keeps_the_band():
    rng = np.random.default_rng(0)
    band = 0.3
    coarse = LevelSet.from_dense(rng.uniform(-band, band, (16, 16, 16)), (0.0, 0.0, 0.0), 0.1, band=band)
    fine = upsample_tricubic(coarse)
    _, _, c = coarse.to_dense()
    _, _, v = fine.to_dense()
    np.testing.assert_array_equal(v[::2, ::2, ::2][:16, :16, :16], c)
    assert v.min() >= -np.float32(band) and v.max() <= np.float32(band)
    with pytest.raises(InputTypeError):
        upsample_tricubic(np.zeros((4, 4, 4)))  # type: ignore[arg-type]


def test_baseline_gives_the_doubled_lattice(random_model):
    pts = ball_particles(3000, 0.3)
    surface = METHODS["ours_tricubic"](pts, voxel_size=0.025, particle_spacing=0.03, model=random_model, device="cpu")
    assert surface.voxel_size == pytest.approx(0.025) and surface.stats["upsampled"] == "tricubic"
    assert not surface.stats["params"]["doubling"]
    assert (surface.grid.data < 0).any()
