"""Particle readers, atomic writes and mesh output (o3d_fluidsurf.formats)."""

from __future__ import annotations

import gzip
import os
import shutil
import stat
import struct
from pathlib import Path

import meshio
import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.errors import FluidSurfError, InputError, InputTypeError, MeshError, ParticleFileError
from o3d_fluidsurf.formats.atomic import atomic_output, write_atomic
from o3d_fluidsurf.formats.mesh_files import write_mesh
from o3d_fluidsurf.formats.particle_files import read_particles

DATA = Path(__file__).parent / "data"
BGEO_24389 = DATA / "dam_break_frame_23_24389_particles.bgeo"
BGEO_6859 = DATA / "dam_break_frame_9_6859_particles.bgeo"


@pytest.fixture
def cloud_points() -> np.ndarray:
    """``(57, 3) float64`` positions off the origin, with a negative axis."""
    rng = np.random.default_rng(7)
    return rng.uniform(-1.0, 1.0, (57, 3)) * [1.0, 2.0, 0.5] + [10.0, -3.0, 0.25]


def _listing(directory: Path) -> list[str]:
    return sorted(os.listdir(directory))


# --------------------------------------------------------------------------- BGEO
def _bgeo_bytes(points: np.ndarray, attrs=(), *, version: int = 5) -> bytes:
    """Classic BGEO V5 as Partio writes it.

    ``attrs``: ``(name, size, houdini_type, default_block, per_point (N, size) >i4 or >f4)``.
    """
    n = len(points)
    out = [b"BgeoV", struct.pack(">9i", version, n, 0, 0, 0, len(attrs), 0, 0, 0)]
    for name, size, kind, default, _ in attrs:
        out += [struct.pack(">H", len(name)), name.encode(), struct.pack(">Hi", size, kind), default]
    cols = [points.astype(">f4"), np.full((n, 1), 1.0, ">f4")]  # P = (x, y, z, w=1)
    cols += [a.view(">f4").reshape(n, -1) for *_, a in attrs]
    out.append(np.hstack(cols).astype(">f4").tobytes())
    out.append(b"\x00\xff")
    return b"".join(out)


def test_bgeo_splishsplash_frames():
    big = read_particles(BGEO_24389)
    assert big.shape == (24389, 3) and big.dtype == np.float64 and big.flags.c_contiguous
    np.testing.assert_allclose(big[0], [0.4560402, 0.1329356, 0.1653251], rtol=1e-5)
    np.testing.assert_allclose(big.min(axis=0), [-1.5132833, 0.0314089, -0.7644619], rtol=1e-5)
    np.testing.assert_allclose(big.max(axis=0), [1.5161357, 3.9659164, 0.7656754], rtol=1e-5)

    # This frame has point attributes (id int, density float, velocity vector) after P.
    small = read_particles(BGEO_6859)
    assert small.shape == (6859, 3)
    np.testing.assert_allclose(small[0], [-1.9102242, 0.0586448, 0.1578939], rtol=1e-5)
    assert np.all(small[:, 1] > 0.0)  # a dam break above the floor: no attribute words read as y


def test_bgeo_matches_pysplashsurf_reader():
    """Cross-check against the reader that splashsurf's Python bindings ship."""
    bgeo = pytest.importorskip("pysplashsurf.bgeo")
    for path in (BGEO_24389, BGEO_6859):
        ref = bgeo.readbgeo_to_meshio(str(path)).points
        np.testing.assert_array_equal(read_particles(path), ref.astype(np.float64))


def test_bgeo_uncompressed_and_gz_extension(tmp_path):
    raw = gzip.decompress(BGEO_6859.read_bytes())
    plain = tmp_path / "frame.bgeo"
    plain.write_bytes(raw)
    gz = tmp_path / "frame.BGEO.GZ"
    shutil.copy(BGEO_6859, gz)
    expected = read_particles(BGEO_6859)
    np.testing.assert_array_equal(read_particles(plain), expected)
    np.testing.assert_array_equal(read_particles(gz), expected)


