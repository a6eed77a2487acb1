"""Frame sequences: patterns, resumable outputs, corrupt frames, local and Dask workers, SIGKILL."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ball_particles

import o3d_fluidsurf as fs
from o3d_fluidsurf.cli import main
from o3d_fluidsurf.errors import InputError, InputTypeError, ParticleFileError
from o3d_fluidsurf.formats.checks import check_mesh_file, check_vdb_file, stale_temp_files
from o3d_fluidsurf.formats.mesh_files import write_mesh
from o3d_fluidsurf.formats.particle_files import read_particles
from o3d_fluidsurf.formats.vdb_read import read_vdb
from o3d_fluidsurf.sequence.frames import expand_pattern, output_path
from o3d_fluidsurf.sequence.run import reconstruct_sequence

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SEQ_DIRS = sorted(DATA.glob("sequence_dam_break_*_particles"))
DX = 0.1  # coarse: a frame of the 2,431-particle dam break takes about half a second


@pytest.fixture(scope="module")
def seq_dir() -> Path:
    if not SEQ_DIRS:
        pytest.skip("no sequence fixture (python -m pipelines.tools.make_sequence makes it)")
    return SEQ_DIRS[0]


def _copy_frames(src: Path, dst: Path, numbers) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for k in numbers:
        shutil.copy(src / f"fluid_{k}.bgeo", dst / f"fluid_{k}.bgeo")
    return dst


def _summary(out: str) -> dict[str, int]:
    m = re.search(r"summary: (\d+) frames: (\d+) done, (\d+) skipped \(outputs existed\), (\d+) failed", out)
    assert m, out
    return dict(zip(("frames", "done", "skipped", "failed"), map(int, m.groups())))


def _dense(path: Path) -> tuple[np.ndarray, np.ndarray]:
    values, _h, origin = read_vdb(path).to_dense()
    return values, origin


#: Frames 1–4 at the coarse voxel size, no progress bar: the options of the sequence runs compared with ``reference``.
FRAMES_1_TO_4 = ("-s", "1", "-e", "4", "--voxel-size", str(DX), "--no-progress")


def _sequence_args(
    src: Path, out: Path, *options: str, vdb: str = "s_{}.vdb", mesh: str | None = "m_{}.ply"
) -> list[str]:
    """``sequence <src>/fluid_{}.bgeo -o <out>/<vdb> [--mesh <out>/<mesh>] <options>``."""
    args = ["sequence", str(src / "fluid_{}.bgeo"), "-o", str(out / vdb)]
    if mesh is not None:
        args += ["--mesh", str(out / mesh)]
    return args + list(options)


def _run_frames_1_to_4(capsys: pytest.CaptureFixture[str], seq_dir: Path, out: Path, *options: str) -> str:
    """Run frames 1–4 of ``seq_dir`` into ``out`` with ``options``; check all four were done; its output."""
    rc = main(_sequence_args(seq_dir, out, *FRAMES_1_TO_4, *options))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert _summary(text) == {"frames": 4, "done": 4, "skipped": 0, "failed": 0}
    return text


# ------------------------------------------------------------------------ patterns
def _touch(d: Path, *names: str) -> None:
    d.mkdir(parents=True, exist_ok=True)
    for n in names:
        (d / n).write_bytes(b"x")


def test_pattern_natural_order_range_and_padding(tmp_path):
    d = tmp_path / "in [1]"  # glob metacharacters in the directory must be literal
    _touch(d, "fluid_10.bgeo", "fluid_2.bgeo", "fluid_1.bgeo", "fluid_x.bgeo", "fluid_3.bgeo.bak", "other_4.bgeo")
    frames = expand_pattern(d / "fluid_{}.bgeo")
    assert [f.label for f in frames] == ["1", "2", "10"]
    assert [f.number for f in frames] == [1, 2, 10]
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[2].source == d / "fluid_10.bgeo"
    assert [f.number for f in expand_pattern(d / "fluid_{}.bgeo", 2, 10)] == [2, 10]
    assert [f.number for f in expand_pattern(d / "fluid_{}.bgeo", start=2)] == [2, 10]
    assert [f.number for f in expand_pattern(d / "fluid_{}.bgeo", end=2)] == [1, 2]
    with pytest.raises(InputError, match="no frame .* lies in 3–9"):
        expand_pattern(d / "fluid_{}.bgeo", 3, 9)

    p = tmp_path / "padded"
    _touch(p, "f_0007.bgeo", "f_0010.bgeo", "f_0100.bgeo")
    frames = expand_pattern(p / "f_{}.bgeo")
    assert [f.label for f in frames] == ["0007", "0010", "0100"]
    assert output_path(tmp_path / "out" / "s_{}.vdb", frames[0]) == tmp_path / "out" / "s_0007.vdb"


def test_pattern_errors(tmp_path):
    _touch(tmp_path, "fluid_7.bgeo", "fluid_007.bgeo")
    with pytest.raises(InputError, match="frame 7 matches two files"):
        expand_pattern(tmp_path / "fluid_{}.bgeo")
    with pytest.raises(InputError, match="no file matches"):
        expand_pattern(tmp_path / "none_{}.bgeo")
    with pytest.raises(InputError, match="exactly once, found 0"):
        expand_pattern(tmp_path / "fluid_7.bgeo")
    with pytest.raises(InputError, match="exactly once, found 2"):
        expand_pattern(tmp_path / "fluid_{}_{}.bgeo")
    with pytest.raises(InputError, match="in the file name"):
        expand_pattern(tmp_path / "{}" / "fluid.bgeo")
    with pytest.raises(InputError, match="start frame 5 is after end frame 2"):
        expand_pattern(tmp_path / "fluid_{}.bgeo", 5, 2)


def test_cli_usage_errors(tmp_path, capsys, seq_dir):
    pattern = str(seq_dir / "fluid_{}.bgeo")
    assert main(["sequence", pattern, "-o", str(tmp_path / "s.vdb")]) == 2
    assert "exactly once" in capsys.readouterr().err
    assert main(["sequence", pattern, "-o", str(tmp_path / "s_{}.ply")]) == 2
    assert "must end in .vdb" in capsys.readouterr().err
    assert main(["sequence", pattern, "-o", str(tmp_path / "s_{}.vdb"), "--jobs", "2", "--dask-local", "2"]) == 2
    assert "not allowed with" in capsys.readouterr().err
    assert main(["sequence", str(tmp_path / "x_{}.bgeo"), "-o", str(tmp_path / "s_{}.vdb")]) == 2
    assert "no file matches" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.vdb"))


# ------------------------------------------------------------------ output checks
@pytest.fixture(scope="module")
def small_surface():
    return fs.reconstruct(ball_particles(1500, 0.3), 0.06, threads=1)


def test_vdb_check_against_reader(tmp_path, small_surface):
    path = tmp_path / "s.vdb"
    small_surface.to_vdb(path)
    assert check_vdb_file(path) is None
    read_vdb(path)  # the full reader agrees
    raw = path.read_bytes()
    # Every cut of the file is caught, in the header, the grid table or the voxel data.
    cuts = sorted(set(range(400)) | set(np.linspace(400, len(raw) - 1, 80).astype(int).tolist()))
    for n in cuts:
        path.write_bytes(raw[:n])
        assert check_vdb_file(path) is not None, n
    # read_vdb is slow on most truncated files (OpenVDB reads garbage lengths), so it
    # is compared on the quickly rejected ones only.
    for n in (0, 8, 30):
        path.write_bytes(raw[:n])
        with pytest.raises(fs.VDBError):
            read_vdb(path)
    path.write_bytes(b"not a vdb file at all, but long enough to have a header " * 4)
    assert "magic" in check_vdb_file(path)


def test_vdb_check_two_grids(tmp_path, small_surface):
    from o3d_fluidsurf.formats.vdb import import_openvdb

    vdb = import_openvdb()
    one, two = tmp_path / "a.vdb", tmp_path / "b.vdb"
    small_surface.to_vdb(one)
    grid = vdb.read(str(one), "surface")
    other = grid.deepCopy()
    other.name = "other"
    vdb.write(str(two), [grid, other])
    assert check_vdb_file(two) is None
    raw = two.read_bytes()
    two.write_bytes(raw[: len(raw) - len(raw) // 4])  # the second grid is cut
    assert "truncated" in check_vdb_file(two)


@pytest.mark.parametrize("ext", [".ply", ".stl"])
def test_mesh_check_binary(tmp_path, small_surface, ext):
    import open3d as o3d

    mesh = small_surface.to_mesh()
    path = write_mesh(mesh, tmp_path / f"m{ext}")
    assert check_mesh_file(path) is None
    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == len(mesh.triangles)
    raw = path.read_bytes()
    for n in [0, 10, len(raw) // 3, len(raw) - 1]:
        path.write_bytes(raw[:n])
        assert check_mesh_file(path) is not None, n


def test_mesh_check_rejects_non_triangles_and_empty(tmp_path):
    import open3d as o3d

    quad = tmp_path / "q.ply"
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    quad.write_bytes(header.encode() + v.tobytes() + bytes([4]) + np.arange(4, dtype="<i4").tobytes())
    assert check_mesh_file(quad) is not None
    empty = tmp_path / "e.obj"
    empty.write_text("# nothing\n")
    assert check_mesh_file(empty) is not None
    tri = o3d.geometry.TriangleMesh.create_tetrahedron()
    ok = write_mesh(tri, tmp_path / "t.obj")
    assert check_mesh_file(ok) is None


def _dead_pid() -> int:
    """The PID of a process that has exited."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temp_names(tmp_path):
    target = tmp_path / "surface_7.vdb"
    from o3d_fluidsurf.formats.atomic import atomic_output

    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        name = tmp.name
        # a live process's temporary (here ours) is never stale
        assert name.startswith(f".surface_7.tmp{os.getpid()}-") and stale_temp_files(target) == []
        raise RuntimeError
    assert not (tmp_path / name).exists()
    dead = tmp_path / f".surface_7.tmp{_dead_pid()}-0123abcd.vdb"
    legacy = tmp_path / ".surface_7.tmpABCD1234.vdb"  # earlier versions: no PID
    nested = tmp_path / "..surface_7.tmpABCD1234.tmpEFGH5678.vdb"  # earlier versions' nested staging
    live = tmp_path / f".surface_7.tmp{os.getppid()}-0123abcd.vdb"
    for f in (dead, legacy, nested, live):
        f.write_bytes(b"")
    (tmp_path / ".surface_70.tmpABCD1234.vdb").write_bytes(b"")  # another frame's
    (tmp_path / ".surface_7.tmpABCD1234.ply").write_bytes(b"")  # another output's
    assert stale_temp_files(target) == sorted([dead, legacy, nested])


