"""Triangle meshes of the narrow band (o3d_fluidsurf.ops.meshing, docs/method.md §7)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import noisy_field
from hypothesis import given, settings
from hypothesis import strategies as st
from references import same_mesh

from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.kernels import meshing as _mc_kernels
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.ops import meshing as mesh_mod
from o3d_fluidsurf.ops.meshing import marching_cubes_band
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


def make_sphere_surface(centre, radius=R, h=H, **kw) -> FluidSurface:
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
def sphere_surface() -> FluidSurface:
    return make_sphere_surface(CENTRE)


# -------------------------------------------------------------------------- acceptance
def test_sphere_mesh_is_closed_accurate_and_outward(sphere_surface: FluidSurface) -> None:
    mesh = sphere_surface.to_mesh()
    assert isinstance(mesh, o3d.geometry.TriangleMesh)
    assert_closed_manifold(mesh)
    err = radial_error(mesh, CENTRE, R)
    # Linear interpolation of the exact SDF along cell edges: ≤ h²/(8R) ≈ 0.0083 h here.
    assert err.max() < 0.01 * H, err.max() / H
    assert_outward(mesh, CENTRE)
    assert mesh.has_vertex_normals()
    assert np.asarray(mesh.vertices).dtype == np.float64


def test_clean_false_is_also_closed(sphere_surface: FluidSurface) -> None:
    raw = sphere_surface.to_mesh(clean=False)
    cleaned = sphere_surface.to_mesh(clean=True)
    assert_closed_manifold(raw)
    assert len(raw.vertices) == len(cleaned.vertices)
    assert len(raw.triangles) == len(cleaned.triangles)


def test_iso_offsets_the_surface(sphere_surface: FluidSurface) -> None:
    mesh = sphere_surface.to_mesh(iso=H)
    assert_closed_manifold(mesh)
    assert radial_error(mesh, CENTRE, R + H).max() < 0.01 * H
    inner = sphere_surface.to_mesh(iso=-1.5 * H)
    assert radial_error(inner, CENTRE, R - 1.5 * H).max() < 0.01 * H


def test_far_from_origin_meshes_in_place() -> None:
    centre = np.array([1.0e5, -1.0e5 + 0.0113, 2.5e4 + 0.007])
    s = make_sphere_surface(centre, radius=0.15)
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


def test_block_layout_does_not_change_the_mesh(sphere_surface: FluidSurface) -> None:
    """Seams fall elsewhere when the same field is stored from another block origin."""
    origin, h, values = sphere_surface.to_dense()
    padded = np.pad(values, ((3, 0), (5, 0), (1, 0)), constant_values=sphere_surface.band)
    other = FluidSurface.from_dense(
        padded, origin=origin - np.array([3, 5, 1]) * h, voxel_size=h, band=sphere_surface.band
    )
    assert np.any((other.origin_index - sphere_surface.origin_index) % 8 != 0)
    va, fa = marching_cubes_band(sphere_surface)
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
    full = make_sphere_surface(CENTRE)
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
    h = 0.1
    s = noisy_field(seed, (17, 16, 15), h)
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
    s = make_sphere_surface(centre, radius=radius_h * h, h=h)
    mesh = s.to_mesh()
    assert_closed_manifold(mesh)
    # Interpolation error bound h²/(8(r − h)) plus a little.
    bound = h * h / (8 * (radius_h - 1) * h) + 1e-3 * h
    assert radial_error(mesh, centre, radius_h * h).max() < bound


# ------------------------------------------------------------------------- edge cases
def test_iso_outside_the_band_is_refused(sphere_surface: FluidSurface) -> None:
    for iso in (sphere_surface.band, -sphere_surface.band, 2 * sphere_surface.band, float("nan"), float("inf")):
        with pytest.raises(MeshError, match="band"):
            sphere_surface.to_mesh(iso=iso)
    with pytest.raises(InputError):
        sphere_surface.to_mesh(iso="0")  # type: ignore[arg-type]
    from o3d_fluidsurf.ops.meshing import extract_mesh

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


# ------------------------------------------------- fast path against the reference


def torus_phi(centre, big, small):
    c = np.asarray(centre, dtype=np.float64)

    def phi(nodes, h):
        x = nodes * h - c
        return np.hypot(np.hypot(x[..., 0], x[..., 1]) - big, x[..., 2]) - small

    return phi


def two_balls_phi(a, ra, b, rb):
    def phi(nodes, h):
        x = nodes * h
        return np.minimum(np.linalg.norm(x - a, axis=-1) - ra, np.linalg.norm(x - b, axis=-1) - rb)

    return phi


def box_phi(nodes, h):
    d = np.abs(nodes - 5) - np.array([3, 3, 2])  # whole numbers: φ = 0 exactly on the faces
    return d.max(axis=-1) * h


def random_surface(kind: str, seed: int) -> FluidSurface:
    """Fields that reach every Lewiner case, ambiguous faces and cell interiors included."""
    rng = np.random.default_rng(seed)
    h, band = 0.1, 0.3
    shape = (14, 13, 12)
    if kind == "jumps":  # clamped network output at its worst: ±band side by side, exact zeros
        vals = rng.choice([-band, band, 0.0], size=shape, p=[0.45, 0.45, 0.1])
        vals = np.clip(vals + rng.normal(0.0, 0.05, shape) * (rng.random(shape) < 0.3), -band, band)
    elif kind == "uniform":
        vals = rng.uniform(-band, band, shape)
    else:  # "checker": alternating signs, mostly ambiguous faces (cases 10, 12, 13)
        g = np.indices(shape).sum(axis=0) % 2 * 2 - 1.0
        vals = band * 0.9 * g * rng.uniform(0.05, 1.0, shape) * np.where(rng.random(shape) < 0.15, -1, 1)
    return FluidSurface.from_dense(vals, origin=rng.integers(-50, 50, 3) * h, voxel_size=h, band=band)


SURFACES = {
    "sphere": lambda: make_sphere_surface(CENTRE),
    "sphere off the block grid": lambda: make_sphere_surface(CENTRE + np.array([0.0113, -0.0271, 0.0049]), radius=0.13),
    "torus": lambda: sdf_surface(torus_phi([0.3, 0.31, 0.29], 0.2, 0.07), [0.0, 0.0, 0.1], [0.6, 0.6, 0.5], H),
    "touching spheres": lambda: sdf_surface(
        two_balls_phi(np.array([0.2, 0.2, 0.2]), 0.1, np.array([0.2 + 0.18, 0.2, 0.2]), 0.08),
        [0.0, 0.0, 0.0],
        [0.6, 0.4, 0.4],
        H,
    ),
    "box with nodes on iso": lambda: sdf_surface(box_phi, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.1),
    "far from origin": lambda: make_sphere_surface(np.array([1.0e5, -1.0e5 + 0.0113, 2.5e4 + 0.007]), radius=0.15),
    "jumps 0": lambda: random_surface("jumps", 0),
    "jumps 1": lambda: random_surface("jumps", 1),
    "uniform": lambda: random_surface("uniform", 2),
    "checker": lambda: random_surface("checker", 3),
}


def assert_same_mesh(va, fa, vb, fb, h) -> None:
    assert va.shape == vb.shape and fa.shape == fb.shape
    # Edge vertices are computed in float64 either way, only summed in another order.
    assert same_mesh(va, fa, vb, fb, atol=1e-9 * h)


@pytest.mark.parametrize("name", list(SURFACES))
def test_fast_marching_cubes_equals_the_reference(name: str) -> None:
    s = SURFACES[name]()
    for iso in (0.0, 0.37 * s.voxel_size, -0.5 * s.voxel_size):
        with reference_kernels():
            vr, fr = marching_cubes_band(s, iso)
        vf, ff = marching_cubes_band(s, iso)
        assert len(ff) > 0
        assert vf.dtype == np.float64 and ff.dtype == np.int64
        assert_same_mesh(vr, fr, vf, ff, s.voxel_size)


@pytest.mark.parametrize("name", ["sphere", "torus", "jumps 0", "checker"])
def test_fast_mesh_equals_the_reference_mesh(name: str) -> None:
    """The whole of extract_mesh: the fast clean-up returns what pymeshlab's does."""
    s = SURFACES[name]()
    for clean in (True, False):
        with reference_kernels():
            ref = mesh_mod.extract_mesh(s, clean=clean)
        fast = mesh_mod.extract_mesh(s, clean=clean)
        assert_same_mesh(
            np.asarray(ref.vertices),
            np.asarray(ref.triangles),
            np.asarray(fast.vertices),
            np.asarray(fast.triangles),
            s.voxel_size,
        )
        np.testing.assert_allclose(
            np.asarray(fast.vertex_normals)[np.lexsort(np.asarray(fast.vertices).T)],
            np.asarray(ref.vertex_normals)[np.lexsort(np.asarray(ref.vertices).T)],
            atol=1e-6,
        )


