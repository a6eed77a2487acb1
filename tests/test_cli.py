"""The ``o3d-fluidsurf`` command line (o3d_fluidsurf.cli), run in-process through main()."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import types
from pathlib import Path

import open3d as o3d
import pytest

from o3d_fluidsurf.cli import DEBUG_ENV, main
from o3d_fluidsurf.errors import MeshError

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"
VTK_125 = DATA / "free_particles_125_particles.vtk"
PREFIX = "o3d-fluidsurf: error: "


class _FakeSurface:
    """Stands in for a FluidSurface: the CLI only needs these members."""

    voxel_size = 0.25
    stats = {"feature_voxel_size": 0.5}
    grid = [None] * 3
    fail_mesh = False

    def to_vdb(self, path) -> None:
        Path(path).write_bytes(b"fake vdb")

    def to_mesh(self):
        if self.fail_mesh:
            raise MeshError("iso value outside the band")
        return o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=6)


@pytest.fixture
def fake_reconstruct(monkeypatch):
    """Replace the reconstruct module with a recorder; ``calls`` holds its arguments.

    The module entry is replaced (not patched) so these tests run even before the real
    pipeline imports.
    """
    calls: list[tuple[tuple, dict]] = []
    behaviour = {"raise": None, "surface": _FakeSurface()}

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
    "unknown option": (lambda d: ["reconstruct", str(VTK_125), "--smooth"], "unrecognized arguments"),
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


def test_mesh_failure_leaves_no_vdb_either(in_tmp, fake_reconstruct, capsys):
    fake_reconstruct.behaviour["surface"].fail_mesh = True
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
    assert kwargs == {"model": model, "device": "cpu", "threads": 2, "progress": False}
    # Default VDB name: the input's stem, in the current directory.
    assert sorted(os.listdir(in_tmp)) == ["free_particles_125_particles.vdb", "m.pt", "surface.obj"]
    assert (in_tmp / "free_particles_125_particles.vdb").read_bytes() == b"fake vdb"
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
    not _importable("o3d_fluidsurf.engine.reconstruct", "o3d_fluidsurf.formats.vdb", "o3d_fluidsurf.formats.meshing"),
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