# ------------------------------------------------------------- reconstruct_sequence
def test_reconstruct_sequence_on_arrays_and_clouds(random_model):
    import open3d as o3d

    a = ball_particles(800, 0.3, seed=1)
    b = ball_particles(900, 0.25, centre=(0.1, 0, 0), seed=2)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    results = list(reconstruct_sequence([a, cloud], model=random_model, threads=1))
    assert [r.index for r in results] == [0, 1] and all(r.status == "done" for r in results)
    # one voxel size for the sequence, suggested from the first frame
    dx = fs.suggest_voxel_size(a)
    assert all(r.voxel_size == dx for r in results)
    for r, pts in zip(results, (a, b)):
        ref = fs.reconstruct(pts, dx, model=random_model, threads=1)
        assert r.particles == len(pts) and r.surface is not None
        np.testing.assert_array_equal(r.surface.to_dense()[0], ref.to_dense()[0])
    with pytest.raises(InputError, match=r"frames\[1\].*non-finite"):
        reconstruct_sequence([a, np.full((5, 3), np.nan)])
    with pytest.raises(InputTypeError, match="single path"):
        reconstruct_sequence("frame.bgeo")
    with pytest.raises(InputError, match="frames is empty"):
        reconstruct_sequence([])
    with pytest.raises(InputError, match="choose one of"):
        list(reconstruct_sequence([a], DX, jobs=2, dask_local=2))


