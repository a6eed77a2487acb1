"""File formats: per-particle attributes in, meshes with vertex attributes and VDB extra grids out."""

from __future__ import annotations

import base64
import gzip
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import meshio
import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.errors import InputError, InputTypeError, ParticleFileError, VDBError
from o3d_fluidsurf.formats.frame import write_frame
from o3d_fluidsurf.formats.mesh_files import ATTRIBUTE_MESH_EXTENSIONS, MESH_EXTENSIONS, write_mesh
from o3d_fluidsurf.formats.particle_files import read_particle_data, read_particles
from o3d_fluidsurf.ops.attributes import interpolate
from o3d_fluidsurf.structures.particles import ParticleData
from o3d_fluidsurf.surface import FluidSurface

DATA = Path(__file__).parent / "data"
BGEO_ATTRS = DATA / "dam_break_frame_9_6859_particles.bgeo"  # id, density, velocity
BGEO_PLAIN = DATA / "dam_break_frame_23_24389_particles.bgeo"
VTK_ATTRS = DATA / "double_dam_break_frame_01_4732_particles.vtk"  # id, velocity
VTU_ATTRS = DATA / "fluid_250_particles.vtu"  # velocity, pressure, density, index
VDB_PRINT = shutil.which("vdb_print")


# --------------------------------------------------------------------------- particles in
def test_bgeo_attributes_of_a_splishsplash_frame():
    data = read_particle_data(BGEO_ATTRS)
    assert data.names == ("id", "density", "velocity")
    assert data.attributes["id"].dtype == np.int64 and data.attributes["id"].shape == (6859,)
    assert data.attributes["density"].shape == (6859,)
    assert data.attributes["velocity"].shape == (6859, 3)
    assert np.array_equal(np.sort(data.attributes["id"]), np.arange(6859))  # SPlisHSPlasH numbers its particles
    assert 500.0 < float(np.median(data.attributes["density"])) < 1500.0  # kg/m³, water
    np.testing.assert_array_equal(data.positions, read_particles(BGEO_ATTRS))
    assert read_particle_data(BGEO_PLAIN).attributes == {}


@pytest.mark.parametrize("path", [BGEO_ATTRS, BGEO_PLAIN], ids=lambda p: p.name)
def test_bgeo_reader_agrees_with_pysplashsurf(path):
    """Bit for bit with the BGEO reader shipped in pysplashsurf (positions and attributes)."""
    bgeo = pytest.importorskip("pysplashsurf.bgeo")
    ref = bgeo.readbgeo_to_meshio(str(path))
    ours = read_particle_data(path)
    np.testing.assert_array_equal(ours.positions, ref.points.astype(np.float64))
    assert set(ours.attributes) == set(ref.point_data)
    for name, values in ref.point_data.items():
        np.testing.assert_array_equal(ours.attributes[name], np.asarray(values).astype(ours.attributes[name].dtype))


def _bgeo(points: np.ndarray, attrs: list[tuple[str, int, int, bytes, np.ndarray]]) -> bytes:
    """Classic BGEO V5: ``attrs`` = (name, size, type, default block, per-point (N, size) big-endian words)."""
    n = len(points)
    out = [b"BgeoV", struct.pack(">9i", 5, n, 0, 0, 0, len(attrs), 0, 0, 0)]
    for name, size, kind, default, _ in attrs:
        out += [struct.pack(">H", len(name)), name.encode(), struct.pack(">Hi", size, kind), default]
    cols = [points.astype(">f4"), np.ones((n, 1), ">f4")] + [a.view(">f4").reshape(n, -1) for *_, a in attrs]
    return b"".join(out) + np.hstack(cols).astype(">f4").tobytes() + b"\x00\xff"


