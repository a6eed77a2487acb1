"""The evaluation suite (pipelines/evaluation, pipelines/evaluation/report.py): metrics against
slow obviously-correct references, one experiment end to end at the tiny size, and the
whole quick report (slow)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.surface import FluidSurface
from pipelines.evaluation import common as C
from pipelines.evaluation import enright as E
from pipelines.evaluation import merging as M
from pipelines.evaluation import rigid_motion as R


def _sphere_surface(h: float, radius: float, centre=(0.5, 0.5, 0.5), n: int = 48) -> FluidSurface:
    """The exact SDF of a sphere sampled on nodes ``N·h`` (a FluidSurface with no method behind it)."""
    lo = np.floor((np.asarray(centre) - 0.5 * n * h) / h) * h
    g = lo + h * np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1)
    phi = np.linalg.norm(g - np.asarray(centre), axis=-1) - radius
    return FluidSurface.from_dense(phi, lo, h, band=8 * h)


# --------------------------------------------------------------------------- metrics


def test_distance_estimate_is_the_distance_for_an_sdf_and_scale_free():
    h = 0.01
    s = _sphere_surface(h, 0.12)
    u = C.fibonacci_sphere(500)
    r = np.random.default_rng(0).uniform(0.09, 0.15, (500, 1))
    x = 0.5 + u * r
    d = C.distance_estimate(s, x)
    np.testing.assert_allclose(d, r[:, 0] - 0.12, atol=0.03 * h)  # trilinear φ of a curved SDF: O(h²/r)
    # A φ that is not a distance (3× steeper) gives the same estimate: the point of φ/‖∇φ‖.
    s3 = FluidSurface.from_dense(3 * s.to_dense()[2].astype(np.float64), s.to_dense()[0], h, band=24 * h)
    np.testing.assert_allclose(C.distance_estimate(s3, x), d, atol=1e-5 * h)


def test_distance_estimate_is_capped_where_no_surface_is_near():
    h = 0.01
    s = _sphere_surface(h, 0.05)
    d = C.distance_estimate(s, np.array([[0.5, 0.5, 0.5 + 0.4], [0.5, 0.5, 0.5]]))
    assert d[0] == pytest.approx(C.DISTANCE_CAP_H * h)  # far outside the band: gradient 0
    assert d[1] < 0


def test_calibrated_offset_is_the_minimum_of_E_over_a_brute_force_scan():
    h = 0.01
    s = _sphere_surface(h, 0.12)
    rng = np.random.default_rng(1)
    # Markers on a sphere 0.3h bigger, with noise: E is smallest near c = +0.3h.
    markers = 0.5 + C.fibonacci_sphere(800) * (0.123 + rng.normal(0, 0.002, (800, 1)))
    c = C.calibrate_offset(s, markers)
    scan = np.linspace(-2 * h, 2 * h, 161)
    e_scan = [C.enright_error(s, markers, o) for o in scan]
    assert C.enright_error(s, markers, c) <= min(e_scan) + 1e-9
    assert C.enright_error(s, markers, c) <= C.enright_error(s, markers, 0.0)
    assert c == pytest.approx(0.3 * h, abs=0.1 * h)


def test_ray_extent_finds_the_radius():
    h = 0.01
    s = _sphere_surface(h, 0.1)
    dirs = C.fibonacci_sphere(64)
    r = C.ray_extent(s, np.full((64, 3), 0.5), dirs, 0.2)
    np.testing.assert_allclose(r, 0.1, atol=0.05 * h)  # the trilinear zero set of a curved SDF lies O(h²/r) inside
    # An origin outside gives 0; a ray shorter than the radius stays inside.
    assert C.ray_extent(s, np.array([[0.9, 0.5, 0.5]]), np.array([[1.0, 0, 0]]), 0.1)[0] == 0.0
    assert C.ray_extent(s, np.array([[0.5, 0.5, 0.5]]), np.array([[1.0, 0, 0]]), 0.05)[0] >= 0.05


def test_inside_components_counts_separate_balls():
    h = 0.01
    n = 40
    g = h * np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1)
    a = np.linalg.norm(g - 0.1, axis=-1) - 0.05
    b = np.linalg.norm(g - 0.3, axis=-1) - 0.05
    s = FluidSurface.from_dense(np.minimum(a, b), np.zeros(3), h, band=8 * h)
    assert C.inside_components(s) == 2
    s1 = FluidSurface.from_dense(a, np.zeros(3), h, band=8 * h)
    assert C.inside_components(s1) == 1


def test_mesh_volume_of_a_sphere_mesh():
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=0.2, resolution=60)
    assert C.mesh_volume(m) == pytest.approx(4 / 3 * math.pi * 0.2**3, rel=2e-3)


def test_smooth_fit_residual_removes_low_degrees_and_keeps_noise():
    u = C.fibonacci_sphere(4000)
    smooth = 0.3 * u[:, 0] * u[:, 1] + 0.1 * u[:, 2] ** 3 - 0.05
    assert np.sqrt(np.mean(C.smooth_fit_residual(u, smooth) ** 2)) < 1e-10
    noise = np.random.default_rng(2).normal(0, 0.01, 4000)
    rms = np.sqrt(np.mean(C.smooth_fit_residual(u, smooth + noise) ** 2))
    assert 0.009 < rms < 0.0101  # 84 fitted coefficients take ~2 % of the noise's variance


def test_bumpy_sphere_sdf_against_a_brute_force_distance():
    shape = C.bumpy_sphere((0.0, 0.0, 0.0), 0.15)
    surf = shape.surface_points(400_000)  # dense sample of the surface
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    u = C.fibonacci_sphere(300)
    x = u * (shape.surface_radius(u) + rng.uniform(-0.01, 0.01, 300))[:, None]
    brute = cKDTree(surf).query(x)[0]
    d = shape.sdf(x)
    # First-order distance: within 2 % of 0.01 plus the brute force's sampling (~0.3 mm).
    np.testing.assert_allclose(np.abs(d), brute, atol=5e-4)
    assert np.all(np.sign(d) == np.sign(np.linalg.norm(x, axis=1) - shape.surface_radius(u)))
    assert np.abs(shape.sdf(shape.surface_points(100))).max() < 1e-9
    assert abs(shape.y(C.fibonacci_sphere(200_000))).max() == pytest.approx(1.0)
    with pytest.raises(InputError):
        C.BumpySphere((0, 0, 0), 0.1, 0.7)


def test_rk3_enright_flow_is_reversible():
    x0 = np.array([[0.35, 0.35, 0.5], [0.35, 0.5, 0.35], [0.2, 0.35, 0.35]])
    (_, x_half), (_, x_end) = list(E.advect(x0, [150, 300]))
    assert np.linalg.norm(x_half - x0, axis=1).max() > 0.3  # it really moved
    np.testing.assert_allclose(x_end, x0, atol=1e-4)  # and came back at t = T


def test_select_methods_filters_and_rejects_unknown_names():
    assert list(C.select_methods(["ours"])) == ["ours"]
    with pytest.raises(InputError, match="unknown methods"):
        C.select_methods(["no_such_method"])


def test_unit_cache_is_reused_only_for_the_same_config(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"value": 1.5}

    p = tmp_path / "u.json"
    assert C.unit(p, {"a": 1}, False, compute)["value"] == 1.5
    C.unit(p, {"a": 1}, False, compute)
    assert len(calls) == 1
    C.unit(p, {"a": 2}, False, compute)
    C.unit(p, {"a": 2}, True, compute)
    assert len(calls) == 3


def _mesh_of_sdf(sdf, lo: np.ndarray, n: int, h: float):
    """Marching-cubes mesh of an analytic SDF sampled on ``n³`` nodes from ``lo`` (a whole multiple of h)."""
    g = lo + h * np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1)
    phi = sdf(g.reshape(-1, 3)).reshape(n, n, n)
    return FluidSurface.from_dense(phi, lo, h, band=8 * h).to_mesh()


def test_edge_bulge_is_zero_for_the_exact_box_and_negative_for_a_rounded_one():
    from pipelines.evaluation import sharp_edges as S

    h = 1 / 100
    box = S.solid("box")
    lo = np.full(3, 0.25)
    exact = S.edge_bulge(box, np.asarray(_mesh_of_sdf(box.sdf, lo, 50, h).vertices), h)
    assert abs(exact["face_mean_h"]) < 0.05 and abs(exact["bulge_h"]) < 0.15
    inner = box.eroded(3 * h)  # the box rounded with radius 3h at its edges, same faces
    rounded = S.edge_bulge(box, np.asarray(_mesh_of_sdf(lambda x: inner.sdf(x) - 3 * h, lo, 50, h).vertices), h)
    assert abs(rounded["face_mean_h"]) < 0.05
    # Rounding of radius 3h cuts the edge by up to 1.2h; averaged over the 4h-wide edge band, ≈ −0.25h.
    assert rounded["bulge_h"] < exact["bulge_h"] - 0.15


def test_surface_errors_of_the_exact_blobby_sphere_are_small_and_see_an_offset():
    from pipelines.evaluation import density_sweep as D

    h = 1 / 100
    shape = C.blobby_sphere()
    lo = np.full(3, 0.28)
    exact = D.surface_errors(shape, _mesh_of_sdf(shape.sdf, lo, 45, h), h)
    assert abs(exact["bias_h"]) < 0.05 and exact["roughness_h"] < 0.05 and exact["extra_pieces"] == 0
    assert abs(exact["volume_rel"]) < 0.01
    grown = D.surface_errors(shape, _mesh_of_sdf(lambda x: shape.sdf(x) - h, lo, 45, h), h)
    assert grown["bias_h"] == pytest.approx(1.0, abs=0.05)
    assert grown["roughness_h"] < 0.05  # an offset is deviation, not roughness
    assert grown["volume_rel"] > 0.05


# --------------------------------------------------------------------------- with our method


def test_translation_by_whole_cells_leaves_ours_unchanged():
    from o3d_fluidsurf.baselines import METHODS
    from training.shapes import Sphere

    h = 1 / 40
    dx = 2 * h
    particles = C.sample_volume(Sphere(np.array([0.5, 0.5, 0.5]), 0.15), dx, 2.0, 0)
    ref = 0.5 + 0.15 * C.fibonacci_sphere(300)
    eye = np.eye(3)
    # Frames 1 and 2 move by whole cells; frame 3 by a further 0.37Δx, which does change φ
    # (so the test can fail).
    shifts = [[0, 0, 0], [dx, 0, 0], [dx, 2 * dx, -3 * dx], [1.37 * dx, 2 * dx, -3 * dx]]
    motions = [(eye, np.array(t, dtype=np.float64)) for t in shifts]
    rows, last = R.coherence_series(METHODS["ours"], particles, ref, np.full(3, 0.5), motions, h, dx / 2 ** (1 / 3))
    assert last is not None
    assert all(r["error"] is None for r in rows)
    assert rows[1]["change_h"] < 1e-4 and rows[2]["change_h"] < 1e-4
    assert rows[3]["change_h"] > 1e-3


def test_enright_tiny_writes_outputs_and_calibration_helps(tmp_path):
    s = E.run(tmp_path, "tiny", ["ours"])
    d = tmp_path / "enright"
    for name in ("enright.csv", "summary.json", "enright_E.png", "sphere_ours.json", "sphere_meshes.png"):
        assert (d / name).is_file(), name
        assert (d / name).stat().st_size > 100
    res = s["shapes"]["sphere"]["ours"]
    e = [r["E_h"] for r in res["rows"]]
    assert len(e) == len(E.frame_list(E.CONFIGS["tiny"]))
    assert all(x is not None and 0.0 < x < 2.0 for x in e)
    assert e[0] <= res["E0_uncalibrated_h"] + 1e-12
    with open(d / "enright.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["E_h"]) for r in rows] == pytest.approx(e, rel=1e-5)
    assert all(C.png_size_ok(p) for p in d.glob("*.png"))
    # Rerun: reused from the cache (same config), not recomputed.
    mtime = (d / "sphere_ours.json").stat().st_mtime_ns
    E.run(tmp_path, "tiny", ["ours"])
    assert (d / "sphere_ours.json").stat().st_mtime_ns == mtime


def test_merging_tiny_components_are_an_int_sequence(tmp_path):
    s = M.run(tmp_path, "tiny", ["ours"])
    for case in M.CASES:
        res = s["cases"][case]["ours"]
        comps = res["components"]
        assert len(comps) == M.CONFIGS["tiny"]["frames"]
        assert all(isinstance(c, int) and c >= 1 for c in comps)
        # Frame 0: particles 6Δx apart, each its own blob for our method.
        n = M.CONFIGS["tiny"]["line_particles" if case == "line" else "plane_particles"]
        if case == "line":
            assert comps[0] == n
        assert comps[-1] == 1
    assert (tmp_path / "merging" / "merging.png").is_file()
    assert json.loads((tmp_path / "merging" / "summary.json").read_text())["size"] == "tiny"


# --------------------------------------------------------------------------- the whole report


@pytest.mark.slow
def test_quick_report_runs_every_experiment_for_every_method(tmp_path):
    from o3d_fluidsurf.baselines import METHODS
    from pipelines.evaluation import report

    md = tmp_path / "results.md"
    assert report.main(["--size", "quick", "--out", str(tmp_path), "--md", str(md)]) == 0
    text = md.read_text()
    for heading in (
        "## 1. Enright",
        "## 2. Sampling-density",
        "## 3. Rigid",
        "## 4. Merging",
        "## 5. Sharp",
        "## 6. Real frames",
        "## Closing note",
    ):
        assert heading in text
    for m in METHODS:
        assert f"**{m}**" in text
    pngs = list(tmp_path.rglob("*.png"))
    assert len(pngs) > 10 and all(C.png_size_ok(p) for p in pngs)
    for link in (part.split(")")[0] for part in text.split("](")[1:]):
        assert (md.parent / link).is_file(), link
