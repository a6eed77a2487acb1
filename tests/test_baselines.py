"""The baseline reconstruction methods: spheres, brute-force references, PCA of a disc."""

from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest

from o3d_fluidsurf.baselines import METHODS
from o3d_fluidsurf.baselines._common import cubic_spline, flat_level_scale, neighbor_pairs
from o3d_fluidsurf.baselines.anisotropic import SIGMA_FULL, kernel_matrices
from o3d_fluidsurf.errors import InputError

HAVE_SPLASHSURF = importlib.util.find_spec("pysplashsurf") is not None
needs_splashsurf = pytest.mark.skipif(not HAVE_SPLASHSURF, reason="pysplashsurf (extra 'baselines') is not installed")

BASELINES = ["zhu_bridson", "yu_turk", "pahi", "splashsurf", "splashsurf_smoothed"]
H = 0.02  # node spacing; Δx = 2h
DP = ((2 * H) ** 3 / 2) ** (1 / 3)  # 2 particles per Δx cell
RADIUS = 0.3
CENTRE = np.array([0.0137, -0.0211, 0.0093])  # off the grid's symmetry


def _param(name: str):
    marks = [needs_splashsurf] if name.startswith("splashsurf") else []
    return pytest.param(name, marks=marks, id=name)


def jittered_ball(radius: float, dp: float, centre=CENTRE, seed: int = 0) -> np.ndarray:
    """Jittered lattice (±Δp/4) filling a ball of ``radius``: the particles' volume
    ``Δp³`` each fills the ball, so the outermost centres sit ``Δp/2`` inside it."""
    rng = np.random.default_rng(seed)
    g = np.arange(-radius - dp, radius + dp, dp)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    p = p + rng.uniform(-0.25, 0.25, p.shape) * dp
    return p[np.linalg.norm(p, axis=1) < radius - 0.5 * dp] + centre


@pytest.fixture(scope="module")
def ball_points() -> np.ndarray:
    return jittered_ball(RADIUS, DP)


@pytest.fixture(scope="module")
def surfaces(ball_points):
    return {}


def _surface(surfaces, ball_points, name):
    if name not in surfaces:
        surfaces[name] = METHODS[name](ball_points, voxel_size=H, particle_spacing=DP)
    return surfaces[name]