def test_bgeo_all_attribute_types(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (20, 3))
    vel = rng.normal(size=(20, 3)).astype(">f4")
    temp = rng.uniform(size=(20, 1)).astype(">f4")
    ids = (np.arange(20) * 7 - 3).astype(">i4").reshape(20, 1)
    strings = [b"water", b"foam"]
    table = struct.pack(">i", 2) + b"".join(struct.pack(">H", len(s)) + s for s in strings)
    phase = (np.arange(20) % 2).astype(">i4").reshape(20, 1)
    attrs = [
        ("v", 3, 5, b"\x00" * 12, vel),
        ("temperature", 1, 0, b"\x00" * 4, temp),
        ("id", 1, 1, b"\x00" * 4, ids),
        ("phase", 1, 4, table, phase),
    ]
    f = tmp_path / "all.bgeo.gz"
    f.write_bytes(gzip.compress(_bgeo(pts, attrs)))
    data = read_particle_data(f)
    assert data.names == ("v", "temperature", "id", "phase")
    np.testing.assert_array_equal(data.attribute("velocity"), vel.astype(np.float64))
    np.testing.assert_array_equal(data.attributes["temperature"], temp[:, 0].astype(np.float64))
    np.testing.assert_array_equal(data.attributes["id"], np.arange(20) * 7 - 3)
    assert data.attributes["phase"].tolist() == ["water", "foam"] * 10
    np.testing.assert_allclose(data.positions, pts, rtol=1e-6)

    bad = tmp_path / "bad.bgeo"
    bad.write_bytes(_bgeo(pts, [("phase", 1, 4, table, np.full((20, 1), 5, ">i4"))]))
    with pytest.raises(ParticleFileError, match="indexes past its 2 strings"):
        read_particle_data(bad)


def test_vtk_and_vtu_point_data_as_meshio_reads_it():
    for path in (VTK_ATTRS, VTU_ATTRS):
        ref = meshio.read(path)
        data = read_particle_data(path)
        assert set(data.names) == set(ref.point_data)
        for name, values in ref.point_data.items():
            v = np.asarray(values)
            want = v[:, 0] if v.ndim == 2 and v.shape[1] == 1 else v
            np.testing.assert_array_equal(data.attributes[name], want.astype(data.attributes[name].dtype))
    vtu = read_particle_data(VTU_ATTRS, ["vel", "pressure"])
    assert vtu.names == ("velocity", "pressure") and vtu.attributes["pressure"].shape == (250,)


def test_ply_extra_vertex_properties(tmp_path):
    rng = np.random.default_rng(1)
    n = 64
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(rng.uniform(size=(n, 3))))
    vel = rng.normal(size=(n, 3)).astype(np.float32)
    cloud.point["velocity"] = o3d.core.Tensor(vel)
    cloud.point["density"] = o3d.core.Tensor(rng.uniform(size=(n, 1)).astype(np.float32))
    cloud.point["id"] = o3d.core.Tensor(np.arange(n, dtype=np.int32).reshape(n, 1))
    f = tmp_path / "cloud.ply"
    assert o3d.t.io.write_point_cloud(str(f), cloud)
    data = read_particle_data(f)
    assert set(data.names) == {"velocity", "density", "id"}
    np.testing.assert_array_equal(data.attributes["velocity"], vel.astype(np.float64))  # velocity_0..2 regrouped
    assert data.attributes["id"].tolist() == list(range(n))
    only = read_particle_data(f, ["V"])
    assert only.names == ("velocity",)


def test_npz_extra_arrays_of_length_n(tmp_path):
    rng = np.random.default_rng(2)
    pos = rng.uniform(size=(30, 3))
    f = tmp_path / "frame.npz"
    np.savez(
        f,
        positions=pos,
        velocity=rng.normal(size=(30, 3)),
        density=np.ones(30),
        time=np.float64(0.25),
        grid=np.zeros(7),
    )
    data = read_particle_data(f)
    assert data.names == ("velocity", "density")  # the scalar and the length-7 array are not per particle
    np.testing.assert_array_equal(data.positions, pos)


def test_formats_without_named_attributes(tmp_path):
    pos = np.random.default_rng(3).uniform(size=(10, 3))
    np.save(tmp_path / "a.npy", pos)
    (tmp_path / "a.xyz").write_text("\n".join(" ".join(map(repr, p)) + " 7.0" for p in pos))
    for f in ("a.npy", "a.xyz"):
        data = read_particle_data(tmp_path / f)
        assert data.attributes == {} and len(data) == 10