def test_reconstruct_sequence_failed_frame_is_yielded(tmp_path, random_model, seq_dir):
    bad = tmp_path / "bad.bgeo"
    bad.write_bytes((seq_dir / "fluid_1.bgeo").read_bytes()[:500])
    good = seq_dir / "fluid_2.bgeo"
    results = list(reconstruct_sequence([good, bad, good], DX, model=random_model, threads=1))
    assert [r.status for r in results] == ["done", "failed", "done"]
    assert isinstance(results[1].error, ParticleFileError)
    assert results[1].message.startswith(str(bad))
    assert not results[1].ok and results[0].ok


# ------------------------------------------------------------------ the CLI, real frames
@pytest.fixture(scope="module")
def reference(tmp_path_factory, seq_dir):
    """Frames 1–4 through the sequence command in this process (the --jobs 1 path)."""
    out = tmp_path_factory.mktemp("reference")
    assert main(_sequence_args(seq_dir, out, *FRAMES_1_TO_4)) == 0
    return out


def test_sequence_skip_existing_and_force(tmp_path, capsys, seq_dir, reference):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    (out / "m_3.ply").write_bytes((out / "m_3.ply").read_bytes()[:-7])  # an incomplete output is redone
    (out / "s_2.vdb").unlink()
    before = (out / "s_1.vdb").stat().st_mtime_ns
    args = _sequence_args(seq_dir, out, *FRAMES_1_TO_4)
    assert main(args) == 0
    text = capsys.readouterr().out
    assert _summary(text) == {"frames": 4, "done": 2, "skipped": 2, "failed": 0}
    assert "frame 1: skipped" in text and "frame 2: 2,431 particles" in text and "frame 3: 2,431 particles" in text
    assert (out / "s_1.vdb").stat().st_mtime_ns == before
    for k in range(1, 5):
        assert check_vdb_file(out / f"s_{k}.vdb") is None and check_mesh_file(out / f"m_{k}.ply") is None
    np.testing.assert_array_equal(_dense(out / "s_2.vdb")[0], _dense(reference / "s_2.vdb")[0])

    assert main(args + ["--force", "-e", "2"]) == 0
    assert _summary(capsys.readouterr().out) == {"frames": 2, "done": 2, "skipped": 0, "failed": 0}
    assert (out / "s_1.vdb").stat().st_mtime_ns != before

    # another voxel size than the existing outputs': said, not silently mixed
    assert main(args[:-3] + ["--voxel-size", "0.12", "--no-progress", "-e", "2"]) == 0
    captured = capsys.readouterr()
    assert "has voxel size 0.1, this run uses 0.12" in captured.err