def _random_nodes(n: int, lo: float, hi: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.rint(rng.uniform(lo, hi, (n, 3)) / H) * H


# ------------------------------------------------------------------ spheres
@pytest.mark.parametrize("name", [_param(n) for n in BASELINES])
def test_sphere_inside_outside_and_mesh(name, ball_points, surfaces):
    s = _surface(surfaces, ball_points, name)
    assert s.voxel_size == H
    assert s.band == pytest.approx(8 * H)
    assert np.all(s.origin_index % 8 == 0)
    phi = s.sample(np.array([CENTRE, CENTRE + [RADIUS + 4 * DP, 0, 0], CENTRE + [0, 0, 2.0]]))
    assert phi[0] < -0.5 * DP  # clearly inside
    assert phi[1] > 0.0
    assert phi[2] == pytest.approx(s.band)
    mesh = s.to_mesh()
    assert mesh.is_watertight()
    r = np.linalg.norm(np.asarray(mesh.vertices) - CENTRE, axis=1)
    # Every method sits its surface at its own offset (Zhu–Bridson ≈ +0.1 Δp, the
    # anisotropic kernels and splashsurf shrink by ≈ 0.5–0.9 Δp at this resolution);
    # 1.5 Δp catches a wrong scale or sign, and a bumpy or lopsided surface fails the RMS.
    assert abs(r.mean() - RADIUS) < 1.5 * DP, (name, (r.mean() - RADIUS) / DP)
    assert r.std() < 0.3 * DP, (name, r.std() / DP)


def test_inputs_are_checked(ball_points):
    with pytest.raises(InputError):
        METHODS["zhu_bridson"](ball_points, voxel_size=-1.0, particle_spacing=DP)
    with pytest.raises(InputError):
        METHODS["yu_turk"](ball_points, voxel_size=H, particle_spacing=0.0)
    with pytest.raises(InputError):
        METHODS["pahi"](ball_points, voxel_size=H, particle_spacing=DP, band=0.5)
    with pytest.raises(InputError):
        METHODS["zhu_bridson"](np.zeros((3, 2)), voxel_size=H, particle_spacing=DP)
    with pytest.raises(TypeError):
        METHODS["zhu_bridson"](ball_points, voxel_size=H, particle_spacing=DP, no_such_option=1)


def test_translation_by_whole_blocks_translates_phi(ball_points):
    shift = np.array([3, -2, 5]) * 8 * H
    a = METHODS["zhu_bridson"](ball_points, voxel_size=H, particle_spacing=DP)
    b = METHODS["zhu_bridson"](ball_points + shift, voxel_size=H, particle_spacing=DP)
    q = _random_nodes(500, -0.4, 0.4)
    np.testing.assert_allclose(b.sample(q + shift), a.sample(q), atol=1e-6 * H)


# ------------------------------------------------- brute-force references
def _zb_reference(p, nodes, r, big_r, band):
    """Zhu & Bridson's φ straight from the formula, all particles against all nodes."""
    d2 = ((nodes[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    w = np.maximum(0.0, 1.0 - d2 / big_r**2) ** 3
    sw = w.sum(1)
    xbar = (w[:, :, None] * p[None]).sum(1) / np.maximum(sw, 1e-300)[:, None]
    phi = np.where(sw > 0, np.linalg.norm(nodes - xbar, axis=1) - r, band)
    return np.clip(phi, -band, band)


def test_zhu_bridson_matches_brute_force(ball_points, surfaces):
    s = _surface(surfaces, ball_points, "zhu_bridson")
    q = _random_nodes(400, -0.4, 0.4)
    ref = _zb_reference(ball_points, q, DP, 2 * DP, s.band)
    np.testing.assert_allclose(s.sample(q), ref, atol=1e-6 * H)
    assert (ref < s.band).sum() > 100 and (ref == s.band).sum() > 20  # both kinds were tested


def _kernels_reference(p, hs, power, lam=0.9, k_r=4.0, k_n=0.5, n_eps=25):
    """Yu & Turk's per-particle quantities, one particle at a time, all distances brute force."""
    r = 2 * hs
    n = len(p)
    out = {k: [] for k in ("centres", "g", "det", "volume", "stretch")}
    for i in range(n):
        d = np.linalg.norm(p - p[i], axis=1)
        nb = d < r
        w = 1 - (d[nb] / r) ** 3
        xw = (w[:, None] * p[nb]).sum(0) / w.sum()
        out["centres"].append((1 - lam) * p[i] + lam * xw)
        e = p[nb] - xw
        c = (w[:, None, None] * e[:, :, None] * e[:, None, :]).sum(0) / w.sum()
        sig, rot = np.linalg.eigh(c)
        sig, rot = sig[::-1], rot[:, ::-1]
        sig_t = np.maximum(sig, sig[0] / k_r)
        s = (sig_t / (SIGMA_FULL * r * r)) ** power
        if nb.sum() - 1 < n_eps:
            s = np.full(3, k_n)
        g = rot @ np.diag(1 / (hs * s)) @ rot.T
        out["g"].append(g)
        out["det"].append(np.linalg.det(g))
        out["stretch"].append(s)
        q = d[nb] / hs
        ws = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0)) / (np.pi * hs**3)
        out["volume"].append(1 / ws.sum())
    return {k: np.array(v) for k, v in out.items()}


def _aniso_field_reference(ref, nodes):
    f = np.zeros(len(nodes))
    for c, g, det, vol in zip(ref["centres"], ref["g"], ref["det"], ref["volume"]):
        q = np.linalg.norm((nodes - c) @ g.T, axis=1)
        m4 = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0))
        f += vol * det * m4 / np.pi
    return f


