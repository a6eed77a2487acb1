"""Mesh options (issue 18): ∇φ normals, the box cut, smoothing, decimation, checks."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.ops.mesh_options import MeshOptions, check_mesh, clip_to_aabb, mesh_volume
from o3d_fluidsurf.surface import FluidSurface

H = 0.01
CENTRE = np.array([0.0013, 0.0021, -0.0007])  # off the grid's symmetry


def _sphere(radius_h: float) -> FluidSurface:
    r = radius_h * H
    n = int(2 * r / H) + 12
    o = -(n // 2) * H
    x = o + np.arange(n) * H
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    phi = np.sqrt((X - CENTRE[0]) ** 2 + (Y - CENTRE[1]) ** 2 + (Z - CENTRE[2]) ** 2) - r
    return FluidSurface.from_dense(phi, (o, o, o), H, band=4 * H)


def _angles(normals: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    true = (vertices - CENTRE) / np.linalg.norm(vertices - CENTRE, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((normals * true).sum(axis=1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def sphere():
    return _sphere(10.0)


def test_grad_phi_normals_on_an_analytic_sphere(sphere):
    """Sphere of radius 10 h (h = 0.01), 1,874 vertices; measured angles to the true normals:

    ∇φ (central differences, trilinear): max 0.13°, mean 0.05°;
    exact gradient of the trilinear interpolant: max 4.0°;
    Open3D's face-average vertex normals: max 4.6°, mean 1.9°.
    """
    plain = sphere.to_mesh()
    mesh = sphere.to_mesh(options=MeshOptions(normals=True))
    v = np.asarray(mesh.vertices)
    np.testing.assert_array_equal(v, np.asarray(plain.vertices))
    grad = _angles(np.asarray(mesh.vertex_normals), v)
    face = _angles(np.asarray(plain.vertex_normals), v)
    assert grad.max() < 1.0, grad.max()  # the acceptance criterion
    assert grad.max() < 0.25 and grad.mean() < 0.1
    assert face.max() > 2.0 and grad.mean() < face.mean() / 10  # the face averages are much worse
    assert _angles(sphere.normals(v, method="trilinear"), v).max() < 6.0
    np.testing.assert_allclose(np.linalg.norm(sphere.normals(v), axis=1), 1.0, atol=1e-12)
    # |∇φ| ≈ 1 for a distance field, 0 far outside (clamped values)
    np.testing.assert_allclose(np.linalg.norm(sphere.gradient(v), axis=1), 1.0, atol=0.01)
    assert np.all(sphere.normals([[5.0, 5.0, 5.0]]) == 0.0)
    with pytest.raises(InputError, match="method"):
        sphere.gradient(v, method="sobel")


def test_normals_are_written_to_ply_obj_vtk_vtu(sphere, tmp_path):
    import meshio

    from o3d_fluidsurf.formats.frame import write_frame

    opts = MeshOptions(normals=True)
    ref = sphere.normals(np.asarray(sphere.to_mesh().vertices))
    for ext in (".ply", ".obj", ".vtk", ".vtu"):
        path = tmp_path / f"m{ext}"
        write_frame(sphere, vdb_path=None, mesh_path=path, mesh_options=opts)
        if ext in (".vtk", ".vtu"):
            n = meshio.read(str(path)).point_data["normals"]
        else:
            n = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertex_normals)
        assert n.shape == ref.shape
        # same vertex order as written; OBJ stores 6 decimals
        assert np.abs(np.sort(n, axis=0) - np.sort(ref, axis=0)).max() < 1e-5, ext


def test_clip_to_aabb_cuts_and_keeps_the_rest_connected(sphere):
    mesh = sphere.to_mesh()
    lo, hi = (-1.0, -1.0, CENTRE[2]), (1.0, 1.0, 1.0)
    cut = sphere.to_mesh(options=MeshOptions(aabb=(lo, hi), check=True))
    v = np.asarray(cut.vertices)
    assert v[:, 2].min() == pytest.approx(CENTRE[2], abs=1e-15) and v[:, 2].min() >= CENTRE[2]
    # a hemisphere: half the area, open along one circle
    assert cut.get_surface_area() == pytest.approx(mesh.get_surface_area() / 2, rel=0.02)
    report = sphere.stats["mesh"]
    chk = report["check"]
    assert not chk.closed and chk.boundary_edges > 0 and chk.edge_manifold and chk.oriented
    assert not chk.ok and "NOT closed" in chk.line()
    # clipping keeps the winding: the volume under the cap, closed by the plane, is positive
    assert mesh_volume(v, np.asarray(cut.triangles)) > 0
    # the box that holds everything changes nothing
    v2, f2 = clip_to_aabb(np.asarray(mesh.vertices), np.asarray(mesh.triangles), (-1, -1, -1), (1, 1, 1))
    assert f2.shape == np.asarray(mesh.triangles).shape
    with pytest.raises(MeshError, match="removes every triangle"):
        sphere.to_mesh(options=MeshOptions(aabb=((5, 5, 5), (6, 6, 6))))


def test_smoothing_preserves_volume_and_decimation_reduces(sphere):
    mesh = sphere.to_mesh(options=MeshOptions(smooth_iters=10, decimate=1000, check=True))
    rep = sphere.stats["mesh"]
    assert len(mesh.triangles) <= 1000 and rep["decimated_to"] == len(mesh.triangles)
    assert abs(rep["smooth_volume_change"]) < 0.02  # Taubin, on a coarse decimated sphere (measured 1.05 %)
    assert rep["check"].closed and rep["check"].edge_manifold


def test_check_mesh_finds_problems():
    good = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=10)
    assert check_mesh(good).ok and "mesh check: OK" in check_mesh(good).line()
    two = good + o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=10).translate((0.5, 0, 0))
    res = check_mesh(two)
    assert res.self_intersecting_faces > 0 and not res.ok
    flipped = o3d.geometry.TriangleMesh(good)
    tris = np.asarray(flipped.triangles).copy()
    tris[0] = tris[0, ::-1]
    flipped.triangles = o3d.utility.Vector3iVector(tris)
    assert not check_mesh(flipped).oriented
    with pytest.raises(InputTypeError):
        check_mesh("mesh.ply")  # type: ignore[arg-type]


def test_iso_offset_moves_the_surface(sphere):
    r0 = np.linalg.norm(np.asarray(sphere.to_mesh().vertices) - CENTRE, axis=1).mean()
    r1 = np.linalg.norm(np.asarray(sphere.to_mesh(options=MeshOptions(iso=H)).vertices) - CENTRE, axis=1).mean()
    assert r1 - r0 == pytest.approx(H, rel=0.02)
    with pytest.raises(MeshError, match="outside the narrow band"):
        sphere.to_mesh(options=MeshOptions(iso=1.0))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"smooth_iters": -1}, "smooth_iters"),
        ({"smooth_iters": 1.5}, "smooth_iters"),
        ({"decimate": 0}, "decimate"),
        ({"iso": float("nan")}, "finite"),
        ({"aabb": ((0, 0, 0), (0, 1, 1))}, "inverted or empty along x"),
        ({"aabb": ((0, 0, float("nan")), (1, 1, 1))}, "finite"),
        ({"aabb": ((0, 0, 0),)}, "aabb"),
    ],
)
def test_bad_mesh_options(kwargs, match):
    with pytest.raises(InputError, match=match):
        MeshOptions(**kwargs)


def test_bad_mesh_option_types():
    with pytest.raises(InputTypeError):
        MeshOptions(normals="yes")  # type: ignore[arg-type]
    with pytest.raises(InputTypeError):
        MeshOptions(iso="0")  # type: ignore[arg-type]
    assert MeshOptions().is_default and not MeshOptions(normals=True).is_default