def test_random_fields_reach_every_kind_of_tiling() -> None:
    """The comparisons above exercise the decision tree: most of Lewiner's tilings occur."""
    rows = []
    for name in ("jumps 0", "jumps 1", "uniform", "checker"):
        s = SURFACES[name]()
        cand, src = mesh_mod._candidates(s, 0.0)
        n = len(cand)
        boxes = np.empty((n, 9, 9, 9), np.float32)
        straddle = np.empty(n, np.bool_)
        grid = (s.grid.data, np.float32(s.grid.fill), src)
        levels = (s.band, 0.0, 1e-3 * s.voxel_size, 2e-5 * s.band)
        _mc_kernels.condition_boxes(grid, cand, s.origin_index, levels, (boxes, straddle))
        cell_row = np.empty((n, 512), np.int16)
        counts = tuple(np.empty(n, np.int64) for _ in range(3))
        _mc_kernels.count_cells(boxes, straddle, 0.0, (np.empty((n, 8, 8, 8, 3), np.int16), cell_row, *counts))
        rows.append(cell_row[cell_row >= 0])
    tiling = np.searchsorted(_mc_kernels._BASE, np.concatenate(rows), side="right") - 1
    used = {_mc_kernels._TILINGS[t] for t in np.unique(tiling)}
    for name in (
        "TILING3_2",
        "TILING4_1",
        "TILING6_2",
        "TILING7_3",
        "TILING7_4_1",
        "TILING10_2",
        "TILING12_2",
        "TILING13_2",
        "TILING13_3",
        "TILING13_4",
        "TILING13_5_1",
        "TILING14",
    ):
        assert name in used, name