def test_sequence_corrupt_frame_reported_and_skipped(tmp_path, capsys, seq_dir):
    src = _copy_frames(seq_dir, tmp_path / "in", [1, 2, 3])
    raw = (src / "fluid_2.bgeo").read_bytes()
    (src / "fluid_2.bgeo").write_bytes(raw[: len(raw) // 2])  # a truncated gzip stream
    out = tmp_path / "out"
    rc = main(_sequence_args(src, out, "--voxel-size", str(DX), "--no-progress", mesh=None))
    captured = capsys.readouterr()
    assert rc == 1
    errors = [line for line in captured.err.splitlines() if "error" in line]
    assert len(errors) == 1 and str(src / "fluid_2.bgeo") in errors[0] and "frame 2" in errors[0]
    assert _summary(captured.out) == {"frames": 3, "done": 2, "skipped": 0, "failed": 1}
    assert sorted(p.name for p in out.iterdir()) == ["s_1.vdb", "s_3.vdb"]
    # a rerun keeps the finished frames and fails the corrupt one again
    assert main(_sequence_args(src, out, "--voxel-size", str(DX), "--no-progress", mesh=None)) == 1
    assert _summary(capsys.readouterr().out) == {"frames": 3, "done": 0, "skipped": 2, "failed": 1}


def test_sequence_suggested_voxel_size_is_shared(tmp_path, capsys, seq_dir):
    src = _copy_frames(seq_dir, tmp_path / "in", [1, 2])
    out = tmp_path / "out"
    assert main(["sequence", str(src / "fluid_{}.bgeo"), "-o", str(out / "s_{}.vdb"), "--no-progress"]) == 0
    text = capsys.readouterr().out
    dx = fs.suggest_voxel_size(read_particles(src / "fluid_1.bgeo"))
    assert f"voxel size {dx:.6g} for every frame (suggested from frame 1" in text
    for k in (1, 2):
        assert read_vdb(out / f"s_{k}.vdb").stats["feature_voxel_size"] == pytest.approx(dx, rel=1e-12)


def test_jobs_2_equals_jobs_1(tmp_path, capsys, seq_dir, reference):
    out = tmp_path / "out"
    text = _run_frames_1_to_4(capsys, seq_dir, out, "--jobs", "2")
    assert "2 worker processes × 1 torch thread" in text
    assert [m.group(1) for m in re.finditer(r"^frame (\d+):", text, re.MULTILINE)] == ["1", "2", "3", "4"]
    for k in range(1, 5):
        got, want = _dense(out / f"s_{k}.vdb"), _dense(reference / f"s_{k}.vdb")
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[0], want[0])  # the same φ, bit for bit
        assert check_mesh_file(out / f"m_{k}.ply") is None


def test_dask_local_cluster(tmp_path, capsys, seq_dir, reference):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    text = _run_frames_1_to_4(capsys, seq_dir, out, "--dask-local", "2")
    assert "Dask local cluster (127.0.0.1) of 2 worker processes" in text
    for k in range(1, 5):
        assert check_vdb_file(out / f"s_{k}.vdb") is None and check_mesh_file(out / f"m_{k}.ply") is None
        np.testing.assert_array_equal(_dense(out / f"s_{k}.vdb")[0], _dense(reference / f"s_{k}.vdb")[0])


def test_sigkill_then_resume(tmp_path, seq_dir):
    frames = list(range(1, 7))
    src = _copy_frames(seq_dir, tmp_path / "in", frames)
    out = tmp_path / "out"
    args = _sequence_args(src, out, "--voxel-size", str(DX), "--no-progress", "--threads", "1")
    cmd = [sys.executable, "-m", "o3d_fluidsurf", *args]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while not (out.is_dir() and any(out.glob("s_*.vdb"))):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no output appeared"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # what a killed run leaves: finished frames (complete files) and maybe a temporary
    finished = sorted(int(p.stem.split("_")[1]) for p in out.glob("s_*.vdb") if (out / f"m_{p.stem[2:]}.ply").exists())
    assert 1 <= len(finished) < len(frames)
    for p in out.iterdir():
        if not p.name.startswith("."):
            assert (check_vdb_file(p) if p.suffix == ".vdb" else check_mesh_file(p)) is None, p
    (out / ".s_5.tmpdeadbeef.vdb").write_bytes(b"half a file")  # as a kill during a write leaves it
    stale = len(list(out.glob(".*.tmp*")))

    rerun = subprocess.run(cmd, check=False, capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    counts = _summary(rerun.stdout)
    assert counts == {"frames": len(frames), "done": len(frames) - len(finished), "skipped": len(finished), "failed": 0}
    done_now = [int(m.group(1)) for m in re.finditer(r"^frame (\d+): 2,431 particles", rerun.stdout, re.MULTILINE)]
    assert sorted(done_now) == sorted(set(frames) - set(finished))
    assert f"removed {stale} stale temporary files" in rerun.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"s_{k}.vdb" for k in frames] + [f"m_{k}.ply" for k in frames]
    )
    for k in frames:
        assert check_vdb_file(out / f"s_{k}.vdb") is None and check_mesh_file(out / f"m_{k}.ply") is None
        read_vdb(out / f"s_{k}.vdb")