@pytest.mark.parametrize("name,power", [("yu_turk", 1.0), ("pahi", 0.5)])
def test_anisotropic_matches_brute_force(name, power, ball_points, surfaces):
    sub = ball_points[
        np.linalg.norm(ball_points - CENTRE - [RADIUS, 0, 0], axis=1) < 0.12
    ]  # a cap: surface and interior
    hs = 1.25 * DP
    kp = kernel_matrices(sub, hs, variant=name)
    ref = _kernels_reference(sub, hs, power)
    np.testing.assert_allclose(kp["centres"], ref["centres"], atol=1e-12)
    np.testing.assert_allclose(kp["g"], ref["g"], rtol=1e-7, atol=1e-7 / hs)
    np.testing.assert_allclose(kp["det"], ref["det"], rtol=1e-7)
    np.testing.assert_allclose(kp["volume"], ref["volume"], rtol=1e-10)
    assert (kp["neighbours"] < 25).any() and (kp["neighbours"] >= 25).any()  # both kernel kinds occur
    s = METHODS[name](sub, voxel_size=H, particle_spacing=DP)
    q = np.rint((_random_nodes(300, -0.1, 0.1) + CENTRE + [RADIUS, 0, 0]) / H) * H
    f = _aniso_field_reference(ref, q)
    want = np.clip(np.where(f > 0, (0.5 - f) * s.stats["scale"], s.band), -s.band, s.band)
    np.testing.assert_allclose(s.sample(q), want, atol=1e-5 * H)
    assert (f > 0.5).sum() > 20 and (f < 0.5).sum() > 20


def test_neighbor_pairs_kdtree_matches_brute(ball_points):
    sub = ball_points[:400]
    a = neighbor_pairs(sub, 2.5 * DP)
    b = neighbor_pairs(sub, 2.5 * DP, method="brute")
    ka = np.sort(a[0] * 1000 + a[1])
    kb = np.sort(b[0] * 1000 + b[1])
    np.testing.assert_array_equal(ka, kb)
    # the compiled cell-list sums are the pair-list sums
    cells = kernel_matrices(sub, 1.25 * DP)
    pairs = kernel_matrices(sub, 1.25 * DP, neighbor_method="kdtree")
    for key in ("centres", "g", "det", "volume", "neighbours"):
        np.testing.assert_allclose(cells[key], pairs[key], rtol=1e-9, atol=1e-9 * np.abs(pairs[key]).max())


def test_flat_level_scale_of_the_cubic_spline():
    # a unit-integral kernel: c(0) = 1/2, so iso 0.5 lies on the plane, and the slope
    # there is ∫ W over the plane = 2π ∫ W r dr
    hs = 0.3
    z, scale = flat_level_scale(lambda r: cubic_spline(r / hs) / (np.pi * hs**3), 2 * hs, 0.5)
    assert abs(z) < 1e-3 * hs
    rr = np.linspace(0, 2 * hs, 200001)
    slope = 2 * np.pi * np.trapz(cubic_spline(rr / hs) / (np.pi * hs**3) * rr, rr)
    assert scale == pytest.approx(1 / slope, rel=1e-4)
    z6, _ = flat_level_scale(lambda r: cubic_spline(r / hs) / (np.pi * hs**3), 2 * hs, 0.6)
    assert z6 < 0  # a higher level lies inside the fluid
    with pytest.raises(InputError):
        flat_level_scale(lambda r: cubic_spline(r), 2.0, 1.5)


