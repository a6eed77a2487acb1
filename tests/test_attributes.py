"""Interpolation of per-particle attributes onto points (o3d_fluidsurf.ops.attributes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.ops.attributes import cubic_spline, default_radius, interpolate, interpolate_attributes
from o3d_fluidsurf.structures.particles import ATTRIBUTE_ALIASES, ParticleData, resolve_attribute
from o3d_fluidsurf.surface import FluidSurface


def _lattice(n: int, a: float) -> np.ndarray:
    """``((2n+1)³, 3)`` nodes of a uniform lattice of spacing ``a`` centred on the origin."""
    g = np.arange(-n, n + 1) * a
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


@pytest.fixture
def attribute_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random particles, densities and query points (some far from every particle)."""
    rng = np.random.default_rng(3)
    positions = rng.uniform(0.0, 1.0, (1500, 3))
    densities = rng.uniform(900.0, 1100.0, 1500)
    points = np.vstack([rng.uniform(-0.1, 1.1, (400, 3)), [[5.0, 5.0, 5.0], [-3.0, 0.5, 0.5]]])
    return positions, densities, points


# --------------------------------------------------------------------------- kernel
def test_cubic_spline_is_normalised_continuous_and_compact():
    R = 0.7
    r = np.linspace(0.0, R, 200_001)
    w = cubic_spline(r, R)
    integral = np.trapz(4.0 * math.pi * r**2 * w, r)
    assert integral == pytest.approx(1.0, rel=1e-6)
    half = cubic_spline(np.array([0.5 * R - 1e-12, 0.5 * R + 1e-12]), R)
    assert half[0] == pytest.approx(half[1], rel=1e-9)
    assert cubic_spline(np.array([R, 1.5 * R]), R).tolist() == [0.0, 0.0]
    assert np.all(np.diff(w) <= 1e-12)  # decreasing in r


# --------------------------------------------------------------------------- fast vs reference
@pytest.mark.parametrize("with_density", [False, True])
def test_kdtree_matches_brute_force(attribute_scene, with_density):
    positions, densities, points = attribute_scene
    rng = np.random.default_rng(5)
    rho = densities if with_density else None
    for values in (rng.normal(size=1500), rng.normal(size=(1500, 3)) * 10 + 4, rng.integers(0, 99, 1500)):
        fast = interpolate(positions, values, points, 0.12, densities=rho)
        slow = interpolate(positions, values, points, 0.12, densities=rho, method="brute")
        assert fast.shape == slow.shape == (points.shape[0],) + values.shape[1:]
        np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-12)


def test_kdtree_batches_agree_with_one_batch(attribute_scene, monkeypatch):
    import o3d_fluidsurf.ops.attributes as attributes

    positions, _, points = attribute_scene
    values = np.random.default_rng(2).normal(size=(1500, 3))
    whole = interpolate(positions, values, points, 0.1)
    monkeypatch.setattr(attributes, "_BATCH_POINTS", 37)
    np.testing.assert_allclose(interpolate(positions, values, points, 0.1), whole, rtol=1e-13, atol=1e-14)


def test_matches_pysplashsurf_first_order_corrected_sph(attribute_scene):
    """With densities our weights are splashsurf's Shepard-corrected SPH interpolation."""
    pysplashsurf = pytest.importorskip("pysplashsurf")
    positions, densities, points = attribute_scene
    values = np.random.default_rng(8).normal(size=1500)
    interp = pysplashsurf.SphInterpolator(positions, densities, 0.01, 0.15)
    theirs = interp.interpolate_quantity(values, points, first_order_correction=True)
    ours = interpolate(positions, values, points, 0.15, densities=densities)
    theirs = np.asarray(theirs)
    reached = np.isfinite(theirs)  # theirs is 0/0 = NaN where no particle is in reach, ours the nearest value
    assert 300 < reached.sum() < points.shape[0]
    np.testing.assert_allclose(ours[reached], np.asarray(theirs)[reached], rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- properties
@settings(max_examples=25, deadline=None)
@given(
    value=st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.02, 0.5),
)
def test_constant_attribute_is_reproduced_exactly(value, seed, radius):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0.0, 1.0, (200, 3))
    points = rng.uniform(-0.5, 1.5, (50, 3))
    out = interpolate(positions, np.full(200, value), points, radius, densities=rng.uniform(1, 2, 200))
    assert np.array_equal(out, np.full(50, value))
    vec = interpolate(positions, np.tile([value, -value, 1.0], (200, 1)), points, radius)
    assert np.array_equal(vec, np.tile([value, -value, 1.0], (50, 1)))


@pytest.mark.parametrize("support", [2.5, 3.0])
def test_linear_field_on_a_lattice_is_reproduced_away_from_the_boundary(support):
    a = 0.1
    positions = _lattice(10, a)
    grad = np.array([1.0, -2.0, 0.5])
    field = positions @ grad + 3.0
    R = support * a
    rng = np.random.default_rng(11)
    inner = 10 * a - R  # points whose whole kernel support lies in the lattice
    points = np.vstack([rng.uniform(-inner, inner, (1000, 3)), positions[np.abs(positions).max(axis=1) <= inner][:50]])
    out = interpolate(positions, field, points, R)
    # Shepard weights reproduce a linear field only where the neighbours are symmetric;
    # off-node the error stays a small fraction of the change across one spacing.
    err = np.abs(out - (points @ grad + 3.0)) / (np.linalg.norm(grad) * a)
    assert err.max() < 0.01
    assert err[-50:].max() < 1e-9  # at lattice nodes the neighbourhood is symmetric: exact


