"""The VDB writer's cheap checks catch what the full read-back caught (issue 23, part 2).

The writer used to read the whole grid back and compare it with the surface both ways
(0.3–0.7 s at 1 M particles). Now it checks the built grid against the data it holds
(:func:`o3d_fluidsurf.formats.vdb._check_grid`: the active voxel count, a sample of
inactive values) and the written file's structure
(:func:`o3d_fluidsurf.formats.checks.check_vdb_file`: header, grid table, offsets against
the size). Each fault below is made on purpose; the test shows that the full read-back
(the file read with :func:`~o3d_fluidsurf.formats.vdb_read.read_vdb` and compared
with the surface) sees it, and that the cheap checks refuse it too.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_vdb import assert_same_field, make_sphere_surface

from o3d_fluidsurf.errors import OutputError, VDBError
from o3d_fluidsurf.formats.checks import check_vdb_file
from o3d_fluidsurf.surface import FluidSurface

vdb = pytest.importorskip("pyopenvdb", reason="OpenVDB Python bindings (python3-openvdb) not installed")
import o3d_fluidsurf.formats.vdb as vdb_mod  # noqa: E402  (after the skip: needs the bindings)


def _full_read_back_differs(surface: FluidSurface, path: Path) -> bool:
    """The old safety net, as a reference: read the file and compare every voxel."""
    try:
        back = FluidSurface.from_vdb(path)
    except Exception:  # a file that cannot be read differs
        return True
    try:
        assert_same_field(surface, back)
    except AssertionError:
        return True
    return False


def _cut_sphere() -> FluidSurface:
    """A band that jumps from inside to +band: the fill errs unless the writer activates the jump."""
    full = make_sphere_surface((0.5, 0.5, 0.5), 0.3, 0.02)
    origin, h, values = full.to_dense()
    cut = values[:, :, values.shape[2] // 2 :]
    return FluidSurface.from_dense(cut, origin=origin + [0.0, 0.0, (values.shape[2] // 2) * h], voxel_size=h,
                                   band=full.band)  # fmt: skip


@pytest.fixture(scope="module")
def sphere() -> FluidSurface:
    return make_sphere_surface((0.213, -0.187, 0.402), 0.33, 0.02, lo_pad=5)


def test_the_cheap_checks_pass_what_reads_back_exactly(sphere: FluidSurface, tmp_path: Path) -> None:
    for s in (sphere, _cut_sphere()):
        path = tmp_path / "ok.vdb"
        vdb_mod.write_vdb(s, path)
        assert check_vdb_file(path) is None and not _full_read_back_differs(s, path)


@pytest.mark.parametrize("keep", [0.0, 0.3, 0.9, 0.999])
def test_a_truncated_file_is_refused(sphere: FluidSurface, tmp_path: Path, keep: float) -> None:
    """Truncation (a full disk: OpenVDB reports no short write). The old read-back ran on
    the grid in memory, so this was the header walk's to catch before as well; OpenVDB's
    own reader takes minutes on some cut files, so it is not the reference here."""
    path = tmp_path / "t.vdb"
    vdb_mod.write_vdb(sphere, path)
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    assert check_vdb_file(path) is not None


def test_a_writer_that_leaves_a_short_file_leaves_nothing(
    sphere: FluidSurface, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bindings = vdb_mod.import_openvdb()

    class Short:
        def __getattr__(self, name: str) -> Any:
            return getattr(bindings, name)

        def write(self, path: str, grids: Any) -> None:
            bindings.write(path, grids)
            with open(path, "r+b") as fh:
                fh.truncate(os.path.getsize(path) - 100)

    monkeypatch.setattr(vdb_mod, "import_openvdb", lambda: Short())
    target = tmp_path / "s.vdb"
    with pytest.raises(OutputError, match="truncated"):
        vdb_mod.write_vdb(sphere, target)
    assert list(tmp_path.iterdir()) == []


def _without_check(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vdb_mod, "_check_grid", lambda *args: None)


@pytest.mark.parametrize("fault", ["lost group", "stray voxel", "hidden voxel", "wrong fill"])
def test_a_corrupted_grid_is_refused_by_both(fault: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A grid that is not the surface: a group copy lost, an extra active voxel, an active
    voxel written as background, or a flood fill left to err (no sign violations made active)."""
    s = _cut_sphere() if fault == "wrong fill" else make_sphere_surface((0.213, -0.187, 0.402), 0.33, 0.02, lo_pad=5)
    if fault == "lost group":
        copy = vdb_mod._copy_groups

        def lossy(grid: Any, origins: np.ndarray, dense: np.ndarray, tolerance: Any) -> None:
            copy(grid, origins[1:], dense[1:], tolerance)

        monkeypatch.setattr(vdb_mod, "_copy_groups", lossy)
    elif fault in ("stray voxel", "hidden voxel"):
        blocks = vdb_mod._copy_blocks

        def tampered(grid: Any, coords: np.ndarray, origin: np.ndarray, data: np.ndarray, *rest: Any) -> None:
            blocks(grid, coords, origin, data, *rest)
            k, i, j, l = (int(x[0]) for x in np.nonzero(np.abs(data) < np.float32(grid.background)))
            ijk = tuple(int(x) for x in origin + coords[k] * 8 + (i, j, l))
            acc = grid.getAccessor()
            if fault == "hidden voxel":
                acc.setValueOff(ijk, grid.background)
            else:  # a stray voxel far from the band
                acc.setValueOn(tuple(v + 64 for v in ijk), 0.5 * grid.background)

        monkeypatch.setattr(vdb_mod, "_copy_blocks", tampered)
    else:

        def none_found(sgrid: Any, data: np.ndarray, band32: Any) -> tuple[np.ndarray, np.ndarray]:
            return np.zeros(data.shape, bool), np.zeros((0, 3), np.int64)

        monkeypatch.setattr(vdb_mod, "_sign_violations", none_found)
    path = tmp_path / "c.vdb"
    with pytest.raises(VDBError, match="internal error"):
        vdb_mod.write_vdb(s, path)
    assert not path.exists()
    _without_check(monkeypatch)  # the reference: the same fault, written, read back in full
    vdb_mod.write_vdb(s, path)
    assert check_vdb_file(path) is None  # a structurally complete file ...
    assert _full_read_back_differs(s, path)  # ... holding the wrong grid
