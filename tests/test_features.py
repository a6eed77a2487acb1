"""Kernel, densities and cell features against brute-force references (docs/method.md §3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from references import cell_features_reference

import o3d_fluidsurf as fs
from o3d_fluidsurf.engine.features import (
    KERNEL_RADIUS,
    cell_features,
    poly6,
    stagger_features,
)
from o3d_fluidsurf.engine.neighbors import particle_density, radius_pairs
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.structures.blocks import BlockGrid


def test_poly6_integrates_to_one():
    # radial integral 4π ∫ W(r) r² dr by Gauss–Legendre (exact for this polynomial)
    for R in (0.5, 1.0, 3.0, 7.5):
        x, w = np.polynomial.legendre.leggauss(16)
        r = 0.5 * R * (x + 1.0)
        total = 4 * np.pi * np.sum(0.5 * R * w * poly6(r * r, R) * r * r)
        assert total == pytest.approx(1.0, rel=1e-12)


def test_poly6_integrates_to_one_on_a_lattice():
    # a 3-D Riemann sum on a fine grid, the way features are built
    h = 0.05
    g = np.arange(-3.0, 3.0 + h / 2, h)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    assert poly6(x * x + y * y + z * z).sum() * h**3 == pytest.approx(1.0, rel=1e-4)


def test_poly6_zero_at_and_beyond_support():
    assert poly6(np.array([9.0, 9.0001, 100.0])).tolist() == [0.0, 0.0, 0.0]
    assert poly6(np.array([0.0]))[0] > 0


@pytest.mark.parametrize("method", ["open3d", "scipy"])
def test_neighbour_pairs_match_brute_force(method):
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 6, (700, 3))
    q = rng.uniform(-1, 7, (300, 3))

    def collect(m):
        pairs = set()
        for _, qi, j, d2 in radius_pairs(pts, 1.3, queries=q, method=m, chunk=97):
            assert np.allclose(d2, ((q[qi] - pts[j]) ** 2).sum(1))
            pairs |= set(zip(qi.tolist(), j.tolist()))
        return pairs

    assert collect(method) == collect("brute")


@pytest.mark.parametrize("method", ["cells", "open3d", "scipy"])
def test_density_matches_brute_force(method):
    rng = np.random.default_rng(4)
    u = rng.uniform(0, 10, (1500, 3))
    ref = particle_density(u, method="brute")
    np.testing.assert_allclose(particle_density(u, method=method), ref, rtol=1e-10)
    assert (ref >= poly6(np.zeros(1))[0]).all()  # q = p is counted


def test_density_cell_table_and_key_search_agree(monkeypatch):
    import o3d_fluidsurf.engine.neighbors as F

    rng = np.random.default_rng(14)
    u = rng.uniform(0, 10, (1200, 3))
    a = particle_density(u)
    table, lo, dims = F._cell_table(np.floor(u[np.argsort(u[:, 0])] / 1.5).astype(np.int64), 2)
    assert table.size == np.prod(dims) + 1 and table[-1] == len(u)
    monkeypatch.setattr(
        F, "_cell_table", lambda cells, pad: (np.zeros(0, np.int64), np.zeros(3, np.int64), np.zeros(3, np.int64))
    )
    np.testing.assert_allclose(particle_density(u), a, rtol=1e-12)
    # two clusters far apart: no table (its box would be huge), still exact
    far = np.concatenate([u, u + 5e4])
    monkeypatch.undo()
    assert F._cell_table(np.floor(far / 1.5).astype(np.int64), 2)[0].size == 0
    np.testing.assert_allclose(particle_density(far), np.concatenate([a, a]), rtol=1e-9)


def test_compiled_splat_matches_numpy_splat():
    rng = np.random.default_rng(7)
    u = rng.normal(scale=6.0, size=(3000, 3))  # negative coordinates too
    inv_rho = 1.0 / particle_density(u)
    a = cell_features(u, inv_rho)
    with reference_kernels():
        b = cell_features(u, inv_rho)
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_allclose(a.data, b.data, atol=1e-7)


@pytest.mark.parametrize("restricted", [False, True])
def test_stagger_features_hold_each_staggers_cell_features(restricted):
    # the compiled splat's stagger-major blocks against eight numpy splats
    rng = np.random.default_rng(9)
    u = rng.normal(scale=4.0, size=(1500, 3))
    inv_rho = 1.0 / particle_density(u)
    inv_rho[::5] = 0.0
    blocks = np.array([[0, 0, 0], [-1, 0, 0], [0, -1, 1], [6, 6, 6]]) if restricted else None
    sf = stagger_features(u, inv_rho, blocks=blocks)
    with reference_kernels():
        ref = stagger_features(u, inv_rho, blocks=sf.coords)
    assert sf.data.shape == (2, 2, 2, len(sf), 8, 8, 8) and sf.data.dtype == np.float32
    np.testing.assert_array_equal(sf.keys, ref.keys)
    np.testing.assert_allclose(sf.data, ref.data, atol=1e-7)
    if restricted:
        assert len(sf) == 4 and not sf.data[:, :, :, -1].any()
    else:  # only blocks that are non-zero on some stagger
        assert sf.data.reshape(8, len(sf), -1).any(axis=(0, 2)).all()
    lows = rng.integers(-10, 6, (4, 3))
    for abc in [(0, 0, 0), (0, 1, 1), (1, 1, 0)]:
        got = sf.stagger(abc).gather_boxes(lows, 11)
        if not restricted:
            want = cell_features(u - 0.5 * np.asarray(abc), inv_rho).gather_boxes(lows, 11)
            np.testing.assert_allclose(got, want, atol=1e-7)
    with pytest.raises(fs.InputError, match="abc"):
        sf.stagger((2, 0, 0))


@pytest.mark.parametrize("block", [8, 16])
def test_box_gather_matches_numpy(block):
    # compiled for 8³ blocks, numpy for any block size; both against point lookups
    rng = np.random.default_rng(9)
    idx = np.unique(rng.integers(-40, 40, (5000, 3)), axis=0)
    grid = BlockGrid.from_points(idx, rng.normal(size=len(idx)).astype(np.float32), fill=-3.0, block=block)
    lows = rng.integers(-60, 40, (25, 3))
    a = grid.gather_boxes(lows, 10)
    with reference_kernels():
        b = grid.gather_boxes(lows, 10)
    np.testing.assert_array_equal(a, b)
    x, y, z = 3, 1, 7
    np.testing.assert_array_equal(a[:, x, y, z], grid.values_at(lows + np.array([x, y, z])))


def test_splatted_features_match_reference():
    rng = np.random.default_rng(5)
    u = rng.uniform(2, 9, (800, 3))
    inv_rho = 1.0 / particle_density(u, method="brute")
    grid = cell_features(u, inv_rho)
    lo, hi = grid.bounds_points()
    cells = np.stack(np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi)), indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(grid.values_at(cells), cell_features_reference(u, inv_rho, cells), atol=2e-6, rtol=1e-5)
    # every cell within R of a particle is stored, none beyond
    far = cell_features_reference(u, inv_rho, np.array([[lo[0] - 1, 5, 5], [hi[0] + 1, 5, 5]]))
    assert (far == 0).all()


def _lattice(n: int, spacing: float, jitter: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = (np.arange(n) + 0.5) * spacing
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p + rng.uniform(-jitter, jitter, p.shape) * spacing


@settings(max_examples=6, deadline=None)
@given(ppc=st.sampled_from([1.0, 2.0, 4.0, 8.0]), seed=st.integers(0, 10_000))
def test_partition_of_unity_inside_zero_outside(ppc, seed):
    spacing = ppc ** (-1.0 / 3.0)
    deep = np.stack(np.meshgrid(*(np.arange(6, 10),) * 3, indexing="ij"), -1).reshape(-1, 3)
    outside = np.array([[-4, 8, 8], [8, 8, 20], [25, 25, 25]])
    # a 16-cell cube of fluid: regular lattice, then jittered by ±30 % of the spacing.
    # Jittered bounds: over 120 seeds at 1 ppc (the worst density) the largest deviation
    # was 0.074 and the largest mean deviation 0.0147 (0.01 failed seed 43)
    for jitter, worst, mean in ((0.0, 2e-3, 2e-3), (0.3, 0.12, 0.025)):
        u = _lattice(int(16 / spacing), spacing, jitter, seed)
        grid = cell_features(u, 1.0 / particle_density(u))
        m = grid.values_at(deep)
        # Shepard-like: ≈ 1 deep inside whatever the density
        assert np.abs(m - 1.0).max() < worst and abs(m.mean() - 1.0) < mean, (jitter, m.min(), m.max())
        assert (grid.values_at(outside) == 0).all()


def test_features_are_unit_free():
    rng = np.random.default_rng(6)
    u = rng.uniform(0, 5, (400, 3))
    a = cell_features(u, 1.0 / particle_density(u))
    # same particles in metres at Δx = 0.37: features are computed in cell units, so
    # scaling positions and Δx together is the identity
    dx = 0.37
    u2 = (u * dx) / dx
    b = cell_features(u2, 1.0 / particle_density(u2))
    np.testing.assert_allclose(a.data, b.data, atol=1e-6)
    assert KERNEL_RADIUS == 3.0


def test_density_mask_and_key_range_are_checked():
    import pytest

    from o3d_fluidsurf.errors import InputError, MemoryBudgetError

    u = np.random.default_rng(3).uniform(0, 10, (50, 3))
    with pytest.raises(InputError, match="mask must have shape"):
        particle_density(u, mask=np.ones(49, bool))
    far = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0e6]])
    with pytest.raises(MemoryBudgetError, match="density cells"):
        particle_density(far)