def test_points_out_of_reach_take_the_nearest_particle():
    positions = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    values = np.array([10.0, 20.0, 30.0])
    points = np.array([[0.9, 0.0, 0.0], [0.0, 2.5, 0.0], [0.45, 0.0, 0.0], [-7.0, 0.0, 0.0]])
    out = interpolate(positions, values, points, 0.3)
    # Only the first point has a particle in reach (the one at x = 1): its value alone.
    assert out.tolist() == [20.0, 30.0, 10.0, 10.0]
    # Halfway between two particles, both in reach, equal weights: the mean.
    mid = interpolate(positions, values, np.array([[0.5, 0.0, 0.0]]), 0.8)
    assert mid[0] == pytest.approx(15.0, rel=1e-14)


def test_integer_and_string_attributes_take_the_nearest_value():
    positions = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    points = np.array([[0.2, 0.0, 0.0], [0.7, 0.0, 0.0]])
    ids = interpolate(positions, np.array([7, 9]), points, 5.0)
    assert ids.dtype == np.int64 and ids.tolist() == [7, 9]
    phase = interpolate(positions, np.array(["water", "foam"]), points, 5.0)
    assert phase.tolist() == ["water", "foam"]
    flags = interpolate(positions, np.array([True, False]), points, 5.0)
    assert flags.dtype == bool and flags.tolist() == [True, False]


def test_empty_point_set():
    out = interpolate(np.zeros((3, 3)), np.ones((3, 3)), np.zeros((0, 3)), 1.0)
    assert out.shape == (0, 3)
    assert interpolate(np.zeros((3, 3)), np.ones(3), np.zeros((0, 3)), 1.0, method="brute").shape == (0,)


def test_interpolate_attributes_many_at_once(attribute_scene):
    positions, densities, points = attribute_scene
    rng = np.random.default_rng(4)
    data = ParticleData(
        positions, {"velocity": rng.normal(size=(1500, 3)), "density": densities, "id": np.arange(1500)}
    )
    got = interpolate_attributes(data, ["vel", "RHO", "id"], points, 0.1)
    assert list(got) == ["velocity", "density", "id"]
    np.testing.assert_allclose(got["velocity"], interpolate(positions, data.attributes["velocity"], points, 0.1))
    np.testing.assert_allclose(got["density"], interpolate(positions, densities, points, 0.1))
    with pytest.raises(InputError, match=r"no particle attribute 'pressure'.*available: velocity, density, id"):
        interpolate_attributes(data, ["pressure"], points, 0.1)
    with pytest.raises(InputTypeError, match="not a str"):
        interpolate_attributes(data, "velocity", points, 0.1)


# --------------------------------------------------------------------------- names
def test_resolve_attribute_exact_case_and_aliases():
    names = ["id", "density", "velocity"]
    assert resolve_attribute("velocity", names) == "velocity"
    assert resolve_attribute("Velocity", names) == "velocity"
    for alias in ("vel", "v", "V", "velocities"):
        assert resolve_attribute(alias, names) == "velocity"
    assert resolve_attribute("rho", names) == "density"
    assert resolve_attribute("vel", ["Vel", "x"]) == "Vel"
    with pytest.raises(
        InputError, match=r"frame\.bgeo: no particle attribute 'pressure'.*available: id, density, velocity"
    ):
        resolve_attribute("pressure", names, where="frame.bgeo")
    with pytest.raises(InputError, match="ambiguous"):
        resolve_attribute("vel", ["v", "velocity"])
    with pytest.raises(InputTypeError):
        resolve_attribute(3, names)  # type: ignore[arg-type]
    # Houdini's P is the position, never an alias of anything.
    assert all("p" not in group for group in ATTRIBUTE_ALIASES)


def test_default_radius_is_three_feature_voxels():
    s = FluidSurface.from_dense(np.full((8, 8, 8), -0.1), (0.0, 0.0, 0.0), 0.05, band=0.2)
    assert default_radius(s) == pytest.approx(6 * 0.05)
    s.stats["feature_voxel_size"] = 0.1
    assert default_radius(s) == pytest.approx(0.3)


# --------------------------------------------------------------------------- bad input
def test_bad_input_is_refused_with_the_argument_named():
    p = np.zeros((4, 3))
    with pytest.raises(InputError, match="radius"):
        interpolate(p, np.ones(4), p, 0.0)
    with pytest.raises(InputTypeError, match="radius"):
        interpolate(p, np.ones(4), p, "1")  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"values must have shape \(4,\)"):
        interpolate(p, np.ones(5), p, 1.0)
    with pytest.raises(InputError, match="non-finite.*particle 2"):
        interpolate(p, np.array([0.0, 1.0, np.nan, 2.0]), p, 1.0)
    with pytest.raises(InputError, match="densities"):
        interpolate(p, np.ones(4), p, 1.0, densities=np.array([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="method"):
        interpolate(p, np.ones(4), p, 1.0, method="octree")
    with pytest.raises(InputError, match="points"):
        interpolate(p, np.ones(4), np.zeros((3, 2)), 1.0)
