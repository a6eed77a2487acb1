"""Start-up (issue 23, part 1): the command line meshes and writes without Open3D.

Meshes stay numpy arrays (:class:`~o3d_fluidsurf.structures.mesh.ArrayMesh`) unless an
Open3D operation is asked for; PLY, OBJ and binary STL are our own writers. Each is
compared here with Open3D: the normals bit for bit, the files through Open3D's readers.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.errors import OutputError
from o3d_fluidsurf.formats.checks import check_mesh_file, check_written_mesh
from o3d_fluidsurf.formats.mesh_files import write_mesh
from o3d_fluidsurf.ops.mesh_options import MeshOptions, mesh_level_set, mesh_level_set_arrays
from o3d_fluidsurf.structures.mesh import ArrayMesh, vertex_normals
from o3d_fluidsurf.surface import FluidSurface

DATA = Path(__file__).parent / "data"
H = 0.01


def _blobs() -> FluidSurface:
    """Two overlapping balls off the grid's symmetry: a closed mesh of a few thousand triangles."""
    n = 40
    x = -0.2 + np.arange(n) * H
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    a = np.sqrt((X - 0.0013) ** 2 + (Y - 0.0021) ** 2 + (Z + 0.0007) ** 2) - 0.09
    b = np.sqrt((X - 0.07) ** 2 + (Y - 0.05) ** 2 + (Z - 0.03) ** 2) - 0.06
    return FluidSurface.from_dense(np.minimum(a, b), (-0.2, -0.2, -0.2), H, band=4 * H)


@pytest.fixture(scope="module")
def blobs() -> FluidSurface:
    return _blobs()


def _open3d_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    m.compute_vertex_normals()
    return np.asarray(m.vertex_normals)


def test_vertex_normals_are_open3ds_bit_for_bit(blobs):
    mesh = mesh_level_set_arrays(blobs)
    assert mesh.triangles.shape[0] > 1000
    np.testing.assert_array_equal(mesh.vertex_normals, _open3d_normals(mesh.vertices, mesh.triangles))
    # a mesh with an unused vertex and a degenerate triangle: zero normals stay zero, as in Open3D
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [0, 1, 4]], np.int32)
    np.testing.assert_array_equal(vertex_normals(v, f), _open3d_normals(v, f))


@pytest.mark.parametrize(
    "options",
    [None, MeshOptions(), MeshOptions(normals=True, aabb=((-1, -1, 0.0), (1, 1, 1))), MeshOptions(smooth_iters=3)],
    ids=["none", "default", "normals+aabb", "field-smoothing"],
)
def test_array_and_open3d_paths_give_the_same_mesh(options):
    a = mesh_level_set_arrays(_blobs(), options=options)
    b = mesh_level_set(_blobs(), options=options)
    np.testing.assert_array_equal(a.vertices, np.asarray(b.vertices))
    np.testing.assert_array_equal(a.triangles, np.asarray(b.triangles))
    np.testing.assert_array_equal(a.vertex_normals, np.asarray(b.vertex_normals))
    if options is None or not options.normals:  # face averages: Open3D's own on the final mesh
        np.testing.assert_array_equal(a.vertex_normals, _open3d_normals(a.vertices, a.triangles))


@pytest.mark.parametrize("method", ["taubin", "laplacian"])
def test_open3d_steps_round_trip_through_arrays(method):
    """Decimation and mesh smoothing go through Open3D and back: the result is Open3D's."""
    opts = MeshOptions(smooth_iters=2, smooth_method=method, decimate=1500)
    a = mesh_level_set_arrays(_blobs(), options=opts)
    assert 0 < a.triangles.shape[0] <= 1500
    np.testing.assert_array_equal(a.vertex_normals, _open3d_normals(a.vertices, a.triangles))
    b = mesh_level_set(_blobs(), options=opts)
    np.testing.assert_array_equal(a.vertices, np.asarray(b.vertices))
    np.testing.assert_array_equal(a.triangles, np.asarray(b.triangles))


@pytest.mark.parametrize("normals", [True, False], ids=["normals", "no-normals"])
@pytest.mark.parametrize("kind", ["arrays", "open3d"])
def test_our_obj_reads_back_exactly_in_open3d(blobs, tmp_path, normals, kind):
    mesh = mesh_level_set_arrays(blobs)
    if not normals:
        mesh = ArrayMesh(mesh.vertices, mesh.triangles)
    given = mesh if kind == "arrays" else mesh.to_open3d()
    path = write_mesh(given, tmp_path / "m.obj")
    assert path.read_bytes().startswith(b"# Created by o3d_fluidsurf")  # ours, not Open3D's
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.vertices) == len(mesh.vertices) and len(back.triangles) == len(mesh.triangles)
    # Open3D's reader (tinyobjloader: float32) numbers the vertices in the order the faces
    # first use them: compare each triangle's corners and, with normals, their normals
    tb, tm = np.asarray(back.triangles), mesh.triangles

    def f32(a: np.ndarray) -> np.ndarray:
        return a.astype(np.float32).astype(np.float64)

    np.testing.assert_array_equal(np.asarray(back.vertices)[tb], f32(mesh.vertices[tm]))
    assert back.has_vertex_normals() == normals
    if normals:
        # (the reader renormalises them: float32 rounding, then a last bit of float64)
        np.testing.assert_allclose(np.asarray(back.vertex_normals)[tb], f32(mesh.vertex_normals[tm]), atol=1e-12)
    # the file itself keeps every digit of the float64s
    lines = path.read_text().splitlines()
    v = np.array([[float(w) for w in ln.split()[1:]] for ln in lines if ln.startswith("v ")])
    np.testing.assert_array_equal(v, mesh.vertices)
    if normals:
        vn = np.array([[float(w) for w in ln.split()[1:]] for ln in lines if ln.startswith("vn ")])
        np.testing.assert_array_equal(vn, mesh.vertex_normals)