def test_requested_attributes_and_errors(tmp_path):
    data = read_particle_data(BGEO_ATTRS, ["velocity", "vel", "RHO"])
    assert data.names == ("velocity", "density")
    with pytest.raises(ParticleFileError, match=r"no particle attribute 'pressure'.*available: id, density, velocity"):
        read_particle_data(BGEO_ATTRS, ["pressure"])
    with pytest.raises(InputTypeError, match="sequence of str"):
        read_particle_data(BGEO_ATTRS, "velocity")  # type: ignore[arg-type]
    with pytest.raises(ParticleFileError, match="no such file"):
        read_particle_data(tmp_path / "missing.bgeo")
    f = tmp_path / "short.npz"
    np.savez(f, positions=np.zeros((4, 3)), velocity=np.zeros((4, 3)))
    with pytest.raises(ParticleFileError, match="no particle attribute 'density'"):
        read_particle_data(f, ["density"])


def test_particle_data_is_validated_frozen_and_subsettable():
    pos = np.zeros((5, 3))
    vel = np.ones((5, 3))
    data = ParticleData(pos, {"velocity": vel, "id": np.arange(5).reshape(5, 1)})
    assert data.attributes["id"].shape == (5,)
    assert pos.flags.writeable and vel.flags.writeable  # the caller's arrays stay theirs
    assert not data.positions.flags.writeable and not data.attributes["velocity"].flags.writeable
    with pytest.raises(TypeError):
        data.attributes["x"] = vel  # type: ignore[index]
    sub = data.subset(np.array([True, False, True, False, False]))
    assert len(sub) == 2 and sub.attributes["id"].tolist() == [0, 2]
    assert len(data.to_point_cloud().points) == 5
    with pytest.raises(InputError, match=r"attribute 'velocity' has 4 values for 5 particles"):
        ParticleData(pos, {"velocity": np.ones((4, 3))})
    with pytest.raises(InputError, match="positions"):
        ParticleData(np.zeros((5, 2)), {})
    with pytest.raises(InputError, match="unsupported dtype"):
        ParticleData(pos, {"bad": np.array([object()] * 5)})


# --------------------------------------------------------------------------- meshes out
@pytest.fixture
def mesh() -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_sphere(0.5, 10)
    m.compute_vertex_normals()
    return m


def _gltf_counts(path: Path) -> tuple[int, int]:
    """(vertex count, triangle count) from a glTF/GLB's accessors (Open3D embeds the buffer)."""
    raw = path.read_bytes()
    if raw[:4] == b"glTF":
        (length,) = struct.unpack_from("<I", raw, 12)
        doc = json.loads(raw[20 : 20 + length])
    else:
        doc = json.loads(raw)
    prim = doc["meshes"][0]["primitives"][0]
    for buf in doc["buffers"]:  # the embedded buffer decodes to its declared length
        assert len(base64.b64decode(buf["uri"].split(",", 1)[1])) == buf["byteLength"]
    return doc["accessors"][prim["attributes"]["POSITION"]]["count"], doc["accessors"][prim["indices"]]["count"] // 3


@pytest.mark.parametrize("ext", MESH_EXTENSIONS)
def test_every_mesh_format_round_trips_counts(mesh, tmp_path, ext):
    f = write_mesh(mesh, tmp_path / f"m{ext}")
    assert sorted(os.listdir(tmp_path)) == [f"m{ext}"]
    v, t = len(mesh.vertices), len(mesh.triangles)
    if ext in (".gltf", ".glb"):
        assert _gltf_counts(f) == (v, t)  # Open3D's reader (assimp) cannot read back the GLB it writes
    elif ext in (".vtk", ".vtu"):
        back = meshio.read(f)
        assert back.points.shape == (v, 3) and back.cells_dict["triangle"].shape == (t, 3)
        np.testing.assert_array_equal(back.cells_dict["triangle"], np.asarray(mesh.triangles))
        np.testing.assert_array_equal(back.points, np.asarray(mesh.vertices))
    else:
        back = o3d.io.read_triangle_mesh(str(f))
        assert len(back.triangles) == t
        if ext == ".stl":  # STL stores three corners per triangle; the reader merges some of them
            assert np.unique(np.asarray(back.vertices).round(6), axis=0).shape[0] == v
        else:
            assert len(back.vertices) == v


