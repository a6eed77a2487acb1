"""Smoothing that never folds the mesh (issue 27): the field method on real frames, a one-cell
sheet and a sphere; the CLI's flags and bad input."""

from __future__ import annotations

import ast
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.ops.mesh_options import MeshOptions, check_mesh, mesh_volume
from o3d_fluidsurf.ops.smoothing import shift_level_set, smooth_level_set
from o3d_fluidsurf.surface import FluidSurface

DATA = Path(__file__).parent / "data"
FRAMES = ["dam_break_frame_9_6859_particles.bgeo", "double_dam_break_frame_01_4732_particles.vtk"]
ITERATIONS = (5, 10, 25)
H = 0.01


def _volume(mesh) -> float:
    return mesh_volume(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


@pytest.fixture(scope="module")
def frames() -> dict[str, FluidSurface]:
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    return {name: fs.reconstruct(read_particles(DATA / name), progress=False) for name in FRAMES}


def _grid_points(n: int) -> np.ndarray:
    x = -(n // 2) * H + np.arange(n) * H
    return np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1)


def _sheet(thickness_h: float = 1.0) -> FluidSurface:
    """A disc of radius 20 h, ``thickness_h`` cells thick, tilted off the grid axes."""
    n = 60
    p = _grid_points(n) + 0.0003
    normal = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    phi = np.maximum(np.abs(p @ normal) - 0.5 * thickness_h * H, np.linalg.norm(p, axis=-1) - 0.2)
    return FluidSurface.from_dense(phi, (-(n // 2) * H,) * 3, H, band=8 * H)


CENTRE = np.array([0.0013, 0.0021, -0.0007])


def _sphere(noise_h: float, band_h: float = 8.0) -> FluidSurface:
    n = 40
    p = _grid_points(n)
    phi = np.linalg.norm(p - CENTRE, axis=-1) - 10 * H
    phi += noise_h * H * np.random.default_rng(0).standard_normal(phi.shape)
    return FluidSurface.from_dense(phi, (-(n // 2) * H,) * 3, H, band=band_h * H)


def _rms_h(mesh) -> float:
    v = np.asarray(mesh.vertices)
    return float(np.sqrt(np.mean((np.linalg.norm(v - CENTRE, axis=1) - 10 * H) ** 2)) / H)


# ----------------------------------------------------------------- acceptance
@pytest.mark.parametrize("name", FRAMES)
def test_default_smoothing_never_folds_real_frames(frames, name):
    surface = frames[name]
    raw = surface.to_mesh()
    assert check_mesh(raw).ok
    for it in ITERATIONS:
        mesh = surface.to_mesh(options=MeshOptions(smooth_iters=it, check=True))
        rep = surface.stats["mesh"]
        assert rep["smooth_method"] == "field"
        assert rep["check"].ok, (it, rep["check"].line())
        assert rep["check"].self_intersecting_faces == 0
        change = (_volume(mesh) - _volume(raw)) / _volume(raw)
        if it == 10:
            assert abs(change) <= 0.01, change  # measured: below 0.01 %
        assert abs(change - rep["smooth_volume_change"]) < 1e-9


def test_default_smoothing_never_folds_a_one_cell_sheet():
    sheet = _sheet(1.0)
    raw = sheet.to_mesh()
    assert check_mesh(raw).ok
    for it in ITERATIONS:
        mesh = sheet.to_mesh(options=MeshOptions(smooth_iters=it, check=True))
        rep = sheet.stats["mesh"]
        assert rep["check"].ok, (it, rep["check"].line())
        # the sheet stays one piece of about the same area (plain mean-curvature flow eats its rim)
        assert len(mesh.cluster_connected_triangles()[1]) == 1
        assert mesh.get_surface_area() > 0.85 * raw.get_surface_area()
        assert abs(_volume(mesh) / _volume(raw) - 1.0) <= 0.01


@pytest.mark.parametrize("noise_h", [0.0, 0.15])
def test_sphere_rms_no_worse(noise_h):
    sphere = _sphere(noise_h)
    raw = _rms_h(sphere.to_mesh())
    for it in ITERATIONS:
        smoothed = _rms_h(sphere.to_mesh(options=MeshOptions(smooth_iters=it)))
        if noise_h > 0:  # a rough sphere: measured 0.122 h raw, 0.065 / 0.056 / 0.047 h smoothed
            assert smoothed < 0.7 * raw, (it, raw, smoothed)
        else:  # the exact SDF: 0.005 h raw (marching cubes' chords), 0.006 / 0.007 / 0.013 h smoothed
            assert smoothed < 0.02, (it, raw, smoothed)


def test_sphere_of_particles_rms_no_worse():
    """The acceptance on a reconstructed sphere (pipelines/evaluation/smoothing.py's scene, coarser):
    measured 0.1399 h raw, 0.1386 / 0.1375 / 0.1348 h at 5 / 10 / 25 iterations."""
    import o3d_fluidsurf as fs
    from pipelines.evaluation.common import sample_volume
    from training.shapes import Sphere

    h, c, r = 1 / 80, np.array([0.5, 0.5, 0.5]), 0.15
    surface = fs.reconstruct(sample_volume(Sphere(c, r), 2 * h, 2.0, 5), 2 * h, progress=False)

    def rms(mesh) -> float:
        return float(np.sqrt(np.mean((np.linalg.norm(np.asarray(mesh.vertices) - c, axis=1) - r) ** 2)) / h)

    raw = rms(surface.to_mesh())
    for it in ITERATIONS:
        assert rms(surface.to_mesh(options=MeshOptions(smooth_iters=it))) <= raw, it


def test_field_smoothing_keeps_blocks_and_input():
    sphere = _sphere(0.15, band_h=4.0)  # a narrow band works too
    before = sphere.grid.data.copy()
    out = smooth_level_set(sphere, 5)
    assert isinstance(out, FluidSurface) and out is not sphere
    np.testing.assert_array_equal(sphere.grid.data, before)  # not modified
    np.testing.assert_array_equal(out.grid.keys, sphere.grid.keys)  # same sparse blocks
    assert np.abs(out.grid.data).max() <= sphere.band
    assert out.stats["smoothing"]["iterations"] == 5
    assert smooth_level_set(sphere, 0).grid.data.tobytes() == sphere.grid.data.tobytes()
    shifted = shift_level_set(sphere, 0.5 * H)
    at = CENTRE[None] + [[10 * H, 0, 0]]
    assert shifted.sample(at)[0] - sphere.sample(at)[0] == pytest.approx(0.5 * H, rel=1e-4)


def test_other_methods_run_and_laplacian_is_guarded(frames):
    surface = frames[FRAMES[0]]
    for method in ("taubin", "laplacian"):
        surface.to_mesh(options=MeshOptions(smooth_iters=5, smooth_method=method))
        rep = surface.stats["mesh"]
        assert rep["smooth_method"] == method and abs(rep["smooth_volume_change"]) < 0.01
    mesh = surface.to_mesh(options=MeshOptions(smooth_iters=10, smooth_method="laplacian"))
    assert check_mesh(mesh).self_intersecting_faces == 0  # measured 0 at 5/10/25


def test_ops_imports_stay_below_formats():
    """ops may import structures, kernels, params, errors, _types, numpy/scipy/open3d only."""
    allowed = ("o3d_fluidsurf.structures", "o3d_fluidsurf.kernels", "o3d_fluidsurf.params")
    allowed += ("o3d_fluidsurf.errors", "o3d_fluidsurf._types", "o3d_fluidsurf.ops")
    root = Path(__file__).parents[1] / "o3d_fluidsurf" / "ops"
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                if n.startswith("o3d_fluidsurf"):
                    assert n.startswith(allowed), (path.name, n)


# ------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"smooth_iters": -1}, "smooth_iters"),
        ({"smooth_method": "gaussian"}, "smooth_method must be one of field, taubin, laplacian"),
        ({"smooth_method": None}, "smooth_method"),
    ],
)
def test_mesh_options_refuse_bad_smoothing(kwargs, match):
    with pytest.raises(InputError, match=match):
        MeshOptions(**kwargs)


def test_smoothing_with_iso_outside_the_band_is_an_input_error():
    sphere = _sphere(0.0, band_h=4.0)
    with pytest.raises(InputError, match="outside the band"):
        sphere.to_mesh(options=MeshOptions(iso=3.5 * H, smooth_iters=3))
    with pytest.raises(InputError, match="outside the band"):
        sphere.to_mesh(options=MeshOptions(iso=-3.5 * H, smooth_iters=3, smooth_method="taubin"))
    sphere.to_mesh(options=MeshOptions(iso=2.0 * H, smooth_iters=3))  # inside: fine


# ------------------------------------------------------------------------- CLI
@pytest.fixture
def cli_with(monkeypatch, tmp_path):
    """Run the CLI with ``reconstruct`` replaced by one that returns a given surface."""
    from o3d_fluidsurf.cli import DEBUG_ENV, main

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(DEBUG_ENV, raising=False)
    src = tmp_path / "p.npy"
    np.save(src, np.random.default_rng(0).random((50, 3)))

    def run(surface, *args: str) -> int:
        module = types.ModuleType("o3d_fluidsurf.engine.reconstruct")
        module.reconstruct = lambda *a, **k: surface  # type: ignore[attr-defined]
        monkeypatch.setitem(sys.modules, "o3d_fluidsurf.engine.reconstruct", module)
        return main(["reconstruct", str(src), "--no-progress", *args])

    return run


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("o3d-fluidsurf: error: ")
    return lines[0]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--mesh", "m.ply", "--smooth-iters", "-1"], "--smooth-iters: must be an integer >= 0"),
        (["--mesh", "m.ply", "--smooth", "gauss", "--smooth-iters", "3"], "--smooth: must be one of field, taubin"),
        (["--mesh", "m.ply", "--smooth-iters", "3", "--iso", "0.035"], "outside the band"),
        (["--smooth-vdb"], "--smooth-vdb smooths the level set: it needs --smooth-iters"),
        (
            ["--smooth-vdb", "--smooth-iters", "2", "--smooth", "taubin"],
            "needs --smooth-iters N > 0 and --smooth field",
        ),
        (["--smooth", "taubin"], "--smooth apply to the mesh: give --mesh too"),
    ],
)
def test_cli_bad_smoothing_is_one_line_exit_2(cli_with, capsys, args, match):
    assert cli_with(_sphere(0.0, band_h=4.0), *args) == 2
    assert match in _one_error_line(capsys.readouterr().err)
    assert not Path("m.ply").exists()


def test_cli_check_mesh_passes_after_smooth_iters_10(cli_with, frames, capsys):
    for name in FRAMES:
        assert cli_with(frames[name], "--mesh", "m.ply", "--smooth-iters", "10", "--check-mesh") == 0
        out = capsys.readouterr().out
        assert "mesh check: OK" in out and "smoothed: volume" in out and "(field, 10 iterations)" in out


def test_cli_smooth_vdb_writes_the_smoothed_level_set(cli_with, capsys):
    sphere = _sphere(0.15)
    assert cli_with(sphere, "-o", "s.vdb", "--mesh", "s.ply", "--smooth-iters", "4", "--smooth-vdb") == 0
    assert "level set smoothed (field, 4 iterations" in capsys.readouterr().out
    back = FluidSurface.from_vdb("s.vdb")
    ref = smooth_level_set(sphere, 4)
    d = np.random.default_rng(1).normal(size=(200, 3))
    pts = CENTRE + (10 * H + np.linspace(-2 * H, 2 * H, 200))[:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)
    # the same field up to the final volume correction (a constant shift below 0.01 h)
    diff = back.sample(pts) - ref.sample(pts)
    assert np.ptp(diff) < 1e-4 * H + 1e-6 and abs(diff).max() < 0.01 * H
    assert np.abs(back.sample(pts) - sphere.sample(pts)).max() > 0.01 * H  # it was smoothed
    # without --mesh too
    assert cli_with(sphere, "-o", "t.vdb", "--smooth-iters", "2", "--smooth-vdb") == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        "dam_break_frame_23_24389_particles.bgeo",
        "double_dam_break_frame_26_4732_particles.vtk",
        "octocat_32614_particles.bgeo",
        "hilbert_46843_particles.bgeo",
    ],
)
def test_default_smoothing_never_folds_large_frames(name):
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    path = DATA / name
    if not path.is_file():
        path = Path(__file__).parents[2] / "shared" / "data" / "splashsurf" / name
    if not path.is_file():
        pytest.skip(f"{name} not found")
    surface = fs.reconstruct(read_particles(path), progress=False)
    raw = _volume(surface.to_mesh())
    for it in ITERATIONS:
        mesh = surface.to_mesh(options=MeshOptions(smooth_iters=it, check=True))
        assert surface.stats["mesh"]["check"].ok
        if it == 10:
            assert abs(_volume(mesh) / raw - 1.0) <= 0.01


def test_compiled_kernels_match_the_numpy_reference():
    from o3d_fluidsurf.kernels.runtime import reference_kernels

    rough = _sphere(0.3, band_h=4.0)
    with reference_kernels():
        ref = smooth_level_set(rough, 3)
    fast = smooth_level_set(rough, 3)
    np.testing.assert_allclose(fast.grid.data, ref.grid.data, atol=1e-6 * H)
