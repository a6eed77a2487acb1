"""The baselines' kernels under the package's one switch: compiled and plain-Python loops agree."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from o3d_fluidsurf.baselines import METHODS
from o3d_fluidsurf.baselines._common import splat_kernels
from o3d_fluidsurf.kernels.runtime import HAVE_NUMBA, reference_kernels

H = 0.05
DP = 0.08


def _small_ball(seed: int = 3) -> np.ndarray:
    """~120 jittered particles in a ball: small enough for the interpreted loops."""
    rng = np.random.default_rng(seed)
    g = np.arange(-0.3, 0.3 + 1e-9, DP)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    p = p[np.linalg.norm(p, axis=1) < 0.26]
    return p + rng.uniform(-0.2, 0.2, p.shape) * DP + [0.011, -0.007, 0.003]


def test_the_switch_picks_one_set() -> None:
    assert splat_kernels(compiled=False).compiled is False
    assert splat_kernels(compiled=True).compiled is True
    with reference_kernels():
        assert splat_kernels().compiled is False
    assert splat_kernels().compiled is HAVE_NUMBA


_SPLASH = importlib.util.find_spec("pysplashsurf") is not None


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba missing: only the plain loops exist")
@pytest.mark.parametrize(
    "name",
    [
        "zhu_bridson",
        "yu_turk",
        "pahi",
        pytest.param("splashsurf", marks=pytest.mark.skipif(not _SPLASH, reason="pysplashsurf missing")),
        pytest.param("splashsurf_smoothed", marks=pytest.mark.skipif(not _SPLASH, reason="pysplashsurf missing")),
    ],
)
def test_reference_loops_match_compiled(name: str) -> None:
    """Same blocks, same φ to rounding: the interpreted loops are the compiled ones' reference."""
    points = _small_ball()
    compiled = METHODS[name](points, voxel_size=H, particle_spacing=DP)
    with reference_kernels():
        plain = METHODS[name](points, voxel_size=H, particle_spacing=DP)
    assert np.array_equal(compiled.grid.coords, plain.grid.coords)
    assert np.array_equal(compiled.origin_index, plain.origin_index)
    np.testing.assert_allclose(plain.grid.data, compiled.grid.data, rtol=0, atol=1e-6 * compiled.band)