# ------------------------------------------------------------- flat disc
def _disc(spacing: float, radius: float, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = np.arange(-radius, radius + spacing, spacing)
    p = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    p = p + rng.uniform(-0.2, 0.2, p.shape) * spacing
    p = p[np.linalg.norm(p, axis=1) < radius]
    return np.column_stack([p, np.zeros(len(p))])


def test_disc_pca_and_smoothed_centres():
    hs = 1.0
    p = _disc(0.4, 6.0)  # ~120 neighbours within 2 h_s in the plane
    yt = kernel_matrices(p, hs, variant="yu_turk")
    pa = kernel_matrices(p, hs, variant="pahi")
    inner = np.linalg.norm(p, axis=1) < 3.0
    # one vanishing eigenvalue, along the disc's normal
    assert np.all(yt["sigma"][inner, 2] < 1e-12)
    assert np.all(yt["sigma"][inner, 1] > 0.1 * (SIGMA_FULL * 4 * hs**2))
    np.testing.assert_allclose(np.abs(yt["axes"][inner, 2, 2]), 1.0, atol=1e-9)
    # clamped: the normal stretch is the largest over k_r (Yu & Turk) or over √k_r (Pahi)
    np.testing.assert_allclose(yt["stretch"][inner, 2], yt["stretch"][inner, 0] / 4.0, rtol=1e-9)
    np.testing.assert_allclose(pa["stretch"][inner, 2], pa["stretch"][inner, 0] / 2.0, rtol=1e-9)
    # Pahi's stretch is the square root of Yu & Turk's (both in units of σ_full)
    np.testing.assert_allclose(pa["stretch"][inner], np.sqrt(yt["stretch"][inner]), rtol=1e-12)
    # so its kernel is thicker across the sheet: G's normal component is smaller
    assert np.all(pa["g"][inner, 2, 2] < yt["g"][inner, 2, 2])
    # Laplacian smoothing keeps the centres in the plane and pulls the rim inwards
    assert np.abs(yt["centres"][:, 2]).max() < 1e-12
    rim = np.linalg.norm(p, axis=1) > 5.6
    assert np.all(np.linalg.norm(yt["centres"][rim], axis=1) < np.linalg.norm(p[rim], axis=1))
    np.testing.assert_allclose(yt["centres"], pa["centres"])  # the centres do not depend on the variant


def test_isolated_particles_get_isotropic_kernels():
    p = np.array([[0.0, 0, 0], [5.0, 0, 0], [0, 7.0, 0]])
    kp = kernel_matrices(p, 1.0)
    np.testing.assert_allclose(kp["stretch"], 0.5)
    np.testing.assert_allclose(kp["g"], np.broadcast_to(np.eye(3) * 2.0, (3, 3, 3)))
    np.testing.assert_allclose(kp["centres"], p)
    s = METHODS["yu_turk"](p * 0.01, voxel_size=0.002, particle_spacing=0.01)
    assert s.sample(p[:1] * 0.01)[0] < 0 and len(s.grid) > 0


# -------------------------------------------------------------- splashsurf
#: pysplashsurf's parameters of the splashsurf baselines at this test's scale: particle radius
#: DP/2, kernel 2 radii, marching-cubes cell H, iso 0.6.
_SPLASHSURF_SETTINGS = {
    "particle_radius": DP / 2,
    "smoothing_length": 2.0,
    "cube_size": H / (DP / 2),
    "iso_surface_threshold": 0.6,
}


@needs_splashsurf
def test_splashsurf_field_is_splashsurfs(ball_points, surfaces):
    import pysplashsurf as ps

    s = _surface(surfaces, ball_points, "splashsurf")
    r = DP / 2
    rec = ps.reconstruct_surface(ball_points, **_SPLASHSURF_SETTINGS, global_neighborhood_list=True)
    # splashsurf's own marching-cubes vertices lie on our zero level (same grid, same field)
    v = np.asarray(rec.mesh.vertices)
    assert np.abs(s.sample(v)).max() < 1e-4 * H
    # and our compiled colour field is splashsurf's SPH interpolation at random nodes
    interp = ps.SphInterpolator(ball_points, rec.particle_densities, (2 * r) ** 3 * 1000.0, 4 * r)
    q = _random_nodes(400, -0.4, 0.4)
    c = interp.interpolate_quantity(np.ones(len(ball_points)), q)
    want = np.clip(np.where(c > 0, (0.6 - c) * s.stats["scale"], s.band), -s.band, s.band)
    np.testing.assert_allclose(s.sample(q), want, atol=1e-5 * H)


@needs_splashsurf
def test_splashsurf_smoothed_is_the_distance_to_its_mesh(ball_points, surfaces):
    import pysplashsurf as ps
    from references import mesh_distance_reference

    s = _surface(surfaces, ball_points, "splashsurf_smoothed")
    mesh, _ = ps.reconstruction_pipeline(
        ball_points,
        **_SPLASHSURF_SETTINGS,
        mesh_cleanup=True,
        mesh_smoothing_weights=True,
        mesh_smoothing_iters=25,
    )
    v = np.asarray(mesh.mesh.vertices)
    t = np.asarray(mesh.mesh.triangles)
    q = _random_nodes(3000, -0.4, 0.4)
    ref = mesh_distance_reference(v, t, q)
    got = s.sample(q)
    near = np.abs(ref) < 3 * H
    assert near.sum() > 50
    np.testing.assert_allclose(got[near], ref[near], atol=1e-5 * H)
    assert np.all(np.sign(got) == np.sign(ref))
    # smoothing changed the surface (else this variant would measure nothing new)
    raw = _surface(surfaces, ball_points, "splashsurf")
    assert np.abs(raw.sample(v)).max() > 0.05 * H


# ------------------------------------------------------------------ timing
@pytest.mark.slow
@pytest.mark.parametrize("name", [_param(n) for n in BASELINES])
def test_timing_20k_particles_at_h_1_200(name):
    h = 1 / 200
    dp = ((2 * h) ** 3 / 2) ** (1 / 3)
    p = jittered_ball(0.134, dp)  # ~18K particles
    METHODS[name](p[:300], voxel_size=h, particle_spacing=dp)  # compile
    t = time.perf_counter()
    s = METHODS[name](p, voxel_size=h, particle_spacing=dp)
    dt = time.perf_counter() - t
    print(f"{name}: {len(p)} particles, {dt:.2f} s, {len(s.grid)} blocks")
    assert dt < 30.0


def test_point_triangle_distance_handles_degenerate_triangles():
    # smoothed meshes can hold zero-area triangles (collinear or repeated vertices);
    # the distance is then the distance to the segment they span
    from o3d_fluidsurf.kernels.mesh_distance import point_triangle_d2 as _point_triangle_d2

    rng = np.random.default_rng(5)
    a, b = rng.normal(size=3), rng.normal(size=3)
    tris = [(a, b, 0.5 * (a + b)), (a, a, b), (a, a, a)]
    for p in rng.normal(size=(50, 3)) * 2:
        for t in tris:
            got = _point_triangle_d2(*p, *t[0], *t[1], *t[2])
            s = np.linspace(0, 1, 20001)[:, None]
            seg = np.concatenate([t[0] + s * (t[1] - t[0]), t[1] + s * (t[2] - t[1]), t[2] + s * (t[0] - t[2])])
            ref = ((seg - p) ** 2).sum(axis=1).min()
            assert np.isfinite(got) and abs(got - ref) < 1e-6
    # and a proper triangle still matches a dense sample of its surface
    t = rng.normal(size=(3, 3))
    uv = rng.uniform(size=(200000, 2))
    uv = np.where(uv.sum(axis=1, keepdims=True) > 1, 1 - uv, uv)
    pts = t[0] + uv[:, :1] * (t[1] - t[0]) + uv[:, 1:] * (t[2] - t[0])
    for p in rng.normal(size=(20, 3)) * 2:
        ref = ((pts - p) ** 2).sum(axis=1).min()
        assert abs(_point_triangle_d2(*p, *t[0], *t[1], *t[2]) - ref) < 1e-2 * max(ref, 1e-3) + 1e-4