def test_bgeo_written_with_all_attribute_kinds(tmp_path, cloud_points):
    n = len(cloud_points)
    ids = np.arange(n, dtype=">i4").reshape(n, 1)
    vel = np.linspace(-5, 5, n * 3, dtype=">f4").reshape(n, 3)
    names = np.zeros((n, 1), ">i4")
    index_default = struct.pack(">i", 2) + struct.pack(">H", 5) + b"water" + struct.pack(">H", 3) + b"oil"
    attrs = [
        ("id", 1, 1, struct.pack(">i", 0), ids),
        ("v", 3, 5, struct.pack(">3f", 0, 0, 0), vel),
        ("phase", 1, 4, index_default, names),
    ]
    path = tmp_path / "attrs.bgeo"
    path.write_bytes(gzip.compress(_bgeo_bytes(cloud_points, attrs)))
    np.testing.assert_array_equal(read_particles(path), cloud_points.astype(np.float32).astype(np.float64))


def _refused(path: Path, match: str) -> ParticleFileError:
    """Assert that ``read_particles(path)`` raises a ParticleFileError matching ``match``; return it."""
    with pytest.raises(ParticleFileError, match=match) as info:
        read_particles(path)
    return info.value


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b[: len(b) // 2], "truncated"),
        (lambda b: b"Bgxx" + b[4:], "not a BGEO file"),
        (lambda b: b"\x7fNSJb" + b[5:], "binary-JSON"),
        (lambda b: b[:5] + struct.pack(">i", 6) + b[9:], "version 6"),
        (lambda b: b[:30], "truncated BGEO header"),
    ],
)
def test_bgeo_corrupt(tmp_path, cloud_points, mutate, message):
    path = tmp_path / "bad.bgeo"
    path.write_bytes(mutate(_bgeo_bytes(cloud_points)))
    assert str(path) in str(_refused(path, message))


def test_bgeo_no_points_and_bad_gzip(tmp_path):
    empty = tmp_path / "empty.bgeo"
    empty.write_bytes(_bgeo_bytes(np.zeros((0, 3))))
    with pytest.raises(ParticleFileError, match="no points"):
        read_particles(empty)
    broken = tmp_path / "broken.bgeo"
    broken.write_bytes(BGEO_6859.read_bytes()[:1000])
    with pytest.raises(ParticleFileError, match="gzip"):
        read_particles(broken)


# --------------------------------------------------------------------------- VTK / VTU
@pytest.mark.parametrize(
    "name, n",
    [
        ("cube_2366_particles.vtk", 2366),
        ("double_dam_break_frame_01_4732_particles.vtk", 4732),
        ("free_particles_125_particles.vtk", 125),
        ("fluid_250_particles.vtu", 250),
    ],
)
def test_vtk_files(name, n):
    positions = read_particles(DATA / name)
    assert positions.shape == (n, 3) and positions.dtype == np.float64
    np.testing.assert_array_equal(positions, np.asarray(meshio.read(DATA / name).points, dtype=np.float64))


@pytest.mark.parametrize("ext", [".vtu", ".vtk"])
def test_vtk_round_trip(tmp_path, cloud_points, ext):
    path = tmp_path / f"cloud{ext}"
    cells = [("vertex", np.arange(len(cloud_points)).reshape(-1, 1))]
    meshio.write(path, meshio.Mesh(cloud_points, cells))
    np.testing.assert_array_equal(read_particles(path), cloud_points)


@pytest.mark.parametrize("ext", [".vtk", ".vtu"])
def test_vtk_corrupt_raises_not_exits(tmp_path, capfd, ext):
    garbage = tmp_path / f"garbage{ext}"
    garbage.write_bytes(b"this is not a dataset\n" * 3)
    truncated = tmp_path / f"truncated{ext}"
    source = DATA / ("cube_2366_particles.vtk" if ext == ".vtk" else "fluid_250_particles.vtu")
    truncated.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    for path in (garbage, truncated):
        with pytest.raises(ParticleFileError, match=f"not a readable \\{ext} file") as info:
            read_particles(path)
        assert str(path) in str(info.value)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # meshio.read() would print and sys.exit(1)


