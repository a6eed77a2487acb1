"""v2 training data (issue #16): deformed bodies, thin sheets and filaments, sparse configurations."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from training import deform as D
from training import sampling as P
from training import shapes as S
from training import sparse as SP
from training import thin as T
from training.dataset import V2_STRATEGIES, _body_v2, generate, generate_shard, load_spec, load_split

ROOT = Path(__file__).resolve().parents[1]
TINY_V2 = ROOT / "data_specs" / "tiny_v2.yaml"
SMALL = {
    "sphere": {"radius": (3.0, 8.0)},
    "capped_cylinder": {"radius": (3.0, 6.0), "half_height": (3.0, 6.0)},
    "capped_cone": {"r_bottom": (3.0, 8.0), "half_height": (3.0, 6.0)},
    "torus": {"major": (4.0, 8.0), "minor": (1.5, 3.0)},
}


def _near_surface(body: S.Shape, rng: np.random.Generator, n: int, band: float = 4.0) -> np.ndarray:
    lo, hi = body.bounding_box()
    x = rng.uniform(lo - band, hi + band, (40 * n, 3))
    return x[np.abs(body.sdf(x)) < band][:n]


# --------------------------------------------------------------------------- mesh target


@pytest.mark.parametrize("kind", S.SHAPE_KINDS)
@pytest.mark.parametrize("shell", [False, True])
def test_mesh_sdf_equals_analytic_under_rigid_motion(kind, shell):
    rng = np.random.default_rng(17)
    for _ in range(2):
        body = S.random_shape(kind, rng, 1.0, ranges=SMALL[kind])
        if shell:
            body = S.Shell(body, float(rng.uniform(0.5, 3.0)))
        fmap = D.RigidMap(Rotation.random(rng=rng).as_matrix(), rng.uniform(-20, 20, 3))
        moved = D.DeformedBody(body, fmap)
        x = _near_surface(body, rng, 4000)
        err = np.abs(moved.sdf(fmap.forward(x)) - body.sdf(x))
        assert err.max() < 0.01, (body, err.max())  # Δx = 1


def test_surface_mesh_is_closed_and_pointed_cone_has_an_apex():
    cone = S.CappedCone([0.3, 0.1, 0.2], np.eye(3), 4.0, 0.0, 5.0)
    v, f = D.surface_mesh(cone)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # every edge shared by two triangles: watertight
    assert np.min(np.linalg.norm(v - [0.3, 0.1, 5.2], axis=1)) < 1e-12
    assert np.abs(cone.sdf(v)).max() < 1e-9  # vertices on the analytic surface


def test_random_affine_is_volume_preserving_with_bounded_stretch():
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = D.random_affine(rng, rng.normal(size=3), (1.0, 4.0))
        s = np.linalg.svd(m.matrix, compute_uv=False)
        assert np.linalg.det(m.matrix) == pytest.approx(1.0, abs=1e-12)
        assert 1.0 <= s.max() / s.min() <= 4.0 + 1e-9
        x = rng.normal(size=(5, 3))
        np.testing.assert_allclose(m.inverse(m.forward(x)), x, atol=1e-12)
    m = D.random_affine(rng, np.zeros(3), (4.0, 4.0))
    s = np.linalg.svd(m.matrix, compute_uv=False)
    assert s.max() / s.min() == pytest.approx(4.0)


def test_fourier_flow_is_divergence_free_volume_preserving_and_invertible():
    rng = np.random.default_rng(3)
    flow = D.random_flow(rng, (3, 3), (16.0, 48.0), (1.4, 1.4))
    x = rng.uniform(-20, 20, (200, 3))
    h = 1e-4
    eye = np.eye(3)
    div = sum((flow.velocity(x + h * eye[i]) - flow.velocity(x - h * eye[i]))[:, i] / (2 * h) for i in range(3))
    assert np.abs(div).max() < 1e-8
    jac = np.stack([(flow.forward(x + h * eye[i]) - flow.forward(x - h * eye[i])) / (2 * h) for i in range(3)], -1)
    assert np.abs(np.linalg.det(jac) - 1.0).max() < 1e-5
    s = np.linalg.svd(jac, compute_uv=False)
    assert s.max() <= flow.stretch_bound() + 1e-6 and s.min() >= 1.0 / flow.stretch_bound() - 1e-6
    assert s.max() / s.min() > 1.3  # it does deform
    np.testing.assert_allclose(flow.inverse(flow.forward(x)), x, atol=1e-6)


def test_deformed_sdf_converges_with_the_mesh_and_is_a_distance():
    rng = np.random.default_rng(4)
    body = S.random_shape("torus", rng, 1.0, ranges=SMALL["torus"])
    flow = D.random_flow(rng, (3, 3), (16.0, 16.0), (1.4, 1.4))
    coarse = D.DeformedBody(body, flow)
    fine = D.DeformedBody(body, flow, edge=0.1, tol=0.0005)
    y = flow.forward(_near_surface(body, rng, 3000, 3.0))
    a, b = coarse.sdf(y), fine.sdf(y)
    assert np.abs(a - b).max() < 0.01
    # the sign is the pre-image's; the magnitude a distance: |∇φ| = 1 off the medial axis
    g = np.stack([(coarse.sdf(y + 1e-3 * e) - coarse.sdf(y - 1e-3 * e)) / 2e-3 for e in np.eye(3)], -1)
    assert np.median(np.linalg.norm(g, axis=1)) == pytest.approx(1.0, abs=0.01)
    assert np.all(coarse.band(y[np.abs(a) <= 2.0], 2.0))


# --------------------------------------------------------------------------- particles of the v2 bodies


def _spec_with(name: str):
    from dataclasses import replace

    spec = load_spec(TINY_V2)
    return replace(spec, strategies={name: spec.strategies[name]}, isolated={**spec.isolated, "fraction": 0.0})


def test_deformed_particles_keep_the_gap_in_the_deformed_frame():
    spec = _spec_with("deformed")
    rng = np.random.default_rng(8)
    tags = set()
    for _ in range(4):
        p, body, valid, tag = _body_v2(spec, rng)
        tags.add(tag.split("/")[1])
        assert isinstance(body, D.DeformedBody) and valid is None
        if p.shape[0]:
            assert body.sdf(p).max() < -P.GAP_CELLS + 1e-5
    assert len(tags) >= 1


def test_affine_deformation_keeps_the_particle_density():
    rng = np.random.default_rng(9)
    ball = S.Sphere(rng.random(3), 9.0)
    x = P.sample_particles(ball, 1.0, 2.0, rng, gap=0.0, method="tiled")
    fmap = D.random_affine(rng, ball.center, (4.0, 4.0))
    y = fmap.forward(x)
    # the image is an ellipsoid of the same volume; count deep inside it (no boundary layer)
    inner = fmap.forward(x[ball.sdf(x) < -2.0])
    assert inner.shape[0] / (4 / 3 * math.pi * 7.0**3) == pytest.approx(2.0, rel=0.05)
    s = np.linalg.svd(fmap.matrix, compute_uv=False)
    d = cKDTree(y).query(y, k=2)[0][:, 1]
    assert np.median(d) < np.median(cKDTree(x).query(x, k=2)[0][:, 1]) * 0.95 or s.min() > 0.9


def test_thin_sheets_and_filaments():
    rng = np.random.default_rng(10)
    for delta in (0.5, 0.8):
        p, body, gap = T.sample_thin_sheet(rng, "sphere", 2.0, (delta, delta))
        assert gap == pytest.approx(min(0.25, delta / 4))
        assert body.sdf(p).max() < -gap + 1e-9
        # the sheet carries ppc · volume particles
        vol = body.volume()
        assert p.shape[0] / vol == pytest.approx(2.0, rel=0.1)
    for ppc in (0.5, 1.0, 2.0, 4.0):
        for line in ("torus", "capped_cylinder"):
            p, body, gap = T.sample_filament(rng, ppc, (0.25, 1.0), (0.5, 1.0), line)
            r = body.minor if line == "torus" else body.radius
            assert 0.25 <= r <= 1.0 + 1e-9 or ppc == 0.5
            s = 1.0 / (math.pi * r * r * ppc)
            assert 0.5 - 1e-9 <= s <= 1.0 + 1e-9 or ppc == 0.5
            assert body.sdf(p).max() < -gap + 1e-9
            if line == "torus":  # particles per length = 1/s
                assert p.shape[0] == round(2 * math.pi * body.major / s) or p.shape[0] == 3
    lo, hi = T.filament_radius_range(2.0, (0.25, 1.0), (0.5, 1.0))
    assert lo == pytest.approx(1 / math.sqrt(2 * math.pi)) and hi == pytest.approx(1 / math.sqrt(math.pi))


# --------------------------------------------------------------------------- sparse configurations


def test_sphere_union_sdf_is_exact():
    rng = np.random.default_rng(1)
    n = 20000
    i = np.arange(n) + 0.5
    polar, az = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    unit = np.stack([np.cos(az) * np.sin(polar), np.sin(az) * np.sin(polar), np.cos(polar)], -1)
    cover = 2.0 * math.sqrt(4 * math.pi / n)  # spacing of the boundary samples
    for kind in ("pair", "line", "cluster", "cluster"):
        pts, body = SP.sample_sparse(rng, kind, (1.0, 2.5), (3, 6))
        bnd = np.concatenate([c + unit for c in pts])
        bnd = bnd[np.linalg.norm(bnd[:, None] - pts[None], axis=-1).min(axis=1) >= 1 - 1e-9]
        lo, hi = body.bounding_box()
        x = rng.uniform(lo - 0.5, hi + 0.5, (2000, 3))
        brute = cKDTree(bnd).query(x)[0]
        phi = body.sdf(x)
        inside = np.linalg.norm(x[:, None] - pts[None], axis=-1).min(axis=1) < 1.0
        assert np.all((phi < 0) == inside)
        assert np.all(np.abs(phi) <= brute + 1e-9) and np.all(brute <= np.abs(phi) + cover)


def test_sparse_pairs_join_below_two_cells():
    for s, joined in ((1.9, True), (2.1, False)):
        u = SP.SphereUnion([[0, 0, 0], [s, 0, 0]], 1.0)
        assert (u.sdf(np.array([[s / 2, 0, 0]]))[0] < 0) == joined
    u = SP.SphereUnion([[0, 0, 0], [1.2, 0, 0]], 1.0)
    # at the neck's centre the depth is the neck radius, not the min-formula's 0.4
    assert u.sdf(np.array([[0.6, 0, 0]]))[0] == pytest.approx(-math.sqrt(1 - 0.36))


def test_sparse_configurations_spacing():
    rng = np.random.default_rng(2)
    for kind in ("pair", "line", "cluster"):  # the spray kinds: tests/test_spray_training.py
        for _ in range(20):
            pts, body = SP.sample_sparse(rng, kind, (1.0, 5.0), (3, 8), jitter=0.1)
            d = cKDTree(pts).query(pts, k=2)[0][:, 1]
            assert pts.shape[0] == 2 if kind == "pair" else 3 <= pts.shape[0] <= 8
            assert d.min() >= (0.8 if kind == "line" else 1.0) - 1e-9
            assert d.max() <= (5.0 * 1.2 if kind == "line" else 5.0) + 1e-9


# --------------------------------------------------------------------------- the spec and its shards


def test_v2_spec_shards_are_deterministic_and_cover_every_strategy(tmp_path):
    spec = load_spec(TINY_V2)
    assert spec.v2 and set(V2_STRATEGIES) <= set(spec.strategies)
    a = generate_shard(spec, "val", 0)
    b = generate_shard(spec, "val", 0)
    np.testing.assert_array_equal(a["features"], b["features"])
    np.testing.assert_array_equal(a["targets"], b["targets"])
    assert a["features"].shape == (128, 10, 10, 10) and a["targets"].shape == (128, 27)
    assert np.abs(a["targets"][:, 13]).max() <= 2.0 + 1e-5
    generate(TINY_V2, tmp_path, jobs=1, progress=False)
    x, y = load_split(tmp_path, spec, "train")
    assert x.shape == (512, 10, 10, 10) and np.isfinite(y).all()
    tags = np.concatenate([np.load(p)["tags"] for p in sorted((tmp_path / "tiny_v2").rglob("*.npz"))])
    for part in ("sparse/", "/deformed-", "/regular/", "/inverted/"):
        assert any(part in t for t in tags), part
    assert any("/filament" in t or "/thin-sheet" in t for t in tags)


def test_v1_specs_keep_their_code_path():
    for name in ("tiny", "cpu_small", "paper"):
        spec = load_spec(ROOT / "data_specs" / f"{name}.yaml")
        assert not spec.v2
        assert set(spec.strategies) <= {"regular", "inverted", "thin_sheet"}
        assert all(set(v) == {"weight", "ppc"} for v in spec.strategies.values())
    for name in ("v2", "v2_small"):
        spec = load_spec(ROOT / "data_specs" / f"{name}.yaml")
        assert spec.v2 and set(V2_STRATEGIES) <= set(spec.strategies)


def test_spec_validation(tmp_path):
    bad = tmp_path / "bad.yaml"
    text = TINY_V2.read_text()
    bad.write_text(text.replace("sparse:     {weight: 1.0,", "sparse:     {weight: 1.0, spacingg: 2,"))
    with pytest.raises(ValueError, match="unknown keys"):
        load_spec(bad)
    bad.write_text(text.replace("deformation:\n", "deformation:\n  wiggle: 1\n"))
    with pytest.raises(ValueError, match="unknown deformation keys"):
        load_spec(bad)
