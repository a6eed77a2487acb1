"""Triangle meshes of the narrow band (o3d_fluidsurf.mesh, SPEC §7)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.mesh import marching_cubes_band
from o3d_fluidsurf.surface import FluidSurface

H = 0.02
R = 0.3


def sdf_surface(phi_fn, lo_world, hi_world, h: float, *, band_h: float = 4.0, pad: int = 3) -> FluidSurface:
    """``phi_fn(nodes_world (..., 3)) -> φ`` sampled at nodes ``N·h`` covering the box, clamped to ±band."""
    band = band_h * h
    lo = np.floor(np.asarray(lo_world) / h).astype(np.int64) - pad
    hi = np.ceil(np.asarray(hi_world) / h).astype(np.int64) + pad
    axes = [np.arange(a, b, dtype=np.int64) for a, b in zip(lo, hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    phi = np.clip(phi_fn(nodes, h), -band, band)
    return FluidSurface.from_dense(phi, origin=lo * h, voxel_size=h, band=band)


def sphere_phi(centre, radius):
    c = np.asarray(centre, dtype=np.float64)

    def phi(nodes, h):
        # Relative to the centre in whole nodes first: exact far from the world origin.
        cn = np.floor(c / h)
        return np.linalg.norm((nodes - cn) * h - (c - cn * h), axis=-1) - radius

    return phi


def sphere_surface(centre, radius=R, h=H, **kw) -> FluidSurface:
    c = np.asarray(centre, dtype=np.float64)
    band = kw.get("band_h", 4.0) * h
    return sdf_surface(sphere_phi(c, radius), c - radius - band, c + radius + band, h, **kw)


def assert_closed_manifold(mesh: o3d.geometry.TriangleMesh, euler: int = 2) -> None:
    assert len(mesh.triangles) > 0
    assert mesh.is_edge_manifold(allow_boundary_edges=False)
    assert mesh.is_vertex_manifold()
    assert mesh.is_watertight()
    assert not mesh.is_self_intersecting()
    assert mesh.euler_poincare_characteristic() == euler


def radial_error(mesh: o3d.geometry.TriangleMesh, centre, radius) -> np.ndarray:
    v = np.asarray(mesh.vertices)
    return np.abs(np.linalg.norm(v - np.asarray(centre), axis=1) - radius)


def assert_outward(mesh: o3d.geometry.TriangleMesh, centre) -> None:
    v = np.asarray(mesh.vertices)
    n = np.asarray(mesh.vertex_normals)
    assert np.all(np.einsum("ij,ij->i", n, v - centre) > 0)
    t = np.asarray(mesh.triangles)
    tri = v[t]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", fn, tri.mean(axis=1) - centre) > 0)


CENTRE = np.array([0.513, 0.487, 0.502])


@pytest.fixture(scope="module")
def sphere() -> FluidSurface:
    return sphere_surface(CENTRE)


# -------------------------------------------------------------------------- acceptance
def test_sphere_mesh_is_closed_accurate_and_outward(sphere: FluidSurface) -> None:
    mesh = sphere.to_mesh()
    assert isinstance(mesh, o3d.geometry.TriangleMesh)
    assert_closed_manifold(mesh)
    err = radial_error(mesh, CENTRE, R)
    # Linear interpolation of the exact SDF along cell edges: ≤ h²/(8R) ≈ 0.0083 h here.
    assert err.max() < 0.01 * H, err.max() / H
    assert_outward(mesh, CENTRE)
    assert mesh.has_vertex_normals()
    assert np.asarray(mesh.vertices).dtype == np.float64


def test_clean_false_is_also_closed(sphere: FluidSurface) -> None:
    raw = sphere.to_mesh(clean=False)
    cleaned = sphere.to_mesh(clean=True)
    assert_closed_manifold(raw)
    assert len(raw.vertices) == len(cleaned.vertices)
    assert len(raw.triangles) == len(cleaned.triangles)


def test_iso_offsets_the_surface(sphere: FluidSurface) -> None:
    mesh = sphere.to_mesh(iso=H)
    assert_closed_manifold(mesh)
    assert radial_error(mesh, CENTRE, R + H).max() < 0.01 * H
    inner = sphere.to_mesh(iso=-1.5 * H)
    assert radial_error(inner, CENTRE, R - 1.5 * H).max() < 0.01 * H


def test_far_from_origin_meshes_in_place() -> None:
    centre = np.array([1.0e5, -1.0e5 + 0.0113, 2.5e4 + 0.007])
    s = sphere_surface(centre, radius=0.15)
    assert np.abs(s.origin_index).max() > 4_000_000
    mesh = s.to_mesh()
    assert_closed_manifold(mesh)
    assert radial_error(mesh, centre, 0.15).max() < 0.02 * H
    assert_outward(mesh, centre)


def test_two_spheres_give_two_components() -> None:
    a, b = np.array([0.2, 0.2, 0.2]), np.array([0.62, 0.25, 0.21])

    def phi(nodes, h):
        x = nodes * h
        return np.minimum(np.linalg.norm(x - a, axis=-1) - 0.12, np.linalg.norm(x - b, axis=-1) - 0.1)

    s = sdf_surface(phi, [0.0, 0.0, 0.0], [0.8, 0.45, 0.4], H)
    mesh = s.to_mesh()
    labels, counts, _area = mesh.cluster_connected_triangles()
    assert len(counts) == 2
    assert_closed_manifold(mesh, euler=4)


def test_block_layout_does_not_change_the_mesh(sphere: FluidSurface) -> None:
    """Seams fall elsewhere when the same field is stored from another block origin."""
    origin, h, values = sphere.to_dense()
    padded = np.pad(values, ((3, 0), (5, 0), (1, 0)), constant_values=sphere.band)
    other = FluidSurface.from_dense(padded, origin=origin - np.array([3, 5, 1]) * h, voxel_size=h, band=sphere.band)
    assert np.any((other.origin_index - sphere.origin_index) % 8 != 0)
    va, fa = marching_cubes_band(sphere)
    vb, fb = marching_cubes_band(other)
    assert va.shape == vb.shape and fa.shape == fb.shape
    order_a = np.lexsort(va.T)
    order_b = np.lexsort(vb.T)
    np.testing.assert_allclose(va[order_a], vb[order_b], rtol=0, atol=1e-12)
    # Same triangles, as sets of welded vertices.
    rank_a = np.empty(len(va), np.int64)
    rank_a[order_a] = np.arange(len(va))
    rank_b = np.empty(len(vb), np.int64)
    rank_b[order_b] = np.arange(len(vb))
    ta = {tuple(np.roll(t, -int(np.argmin(t)))) for t in rank_a[fa].tolist()}
    tb = {tuple(np.roll(t, -int(np.argmin(t)))) for t in rank_b[fb].tolist()}
    assert ta == tb


def test_band_cut_by_the_stored_region_still_closes() -> None:
    """Inside values at the edge of the stored blocks: the fill (+band) closes the surface,
    including cells whose lowest corner lies in an absent block."""
    full = sphere_surface(CENTRE)
    origin, h, values = full.to_dense()
    k = values.shape[0] // 2
    cut = values[k:, :, :]  # the lower x face of the stored region cuts through the sphere
    s = FluidSurface.from_dense(cut, origin=origin + [k * h, 0.0, 0.0], voxel_size=h, band=full.band)
    mesh = s.to_mesh()
    assert_closed_manifold(mesh)
    v = np.asarray(mesh.vertices)
    assert v[:, 0].min() >= (s.origin_index[0] - 1) * h - 1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_clamped_jumps_stay_manifold(seed: int) -> None:
    """±band jumps and exact zeros (clamped network output at its worst): exact ties in
    marching cubes' face test and Lewiner's cell-interior vertices, welded correctly."""
    rng = np.random.default_rng(seed)
    h, band = 0.1, 0.3
    shape = (17, 16, 15)
    vals = rng.choice([-band, band, 0.0], size=shape, p=[0.45, 0.45, 0.1])
    vals = np.clip(vals + rng.normal(0.0, 0.05, shape) * (rng.random(shape) < 0.3), -band, band)
    s = FluidSurface.from_dense(vals, origin=rng.integers(-50, 50, 3) * h, voxel_size=h, band=band)
    v, f = marching_cubes_band(s)
    frac = np.abs(v / h - np.rint(v / h)) > 1e-9
    assert np.any(frac.sum(axis=1) > 1)  # some vertices lie inside cells, not on edges
    assert np.all(frac.sum(axis=1) >= 1)
    for clean in (False, True):
        mesh = s.to_mesh(clean=clean)
        assert mesh.is_edge_manifold(allow_boundary_edges=False)
        assert mesh.is_vertex_manifold()
        # (Open3D's is_self_intersecting flags some of the thin slivers such jumps make,
        # though exact arithmetic finds no intersection; a distance field has none.)


@settings(max_examples=6, deadline=None)
@given(
    offset=st.tuples(*(st.floats(0.0, 1.0) for _ in range(3))),
    radius_h=st.floats(4.0, 9.0),
)
def test_random_spheres_are_closed(offset, radius_h) -> None:
    h = 0.05
    centre = np.array([1.0, 2.0, -1.0]) + np.asarray(offset) * h
    s = sphere_surface(centre, radius=radius_h * h, h=h)
    mesh = s.to_mesh()
    assert_closed_manifold(mesh)
    # Interpolation error bound h²/(8(r − h)) plus a little.
    bound = h * h / (8 * (radius_h - 1) * h) + 1e-3 * h
    assert radial_error(mesh, centre, radius_h * h).max() < bound


# ------------------------------------------------------------------------- edge cases
def test_iso_outside_the_band_is_refused(sphere: FluidSurface) -> None:
    for iso in (sphere.band, -sphere.band, 2 * sphere.band, float("nan"), float("inf")):
        with pytest.raises(MeshError, match="band"):
            sphere.to_mesh(iso=iso)
    with pytest.raises(InputError):
        sphere.to_mesh(iso="0")  # type: ignore[arg-type]
    from o3d_fluidsurf.mesh import extract_mesh

    with pytest.raises(InputTypeError):
        extract_mesh(np.zeros((4, 4, 4)))  # type: ignore[arg-type]


def test_empty_surface_gives_an_empty_mesh() -> None:
    s = FluidSurface.from_dense(np.full((5, 5, 5), 0.2), origin=(0.0, 0.0, 0.0), voxel_size=0.1, band=0.2)
    mesh = s.to_mesh()
    assert isinstance(mesh, o3d.geometry.TriangleMesh)
    assert len(mesh.triangles) == 0 and len(mesh.vertices) == 0
    # A band that never reaches the iso value is empty too.
    s2 = FluidSurface.from_dense(np.full((9, 9, 9), 0.1), origin=(0.0, 0.0, 0.0), voxel_size=0.1, band=0.2)
    assert len(s2.grid) > 0
    assert len(s2.to_mesh().triangles) == 0


def test_iso_exactly_at_node_values() -> None:
    """Node values equal to the iso value (faces of a box through nodes) weld cleanly."""
    h = 0.1

    def box(nodes, h):
        d = np.abs(nodes - 5) - np.array([3, 3, 2])  # whole numbers: φ = 0 exactly on the faces
        return d.max(axis=-1) * h

    s = sdf_surface(box, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], h)
    assert np.any(s.grid.data == 0)
    mesh = s.to_mesh()
    assert_closed_manifold(mesh)
    v = np.asarray(mesh.vertices)
    # Nodes on the iso value are nudged off it by at most 1.75e-3·h (see mesh._ISO_MARGIN_H).
    assert np.all(np.abs(s.sample(v)) < 2e-3 * h)