@pytest.mark.parametrize("kind", ["arrays", "open3d"])
def test_our_binary_stl_matches_open3ds(blobs, tmp_path, kind):
    mesh = mesh_level_set_arrays(blobs)
    given = mesh if kind == "arrays" else mesh.to_open3d()
    ours = write_mesh(given, tmp_path / "ours.stl")
    assert ours.read_bytes().startswith(b"Created by o3d_fluidsurf")
    ref = o3d.geometry.TriangleMesh(mesh.to_open3d())
    ref.compute_triangle_normals()
    theirs = tmp_path / "open3d.stl"
    assert o3d.io.write_triangle_mesh(str(theirs), ref)
    # the same triangles, corners and face normals as Open3D's writer, byte for byte past the header
    assert ours.stat().st_size == theirs.stat().st_size == 84 + 50 * mesh.triangles.shape[0]
    assert ours.read_bytes()[80:] == theirs.read_bytes()[80:]
    back = o3d.io.read_triangle_mesh(str(ours))
    corners = np.asarray(back.vertices)[np.asarray(back.triangles)]
    np.testing.assert_array_equal(corners, mesh.vertices[mesh.triangles].astype(np.float32).astype(np.float64))


def test_a_cut_obj_is_refused(blobs, tmp_path):
    mesh = mesh_level_set_arrays(blobs)
    path = write_mesh(mesh, tmp_path / "m.obj")
    raw = path.read_bytes()
    n = mesh.triangles.shape[0]
    assert check_written_mesh(path, n) is None and check_mesh_file(path) is None
    last_v = raw.rindex(b"\nv")
    for cut in (len(raw) - 1, len(raw) - 7, raw.rindex(b"\nf ") + 1, len(raw) // 2, last_v + 1):
        path.write_bytes(raw[:cut])
        assert check_written_mesh(path, n) is not None, cut
    path.write_bytes(raw[: raw.index(b"\nf ") + 1])  # every vertex, no face
    assert check_mesh_file(path) == "OBJ with no faces"


def test_a_short_obj_write_leaves_nothing(blobs, tmp_path, monkeypatch):
    """A writer that stops early (a full disk OpenVDB/Open3D-style: no error) is caught by the check."""
    import o3d_fluidsurf.formats.mesh_files as mf

    real = mf._write_obj

    def short(tmp, mesh):
        real(tmp, mesh)
        with open(tmp, "r+b") as fh:
            fh.truncate(fh.seek(0, 2) // 2)

    monkeypatch.setattr(mf, "_write_obj", short)
    with pytest.raises(OutputError):
        write_mesh(mesh_level_set_arrays(blobs), tmp_path / "m.obj")
    assert list(tmp_path.iterdir()) == []


def test_cli_reconstruct_writes_vdb_and_meshes_without_importing_open3d(tmp_path, shipped_model_path):
    frame = DATA / "dam_break_frame_9_6859_particles.bgeo"
    code = (
        "import sys; from o3d_fluidsurf.cli.main import main; "
        f"frame, out = {str(frame)!r}, {str(tmp_path)!r}; "
        "rc = [main(['reconstruct', frame, '-o', out + '/f.vdb', '--mesh', out + f'/f{e}', '--no-progress']) "
        "for e in ('.ply', '.obj', '.stl')]; "
        "assert rc == [0, 0, 0], rc; assert 'open3d' not in sys.modules, 'open3d was imported'; print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stdout + proc.stderr
    for ext in (".ply", ".obj", ".stl"):
        back = o3d.io.read_triangle_mesh(str(tmp_path / f"f{ext}"))
        assert len(back.triangles) > 1000, ext


_EXIT_CODE = """
import atexit, sys, threading, time
from o3d_fluidsurf.cli.safety import exit_now
atexit.register(lambda: print("atexit ran", flush=True))
sys.stdout.write("buffered, no newline")  # must reach the pipe
if sys.argv[1] in ("thread", "daemon", "forced"):  # the interpreter joins all but the daemon
    threading.Thread(target=time.sleep, args=(0.5,), daemon=sys.argv[1] == "daemon").start()
exit_now(3, force=sys.argv[1] == "forced")
"""


@pytest.mark.parametrize("case", ["fast", "daemon", "thread", "slow-env", "forced"])
def test_exit_now_skips_the_teardown_only_when_safe(case):
    env = {**__import__("os").environ}
    if case == "slow-env":
        env["O3D_FLUIDSURF_SLOW_EXIT"] = "1"
    proc = subprocess.run([sys.executable, "-c", _EXIT_CODE, case], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.startswith("buffered, no newline")
    # the normal shutdown (atexit handlers, thread joins) only where something may need it
    assert ("atexit ran" in proc.stdout) == (case in ("thread", "slow-env")), proc.stdout


def test_the_console_script_keeps_its_output_and_status(tmp_path):
    """``python -m o3d_fluidsurf`` through the fast exit: every line and the exit status arrive."""
    ok = subprocess.run([sys.executable, "-m", "o3d_fluidsurf", "--version"], capture_output=True, text=True)
    assert ok.returncode == 0 and ok.stdout.startswith("o3d-fluidsurf ")
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "o3d_fluidsurf",
            "reconstruct",
            str(tmp_path / "none.bgeo"),
            "-o",
            str(tmp_path / "f.vdb"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and bad.stderr.startswith("o3d-fluidsurf: error: ") and bad.stderr.endswith("\n")
