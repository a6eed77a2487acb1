"""The absolute-density channel rho_R1.5 of issue #25 (engine.features, kernels.features.splat_fine)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from o3d_fluidsurf.engine.features import DENSITY_RADIUS, poly6, stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.structures.blocks import BlockGrid


def _brute(u: np.ndarray, cells: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Σ_p W(|c + ½ + shift − u_p|, 1.5) at ``cells`` (M, 3), every particle weighted 1."""
    centres = cells + 0.5 + shift
    d2 = ((centres[:, None, :] - u[None]) ** 2).sum(axis=-1)
    return poly6(d2, DENSITY_RADIUS).sum(axis=1)


def _lattice(n: int, spacing: float, jitter: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = (np.arange(n) + 0.5) * spacing
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p + rng.uniform(-jitter, jitter, p.shape) * spacing


@pytest.mark.parametrize("restricted", [False, True])
def test_compiled_density_matches_reference_and_brute_force(restricted):
    rng = np.random.default_rng(11)
    u = rng.normal(scale=4.0, size=(1200, 3))
    inv_rho = 1.0 / particle_density(u)
    inv_rho[::7] = 0.0  # particles that need not be summed are left out of both channels
    blocks = np.array([[0, 0, 0], [-1, 0, 0], [0, -1, 1], [6, 6, 6]]) if restricted else None
    sf = stagger_features(u, inv_rho, blocks=blocks, density=True)
    with reference_kernels():
        ref = stagger_features(u, inv_rho, blocks=sf.coords, density=True)
    assert sf.density is not None and ref.density is not None
    assert sf.density.shape == sf.data.shape and sf.density.dtype == np.float32
    np.testing.assert_array_equal(sf.keys, ref.keys)
    np.testing.assert_allclose(sf.density, ref.density, atol=1e-6, rtol=1e-6)
    assert sf.density.max() > 0.5
    live = u[inv_rho > 0]
    cells = rng.integers(-6, 6, (200, 3))
    for abc in [(0, 0, 0), (1, 0, 1), (1, 1, 1)]:
        got = BlockGrid(sf.keys, sf.density[abc], 0.0).values_at(cells)
        want = _brute(live, cells.astype(np.float64), 0.5 * np.asarray(abc, np.float64))
        inside = np.isin(
            np.floor_divide(cells, 8).view([("", cells.dtype)] * 3), sf.coords.view([("", cells.dtype)] * 3)
        )
        np.testing.assert_allclose(got[inside.ravel()], want[inside.ravel()], atol=1e-6, rtol=1e-6)


def test_m_c_is_bit_for_bit_the_same_with_the_density_channel():
    rng = np.random.default_rng(12)
    u = rng.normal(scale=5.0, size=(2000, 3))
    inv_rho = 1.0 / particle_density(u)
    a = stagger_features(u, inv_rho)
    b = stagger_features(u, inv_rho, density=True)
    assert a.density is None and a.channels == 8 and b.channels == 16
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.data, b.data)


@pytest.mark.parametrize("compiled", [True, False])
def test_gathered_channels_are_the_staggers_then_their_density(compiled):
    rng = np.random.default_rng(13)
    u = rng.normal(scale=3.0, size=(600, 3))
    sf = stagger_features(u, 1.0 / particle_density(u), density=True)
    lows = rng.integers(-8, 4, (5, 3))
    got = sf.gather_channels(lows, 12, compiled=compiled)
    assert got.shape == (5, 16, 12, 12, 12)
    for k in range(8):
        abc = (k >> 2, (k >> 1) & 1, k & 1)
        np.testing.assert_array_equal(got[:, k], sf.stagger(abc).gather_boxes(lows, 12))
        np.testing.assert_array_equal(got[:, 8 + k], BlockGrid(sf.keys, sf.density[abc], 0.0).gather_boxes(lows, 12))
    # the same boxes when data and density are two separate buffers (the copying path)
    apart = type(sf)(sf.keys, sf.data.copy(), density=sf.density.copy())
    np.testing.assert_array_equal(apart.gather_channels(lows, 12, compiled=compiled), got)


@pytest.mark.parametrize("ppc", [1.0, 2.0, 4.0, 8.0])
def test_density_channel_scales_with_the_density_and_m_c_stays_a_partition_of_unity(ppc):
    # deep inside uniform fluid rho_R1.5 ≈ particles per cell (module docstring), m_c ≈ 1
    spacing = ppc ** (-1.0 / 3.0)
    u = _lattice(int(16 / spacing), spacing, 0.3, 0)
    deep = np.stack(np.meshgrid(*(np.arange(6, 10),) * 3, indexing="ij"), -1).reshape(-1, 3)
    sf = stagger_features(u, 1.0 / particle_density(u), density=True)
    for abc in [(0, 0, 0), (1, 1, 0)]:
        m = sf.stagger(abc).values_at(deep)
        rho = BlockGrid(sf.keys, sf.density[abc], 0.0).values_at(deep)
        assert np.abs(m - 1.0).max() < 0.12 and abs(m.mean() - 1.0) < 0.025
        # a kernel 1.5Δx wide on a jittered lattice: the mean is the density to 6 % (an
        # unjittered lattice at 1 ppc, its particles on the cell centres, gives 0.949)
        assert abs(rho.mean() / ppc - 1.0) < 0.06, (ppc, rho.mean())


def test_doubling_the_particles_doubles_the_density_channel_and_keeps_m_c():
    # every particle twice: ρ_p doubles, so m_c = Σ W/ρ_p is the same; rho_R1.5 = Σ W doubles
    rng = np.random.default_rng(14)
    u = rng.uniform(0.0, 12.0, (1500, 3))
    one = stagger_features(u, 1.0 / particle_density(u), density=True)
    u2 = np.concatenate([u, u])
    two = stagger_features(u2, 1.0 / particle_density(u2), density=True)
    np.testing.assert_array_equal(one.keys, two.keys)
    np.testing.assert_allclose(two.density, 2.0 * one.density, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(two.data, one.data, rtol=1e-5, atol=1e-6)


def test_isolated_particle_density_and_support():
    u = np.array([[10.25, 10.5, 10.5]])
    sf = stagger_features(u, np.ones(1), density=True)
    grid = BlockGrid(sf.keys, sf.density[0, 0, 0], 0.0)
    # cell (10, 10, 10) is centred at (10.5, 10.5, 10.5): r = 0.25
    want = 315.0 / (64.0 * math.pi * DENSITY_RADIUS**9) * (DENSITY_RADIUS**2 - 0.0625) ** 3
    assert grid.values_at(np.array([[10, 10, 10]]))[0] == pytest.approx(want, rel=1e-6)
    # cell (12, 10, 10): r = 1.75 > R' = 1.5, nothing
    assert grid.values_at(np.array([[12, 10, 10]]))[0] == 0.0
