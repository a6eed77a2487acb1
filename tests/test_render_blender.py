"""The Blender example (issue 18): Cycles renders our VDB, and Blender's mesh matches OpenVDB's.

Slow, and skipped without ``blender`` on PATH (Debian: ``apt-get install blender``, 3.4).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "pipelines" / "examples" / "render_blender.py"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender is not installed")
def test_render_blender_matches_openvdb_volume_to_mesh(tmp_path):
    pyopenvdb = pytest.importorskip("pyopenvdb")
    from conftest import ball_particles

    import o3d_fluidsurf as fs

    pts = ball_particles(3000, 0.5, seed=2)
    surface = fs.reconstruct(pts, 0.1)
    vdb = tmp_path / "ball.vdb"
    surface.to_vdb(vdb)
    png, report = tmp_path / "ball.png", tmp_path / "report.json"
    cmd = [sys.executable, str(SCRIPT), str(vdb), str(png), "--samples", "4", "--size", "160", "120"]
    proc = subprocess.run([*cmd, "--report", str(report)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads(report.read_text())
    grid = next(g for g in pyopenvdb.readAll(str(vdb))[0] if g.name == "surface")
    points, _tris, _quads = grid.convertToPolygons(isovalue=0.0, adaptivity=0.0)
    h = rep["voxel_size"]
    assert h == pytest.approx(surface.voxel_size)
    assert rep["vertices"] == len(points)  # the same volumeToMesh
    lo, hi = points.min(axis=0), points.max(axis=0)
    # Blender puts voxel values at cell centres: +h/2 on every axis ...
    np.testing.assert_allclose(np.array(rep["bbox_blender"]) - [lo, hi], h / 2, atol=1e-5 * h + 1e-6)
    # ... which the example's -h/2 object offset removes
    np.testing.assert_allclose(np.array(rep["bbox_corrected"]), [lo, hi], atol=1e-5 * h + 1e-6)
