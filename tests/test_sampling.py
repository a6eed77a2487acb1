"""Particle sampling of analytic bodies (training/sampling.py): Poisson disk, ppc, gaps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from training import sampling as P
from training import shapes as S

SETTINGS = settings(max_examples=5, deadline=None, derandomize=True)
# Bodies of at most ~6Δx keep each example at a few thousand particles.
SMALL = {
    "sphere": {"radius": (3.0, 6.0)},
    "capped_cylinder": {"radius": (3.0, 5.0), "half_height": (3.0, 5.0)},
    "capped_cone": {"r_bottom": (3.0, 6.0), "half_height": (3.0, 5.0)},
    "torus": {"major": (4.0, 6.0), "minor": (1.5, 2.5)},
}


# --------------------------------------------------------------------------- Poisson disk


def test_poisson_disk_separation_maximality_and_box():
    rng = np.random.default_rng(0)
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([5.0, 4.0, 9.0])
    r = 0.5
    p = P.poisson_disk(lo, hi, r, rng)
    assert np.all((p >= lo) & (p < hi))
    d, _ = cKDTree(p).query(p, k=2)
    assert d[:, 1].min() >= r * (1 - 1e-12)
    # Near-maximal: almost nowhere could another point be inserted (Bridson's k = 30
    # leaves rare holes; measured ~0.3 % of the volume).
    q = rng.uniform(lo + 2 * r, hi - 2 * r, (50_000, 3))
    assert np.mean(cKDTree(p).query(q)[0] >= r) < 0.01


def test_poisson_disk_region_and_determinism():
    ball = S.Sphere([1.0, 1.0, 1.0], 2.0)
    run = lambda seed: P.poisson_disk(
        [-2, -2, -2], [4, 4, 4], 0.4, np.random.default_rng(seed), inside=lambda x: ball.sdf(x) < 0
    )  # noqa: E731
    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert np.all(ball.sdf(a) < 0)
    # Filled, and denser than the interior density: Bridson packs points against the
    # region's boundary (here a ball of only 5r), which is why sample_particles grows
    # the set over a margin beyond the cut.
    expected = P.PD_DENSITY / 0.4**3 * ball.volume()
    assert expected < a.shape[0] < 1.25 * expected


def test_poisson_disk_empty_region():
    out = P.poisson_disk([0, 0, 0], [1, 1, 1], 0.1, np.random.default_rng(0), inside=lambda x: np.zeros(len(x), bool))
    assert out.shape == (0, 3)


def test_calibration_constant_reproduces():
    cal = P.calibrate_separation(np.random.default_rng(1), ppcs=(4.0, 1.0), box_separations=20.0, repeats=1)
    assert cal.density == pytest.approx(P.PD_DENSITY, rel=0.02)
    assert cal.exponent == pytest.approx(3.0, abs=0.05)


# --------------------------------------------------------------------------- particles per cell


@pytest.mark.parametrize("ppc", [0.5, 1.0, 2.0, 4.0, 8.0])
def test_sample_particles_gives_requested_ppc(ppc):
    dx = 0.1
    # ~3–7 K particles per case: counting noise (sub-Poisson for these sets) ≪ 5 %.
    half = 0.5 * (6000.0 / ppc) ** (1 / 3) * dx
    box = S.Box([0.03, -0.02, 0.01], np.eye(3), [half, half, half])
    x = P.sample_particles(box, dx, ppc, np.random.default_rng(int(ppc * 10)))
    fluid = box.eroded(P.GAP_CELLS * dx)  # particles fill {φ < −gap}
    measured = x.shape[0] / (fluid.volume() / dx**3)
    assert measured == pytest.approx(ppc, rel=0.05)
    deep_box = box.eroded(0.25 * half)
    deep = np.sum(deep_box.sdf(x) < 0) / (deep_box.volume() / dx**3)
    assert deep == pytest.approx(ppc, rel=0.05)


def test_separation_for_ppc():
    assert P.separation_for_ppc(1.0, 2.0) == pytest.approx(2.0 * P.PD_DENSITY ** (1 / 3))
    assert P.separation_for_ppc(8.0, 1.0) == pytest.approx(0.5 * P.PD_DENSITY ** (1 / 3))


# --------------------------------------------------------------------------- gaps, jitter, strategies


@pytest.mark.parametrize("kind", S.SHAPE_KINDS)
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), strategy=st.sampled_from(["regular", "inverted", "thin_sheet"]))
def test_particles_stay_gap_inside(kind, seed, strategy):
    rng = np.random.default_rng(seed)
    dx = 1.0
    shape = S.random_shape(kind, rng, dx, ranges=SMALL[kind])
    if strategy == "inverted":
        body = S.Inverted.around(shape, 4.0 * dx)
    elif strategy == "thin_sheet":
        body = S.Shell(shape, S.random_shell_delta(rng, dx))
    else:
        body = shape
    ppc = float(rng.choice([0.5, 1.0, 2.0]))
    x = P.sample_particles(body, dx, ppc, rng)
    assert x.shape[0] > 0 and x.dtype == np.float64
    assert np.all(body.sdf(x) < -P.GAP_CELLS * dx)
    lo, hi = body.bounding_box()
    assert np.all((x >= lo) & (x <= hi))
    if strategy == "inverted":
        assert np.all(body.wall_distance(x) >= 0)
    # Jittered: the Poisson-disk hard core r is broken, but no two particles clump
    # (the jitter moves each by at most 0.25r, so pairs stay ≥ 0.5r apart).
    r = P.separation_for_ppc(ppc, dx)
    nn = cKDTree(x).query(x, k=2)[0][:, 1]
    assert nn.min() >= (1 - 2 * P.JITTER_FRACTION) * r - 1e-12
    if x.shape[0] > 200:
        assert nn.min() < r


@pytest.mark.parametrize("mode", ["cut", "resample"])
def test_jitter_modes_keep_gap_and_density(mode):
    dx = 1.0
    box = S.Box([0.4, 0.1, 0.7], np.eye(3), [7.0, 7.0, 3.0])
    x = P.sample_particles(box, dx, 2.0, np.random.default_rng(5), jitter_mode=mode)
    assert np.all(box.sdf(x) < -P.GAP_CELLS * dx)
    fluid = box.eroded(P.GAP_CELLS * dx)
    assert x.shape[0] / fluid.volume() == pytest.approx(2.0, rel=0.05)
    # The outer layer (within the jitter radius of the cut) is not thinned by "cut".
    if mode == "cut":
        r = P.separation_for_ppc(2.0, dx)
        depth = -box.sdf(x) - P.GAP_CELLS * dx
        inner = box.eroded(P.GAP_CELLS * dx + 0.5 * r)
        layer = np.sum(depth < 0.5 * r) / (fluid.volume() - inner.volume())
        assert layer == pytest.approx(2.0, rel=0.08)


def test_max_depth_band():
    dx = 1.0
    sphere = S.Sphere([0.3, 0.2, 0.1], 12.0)
    x = P.sample_particles(sphere, dx, 1.0, np.random.default_rng(2), max_depth=4.0)
    phi = sphere.sdf(x)
    assert np.all((phi < -P.GAP_CELLS) & (phi > -4.0))
    band = 4 / 3 * np.pi * ((12.0 - P.GAP_CELLS) ** 3 - 8.0**3)
    assert x.shape[0] / band == pytest.approx(1.0, rel=0.05)


def test_sample_particles_deterministic():
    shape = S.random_shape("torus", np.random.default_rng(1), 1.0, ranges=SMALL["torus"])
    a = P.sample_particles(shape, 1.0, 2.0, np.random.default_rng(42))
    b = P.sample_particles(shape, 1.0, 2.0, np.random.default_rng(42))
    c = P.sample_particles(shape, 1.0, 2.0, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_too_thin_body_gives_no_particles():
    # A sheet thinner than the two gaps holds no particle.
    shell = S.Shell(S.Sphere([0, 0, 0], 5.0), 0.4)
    assert P.sample_particles(shell, 1.0, 2.0, np.random.default_rng(0)).shape == (0, 3)


# --------------------------------------------------------------------------- tiled method


@pytest.fixture
def small_tiles(monkeypatch):
    """One 24r tile instead of four 48r ones: same code, ~10× cheaper to build."""
    monkeypatch.setattr(P, "TILE_SEPARATIONS", 24.0)
    monkeypatch.setattr(P, "TILE_COUNT", 1)


def test_periodic_tile_is_a_seamless_poisson_disk_set(small_tiles):
    tile = P.periodic_tile(0)
    period = P.TILE_SEPARATIONS
    assert tile is P.periodic_tile(0) and not tile.flags.writeable
    assert np.all((tile >= 0) & (tile < period))
    tree = cKDTree(tile, boxsize=period)
    assert tree.query(tile, k=2)[0][:, 1].min() >= 1 - 1e-12  # across the seams too
    # No boundary, so the whole tile has the calibrated interior density.
    assert tile.shape[0] / period**3 == pytest.approx(P.PD_DENSITY, rel=0.02)
    q = np.random.default_rng(0).uniform(0, period, (20_000, 3))
    assert np.mean(tree.query(q)[0] >= 1) < 0.01
    with pytest.raises(ValueError, match="tile index"):
        P.periodic_tile(1)


@pytest.mark.parametrize("ppc", [0.5, 2.0, 8.0])
def test_tiled_method_ppc_gap_and_determinism(small_tiles, ppc):
    dx = 1.0
    half = 0.5 * (6000.0 / ppc) ** (1 / 3)
    box = S.Box([0.3, 0.6, 0.2], np.eye(3), [half, half, half])
    x = P.sample_particles(box, dx, ppc, np.random.default_rng(1), method="tiled")
    y = P.sample_particles(box, dx, ppc, np.random.default_rng(1), method="tiled")
    np.testing.assert_array_equal(x, y)
    assert np.all(box.sdf(x) < -P.GAP_CELLS * dx)
    assert x.shape[0] / box.eroded(P.GAP_CELLS * dx).volume() == pytest.approx(ppc, rel=0.05)
    r = P.separation_for_ppc(ppc, dx)
    assert cKDTree(x).query(x, k=2)[0][:, 1].min() >= (1 - 2 * P.JITTER_FRACTION) * r - 1e-12


def test_tiled_method_inverted_body(small_tiles):
    shape = S.random_shape("torus", np.random.default_rng(4), 1.0, ranges=SMALL["torus"])
    body = S.Inverted.around(shape, 6.0)
    x = P.sample_particles(body, 1.0, 1.0, np.random.default_rng(2), method="tiled")
    assert np.all(body.sdf(x) < -P.GAP_CELLS)
    assert np.all(body.wall_distance(x) >= 0)


# --------------------------------------------------------------------------- isolated particles


def test_sample_isolated():
    dx = 0.5
    a, body = P.sample_isolated(np.random.default_rng(7), dx, 5)
    b, _ = P.sample_isolated(np.random.default_rng(7), dx, 5)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (5, 3)
    assert np.all((a >= 0) & (a < P.ISOLATED_EXTENT_CELLS * dx))
    assert cKDTree(a).query(a, k=2)[0][:, 1].min() >= 3.0 * dx
    assert isinstance(body, S.IsolatedParticles) and body.radius == dx
    np.testing.assert_allclose(body.sdf(a), -dx)
    with pytest.raises(ValueError, match="could not place"):
        P.sample_isolated(np.random.default_rng(0), 1.0, 50, extent=6.0)


# --------------------------------------------------------------------------- validation


def test_validation_messages():
    rng = np.random.default_rng(0)
    sphere = S.Sphere([0, 0, 0], 4.0)
    with pytest.raises(ValueError, match="ppc must be"):
        P.sample_particles(sphere, 1.0, 0.0, rng)
    with pytest.raises(ValueError, match="dx must be"):
        P.sample_particles(sphere, -1.0, 1.0, rng)
    with pytest.raises(ValueError, match="jitter must lie"):
        P.sample_particles(sphere, 1.0, 1.0, rng, jitter=1.5)
    with pytest.raises(ValueError, match="jitter_mode"):
        P.sample_particles(sphere, 1.0, 1.0, rng, jitter_mode="shake")
    with pytest.raises(ValueError, match="method must be"):
        P.sample_particles(sphere, 1.0, 1.0, rng, method="grid")
    with pytest.raises(ValueError, match="max_depth must be"):
        P.sample_particles(sphere, 1.0, 1.0, rng, max_depth=0.0)
    with pytest.raises(ValueError, match="rng must be"):
        P.sample_particles(sphere, 1.0, 1.0, 3)
    with pytest.raises(ValueError, match="shape must be"):
        P.sample_particles(np.zeros((3, 3)), 1.0, 1.0, rng)
    with pytest.raises(ValueError, match="lo < hi"):
        P.poisson_disk([0, 0, 0], [1, 0, 1], 0.1, rng)
    with pytest.raises(ValueError, match="count must be"):
        P.sample_isolated(rng, 1.0, 0)
    with pytest.raises(ValueError, match="min_separation"):
        P.sample_isolated(rng, 1.0, 2, min_separation=1.0)