@pytest.mark.parametrize("ext", ATTRIBUTE_MESH_EXTENSIONS)
@pytest.mark.parametrize("ascii_", [False, True], ids=["binary", "ascii"])
def test_vertex_attributes_round_trip(mesh, tmp_path, ext, ascii_):
    rng = np.random.default_rng(4)
    v = len(mesh.vertices)
    attrs = {
        "velocity": rng.normal(size=(v, 3)).astype(np.float32),
        "density": rng.uniform(900, 1100, v),
        "id": np.arange(v, dtype=np.int64) * 3,
        "foam": rng.uniform(size=v) > 0.5,
        "age": rng.uniform(0, 4, v).astype(np.float16),  # stored as float32
    }
    f = write_mesh(mesh, tmp_path / f"a{ext}", attributes=attrs, write_ascii=ascii_)
    back = read_particle_data(f)
    assert len(back) == v
    # meshio's ASCII VTU keeps 12 significant digits; everything else is exact.
    rtol = 1e-11 if (ascii_ and ext == ".vtu") else 0.0
    np.testing.assert_allclose(back.positions, np.asarray(mesh.vertices), rtol=rtol, atol=rtol)
    np.testing.assert_allclose(back.attributes["velocity"], attrs["velocity"].astype(np.float64), rtol=rtol)
    np.testing.assert_allclose(back.attributes["density"], attrs["density"], rtol=rtol)
    assert back.attributes["id"].tolist() == attrs["id"].tolist()
    assert back.attributes["foam"].astype(bool).tolist() == attrs["foam"].tolist()
    np.testing.assert_allclose(back.attributes["age"], attrs["age"].astype(np.float64), rtol=rtol)
    np.testing.assert_allclose(
        back.attributes["normals"], np.asarray(mesh.vertex_normals), rtol=max(rtol, 1e-15), atol=1e-15
    )
    if ext == ".ply":
        tri = o3d.io.read_triangle_mesh(str(f))  # an independent reader of the same file
        np.testing.assert_array_equal(np.asarray(tri.triangles), np.asarray(mesh.triangles))
        if not ascii_:
            cloud = o3d.t.io.read_point_cloud(str(f))
            np.testing.assert_array_equal(cloud.point["velocity_1"].numpy()[:, 0], attrs["velocity"][:, 1])
    else:
        np.testing.assert_array_equal(meshio.read(f).cells_dict["triangle"], np.asarray(mesh.triangles))


@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".gltf"])
def test_open3d_own_writers_drop_vertex_attributes(mesh, tmp_path, ext):
    """Why write_mesh has its own PLY writer: Open3D 0.20 loses custom vertex attributes
    in every format (if this starts failing, Open3D learned to keep them)."""
    t = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    t.vertex["velocity"] = o3d.core.Tensor(np.ones((len(mesh.vertices), 3), np.float32))
    f = tmp_path / f"o3d{ext}"
    assert o3d.t.io.write_triangle_mesh(str(f), t)
    back = o3d.t.io.read_triangle_mesh(str(f))
    assert len(back.vertex["positions"]) == len(mesh.vertices)
    assert not any(k.startswith("velocity") for k in back.vertex)
    if ext == ".ply":
        assert b"velocity" not in f.read_bytes()[:2000]


def test_tensor_mesh_vertex_attributes_are_written(mesh, tmp_path):
    t = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    vel = np.random.default_rng(5).normal(size=(len(mesh.vertices), 3)).astype(np.float32)
    t.vertex["velocity"] = o3d.core.Tensor(vel)
    back = read_particle_data(write_mesh(t, tmp_path / "t.vtk"))
    np.testing.assert_array_equal(back.attributes["velocity"], vel.astype(np.float64))


def test_mesh_attribute_errors(mesh, tmp_path):
    v = len(mesh.vertices)
    with pytest.raises(InputError, match=r"\.obj keeps no per-vertex attributes.*\.ply, \.vtk, \.vtu"):
        write_mesh(mesh, tmp_path / "m.obj", attributes={"velocity": np.zeros((v, 3))})
    with pytest.raises(InputError, match=rf"shape \({v},\)"):
        write_mesh(mesh, tmp_path / "m.ply", attributes={"velocity": np.zeros((v + 1, 3))})
    with pytest.raises(InputError, match="whitespace"):
        write_mesh(mesh, tmp_path / "m.ply", attributes={"my velocity": np.zeros(v)})
    with pytest.raises(InputError, match="reserved"):
        write_mesh(mesh, tmp_path / "m.ply", attributes={"nx": np.zeros(v)})
    with pytest.raises(InputError, match="collide"):
        write_mesh(mesh, tmp_path / "m.ply", attributes={"a": np.zeros((v, 2)), "a_0": np.zeros(v)})
    with pytest.raises(InputError, match="beyond 32 bits"):
        write_mesh(mesh, tmp_path / "m.vtk", attributes={"id": np.full(v, 2**40)})
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- VDB extra grids
@pytest.fixture
def ball_surface() -> FluidSurface:
    """An analytic ball of radius 0.6 as a narrow band (h = 0.05, band 0.2)."""
    x = np.arange(-20, 21) * 0.05
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    phi = np.sqrt(X**2 + Y**2 + Z**2) - 0.6
    return FluidSurface.from_dense(phi, (-1.0, -1.0, -1.0), 0.05, band=0.2, stats={"feature_voxel_size": 0.1})


