"""Exactness of the analytic training shapes' signed distance functions (training/shapes.py).

The reference is brute force: the distance to a dense parametric sampling of the surface
(scipy cKDTree) with the sign from an independent inside test. With surface samples no
farther than ``cover`` from any surface point, the brute distance ``d`` brackets the exact
one: ``|φ| ≤ d ≤ |φ| + cover``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from training import shapes as S

SETTINGS = settings(max_examples=6, deadline=None, derandomize=True)


# --------------------------------------------------------------------------- parametric surfaces


def _grid_disk(radius: float, s: float) -> np.ndarray:
    """Square grid of spacing ``s`` clipped to a disk, plus its rim: (P, 2)."""
    n = int(math.ceil(radius / s))
    g = np.arange(-n, n + 1) * s
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) <= radius]
    th = np.linspace(0.0, 2 * np.pi, max(8, int(math.ceil(2 * np.pi * radius / s))), endpoint=False)
    return np.concatenate([xy, radius * np.stack([np.cos(th), np.sin(th)], -1)])


def _revolve(rz: np.ndarray, s: float) -> np.ndarray:
    """Surface of revolution about z through the profile points ``rz`` (P, 2) → (Q, 3)."""
    out = []
    for r, z in rz:
        n = max(8, int(math.ceil(2 * np.pi * r / s)))
        th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        out.append(np.stack([r * np.cos(th), r * np.sin(th), np.full(n, z)], -1))
    return np.concatenate(out)


def _cap(radius: float, z: float, s: float) -> np.ndarray:
    xy = _grid_disk(radius, s)
    return np.concatenate([xy, np.full((xy.shape[0], 1), z)], axis=1)


def surface_samples(shape, s: float) -> np.ndarray:
    """Dense samples of ``shape``'s surface, no surface point farther than ``s`` from one."""
    if isinstance(shape, S.Sphere):
        n = int(4 * np.pi * shape.radius**2 / (s * s)) + 100
        i = np.arange(n) + 0.5
        phi = np.arccos(1 - 2 * i / n)
        th = np.pi * (1 + 5**0.5) * i
        d = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], -1)
        return shape.center + shape.radius * d
    if isinstance(shape, S.CappedCylinder):
        r, h = shape.radius, shape.half_height
        z = np.linspace(-h, h, int(math.ceil(2 * h / s)) + 1)
        local = np.concatenate([_revolve(np.stack([np.full_like(z, r), z], -1), s), _cap(r, -h, s), _cap(r, h, s)])
    elif isinstance(shape, S.CappedCone):
        r1, r2, h = shape.r_bottom, shape.r_top, shape.half_height
        slant = math.hypot(r1 - r2, 2 * h)
        t = np.linspace(0.0, 1.0, int(math.ceil(slant / s)) + 1)
        prof = np.stack([r1 + (r2 - r1) * t, -h + 2 * h * t], -1)
        parts = [_revolve(prof, s)]
        parts += [_cap(r1, -h, s)] if r1 > 0 else []
        parts += [_cap(r2, h, s)] if r2 > 0 else []
        local = np.concatenate(parts)
    elif isinstance(shape, S.Torus):
        R, r = shape.major, shape.minor
        v = np.linspace(0.0, 2 * np.pi, int(math.ceil(2 * np.pi * r / s)), endpoint=False)
        local = _revolve(np.stack([R + r * np.cos(v), r * np.sin(v)], -1), s)
    elif isinstance(shape, S.Box):
        h = shape.half_extents
        parts = []
        for ax in range(3):
            u, w = [a for a in range(3) if a != ax]
            gu = np.linspace(-h[u], h[u], int(math.ceil(2 * h[u] / s)) + 1)
            gw = np.linspace(-h[w], h[w], int(math.ceil(2 * h[w] / s)) + 1)
            uu, ww = (a.ravel() for a in np.meshgrid(gu, gw, indexing="ij"))
            for sign in (-1.0, 1.0):
                f = np.empty((uu.size, 3))
                f[:, ax], f[:, u], f[:, w] = sign * h[ax], uu, ww
                parts.append(f)
        local = np.concatenate(parts)
    else:  # pragma: no cover - test helper misuse
        raise TypeError(type(shape))
    return shape.center + local @ shape.rotation.T