def test_conditioned_boxes_equal_the_numpy_twin() -> None:
    """condition_boxes is mesh._condition (tie-break pattern, nudge off iso) bit for bit,
    negative node indices included."""
    s = SURFACES["box with nodes on iso"]()
    s = FluidSurface(s.grid, s.voxel_size, s.origin_index - np.array([70, 3, 1_000_003]), s.band)
    cand, src = mesh_mod._candidates(s, 0.0)
    delta, amp = 1e-3 * s.voxel_size, 2e-5 * s.band
    boxes = np.empty((len(cand), 9, 9, 9), np.float32)
    straddle = np.empty(len(cand), np.bool_)
    grid = (s.grid.data, np.float32(s.grid.fill), src)
    _mc_kernels.condition_boxes(grid, cand, s.origin_index, (s.band, 0.0, delta, amp), (boxes, straddle))
    lows = cand * 8
    ref = mesh_mod._condition(
        np.clip(s.grid.gather_boxes(lows, 9).astype(np.float64), -s.band, s.band),
        lows + s.origin_index,
        0.0,
        delta,
        amp,
    )
    assert np.any(s.grid.data == 0.0)
    np.testing.assert_array_equal(boxes, ref)
    np.testing.assert_array_equal(straddle, (ref.min(axis=(1, 2, 3)) < 0) & (ref.max(axis=(1, 2, 3)) > 0))