def _swirl(p: np.ndarray) -> np.ndarray:
    """A velocity field (M, 3) that is exactly zero on the z axis."""
    return np.stack([-p[:, 1], p[:, 0], np.zeros(len(p))], axis=1)


def test_extra_grids_next_to_the_level_set(ball_surface, tmp_path):
    from o3d_fluidsurf.formats.vdb import band_nodes, write_vdb
    from o3d_fluidsurf.formats.vdb_read import read_vdb, read_vdb_grid

    plain = tmp_path / "plain.vdb"
    write_vdb(ball_surface, plain)
    f = tmp_path / "extra.vdb"
    nodes = band_nodes(ball_surface)
    speed = np.linalg.norm(nodes * 0.05, axis=1)
    write_vdb(ball_surface, f, extra_grids={"vel": _swirl, "speed": speed})

    a, b = read_vdb(plain), read_vdb(f)  # the level set reads back as without extra grids
    np.testing.assert_array_equal(a.to_dense()[2], b.to_dense()[2])
    assert b.stats["vdb_grid"] == "surface"

    order = np.lexsort((nodes[:, 2], nodes[:, 1], nodes[:, 0]))
    ijk, vel, h = read_vdb_grid(f, "vel")
    assert h == pytest.approx(0.05)
    np.testing.assert_array_equal(ijk, nodes[order])  # active exactly on the band, zero vectors included
    assert (~vel.any(axis=1)).sum() > 0
    np.testing.assert_array_equal(vel, _swirl(nodes[order] * 0.05).astype(np.float32))
    ijk_s, sp, _ = read_vdb_grid(f, "speed")
    np.testing.assert_array_equal(ijk_s, nodes[order])
    np.testing.assert_array_equal(sp, speed[order].astype(np.float32))
    with pytest.raises(VDBError, match="no grid named 'density'.*'vel'"):
        read_vdb_grid(f, "density")
    # a fluid at rest: every band voxel active although all equal the background 0
    rest = tmp_path / "rest.vdb"
    write_vdb(ball_surface, rest, extra_grids={"vel": lambda p: np.zeros_like(p), "density": np.zeros(len(nodes))})
    for grid in ("vel", "density"):
        ijk_r, v_r, _ = read_vdb_grid(rest, grid)
        np.testing.assert_array_equal(ijk_r, nodes[order])
        assert not v_r.any()
    from o3d_fluidsurf.formats.vdb import import_openvdb

    g = import_openvdb().read(str(rest), "vel")
    assert tuple(g.background) == (0.0, 0.0, 0.0) and g.getConstAccessor().getValue((10**6, 0, 0)) == (0.0, 0.0, 0.0)


@pytest.mark.skipif(VDB_PRINT is None, reason="vdb_print (libopenvdb-tools) is not installed")
def test_vdb_print_lists_every_grid(ball_surface, tmp_path):
    from o3d_fluidsurf.formats.vdb import band_nodes, write_vdb

    f = tmp_path / "extra.vdb"
    write_vdb(ball_surface, f, extra_grids={"vel": _swirl, "density": lambda p: 1000.0 + p[:, 2]})
    out = subprocess.run([VDB_PRINT, str(f)], capture_output=True, text=True, timeout=60, check=True).stdout
    rows = {line.split()[0]: line.split()[1] for line in out.splitlines() if line.strip()}
    assert rows == {"surface": "float", "vel": "vec3s", "density": "float"}
    meta = subprocess.run([VDB_PRINT, "-m", str(f)], capture_output=True, text=True, timeout=60, check=True).stdout
    sections: dict[str, dict[str, str]] = {}
    for line in meta.splitlines():
        if line and not line.startswith(" "):
            current = sections.setdefault(line.split()[0], {})
        elif ":" in line:
            key, _, value = line.strip().partition(":")
            current[key] = value.strip()
    assert sections["vel"]["vector_type"] == "contravariant relative"
    assert sections["vel"]["class"] == sections["density"]["class"] == "unknown"
    assert sections["surface"]["class"] == "level set"
    n_band = str(len(band_nodes(ball_surface)))
    assert sections["vel"]["file_voxel_count"] == sections["density"]["file_voxel_count"] == n_band