def inside(shape, x: np.ndarray) -> np.ndarray:
    """Inside test written independently of the SDF formulas."""
    if isinstance(shape, S.Sphere):
        return np.linalg.norm(x - shape.center, axis=1) < shape.radius
    q = (x - shape.center) @ shape.rotation
    rho = np.hypot(q[:, 0], q[:, 1])
    if isinstance(shape, S.CappedCylinder):
        return (rho < shape.radius) & (np.abs(q[:, 2]) < shape.half_height)
    if isinstance(shape, S.CappedCone):
        h = shape.half_height
        radius_at_z = shape.r_bottom + (shape.r_top - shape.r_bottom) * (q[:, 2] + h) / (2 * h)
        return (np.abs(q[:, 2]) < h) & (rho < radius_at_z)
    if isinstance(shape, S.Torus):
        return (rho - shape.major) ** 2 + q[:, 2] ** 2 < shape.minor**2
    if isinstance(shape, S.Box):
        return np.all(np.abs(q) < shape.half_extents, axis=1)
    raise TypeError(type(shape))  # pragma: no cover


def probe_points(shape, rng: np.random.Generator, m: int = 1500, pad: float = 0.4) -> np.ndarray:
    lo, hi = shape.bounding_box()
    size = hi - lo
    return rng.uniform(lo - pad * size, hi + pad * size, (m, 3))


def make_shape(kind: str, rng: np.random.Generator):
    """A random shape of unit-ish size (random_shape at Δx = 0.1 plus the extra Box)."""
    if kind == "box":
        return S.Box(rng.normal(size=3), Rotation.random(rng=rng).as_matrix(), rng.uniform(0.2, 1.2, 3))
    return S.random_shape(kind, rng, 0.1, 1.0)


ALL_KINDS = (*S.SHAPE_KINDS, "box")


def _spacing(shape) -> float:
    lo, hi = shape.bounding_box()
    return float(np.linalg.norm(hi - lo)) / 250.0


# --------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("kind", ALL_KINDS)
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_sdf_matches_brute_force_distance_and_sign(kind, seed):
    rng = np.random.default_rng(seed)
    shape = make_shape(kind, rng)
    s = _spacing(shape)
    tree = cKDTree(surface_samples(shape, s))
    x = probe_points(shape, rng)
    phi = shape.sdf(x)
    d_brute = tree.query(x)[0]
    # Exact distance is a lower bound of the sampled one and at most `cover` below it.
    assert np.all(np.abs(phi) <= d_brute + 1e-9), np.max(np.abs(phi) - d_brute)
    assert np.all(d_brute <= np.abs(phi) + s), np.max(d_brute - np.abs(phi))
    clear = np.abs(phi) > 1e-9
    np.testing.assert_array_equal(phi[clear] < 0, inside(shape, x[clear]))


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_sdf_vanishes_on_parametric_surface(kind):
    rng = np.random.default_rng(11)
    for _ in range(3):
        shape = make_shape(kind, rng)
        y = surface_samples(shape, _spacing(shape) * 4)
        scale = float(np.abs(y).max())
        np.testing.assert_allclose(shape.sdf(y), 0.0, atol=1e-12 * scale + 1e-13)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_gradient_has_unit_norm(kind):
    # An exact SDF has |∇φ| = 1 wherever it is differentiable, i.e. off the medial axis
    # (and, for the torus, its symmetry axis) — sets of measure zero that random points
    # come within the 1e-6 stencil of with probability ~1e-5; the seed is fixed.
    rng = np.random.default_rng(5)
    eps = 1e-6
    for _ in range(3):
        shape = make_shape(kind, rng)
        x = probe_points(shape, rng, m=800)
        grad = np.empty_like(x)
        for a in range(3):
            e = np.zeros(3)
            e[a] = eps
            grad[:, a] = (shape.sdf(x + e) - shape.sdf(x - e)) / (2 * eps)
        np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=2e-5)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_bounding_box_is_tight(kind):
    rng = np.random.default_rng(7)
    for _ in range(4):
        shape = make_shape(kind, rng)
        s = _spacing(shape)
        y = surface_samples(shape, s)
        lo, hi = shape.bounding_box()
        assert np.all(y >= lo - 1e-12) and np.all(y <= hi + 1e-12)
        # The extreme surface points are within one sampling step of the box faces.
        np.testing.assert_allclose(y.min(axis=0), lo, atol=s)
        np.testing.assert_allclose(y.max(axis=0), hi, atol=s)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_volume_matches_monte_carlo(kind):
    rng = np.random.default_rng(8)
    shape = make_shape(kind, rng)
    lo, hi = shape.bounding_box()
    x = rng.uniform(lo, hi, (200_000, 3))
    frac = float(np.mean(shape.sdf(x) < 0))
    mc = frac * float(np.prod(hi - lo))
    # Binomial standard error of the fraction, 5 sigma.
    tol = 5 * math.sqrt(frac * (1 - frac) / x.shape[0]) * float(np.prod(hi - lo))
    assert abs(shape.volume() - mc) < tol


# --------------------------------------------------------------------------- erosion and shells


