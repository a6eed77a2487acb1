"""The smoothing table (issue 27, pipelines/evaluation/smoothing.py): its measures against cases
with known answers, and the tiny run end to end (slow)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipelines.evaluation import smoothing as S


def _mesh(v, f):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(v, float)), o3d.utility.Vector3iVector(np.asarray(f, np.int32))
    )


def test_intersecting_pairs_counts_crossing_triangles_not_neighbours():
    # two triangles through each other, and a third sharing a vertex with the first (touching only)
    v = [[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, -1], [0.5, 0.5, 1], [1.5, 0.5, 0.2], [-1, -1, 1], [-1, 1, 1]]
    assert S.intersecting_pairs(_mesh(v, [[0, 1, 2], [3, 4, 5]])) == 1
    assert S.intersecting_pairs(_mesh(v, [[0, 1, 2], [0, 6, 7]])) == 0
    import open3d as o3d

    assert S.intersecting_pairs(o3d.geometry.TriangleMesh.create_sphere(1.0, 20)) == 0


def test_roughness_is_the_rms_normal_angle_at_edges():
    flat = _mesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    assert S.roughness_deg(flat) == pytest.approx(0.0, abs=1e-6)
    tet = _mesh([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    # the normals of a regular tetrahedron's faces meet at 180° − its dihedral angle arccos(1/3)
    assert S.roughness_deg(tet) == pytest.approx(180.0 - math.degrees(math.acos(1.0 / 3.0)), abs=1e-6)


def test_one_cell_sheet_is_one_cell_thick():
    sheet = S.one_cell_sheet(0.01)
    n = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    assert sheet.sample(np.array([[0.0, 0.0, 0.0]]))[0] == pytest.approx(-0.005, abs=5e-4)
    assert sheet.sample((0.01 * n)[None])[0] > 0.0


@pytest.mark.slow
def test_tiny_run_writes_the_table_and_the_acceptance(tmp_path):
    summary = S.run(tmp_path, "tiny")
    text = S.markdown(summary, "python -m pipelines.evaluation.smoothing --size tiny")
    assert "| field | 5 |" in text and "| splashsurf | 5 |" in text and "Acceptance of issue 27" in text
    frames = summary["results"]["frames"]
    assert all(r["pairs"] == 0 for r in frames["field"])
    assert all(r["exit"] == 0 for r in frames["cli_check_mesh"])
    assert (tmp_path / "smoothing" / "summary.json").is_file()