# --------------------------------------------------------------------------- PLY
@pytest.mark.parametrize("ascii_", [False, True])
def test_ply_round_trip(tmp_path, cloud_points, ascii_):
    path = tmp_path / "cloud.ply"
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points))
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii_)
    np.testing.assert_allclose(read_particles(path), cloud_points, rtol=0, atol=1e-12 if not ascii_ else 1e-4)


def test_ply_of_a_mesh_and_upper_case_extension(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=6)
    path = tmp_path / "SPHERE.PLY"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    np.testing.assert_allclose(read_particles(path), np.asarray(mesh.vertices), atol=1e-6)


def test_ply_float32_vertices(tmp_path, cloud_points):
    path = tmp_path / "f32.ply"
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(cloud_points)}\n"
    header += "property float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n"
    rows = np.zeros(len(cloud_points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1")])
    rows["x"], rows["y"], rows["z"] = cloud_points.T
    path.write_bytes(header.encode() + rows.tobytes())
    np.testing.assert_array_equal(read_particles(path), cloud_points.astype(np.float32).astype(np.float64))


@pytest.mark.parametrize(
    "content, message",
    [
        (b"garbage\n", "not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", "end_header"),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n", "no points"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "lack .* z",
        ),
    ],
)
def test_ply_bad_header(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(ParticleFileError, match=message):
        read_particles(path)


@pytest.mark.parametrize("ascii_", [False, True])
def test_ply_truncated_body_is_an_error(tmp_path, cloud_points, capfd, ascii_):
    """Open3D returns a zero-padded cloud for a truncated PLY; we must refuse it."""
    whole = tmp_path / "whole.ply"
    o3d.io.write_point_cloud(
        str(whole), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points)), write_ascii=ascii_
    )
    cut = tmp_path / "cut.ply"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    with pytest.raises(ParticleFileError, match="corrupt or truncated PLY"):
        read_particles(cut)
    out, err = capfd.readouterr()
    assert "RPly" not in out + err  # the C library's diagnostic went into the message instead


# --------------------------------------------------------------------------- XYZ
def test_xyz_text_with_comments_tabs_crlf_and_extra_columns(tmp_path):
    path = tmp_path / "cloud.xyz"
    path.write_bytes(
        b"# exported particles\r\n\r\n1.5 -2 3e-1\r\n4\t5\t6   0.1 0.2 0.3\r\n  # indented comment\r\n"
        b"-7.25 8 9 # trailing comment\r\n"
    )
    np.testing.assert_array_equal(read_particles(path), [[1.5, -2, 0.3], [4, 5, 6], [-7.25, 8, 9]])


def test_xyz_text_round_trip(tmp_path, cloud_points):
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, cloud_points, fmt="%.17g")
    np.testing.assert_array_equal(read_particles(path), cloud_points)


def test_xyz_binary_round_trip(tmp_path, cloud_points):
    path = tmp_path / "cloud.xyz"
    cloud_points.astype("<f4").tofile(path)
    np.testing.assert_array_equal(read_particles(path), cloud_points.astype(np.float32).astype(np.float64))


def test_xyz_binary_vs_text_ambiguity(tmp_path):
    # Twelve bytes of text are also a valid length for one binary particle: text wins.
    text12 = tmp_path / "text12.xyz"
    text12.write_bytes(b"1.0 2.0 3.0\n")
    np.testing.assert_array_equal(read_particles(text12), [[1.0, 2.0, 3.0]])
    # One binary particle is recognised by its control bytes (1.0f is 00 00 80 3f).
    one = tmp_path / "one.xyz"
    np.array([[1.0, 2.0, 3.0]], "<f4").tofile(one)
    np.testing.assert_array_equal(read_particles(one), [[1.0, 2.0, 3.0]])