def test_extra_grid_errors(ball_surface, tmp_path):
    from o3d_fluidsurf.formats.vdb import write_vdb

    f = tmp_path / "x.vdb"
    with pytest.raises(InputError, match=r"extra grid 'vel'.*shape"):
        write_vdb(ball_surface, f, extra_grids={"vel": np.zeros((3, 3))})
    with pytest.raises(InputError, match="level set's name"):
        write_vdb(ball_surface, f, extra_grids={"surface": lambda p: p[:, 0]})
    with pytest.raises(InputError, match="finite"):
        write_vdb(ball_surface, f, extra_grids={"d": lambda p: np.full(len(p), np.nan)})
    with pytest.raises(InputTypeError, match="mapping"):
        write_vdb(ball_surface, f, extra_grids=[("vel", _swirl)])  # type: ignore[arg-type]
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- write_frame
@pytest.fixture
def ball_data() -> ParticleData:
    """Particles filling the ball, with a swirling velocity, densities and ids."""
    g = np.arange(-12, 13) * 0.05
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    p = p[np.linalg.norm(p, axis=1) < 0.6]
    return ParticleData(p, {"velocity": _swirl(p), "density": 1000.0 + p[:, 2], "id": np.arange(len(p))})


def test_write_frame_with_attributes(ball_surface, ball_data, tmp_path):
    from o3d_fluidsurf.formats.vdb import band_nodes
    from o3d_fluidsurf.formats.vdb_read import read_vdb_grid

    vdb, ply = tmp_path / "f.vdb", tmp_path / "f.ply"
    written = write_frame(ball_surface, vdb_path=vdb, mesh_path=ply, particles=ball_data, attributes=("v", "rho"))
    assert written == [vdb, ply]
    assert sorted(os.listdir(tmp_path)) == ["f.ply", "f.vdb"]
    R = 3 * 0.1
    mesh_back = read_particle_data(ply)
    want = interpolate(ball_data.positions, ball_data.attributes["velocity"], mesh_back.positions, R)
    np.testing.assert_allclose(mesh_back.attributes["velocity"], want, rtol=1e-6, atol=1e-6)  # float32 in the file
    assert mesh_back.attributes["density"].shape == (len(mesh_back),)

    nodes = band_nodes(ball_surface)
    ijk, vel, _ = read_vdb_grid(vdb, "vel")
    order = np.lexsort((nodes[:, 2], nodes[:, 1], nodes[:, 0]))
    want = interpolate(ball_data.positions, ball_data.attributes["velocity"], nodes[order] * 0.05, R)
    np.testing.assert_array_equal(ijk, nodes[order])
    np.testing.assert_allclose(vel, want, rtol=1e-6, atol=1e-6)
    _, dens, _ = read_vdb_grid(vdb, "density")
    assert dens.shape == (len(nodes),)