# ------------------------------------------------------------------- acceptance (slow)
def _edges_shared_twice(mesh) -> bool:
    tri = np.asarray(mesh.triangles)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(tri)) and bool((counts == 2).all())


@pytest.mark.slow
@pytest.mark.parametrize("where", [["--jobs", "2"], ["--dask-local", "2"]])
def test_acceptance_all_frames(tmp_path, seq_dir, where):
    import open3d as o3d

    vdb_print = shutil.which("vdb_print") or "/usr/bin/vdb_print"
    if not os.path.exists(vdb_print):
        pytest.skip("vdb_print (libopenvdb-tools) is not installed")
    out = tmp_path / "out"
    args = _sequence_args(seq_dir, out, "--no-progress", *where, vdb="surface_{}.vdb", mesh="mesh_{}.ply")
    cmd = [sys.executable, "-m", "o3d_fluidsurf", *args]
    run = subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=ROOT, timeout=1800)
    assert run.returncode == 0, run.stderr
    assert _summary(run.stdout) == {"frames": 26, "done": 26, "skipped": 0, "failed": 0}
    for k in range(1, 27):
        info = subprocess.run(
            check=False,
            args=[vdb_print, "-l", str(out / f"surface_{k}.vdb")],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert info.returncode == 0 and "ERROR" not in info.stdout + info.stderr, info.stderr
        assert "Name: surface" in info.stdout and "class: level set" in info.stdout
        mesh = o3d.io.read_triangle_mesh(str(out / f"mesh_{k}.ply"))
        assert _edges_shared_twice(mesh), f"mesh of frame {k} is not closed"


def test_worker_death_becomes_a_failed_frame(random_model):
    """A future that raises (a worker process killed, Dask's KilledWorker) fails that frame only."""
    import o3d_fluidsurf.sequence.executors as executors_mod
    import o3d_fluidsurf.sequence.frames as frames_mod
    import o3d_fluidsurf.sequence.run as run_mod

    class Dying(executors_mod.FrameExecutor):
        def submit(self, fn, task):
            if task.frame.index == 1:

                class Dead:
                    def result(self):
                        raise RuntimeError("A process in the process pool was terminated abruptly")

                return Dead()
            return super().submit(fn, task)

    frames = [ball_particles(600, 0.3, seed=s) for s in range(3)]
    plan = run_mod._plan(
        frames_mod.as_frames(frames),
        0.06,
        params=fs.ReconstructionParams(),
        model=executors_mod.ModelRef.of(random_model),
        device="cpu",
        threads=1,
        vdb=None,
        mesh=None,
        attributes=(),
        skip_existing=False,
        keep_surfaces=False,
    )
    results = list(run_mod._run(plan, Dying(), own=True))
    assert [r.status for r in results] == ["done", "failed", "done"]
    assert "terminated abruptly" in results[1].message and results[1].source.startswith("<array of")


def test_tasks_carry_absolute_paths(tmp_path, monkeypatch, seq_dir):
    """Dask workers run in another directory (or machine): relative paths must not reach them."""
    import o3d_fluidsurf.sequence.executors as executors_mod
    import o3d_fluidsurf.sequence.frames as frames_mod
    import o3d_fluidsurf.sequence.run as run_mod

    _copy_frames(seq_dir, tmp_path / "in", [1, 2])
    monkeypatch.chdir(tmp_path)
    frames = frames_mod.expand_pattern("in/fluid_{}.bgeo")
    plan = run_mod._plan(
        frames,
        DX,
        params=fs.ReconstructionParams(),
        model=executors_mod.ModelRef.of(None),
        device="cpu",
        threads=1,
        vdb="out/s_{}.vdb",
        mesh="out/m_{}.ply",
        attributes=(),
        skip_existing=True,
        keep_surfaces=False,
    )
    for task, k in zip(plan.items, (1, 2)):
        assert isinstance(task, executors_mod.FrameTask)
        assert task.frame.source == tmp_path / "in" / f"fluid_{k}.bgeo"
        assert task.vdb == str(tmp_path / "out" / f"s_{k}.vdb") and task.mesh == str(tmp_path / "out" / f"m_{k}.ply")
        # what is shown to the user stays as written
        assert task.given_source == f"in/fluid_{k}.bgeo"
        assert task.given_outputs == (Path(f"out/s_{k}.vdb"), Path(f"out/m_{k}.ply"))


def test_executor_arguments_are_checked_before_iteration():
    from o3d_fluidsurf.errors import InputError

    pts = np.random.default_rng(0).uniform(0, 1, (200, 3))
    with pytest.raises(InputError, match="choose one of"):
        fs.reconstruct_sequence([pts], jobs=2, dask_local=2)
    with pytest.raises(InputError, match="threads"):
        fs.reconstruct_sequence([pts], threads=0)


def test_write_frame_wants_a_surface(tmp_path):
    from o3d_fluidsurf.errors import InputTypeError
    from o3d_fluidsurf.formats.frame import write_frame

    with pytest.raises(InputTypeError, match="FluidSurface"):
        write_frame(np.zeros((3, 3)), vdb_path=tmp_path / "a.vdb")
    assert not list(tmp_path.iterdir())


def test_worker_processes_compile_kernels_after_their_thread_cap(tmp_path):
    # A spawned worker imports numba (with the default thread count) before its
    # initializer caps NUMBA_NUM_THREADS. A kernel loaded from numba's cache then starts
    # the threads without rereading the variable; the next compile rereads it and must
    # not find a different count. The parent runs the density kernel first so that the
    # worker loads it from the cache; then the worker compiles a fresh kernel.
    import subprocess
    import sys

    from o3d_fluidsurf.engine.neighbors import particle_density

    particle_density(np.random.default_rng(0).uniform(0, 3, (50, 3)))
    script = tmp_path / "worker_compile.py"
    script.write_text(
        """
import multiprocessing as mp

def job():
    import numba
    import numpy as np
    from o3d_fluidsurf.engine.neighbors import particle_density
    rho = particle_density(np.random.default_rng(0).uniform(0, 3, (50, 3)))  # from the cache: threads start
    f = numba.njit(parallel=True)(lambda a: a.sum())  # a fresh compile rereads NUMBA_*
    return float(f(np.ones(100))) + float(rho.min() > 0), numba.config.NUMBA_NUM_THREADS

if __name__ == "__main__":
    from o3d_fluidsurf.sequence.executors import _worker_init
    import os
    with mp.get_context("spawn").Pool(1, initializer=_worker_init, initargs=(1, os.getpid())) as pool:
        print("result", pool.apply(job))
"""
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "result (101.0, 1)" in out.stdout, out.stdout + out.stderr[-2000:]