@pytest.mark.parametrize(
    "content, message",
    [
        (b"1 2 3\n4 five 6\n", "not a text .xyz"),
        (b"1 2\n3 4\n", "not a text .xyz"),
        (b"# only a comment\n\n", "no particles"),
        (b"\x00\x01\x02\x03\x04", "not a multiple of 12"),
        (b"1 2 nan\n", "non-finite"),
    ],
)
def test_xyz_bad(tmp_path, content, message):
    path = tmp_path / "bad.xyz"
    path.write_bytes(content)
    assert str(path) in str(_refused(path, message))


# --------------------------------------------------------------------------- NPY / NPZ
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int32])
def test_npy_round_trip(tmp_path, cloud_points, dtype):
    path = tmp_path / "cloud.npy"
    np.save(path, cloud_points.astype(dtype))
    positions = read_particles(path)
    assert positions.dtype == np.float64
    np.testing.assert_array_equal(positions, cloud_points.astype(dtype).astype(np.float64))


def test_npz_key_priority(tmp_path, cloud_points):
    both = tmp_path / "both.npz"
    np.savez(both, points=cloud_points * 2, positions=cloud_points, velocity=cloud_points * 0)
    np.testing.assert_array_equal(read_particles(both), cloud_points)
    points = tmp_path / "points.npz"
    np.savez_compressed(points, points=cloud_points, velocity=cloud_points * 0)
    np.testing.assert_array_equal(read_particles(points), cloud_points)
    single = tmp_path / "single.npz"
    np.savez(single, cloud_points)  # stored as arr_0
    np.testing.assert_array_equal(read_particles(single), cloud_points)
    ambiguous = tmp_path / "ambiguous.npz"
    np.savez(ambiguous, a=cloud_points, b=cloud_points)
    with pytest.raises(ParticleFileError, match="'a', 'b'"):
        read_particles(ambiguous)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: np.save(p, np.zeros((5, 2))), r"shape \(N, 3\)"),
        (lambda p: np.save(p, np.zeros((0, 3))), "empty"),
        (lambda p: np.save(p, np.array([[1, 2, 3], [4, np.inf, 6]], dtype=float)), "non-finite"),
        (lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True), "not a readable .npy"),
        (lambda p: Path(p).write_bytes(b"\x93NUMPY garbage"), "not a readable .npy"),
        (lambda p: np.savez(open(p, "wb"), positions=np.zeros((3, 3))), "rename it to .npz"),
        (lambda p: np.save(p, np.array([["a", "b", "c"]])), "real numbers"),
    ],
)
def test_npy_bad(tmp_path, make, message):
    path = tmp_path / "bad.npy"
    make(str(path))
    assert str(path) in str(_refused(path, message))