def _shape_and_depth(kind: str, seed: int, frac: float) -> tuple[np.random.Generator, S.Shape, float]:
    """A random shape of ``kind`` (from ``seed``), the generator after it, and the depth
    ``frac`` of half its bounding box's smallest side."""
    rng = np.random.default_rng(seed)
    shape = make_shape(kind, rng)
    lo, hi = shape.bounding_box()
    return rng, shape, frac * 0.5 * float((hi - lo).min())


@pytest.mark.parametrize("kind", ALL_KINDS)
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), frac=st.floats(0.05, 0.6))
def test_eroded_is_the_sublevel_set(kind, seed, frac):
    rng, shape, delta = _shape_and_depth(kind, seed, frac)
    inner = shape.eroded(delta)
    x = probe_points(shape, rng, m=3000, pad=0.0)
    phi = shape.sdf(x)
    if inner is None:
        assert np.all(phi > -delta)
        return
    assert type(inner) is type(shape)
    clear = np.abs(phi + delta) > 1e-9
    np.testing.assert_array_equal(inner.sdf(x)[clear] <= 0, (phi <= -delta)[clear])


def test_eroded_pointed_cone_apex_inside_slab():
    # r_top = 0: the eroded cone's apex lies below the eroded top cap, so it is cut there.
    cone = S.CappedCone([0, 0, 0], np.eye(3), 2.0, 0.0, 1.5)
    inner = cone.eroded(0.3)
    assert inner.r_top == 0.0 and inner.half_height < 1.5 - 0.3
    x = np.random.default_rng(0).uniform(-2, 2, (20_000, 3))
    np.testing.assert_array_equal(inner.sdf(x) <= 0, cone.sdf(x) <= -0.3)


@pytest.mark.parametrize("kind", ALL_KINDS)
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), frac=st.floats(0.1, 0.5))
def test_shell_sdf_is_exact(kind, seed, frac):
    rng, shape, delta = _shape_and_depth(kind, seed, frac)
    shell = S.Shell(shape, delta)
    s = _spacing(shape)
    samples = [surface_samples(shape, s)]
    if shell.inner is not None:
        samples.append(surface_samples(shell.inner, s))
    tree = cKDTree(np.concatenate(samples))
    x = probe_points(shape, rng, m=1500, pad=0.1)
    phi = shell.sdf(x)
    d_brute = tree.query(x)[0]
    assert np.all(np.abs(phi) <= d_brute + 1e-9)
    assert np.all(d_brute <= np.abs(phi) + s)
    inside_shell = inside(shape, x)
    if shell.inner is not None:
        inside_shell &= ~inside(shell.inner, x)
    clear = np.abs(phi) > 1e-9
    np.testing.assert_array_equal(phi[clear] < 0, inside_shell[clear])


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_shell_agrees_with_spec_formula(kind):
    # docs/method.md §9's max(φ, −φ − δ) has the same zero set and sign; its values are equal for
    # smooth bodies and never exceed the exact distance in magnitude (a lower bound).
    rng = np.random.default_rng(3)
    shape = make_shape(kind, rng)
    lo, hi = shape.bounding_box()
    delta = 0.2 * float((hi - lo).min())
    exact, formula = S.Shell(shape, delta), S.Shell(shape, delta, exact=False)
    x = probe_points(shape, rng, m=5000, pad=0.1)
    a, b = exact.sdf(x), formula.sdf(x)
    np.testing.assert_array_equal(a < 0, b < 0)
    assert np.all(np.abs(b) <= np.abs(a) + 1e-12)
    if kind in ("sphere", "torus"):
        np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a[a > 0][b[a > 0] > 0], b[a > 0][b[a > 0] > 0])  # outside: both φ


def test_shell_volume_and_empty_erosion():
    sphere = S.Sphere([0, 0, 0], 1.0)
    assert S.Shell(sphere, 0.25).volume() == pytest.approx(4 / 3 * np.pi * (1 - 0.75**3))
    whole = S.Shell(sphere, 1.5)  # nothing is left after erosion: the shell is the ball
    assert whole.inner is None
    x = np.random.default_rng(0).normal(size=(100, 3))
    np.testing.assert_array_equal(whole.sdf(x), sphere.sdf(x))


# --------------------------------------------------------------------------- inverted, isolated


