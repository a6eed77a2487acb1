"""The ``o3d-fluidsurf`` command line (o3d_fluidsurf.cli), run in-process through main()."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.cli import DEBUG_ENV, main
from o3d_fluidsurf.errors import MeshError

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"
VTK_125 = DATA / "free_particles_125_particles.vtk"
PREFIX = "o3d-fluidsurf: error: "


def _stand_in_surface():
    """A real FluidSurface of a sphere (radius 1, spacing 0.25, feature Δx 0.5): what
    reconstruct() would return, made without the pipeline."""
    from o3d_fluidsurf.surface import FluidSurface

    g = np.arange(-1.75, 1.76, 0.25)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    phi = np.sqrt(x * x + y * y + z * z) - 1.0
    return FluidSurface.from_dense(phi, (-1.75, -1.75, -1.75), 0.25, band=0.75, stats={"feature_voxel_size": 0.5})


@pytest.fixture
def fake_reconstruct(monkeypatch):
    """Replace the reconstruct module with a recorder; ``calls`` holds its arguments.

    The module entry is replaced (not patched) so these tests run even before the real
    pipeline imports.
    """
    calls: list[tuple[tuple, dict]] = []
    behaviour = {"raise": None, "surface": _stand_in_surface()}

    def reconstruct(*args, **kwargs):
        calls.append((args, kwargs))
        if behaviour["raise"] is not None:
            raise behaviour["raise"]
        return behaviour["surface"]

    module = types.ModuleType("o3d_fluidsurf.engine.reconstruct")
    module.reconstruct = reconstruct
    monkeypatch.setitem(sys.modules, "o3d_fluidsurf.engine.reconstruct", module)
    return types.SimpleNamespace(calls=calls, behaviour=behaviour)


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(DEBUG_ENV, raising=False)
    return tmp_path


def _one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(PREFIX) and "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- basics
def test_help_via_python_m(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    run = subprocess.run(
        [sys.executable, "-m", "o3d_fluidsurf", "--help"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "o3d-fluidsurf" in run.stdout and "reconstruct" in run.stdout
    assert run.stderr == ""


def test_version_and_subcommand_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("o3d-fluidsurf 0.")
    assert main(["reconstruct", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--output", "--mesh", "--voxel-size", "--threads", "--model", "--no-progress"):
        assert flag in out


# --------------------------------------------------------------------------- errors
def _garbage_ply(d: Path) -> str:
    (d / "garbage.ply").write_bytes(b"not a ply\n")
    return "garbage.ply"


def _csv(d: Path) -> str:
    (d / "cloud.csv").write_text("1,2,3\n")
    return "cloud.csv"


ERROR_CASES = {
    "missing input": (lambda d: ["reconstruct", "missing.bgeo"], "missing.bgeo: no such file"),
    "negative voxel": (lambda d: ["reconstruct", str(VTK_125), "--voxel-size", "-1"], "--voxel-size: must be a pos"),
    "nan voxel": (lambda d: ["reconstruct", str(VTK_125), "--voxel-size", "nan"], "got 'nan'"),
    "inf voxel": (lambda d: ["reconstruct", str(VTK_125), "--voxel-size=inf"], "got 'inf'"),
    "zero voxel": (lambda d: ["reconstruct", str(VTK_125), "--voxel-size", "0"], "got '0'"),
    "text voxel": (lambda d: ["reconstruct", str(VTK_125), "--voxel-size", "small"], "got 'small'"),
    "zero threads": (lambda d: ["reconstruct", str(VTK_125), "--threads", "0"], "--threads: must be a positive int"),
    "unknown extension": (lambda d: ["reconstruct", _csv(d)], "unknown particle file extension '.csv'"),
    "unreadable input": (lambda d: ["reconstruct", _garbage_ply(d)], "not a PLY file"),
    "output not vdb": (lambda d: ["reconstruct", str(VTK_125), "-o", "out.ply"], "must end in .vdb"),
    "mesh extension": (lambda d: ["reconstruct", str(VTK_125), "--mesh", "out.xyz"], "unsupported mesh extension"),
    "missing out dir": (lambda d: ["reconstruct", str(VTK_125), "-o", "nowhere/out.vdb"], "does not exist"),
    "bad device": (lambda d: ["reconstruct", str(VTK_125), "--device", "tpu"], "invalid choice"),
    "no command": (lambda d: [], "required"),
    "unknown option": (lambda d: ["reconstruct", str(VTK_125), "--smoothing"], "unrecognized arguments"),
    # particle domain and mesh options (issue 18)
    "inverted particle box": (
        lambda d: [
            "reconstruct",
            str(VTK_125),
            "--particle-aabb-min",
            "1",
            "0",
            "0",
            "--particle-aabb-max",
            "0",
            "1",
            "1",
        ],
        "inverted or empty along x",
    ),
    "degenerate particle box": (
        lambda d: [
            "reconstruct",
            str(VTK_125),
            "--particle-aabb-min",
            "0",
            "0",
            "0",
            "--particle-aabb-max",
            "1",
            "0",
            "1",
        ],
        "inverted or empty along y",
    ),
    "nan particle box": (
        lambda d: [
            "reconstruct",
            str(VTK_125),
            "--particle-aabb-min",
            "nan",
            "0",
            "0",
            "--particle-aabb-max",
            "1",
            "1",
            "1",
        ],
        "--particle-aabb-min: must be a finite number, got 'nan'",
    ),
    "half a particle box": (
        lambda d: ["reconstruct", str(VTK_125), "--particle-aabb-min", "0", "0", "0"],
        "--particle-aabb-max is missing",
    ),
    "two numbers for a corner": (
        lambda d: ["reconstruct", str(VTK_125), "--particle-aabb-min", "0", "0", "--particle-aabb-max", "1", "1", "1"],
        "expected 3 arguments",
    ),
    "inverted mesh box": (
        lambda d: [
            "reconstruct",
            str(VTK_125),
            "--mesh",
            "m.ply",
            "--mesh-aabb-min",
            "0",
            "0",
            "5",
            "--mesh-aabb-max",
            "1",
            "1",
            "1",
        ],
        "inverted or empty along z",
    ),
    "negative smoothing": (
        lambda d: ["reconstruct", str(VTK_125), "--mesh", "m.ply", "--smooth-iters", "-1"],
        "--smooth-iters: must be an integer >= 0, got '-1'",
    ),
    "zero decimation": (
        lambda d: ["reconstruct", str(VTK_125), "--mesh", "m.ply", "--decimate", "0"],
        "--decimate: must be a positive integer",
    ),
    "nan iso": (lambda d: ["reconstruct", str(VTK_125), "--mesh", "m.ply", "--iso", "nan"], "--iso: must be a finite"),
    "mesh option without mesh": (lambda d: ["reconstruct", str(VTK_125), "--normals"], "--normals apply to the mesh"),
    "normals in stl": (
        lambda d: ["reconstruct", str(VTK_125), "--mesh", "m.stl", "--normals"],
        "keeps no vertex normals",
    ),
    "sequence inverted box": (
        lambda d: [
            "sequence",
            "f_{}.vtk",
            "-o",
            "o_{}.vdb",
            "--particle-aabb-min",
            "0",
            "0",
            "0",
            "--particle-aabb-max",
            "0",
            "0",
            "0",
        ],
        "inverted or empty along x, y, z",
    ),
    "sequence negative smoothing": (
        lambda d: ["sequence", "f_{}.vtk", "-o", "o_{}.vdb", "--mesh", "m_{}.ply", "--smooth-iters=-2"],
        "must be an integer >= 0",
    ),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_input_is_one_line_exit_2_and_no_output(in_tmp, fake_reconstruct, capsys, case):
    make_argv, expected = ERROR_CASES[case]
    argv = make_argv(in_tmp)
    before = sorted(os.listdir(in_tmp))
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert expected in _one_error_line(err) and out == ""
    assert sorted(os.listdir(in_tmp)) == before
    assert fake_reconstruct.calls == []  # refused before any work


def test_error_inside_reconstruct_is_exit_2(in_tmp, fake_reconstruct, capsys):
    from o3d_fluidsurf.errors import ModelError

    fake_reconstruct.behaviour["raise"] = ModelError("model file not found: m.pt")
    assert main(["reconstruct", str(VTK_125), "--no-progress"]) == 2
    assert "model file not found" in _one_error_line(capsys.readouterr().err)
    assert os.listdir(in_tmp) == []


def test_unexpected_error_is_exit_1_unless_debugging(in_tmp, fake_reconstruct, capsys, monkeypatch):
    fake_reconstruct.behaviour["raise"] = RuntimeError("boom\nsecond line")
    assert main(["reconstruct", str(VTK_125), "--no-progress"]) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert "unexpected RuntimeError: boom second line" in line and DEBUG_ENV in line
    monkeypatch.setenv(DEBUG_ENV, "1")
    with pytest.raises(RuntimeError, match="boom"):
        main(["reconstruct", str(VTK_125), "--no-progress"])


def test_interrupt_is_exit_130(in_tmp, fake_reconstruct, capsys):
    fake_reconstruct.behaviour["raise"] = KeyboardInterrupt()
    assert main(["reconstruct", str(VTK_125), "--no-progress"]) == 130
    assert "interrupted" in _one_error_line(capsys.readouterr().err)
    assert os.listdir(in_tmp) == []


def test_mesh_failure_leaves_no_vdb_either(in_tmp, fake_reconstruct, capsys, monkeypatch):
    import o3d_fluidsurf.formats.frame as frame_mod

    def fail(*args, **kwargs):
        raise MeshError("iso value outside the band")

    monkeypatch.setattr(frame_mod, "mesh_level_set_arrays", fail)
    (in_tmp / "old.vdb").write_bytes(b"previous run")
    assert main(["reconstruct", str(VTK_125), "-o", "old.vdb", "--mesh", "new.ply", "--no-progress"]) == 2
    assert "iso value outside the band" in _one_error_line(capsys.readouterr().err)
    assert sorted(os.listdir(in_tmp)) == ["old.vdb"]
    assert (in_tmp / "old.vdb").read_bytes() == b"previous run"


# --------------------------------------------------------------------------- success
def test_plumbing_with_a_stand_in_pipeline(in_tmp, fake_reconstruct, capsys):
    """Arguments reach reconstruct() and both files land under their final names."""
    model = in_tmp / "m.pt"
    model.write_bytes(b"")
    argv = ["reconstruct", str(VTK_125), "--mesh", "surface.obj", "--voxel-size", "0.5"]
    argv += ["--threads", "2", "--model", str(model), "--device", "cpu", "--no-progress"]
    assert main(argv) == 0
    ((args, kwargs),) = fake_reconstruct.calls
    positions, voxel_size = args
    assert positions.shape == (125, 3) and voxel_size == 0.5
    from o3d_fluidsurf.params import ReconstructionParams

    assert kwargs.pop("params") == ReconstructionParams()  # no particle domain given
    assert kwargs == {"model": model, "device": "cpu", "threads": 2, "progress": False}
    # Default VDB name: the input's stem, in the current directory.
    assert sorted(os.listdir(in_tmp)) == ["free_particles_125_particles.vdb", "m.pt", "surface.obj"]
    assert (in_tmp / "free_particles_125_particles.vdb").read_bytes()[:4] == b" BDV"  # OpenVDB's magic number
    assert len(o3d.io.read_triangle_mesh(str(in_tmp / "surface.obj")).triangles) > 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0] == "wrote free_particles_125_particles.vdb" and lines[1] == "wrote surface.obj"
    assert lines[2].startswith("125 particles, voxel size 0.5, grid spacing 0.25") and lines[2].endswith(" s")
    assert err == ""


def test_default_output_name_for_compound_extension(in_tmp, fake_reconstruct, capsys):
    src = DATA / "dam_break_frame_9_6859_particles.bgeo"
    (in_tmp / "frame.bgeo.gz").write_bytes(src.read_bytes())
    assert main(["reconstruct", "frame.bgeo.gz", "--no-progress"]) == 0
    assert sorted(os.listdir(in_tmp)) == ["frame.bgeo.gz", "frame.vdb"]
    assert "(suggested)" in capsys.readouterr().out


def _importable(*names: str) -> bool:
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            return False
    return True


@pytest.fixture
def random_checkpoint(tmp_path):
    """Random weights with the output bias at −1 (φ ≈ −Δx wherever the network runs).

    Untouched random weights can put φ > 0 on every node, leaving no surface for the
    mesh step; the shifted bias guarantees a zero crossing against the ``+band``
    outside. Nothing here is trained.
    """
    import torch

    from o3d_fluidsurf.model.checkpoints import save_checkpoint
    from o3d_fluidsurf.model.network import FluidSDFNet

    torch.manual_seed(0)
    net = FluidSDFNet()
    with torch.no_grad():
        net.linear2.bias.fill_(-1.0)
    return save_checkpoint(net, tmp_path / "m.pt")


@pytest.mark.skipif(
    not _importable("o3d_fluidsurf.engine.reconstruct", "o3d_fluidsurf.formats.vdb", "o3d_fluidsurf.ops.meshing"),
    reason="reconstruct/vdb/mesh modules not importable yet",
)
def test_end_to_end_with_random_weights(in_tmp, random_checkpoint, capsys):
    """The real pipeline behind the CLI, with a random-weight checkpoint.

    Random weights: this checks the plumbing (read → reconstruct → VDB + mesh on disk,
    exit 0, summary), not the quality of the surface.
    """
    argv = ["reconstruct", str(VTK_125), "-o", "out.vdb", "--mesh", "out.ply", "--model", str(random_checkpoint)]
    argv += ["--threads", "1", "--no-progress"]
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 0, err
    assert (in_tmp / "out.vdb").stat().st_size > 0 and (in_tmp / "out.ply").is_file()
    assert "wrote out.vdb" in out and "wrote out.ply" in out and "125 particles" in out
    assert not [n for n in os.listdir(in_tmp) if ".tmp" in n]


@pytest.mark.skipif(not _importable("o3d_fluidsurf.engine.reconstruct"), reason="reconstruct module not importable yet")
def test_missing_model_file_is_exit_2(in_tmp, capsys):
    assert main(["reconstruct", str(VTK_125), "--model", "missing.pt", "--no-progress"]) == 2
    assert "missing.pt" in _one_error_line(capsys.readouterr().err)
    assert os.listdir(in_tmp) == []


# ------------------------------------------------------------- issue 18: real runs
def _vtk_with(path: Path, points) -> Path:
    import meshio
    import numpy as np

    meshio.write(str(path), meshio.Mesh(np.asarray(points, float), [("vertex", np.arange(len(points))[:, None])]))
    return path


@pytest.fixture(scope="module")
def ball_1m():
    from conftest import ball_particles

    return ball_particles(1000, 0.5, seed=3)  # a 1 m ball, ≈ 2 particles per cell at Δx = 0.1


def test_particle_aabb_drops_a_stray_particle_bit_identically(in_tmp, random_checkpoint, ball_1m, capsys):
    import numpy as np

    from o3d_fluidsurf.surface import FluidSurface

    clean = _vtk_with(in_tmp / "clean.vtk", ball_1m)
    stray = _vtk_with(in_tmp / "stray.vtk", np.vstack([ball_1m, [[1e6, 1e6, 1e6]]]))
    common = ["--voxel-size", "0.1", "--model", str(random_checkpoint), "--threads", "1", "--no-progress"]
    # without the box, the far particle makes the grid too large, and the error names the fix
    assert main(["reconstruct", str(stray), "-o", "bad.vdb", *common]) == 2
    assert "--particle-aabb-min" in _one_error_line(capsys.readouterr().err)
    assert not (in_tmp / "bad.vdb").exists()
    box = ["--particle-aabb-min", "-1", "-1", "-1", "--particle-aabb-max", "1", "1", "1"]
    assert main(["reconstruct", str(stray), "-o", "cut.vdb", *box, *common]) == 0
    out = capsys.readouterr().out
    assert f"{len(ball_1m):,} particles (1 outside --particle-aabb dropped)" in out
    assert main(["reconstruct", str(clean), "-o", "ref.vdb", *common]) == 0
    a, b = FluidSurface.from_vdb(in_tmp / "cut.vdb"), FluidSurface.from_vdb(in_tmp / "ref.vdb")
    np.testing.assert_array_equal(a.grid.keys, b.grid.keys)
    assert a.grid.data.tobytes() == b.grid.data.tobytes()
    # a box with no particle in it: one error line, nothing written
    empty = ["--particle-aabb-min", "5", "5", "5", "--particle-aabb-max", "6", "6", "6"]
    assert main(["reconstruct", str(stray), "-o", "none.vdb", *empty, *common]) == 2
    assert "leaves no particle" in _one_error_line(capsys.readouterr().err)
    assert not (in_tmp / "none.vdb").exists()


def test_mesh_options_end_to_end(in_tmp, random_checkpoint, ball_1m, capsys):
    import numpy as np

    src = _vtk_with(in_tmp / "ball.vtk", ball_1m)
    common = [str(src), "--voxel-size", "0.1", "--model", str(random_checkpoint), "--threads", "1", "--no-progress"]
    argv = ["reconstruct", *common, "-o", "a.vdb", "--mesh", "a.ply", "--normals", "--smooth-iters", "5"]
    argv += ["--decimate", "500", "--check-mesh"]
    code = main(argv)
    out = capsys.readouterr().out
    assert code in (0, 3), out
    assert "mesh check: " in out and ("OK" in out) == (code == 0)
    assert "smoothed: volume" in out and "decimated from" in out
    mesh = o3d.io.read_triangle_mesh(str(in_tmp / "a.ply"))
    assert 0 < len(mesh.triangles) <= 500 and mesh.has_vertex_normals()
    n = np.asarray(mesh.vertex_normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    # a mesh box cut: open at the cut, so --check-mesh fails with exit status 3 (files written)
    cut = ["--mesh-aabb-min", "-1", "-1", "0", "--mesh-aabb-max", "1", "1", "1", "--check-mesh"]
    assert main(["reconstruct", *common, "-o", "b.vdb", "--mesh", "b.vtu", *cut]) == 3
    out = capsys.readouterr().out
    assert "mesh check: FAILED (NOT closed" in out
    assert (in_tmp / "b.vdb").is_file() and (in_tmp / "b.vtu").is_file()
    v = np.asarray(__import__("meshio").read(str(in_tmp / "b.vtu")).points)
    assert v[:, 2].min() >= 0.0
    # a mesh box that removes everything: exit 2, no file
    away = ["--mesh-aabb-min", "5", "5", "5", "--mesh-aabb-max", "6", "6", "6"]
    assert main(["reconstruct", *common, "-o", "c.vdb", "--mesh", "c.ply", *away]) == 2
    assert "removes every triangle" in _one_error_line(capsys.readouterr().err)
    assert not (in_tmp / "c.vdb").exists() and not (in_tmp / "c.ply").exists()
    # an iso level outside the band: exit 2, no file
    assert main(["reconstruct", *common, "-o", "d.vdb", "--mesh", "d.ply", "--iso", "10"]) == 2
    assert "outside the narrow band" in _one_error_line(capsys.readouterr().err)
    assert not (in_tmp / "d.vdb").exists() and not (in_tmp / "d.ply").exists()


def test_help_documents_the_new_options_and_exit_status(capsys):
    assert main(["reconstruct", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--particle-aabb-min", "--mesh-aabb-max", "--normals", "--smooth-iters", "--decimate", "--iso"):
        assert flag in text
    assert "--check-mesh" in text and "3 --check-mesh found a mesh" in text
    assert main(["sequence", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--particle-aabb-max" in text and "3 --check-mesh found" in text


# --------------------------------------------------------------- issue 18: fast start
def _run_timed(args: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    import time

    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, timeout=60)
    return time.perf_counter() - t0, proc


def test_help_and_bad_argument_start_fast():
    """``--help`` and a usage error: median of 5 runs ≤ 0.6 s here (0.3 s goal; ~0.11 s measured)."""
    import statistics

    exe = [sys.executable, "-c", "import sys; from o3d_fluidsurf.cli import main; sys.exit(main())"]
    for extra, status in ((["--help"], 0), (["reconstruct", "x.ply", "--voxel-size", "-1"], 2)):
        times = []
        for _ in range(5):
            dt, proc = _run_timed([*exe, *extra])
            assert proc.returncode == status, proc.stderr
            times.append(dt)
        assert statistics.median(times) < 0.6, times


def test_import_does_not_load_torch_or_open3d():
    code = (
        "import sys, o3d_fluidsurf as fs, o3d_fluidsurf.cli as c; c.build_parser(); "
        "heavy = [m for m in ('torch', 'open3d', 'pyopenvdb', 'numpy', 'numba', 'pymeshlab') if m in sys.modules]; "
        "print(heavy); assert not heavy; "
        "fs.ReconstructionParams; assert 'torch' not in sys.modules; "
        "fs.FluidSurface; assert fs.FluidSurface.__name__ == 'FluidSurface'; "
        "assert fs.FluidSurfError is fs.errors.FluidSurfError"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run(
        [sys.executable, "-c", "import o3d_fluidsurf as fs; fs.no_such_name"], capture_output=True, text=True
    )
    assert "has no attribute 'no_such_name'" in proc.stderr
