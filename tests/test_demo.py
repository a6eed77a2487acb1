"""``make demo`` end to end, on the smallest bundled real frame."""

from __future__ import annotations

from pathlib import Path

from pipelines.examples import demo

ROOT = Path(__file__).resolve().parents[1]


def test_demo_writes_vdb_mesh_and_picture(tmp_path, capsys, shipped_model_path):

    assert demo.main(["--input", str(ROOT / "tests" / "data" / "fluid_250_particles.vtu"), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.splitlines()
    paths = [Path(p) for p in printed[-3:]]
    assert [p.suffix for p in paths] == [".vdb", ".ply", ".png"]
    assert all(p.is_file() and p.stat().st_size > 100 for p in paths)
    import o3d_fluidsurf as fs

    back = fs.FluidSurface.from_vdb(paths[0])
    assert back.voxel_size > 0 and len(back.grid) > 0