def test_inverted_sdf_and_wall_distance():
    shape = S.Torus([0.3, 0.1, -0.2], Rotation.random(rng=np.random.default_rng(1)).as_matrix(), 1.0, 0.3)
    inv = S.Inverted.around(shape, 0.5)
    lo, hi = inv.bounding_box()
    np.testing.assert_allclose(lo, shape.bounding_box()[0] - 0.5)
    x = np.random.default_rng(2).uniform(lo - 0.5, hi + 0.5, (4000, 3))
    np.testing.assert_array_equal(inv.sdf(x), -shape.sdf(x))
    # Inside the box, the wall distance is the depth inside the box as a solid.
    box = S.Box(0.5 * (lo + hi), np.eye(3), 0.5 * (hi - lo))
    wd = inv.wall_distance(x)
    ins = np.all((x > lo) & (x < hi), axis=1)
    np.testing.assert_allclose(wd[ins], -box.sdf(x[ins]), atol=1e-12)
    assert np.all(wd[~ins] <= 0)


def test_isolated_particles_union_of_spheres():
    rng = np.random.default_rng(4)
    c = np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 2.5, 1.0]])
    body = S.IsolatedParticles(c, 1.0)
    x = rng.uniform(-3, 5, (3000, 3))
    brute = (np.linalg.norm(x[:, None, :] - c[None], axis=-1) - 1.0).min(axis=1)
    np.testing.assert_allclose(body.sdf(x), brute, atol=1e-12)
    np.testing.assert_allclose(body.bounding_box()[0], c.min(0) - 1.0)
    np.testing.assert_allclose(body.bounding_box()[1], c.max(0) + 1.0)
    with pytest.raises(ValueError, match="overlap"):
        S.IsolatedParticles([[0, 0, 0], [1.5, 0, 0]], 1.0)


# --------------------------------------------------------------------------- random shapes and validation


@pytest.mark.parametrize("kind", S.SHAPE_KINDS)
def test_random_shape_parameters_and_determinism(kind):
    dx = 0.02
    a = [S.random_shape(kind, np.random.default_rng(9), dx) for _ in range(2)]
    assert repr(a[0]) == repr(a[1])
    rng = np.random.default_rng(10)
    ranges = S.PARAM_RANGES[kind]
    for _ in range(50):
        sh = S.random_shape(kind, rng, dx, extent=10 * dx)
        assert np.all((sh.center >= 0) & (sh.center < 10 * dx))
        if kind == "sphere":
            assert ranges["radius"][0] <= sh.radius / dx <= ranges["radius"][1]
        elif kind == "capped_cylinder":
            assert ranges["radius"][0] <= sh.radius / dx <= ranges["radius"][1]
            assert ranges["half_height"][0] <= sh.half_height / dx <= ranges["half_height"][1]
        elif kind == "capped_cone":
            assert ranges["r_bottom"][0] <= sh.r_bottom / dx <= ranges["r_bottom"][1]
            assert 0.0 <= sh.r_top <= ranges["top_fraction"][1] * sh.r_bottom
        else:
            assert ranges["major"][0] <= sh.major / dx <= ranges["major"][1]
            assert ranges["minor"][0] <= sh.minor / dx <= ranges["minor"][1]
            assert sh.major - sh.minor >= 1.5 * dx * (1 - 1e-12)


def test_random_shape_subcell_offset_and_rotation_are_uniform():
    from scipy.stats import kstest

    rng = np.random.default_rng(12)
    bodies = [S.random_shape("capped_cylinder", rng, 0.5) for _ in range(400)]
    offsets = np.array([b.center for b in bodies]) / 0.5  # extent None: one cell
    assert np.all((offsets >= 0) & (offsets < 1))
    for a in range(3):
        assert kstest(offsets[:, a], "uniform").pvalue > 1e-3
    # A uniformly random axis has uniformly distributed z component on [-1, 1].
    axes = np.array([b.axis for b in bodies])
    assert kstest(axes[:, 2], "uniform", args=(-1, 2)).pvalue > 1e-3


def test_validation_messages():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown shape kind"):
        S.random_shape("cube", rng, 1.0)
    with pytest.raises(ValueError, match="dx must be"):
        S.random_shape("sphere", rng, -1.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        S.random_shape("sphere", rng, 1.0, ranges={"minor": (1, 2)})
    with pytest.raises(ValueError, match="orthonormal"):
        S.CappedCylinder([0, 0, 0], 2 * np.eye(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="reflection"):
        S.Torus([0, 0, 0], -np.eye(3), 2.0, 1.0)
    with pytest.raises(ValueError, match="minor < major"):
        S.Torus([0, 0, 0], np.eye(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="both 0"):
        S.CappedCone([0, 0, 0], np.eye(3), 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"shape \(M, 3\)"):
        S.Sphere([0, 0, 0], 1.0).sdf(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="box_hi must exceed"):
        S.Inverted(S.Sphere([0, 0, 0], 1.0), [0, 0, 0], [1, 0, 1])
    with pytest.raises(ValueError, match="delta must be"):
        S.Shell(S.Sphere([0, 0, 0], 1.0), 0.0)