def test_write_frame_fails_early_and_leaves_nothing(ball_surface, ball_data, tmp_path, monkeypatch):
    vdb, ply = tmp_path / "f.vdb", tmp_path / "f.ply"
    with pytest.raises(InputError, match=r"no particle attribute 'pressure'.*available: velocity, density, id"):
        write_frame(ball_surface, vdb_path=vdb, mesh_path=ply, particles=ball_data, attributes=["pressure"])
    with pytest.raises(InputError, match=r"\.obj keeps no per-vertex attributes"):
        write_frame(ball_surface, vdb_path=vdb, mesh_path=tmp_path / "f.obj", particles=ball_data, attributes=["vel"])
    with pytest.raises(InputError, match="'id' .*cannot be a VDB grid"):
        write_frame(ball_surface, vdb_path=vdb, particles=ball_data, attributes=["id"])
    with pytest.raises(InputError, match="no particles given"):
        write_frame(ball_surface, vdb_path=vdb, attributes=["vel"])
    with pytest.raises(InputTypeError, match="not a str"):
        write_frame(ball_surface, vdb_path=vdb, particles=ball_data, attributes="vel")  # type: ignore[arg-type]
    # Integer attributes still go onto the mesh (nearest particle's id).
    write_frame(ball_surface, vdb_path=None, mesh_path=ply, particles=ball_data, attributes=["id"])
    assert read_particle_data(ply).attributes["id"].dtype == np.int64
    ply.unlink()

    from o3d_fluidsurf.formats import frame as outputs

    def broken(*_args, **_kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(outputs, "write_mesh", broken)
    with pytest.raises(OSError, match="disk full"):
        write_frame(ball_surface, vdb_path=vdb, mesh_path=ply, particles=ball_data, attributes=["vel"])
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- example pipelines
def _example(name: str):
    import importlib

    return importlib.import_module(f"pipelines.examples.{name}")


def test_example_crop_decimate_glb(tmp_path, capsys, shipped_model_path):
    example = _example("example_crop_decimate_glb")
    assert example.main(["--input", str(VTU_ATTRS), "--out", str(tmp_path), "--keep", "0.7"]) == 0
    out = capsys.readouterr().out.splitlines()
    glb = Path(out[-1])
    assert glb.suffix == ".glb" and glb.is_file()
    n_v, n_t = _gltf_counts(glb)
    assert n_t > 0 and n_v > 0
    raw = glb.read_bytes()
    (length,) = struct.unpack_from("<I", raw, 12)
    assert "COLOR_0" in json.loads(raw[20 : 20 + length])["meshes"][0]["primitives"][0]["attributes"]
    kept = int(out[0].split(" of ")[0].replace(",", ""))
    assert 0 < kept < 250
    with pytest.raises(SystemExit):
        example.main(["--help"])


def test_example_raycast_sdf_agrees_with_the_mesh(shipped_model_path):
    example = _example("example_raycast_sdf")
    surface = __import__("o3d_fluidsurf").reconstruct(read_particles(VTU_ATTRS))
    r = example.compare(surface, surface.to_mesh(), 3000, seed=1)
    assert r["points"] == 3000
    # The mesh is φ's zero level set: inside/outside must agree nearly everywhere.
    assert r["sign_agreement"] > 0.99 and r["occupancy_agreement"] > 0.99
    assert r["near_median_abs_diff_h"] < 0.25
    assert example.main(["--input", str(VTU_ATTRS), "--points", "500"]) == 0


# --------------------------------------------------------------------------- command line
def test_cli_reconstruct_with_attributes(tmp_path, capsys, shipped_model_path):
    from o3d_fluidsurf.cli import main
    from o3d_fluidsurf.formats.vdb_read import read_vdb_grid

    vdb, vtk = tmp_path / "f.vdb", tmp_path / "f.vtk"
    argv = [
        "reconstruct",
        str(VTU_ATTRS),
        "-o",
        str(vdb),
        "--mesh",
        str(vtk),
        "--attributes",
        "vel, pressure",
        "--no-progress",
    ]
    assert main(argv) == 0
    mesh = read_particle_data(vtk)
    assert mesh.attributes["velocity"].shape == (len(mesh), 3) and mesh.attributes["pressure"].shape == (len(mesh),)
    assert read_vdb_grid(vdb, "vel")[1].shape[1] == 3 and read_vdb_grid(vdb, "pressure")[1].ndim == 1

    capsys.readouterr()
    assert main(["reconstruct", str(BGEO_ATTRS), "-o", str(tmp_path / "g.vdb"), "--attributes", "temperature"]) == 2
    err = capsys.readouterr().err
    assert "no particle attribute 'temperature'" in err and "available: id, density, velocity" in err
    assert main(["reconstruct", str(VTU_ATTRS), "-o", str(tmp_path / "g.vdb"), "--mesh", str(tmp_path / "g.obj"),
                 "--attributes", "velocity"]) == 2  # fmt: skip
    assert "keeps no per-vertex attributes" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["f.vdb", "f.vtk"]