def test_npz_corrupt(tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    _refused(path, "not a readable .npz")


# --------------------------------------------------------------------------- generic errors
def test_generic_errors(tmp_path):
    with pytest.raises(ParticleFileError, match="no such file") as info:
        read_particles(tmp_path / "missing.ply")
    assert "missing.ply" in str(info.value)
    unknown = tmp_path / "cloud.csv"
    unknown.write_text("1,2,3\n")
    with pytest.raises(ParticleFileError, match="unknown particle file extension '.csv'"):
        read_particles(unknown)
    with pytest.raises(ParticleFileError, match="unknown particle file extension"):
        read_particles(tmp_path / ".ply")  # a hidden file named only by an extension
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    with pytest.raises(ParticleFileError, match="not a regular file"):
        read_particles(folder)
    empty = tmp_path / "empty.vtk"
    empty.write_bytes(b"")
    with pytest.raises(ParticleFileError, match="empty"):
        read_particles(empty)
    with pytest.raises(InputTypeError):
        read_particles(42)  # type: ignore[arg-type]


def test_particle_file_error_is_a_value_error():
    assert issubclass(ParticleFileError, ValueError) and issubclass(ParticleFileError, FluidSurfError)


# --------------------------------------------------------------------------- atomic writes
def test_write_atomic_success_keeps_extension_and_normal_mode(tmp_path):
    seen = []

    def writer(tmp: str) -> None:
        seen.append(tmp)
        Path(tmp).write_bytes(b"payload")

    target = tmp_path / "out.ply"
    assert write_atomic(target, writer) == target
    assert target.read_bytes() == b"payload"
    assert _listing(tmp_path) == ["out.ply"]
    tmp_name = Path(seen[0]).name
    assert Path(seen[0]).parent == tmp_path and tmp_name.startswith(".out.tmp") and tmp_name.endswith(".ply")
    reference = tmp_path / "reference"
    reference.write_bytes(b"")  # what open() gives under the current umask, not mkstemp's 0600
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(reference.stat().st_mode)


def test_write_atomic_failure_leaves_target_and_no_temp(tmp_path):
    target = tmp_path / "out.vdb"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)

    def failing(tmp: str) -> None:
        Path(tmp).write_bytes(b"half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        write_atomic(target, failing)
    assert target.read_bytes() == b"old" and _listing(tmp_path) == ["out.vdb"]

    def interrupted(tmp: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(tmp_path / "new.vdb", interrupted)
    assert _listing(tmp_path) == ["out.vdb"]

    # A successful rewrite keeps the permissions the file had.
    write_atomic(target, lambda tmp: Path(tmp).write_bytes(b"new"))
    assert target.read_bytes() == b"new" and stat.S_IMODE(target.stat().st_mode) == 0o640


def test_write_atomic_writer_that_removes_its_file(tmp_path):
    with pytest.raises(OSError, match="left no file"):
        write_atomic(tmp_path / "x.ply", lambda tmp: os.unlink(tmp))
    assert _listing(tmp_path) == []


def test_atomic_output_bad_destinations(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        with atomic_output(tmp_path / "nowhere" / "x.ply"):
            pass
    assert info.value.filename == str(tmp_path / "nowhere")
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(IsADirectoryError):
        with atomic_output(tmp_path / "dir.ply"):
            pass
    assert _listing(tmp_path) == ["dir.ply"]


# --------------------------------------------------------------------------- meshes
@pytest.mark.parametrize("ext", [".ply", ".obj", ".stl", ".off"])
def test_write_mesh_round_trip(tmp_path, ext):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=8)
    path = write_mesh(mesh, tmp_path / f"sphere{ext}")
    assert _listing(tmp_path) == [f"sphere{ext}"]
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.triangles) == len(mesh.triangles)
    assert not mesh.has_triangle_normals()  # STL needs normals: computed on a copy


def test_write_mesh_tensor_mesh(tmp_path):
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box())
    path = write_mesh(mesh, tmp_path / "box.obj")
    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == 12


def test_write_mesh_failure_leaves_nothing(tmp_path, capfd):
    target = tmp_path / "empty.ply"
    target.write_bytes(b"previous")
    with pytest.raises(MeshError, match="could not write"):
        write_mesh(o3d.geometry.TriangleMesh(), target)  # Open3D refuses 0-vertex PLYs
    assert target.read_bytes() == b"previous" and _listing(tmp_path) == ["empty.ply"]
    assert "Open3D" not in capfd.readouterr().out
    with pytest.raises(InputError, match="unsupported mesh extension '.xyz'"):
        write_mesh(o3d.geometry.TriangleMesh.create_box(), tmp_path / "box.xyz")
    with pytest.raises(InputTypeError):
        write_mesh(np.zeros((3, 3)), tmp_path / "box.ply")
    assert _listing(tmp_path) == ["empty.ply"]