@pytest.mark.parametrize("name", list(SURFACES))
def test_fast_output_has_what_the_clean_up_proof_assumes(name: str) -> None:
    """_clean_fast skips pymeshlab on the grounds checked here: distinct vertex positions;
    every triangle lying in one grid plane flagged TRI_IN_FACE; every triangle using a
    cell-centre vertex flagged TRI_HAS_CENTRE; no unused vertex."""
    s = SURFACES[name]()
    v, f, flags = mesh_mod._marching_cubes_band_fast(s, 0.0, _mc_kernels)
    g = v / s.voxel_size - s.origin_index  # local node units, small numbers
    assert np.unique(v, axis=0).shape[0] == v.shape[0]
    whole = np.abs(g - np.rint(g)) < 1e-6
    assert np.all(np.isin(whole.sum(axis=1), [0, 2]))  # on a grid edge, or inside a cell
    centre_vertex = whole.sum(axis=1) == 0
    tri_whole = whole[f]  # (F, 3 vertices, 3 axes)
    same_plane = np.zeros(len(f), bool)
    for axis in range(3):
        r = np.rint(g[f, axis])
        same_plane |= tri_whole[:, :, axis].all(axis=1) & (r[:, 0] == r[:, 1]) & (r[:, 1] == r[:, 2])
    in_face = (flags & _mc_kernels.TRI_IN_FACE) != 0
    assert np.all(in_face[same_plane])
    assert np.array_equal(centre_vertex[f].any(axis=1), (flags & _mc_kernels.TRI_HAS_CENTRE) != 0)
    assert np.bincount(f.ravel(), minlength=len(v)).min() > 0


def test_clean_fast_defers_to_pymeshlab_when_there_is_something_to_clean() -> None:
    v, f = marching_cubes_band(SURFACES["sphere"]())
    cases = {
        "duplicate face": (v, np.concatenate([f, f[:1, ::-1]])),
        # (a copy of vertex 0: the cross product is exactly zero, a midpoint's need not be)
        "zero-area face": (np.concatenate([v, v[:1]]), np.concatenate([f, [[0, 1, len(v)]]])),
        "unused vertex": (np.concatenate([v, [[9.0, 9.0, 9.0]]]), f),
    }
    for what, (vv, ff) in cases.items():
        ref_v, ref_f = mesh_mod._clean(vv, ff)
        assert (len(ref_v), len(ref_f)) != (len(vv), len(ff)), what  # pymeshlab did clean something
        got_v, got_f = mesh_mod._clean_fast(vv, ff, None, _mc_kernels)
        assert_same_mesh(ref_v, ref_f, got_v, got_f, H)
    # Nothing to clean: returned as is, without pymeshlab.
    got_v, got_f = mesh_mod._clean_fast(v, f, None, _mc_kernels)
    assert got_v is v and got_f is f


def test_fast_torus_and_touching_spheres_are_closed_manifolds() -> None:
    assert_closed_manifold(SURFACES["torus"]().to_mesh(), euler=0)
    # The two balls touch in one point, which falls between nodes: two closed components.
    touching = SURFACES["touching spheres"]().to_mesh()
    assert_closed_manifold(touching, euler=4)
    assert len(touching.cluster_connected_triangles()[1]) == 2


def test_other_block_sizes_and_dtypes_mesh_the_same() -> None:
    """4³ blocks (the kernels know only 8³: the reference runs) and float64 values."""
    from o3d_fluidsurf.structures.blocks import BlockGrid

    s = SURFACES["sphere off the block grid"]()
    k, i, j, l = np.nonzero(np.ones(s.grid.data.shape, bool))
    nodes = s.grid.coords[k] * 8 + np.stack([i, j, l], axis=1)
    values = s.grid.data[k, i, j, l]
    with reference_kernels():
        v0, f0 = marching_cubes_band(s)
    for grid in (
        BlockGrid.from_points(nodes, values, fill=s.band, block=4),
        BlockGrid(s.grid.keys, s.grid.data.astype(np.float64), s.grid.fill),
    ):
        other = FluidSurface(grid, s.voxel_size, s.origin_index, s.band)
        v1, f1 = marching_cubes_band(other)
        assert_same_mesh(v0, f0, v1, f1, s.voxel_size)
        assert len(other.to_mesh().triangles) == len(f0)