# --------------------------------------------------------------------------- particle data
@pytest.mark.parametrize(
    "path", sorted(p for p in DATA.iterdir() if p.is_file() and p.name != "LICENSE-splashsurf"), ids=lambda p: p.name
)
def test_read_particle_data_positions_are_read_particles(path):
    from o3d_fluidsurf.formats.particle_files import read_particle_data

    data = read_particle_data(path)
    np.testing.assert_array_equal(data.positions, read_particles(path))
    assert data.source == path
    assert all(v.shape[0] == len(data) for v in data.attributes.values())


def test_write_mesh_with_attributes_failure_keeps_the_old_file(tmp_path, monkeypatch):
    import o3d_fluidsurf.formats.mesh_files as io_mod

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=4)
    target = tmp_path / "m.ply"
    target.write_bytes(b"previous")

    def broken(tmp, *_args):
        Path(tmp).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(io_mod, "_write_ply", broken)
    with pytest.raises(OSError, match="disk full"):
        write_mesh(mesh, target, attributes={"density": np.ones(len(mesh.vertices))})
    assert target.read_bytes() == b"previous" and _listing(tmp_path) == ["m.ply"]


# ------------------------------------------------------------ JSON particles (issue 18)
def test_json_particles_round_trip(tmp_path):
    import json

    from o3d_fluidsurf.formats.particle_files import PARTICLE_EXTENSIONS, read_particle_data, read_particles

    assert ".json" in PARTICLE_EXTENSIONS
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    p = tmp_path / "frame_50_particles.json"
    p.write_text(json.dumps(pts.tolist()))
    np.testing.assert_array_equal(read_particles(p), pts)
    data = read_particle_data(p)
    np.testing.assert_array_equal(data.positions, pts)
    assert data.names == ()
    p.write_text("[[1, 2, 3], [4, 5, 6]]")  # integers are fine
    np.testing.assert_array_equal(read_particles(p), [[1.0, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    "text,match",
    [
        ("[[1, 2, 3], [4, 5]]", r"particle 1 is not an \[x, y, z\] triple"),
        ('{"positions": []}', "must be a list"),
        ("[[1, 2, true]]", "particle 0 is not"),
        ('[[1, 2, "3"]]', "particle 0 is not"),
        ("[[1, 2, 3]", "not valid JSON"),
        ("[]", "holds no particles"),
        ("[" * 100000, "nested too deeply"),
        ("[[1, 2, NaN]]", "non-finite"),
        ("[[1, 2, 1" + "0" * 400 + "]]", "too large"),
        ("[[1, 2, 1" + "0" * 5000 + "]]", "not a readable JSON"),
    ],
)
def test_json_particles_malformed(tmp_path, text, match):
    p = tmp_path / "bad.json"
    p.write_text(text, encoding="utf-8")
    _refused(p, match)


def test_json_not_utf8(tmp_path):
    p = tmp_path / "bad.json"
    p.write_bytes(b"\xff\xfe[[1,2,3]]")
    _refused(p, "bad.json")


def test_npy_header_claiming_a_huge_array_is_refused(tmp_path):
    """Found by the fuzzer: numpy allocated the header's shape (terabytes) before reading."""
    from o3d_fluidsurf.errors import ParticleFileError
    from o3d_fluidsurf.formats.particle_files import read_particles

    p = tmp_path / "huge.npy"
    blob = np.lib.format.header_data_from_array_1_0(np.zeros((4, 3)))
    blob["shape"] = (10**11, 3)
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, blob)
    p.write_bytes(buf.getvalue() + np.zeros((4, 3)).tobytes())
    with pytest.raises(ParticleFileError, match="truncated or corrupt"):
        read_particles(p)
    q = tmp_path / "huge.npz"
    np.savez(q, positions=np.zeros((4, 3)))
    import zipfile

    with zipfile.ZipFile(q, "w") as z:
        z.writestr("positions.npy", buf.getvalue() + np.zeros((4, 3)).tobytes())
    with pytest.raises(ParticleFileError, match="truncated or corrupt"):
        read_particles(q)
