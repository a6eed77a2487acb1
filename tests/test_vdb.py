"""OpenVDB output and input (o3d_fluidsurf.formats.vdb, docs/method.md §7)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import noisy_field

from o3d_fluidsurf.errors import InputError, VDBError
from o3d_fluidsurf.structures.blocks import BlockGrid
from o3d_fluidsurf.surface import FluidSurface

vdb = pytest.importorskip("pyopenvdb", reason="OpenVDB Python bindings (python3-openvdb) not installed")
import o3d_fluidsurf.formats.vdb as vdb_mod  # noqa: E402  (after the skip: needs the bindings)
import o3d_fluidsurf.formats.vdb_read as vdb_read_mod  # noqa: E402

VDB_PRINT = "/usr/bin/vdb_print"


def make_sphere_surface(
    centre: tuple[float, float, float],
    radius: float,
    h: float,
    *,
    band_h: float = 4.0,
    lo_pad: int = 3,
    stats: dict | None = None,
) -> FluidSurface:
    """Exact sphere SDF sampled at nodes ``N·h`` around ``centre`` (3,), clamped to ±band."""
    c = np.asarray(centre, dtype=np.float64)
    band = band_h * h
    lo = np.floor((c - radius - band) / h).astype(np.int64) - lo_pad
    hi = np.ceil((c + radius + band) / h).astype(np.int64) + 3
    axes = [np.arange(a, b, dtype=np.int64) for a, b in zip(lo, hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    phi = np.linalg.norm(nodes * h - c, axis=-1) - radius
    return FluidSurface.from_dense(np.clip(phi, -band, band), origin=lo * h, voxel_size=h, band=band, stats=stats)


def all_nodes(s: FluidSurface) -> np.ndarray:
    """Global node indices ``(M, 3) int64`` of every stored block of ``s``."""
    r = np.arange(s.grid.block)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    return (s.grid.coords[:, None, :] * s.grid.block + rel[None]).reshape(-1, 3) + s.origin_index


def values_at_global(s: FluidSurface, nodes: np.ndarray) -> np.ndarray:
    return s.grid.values_at(nodes - s.origin_index).astype(np.float64)


def assert_same_field(a: FluidSurface, b: FluidSurface, seed: int = 0) -> None:
    """Same voxel size, band, node values everywhere and trilinear samples."""
    assert b.voxel_size == pytest.approx(a.voxel_size, rel=1e-12)
    assert b.band == pytest.approx(a.band, rel=1e-7)
    nodes = np.concatenate([all_nodes(a), all_nodes(b)])
    np.testing.assert_array_equal(values_at_global(a, nodes), values_at_global(b, nodes))
    lo, hi = a.bounds
    rng = np.random.default_rng(seed)
    pts = rng.uniform(lo - 3 * a.voxel_size, hi + 3 * a.voxel_size, (4000, 3))
    np.testing.assert_allclose(b.sample(pts), a.sample(pts), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def sphere_surface() -> FluidSurface:
    # Radius 0.3, h = 0.02, band 4h; the centre is off-grid on purpose.
    return make_sphere_surface((0.513, 0.487, 0.502), 0.3, 0.02, stats={"feature_voxel_size": 0.04})


# ------------------------------------------------------------------------- round trips
def test_sphere_round_trips_unchanged(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    path = tmp_path / "sphere.vdb"
    sphere_surface.to_vdb(path)
    back = FluidSurface.from_vdb(path)
    assert_same_field(sphere_surface, back)
    assert back.stats["vdb_grid"] == "surface"
    assert back.stats["feature_voxel_size"] == pytest.approx(0.04)
    # Inside is -band, far outside +band, and the band itself is the exact SDF.
    assert back.sample([[0.513, 0.487, 0.502]])[0] == pytest.approx(-sphere_surface.band)
    assert back.sample([[5.0, 5.0, 5.0]])[0] == pytest.approx(sphere_surface.band)


def test_file_layout_follows_the_spec(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    path = tmp_path / "sphere.vdb"
    sphere_surface.to_vdb(path)
    grid = vdb.read(str(path), "surface")
    h, band = sphere_surface.voxel_size, sphere_surface.band
    assert grid.gridClass == vdb.GridClass.LEVEL_SET
    assert grid.background == pytest.approx(band, rel=1e-7)
    assert grid.transform.voxelSize() == pytest.approx((h, h, h), rel=1e-12)
    # Voxel ijk is node N at N·h: no half-voxel shift.
    assert grid.transform.indexToWorld((10, -3, 7)) == pytest.approx((10 * h, -3 * h, 7 * h), abs=1e-12)
    nodes = all_nodes(sphere_surface)
    want = values_at_global(sphere_surface, nodes)
    acc = grid.getConstAccessor()
    pick = np.random.default_rng(1).choice(len(nodes), 500, replace=False)
    got = np.array([acc.getValue(tuple(int(x) for x in nodes[k])) for k in pick])
    np.testing.assert_array_equal(got, want[pick].astype(np.float32))
    # Active voxels are exactly the band |φ| < band; the interior is flood-filled negative.
    assert grid.activeVoxelCount() == int((np.abs(want) < np.float32(band)).sum())
    centre = tuple(int(round(x / h)) for x in (0.513, 0.487, 0.502))
    assert acc.getValue(centre) == pytest.approx(-band, rel=1e-7)
    assert not acc.isValueOn(centre)
    meta = grid.metadata
    assert meta["band_voxels"] == pytest.approx(4.0)
    assert meta["feature_voxel_size"] == pytest.approx(0.04)
    assert "o3d_fluidsurf_version" in meta


@pytest.mark.skipif(not os.path.exists(VDB_PRINT), reason="vdb_print (openvdb-tools) not installed")
def test_vdb_print_lists_a_level_set(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    path = tmp_path / "sphere.vdb"
    sphere_surface.to_vdb(path)
    run = subprocess.run([VDB_PRINT, "-l", str(path)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    out = run.stdout
    assert re.search(r"^Name:\s*surface\s*$", out, re.M), out
    assert re.search(r"^\s*class:\s*level set\s*$", out, re.M), out
    vs = re.search(r"^\s*voxel size:\s*([0-9.eE+-]+)\s*$", out, re.M)
    assert vs is not None, out
    assert float(vs.group(1)) == pytest.approx(sphere_surface.voxel_size, rel=1e-5)
    bg = re.search(r"Background value:\s*([0-9.eE+-]+)", out)
    assert bg is not None and float(bg.group(1)) == pytest.approx(sphere_surface.band, rel=1e-5)
    assert re.search(r"Type:\s*Tree_float_5_4_3", out)


def test_far_from_origin_round_trip(tmp_path: Path) -> None:
    s = make_sphere_surface((1.0e5, -1.0e5 + 0.011, 2.0e4), 0.1, 0.02)
    assert abs(int(s.origin_index[0])) > 4_000_000
    path = tmp_path / "far.vdb"
    s.to_vdb(path)
    back = FluidSurface.from_vdb(path)
    assert_same_field(s, back)
    assert back.sample([[1.0e5, -1.0e5 + 0.011, 2.0e4]])[0] == pytest.approx(-s.band)


def test_round_trip_across_root_nodes(tmp_path: Path) -> None:
    """Leaves in several of OpenVDB's 4096³ root children, in no lexicographic order."""
    # Straddles x = 0 and y = 0 but not z = 0 (so the lexicographically first root child
    # is not the lowest on every axis) ...
    a = make_sphere_surface((0.0, 0.25, 0.25), 0.2, 0.02)
    # ... and a second body 8000 voxels away, at negative y.
    b = make_sphere_surface((3.0, -160.0, 0.1), 0.1, 0.02)
    nodes = np.concatenate([all_nodes(a), all_nodes(b)])
    vals = np.concatenate([values_at_global(a, all_nodes(a)), values_at_global(b, all_nodes(b))])
    keep = vals < a.band
    grid = BlockGrid.from_points(nodes[keep] - a.origin_index, vals[keep], fill=a.band, dtype=np.float32)
    both = FluidSurface(grid, a.voxel_size, a.origin_index, a.band)
    path = tmp_path / "both.vdb"
    both.to_vdb(path)
    back = FluidSurface.from_vdb(path)
    assert_same_field(both, back)
    assert back.sample([[0.0, 0.25, 0.25], [3.0, -160.0, 0.1]]) == pytest.approx(-a.band)
    assert back.sample([[0.0, 0.1, 0.25]])[0] == pytest.approx(-0.05, abs=1e-3)


def test_truncated_band_round_trips(tmp_path: Path) -> None:
    """A field that jumps from inside to +band (not a proper band) still reads back exactly."""
    full = make_sphere_surface((0.5, 0.5, 0.5), 0.3, 0.02)
    origin, h, values = full.to_dense()
    cut = values[:, :, values.shape[2] // 2 :]  # inside values reach the array's edge
    s = FluidSurface.from_dense(
        cut, origin=origin + [0.0, 0.0, (values.shape[2] // 2) * h], voxel_size=h, band=full.band
    )
    stored, absent = vdb_mod._sign_violations(s.grid, s.grid.data, np.float32(s.band))
    assert stored.any() and len(absent) > 0  # -band next to +band: flood fill alone would err
    path = tmp_path / "cut.vdb"
    s.to_vdb(path)
    assert_same_field(s, FluidSurface.from_vdb(path))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_field_needs_no_repair(seed: int, tmp_path: Path) -> None:
    """Signed flood fill alone reproduces even a field of random ±band jumps: the writer
    makes the ±band nodes next to a sign change active, so the fill cannot err."""
    s = noisy_field(seed, (30, 27, 25))
    path = tmp_path / "noise.vdb"
    s.to_vdb(path)
    assert_same_field(s, FluidSurface.from_vdb(path))


@pytest.mark.parametrize("group, staging", [(4, None), (4, "one"), (3, None)])
def test_grouped_copies_write_what_one_copy_per_leaf_writes(
    group: int, staging: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Blocks go into OpenVDB several leaves per copyFromArray call. Grouped (staged all at
    once or one group at a time) the file holds the same voxels, active the same way, as
    with one leaf per call (group 1, the obviously-correct form), with no repair needed."""
    s = make_sphere_surface((0.213, -0.187, 0.402), 0.33, 0.02, lo_pad=5)  # origin not a multiple of 8
    assert (s.origin_index % 8).any()
    nodes = vdb_mod.band_nodes(s)
    speed = np.linalg.norm(nodes * 0.02, axis=1)
    vel = np.stack([speed, -speed, nodes[:, 2] * 0.02], axis=1)
    extra = {"speed": speed, "vel": vel}

    calls: list[int] = []
    copy = vdb_mod._copy_groups

    def counted(grid, origins, *rest):  # type: ignore[no-untyped-def]
        calls.append(len(origins))
        copy(grid, origins, *rest)

    monkeypatch.setattr(vdb_mod, "_copy_groups", counted)
    ref = tmp_path / "ref.vdb"
    monkeypatch.setattr(vdb_mod, "_COPY_GROUP", 1)
    vdb_mod.write_vdb(s, ref, extra_grids=extra)
    per_leaf = sum(calls)
    assert per_leaf >= len(s.grid) // 2  # about one call per leaf (less the deep interior)

    calls.clear()
    monkeypatch.setattr(vdb_mod, "_COPY_GROUP", group)
    if staging == "one":
        monkeypatch.setattr(vdb_mod, "_COPY_BYTES", 1)
    path = tmp_path / "grouped.vdb"
    vdb_mod.write_vdb(s, path, extra_grids=extra)
    assert sum(calls) < per_leaf // 4  # far fewer calls
    if staging == "one":
        assert set(calls) == {1}

    assert_same_field(s, FluidSurface.from_vdb(ref))
    assert_same_field(s, FluidSurface.from_vdb(path))
    order = np.lexsort((nodes[:, 2], nodes[:, 1], nodes[:, 0]))
    for name, values in extra.items():
        for f in (ref, path):
            ijk, got, _ = vdb_read_mod.read_vdb_grid(f, name)
            np.testing.assert_array_equal(ijk, nodes[order])
            np.testing.assert_array_equal(got, values[order].astype(np.float32))
    # a proper band (no sign jumps) has exactly its |φ| < band nodes active, in every grid
    band32 = np.float32(s.band)
    stored, absent = vdb_mod._sign_violations(s.grid, np.clip(s.grid.data, -band32, band32), band32)
    assert not stored.any() and len(absent) == 0
    for name in ("surface", "speed", "vel"):
        a, b = (vdb.read(str(f), name) for f in (ref, path))
        assert a.activeVoxelCount() == b.activeVoxelCount() == len(nodes)
        assert a.leafCount() == b.leafCount()


def test_empty_surface_round_trips(tmp_path: Path) -> None:
    s = FluidSurface.from_dense(np.full((4, 4, 4), 0.1), origin=(0.0, 0.0, 0.0), voxel_size=0.05, band=0.1)
    assert len(s.grid) == 0
    s.to_vdb(tmp_path / "empty.vdb")
    back = FluidSurface.from_vdb(tmp_path / "empty.vdb")
    assert len(back.grid) == 0
    assert back.band == pytest.approx(0.1)
    assert back.sample([[0.1, 0.1, 0.1]])[0] == pytest.approx(0.1)


def test_custom_grid_name(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    path = tmp_path / "named.vdb"
    sphere_surface.to_vdb(path, name="fluid_sdf")
    assert FluidSurface.from_vdb(path, name="fluid_sdf").stats["vdb_grid"] == "fluid_sdf"
    assert FluidSurface.from_vdb(path).stats["vdb_grid"] == "fluid_sdf"
    with pytest.raises(VDBError, match="no grid named 'surface'"):
        FluidSurface.from_vdb(path, name="surface")
    with pytest.raises(InputError):
        sphere_surface.to_vdb(path, name="")


# ----------------------------------------------------------------------- atomic writes
def test_failed_write_leaves_no_file_and_keeps_the_old_one(
    sphere_surface: FluidSurface, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "out.vdb"
    target.write_bytes(b"previous content")

    real = vdb_mod.import_openvdb()

    class Broken:  # the real bindings, but a write that fails half-way
        def __getattr__(self, name: str):
            return getattr(real, name)

        def write(self, path, _grids):
            Path(path).write_bytes(b"half a file")
            raise RuntimeError("disk full")

    monkeypatch.setattr(vdb_mod, "import_openvdb", lambda: Broken())
    with pytest.raises(VDBError, match="disk full"):
        sphere_surface.to_vdb(target)
    assert sorted(os.listdir(tmp_path)) == ["out.vdb"]
    assert target.read_bytes() == b"previous content"

    fresh = tmp_path / "new.vdb"
    with pytest.raises(VDBError):
        sphere_surface.to_vdb(fresh)
    assert sorted(os.listdir(tmp_path)) == ["out.vdb"]


def test_write_replaces_an_existing_file(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    target = tmp_path / "out.vdb"
    target.write_bytes(b"old")
    sphere_surface.to_vdb(target)
    assert sorted(os.listdir(tmp_path)) == ["out.vdb"]
    assert_same_field(sphere_surface, FluidSurface.from_vdb(target))


def test_write_into_missing_directory(sphere_surface: FluidSurface, tmp_path: Path) -> None:
    with pytest.raises(VDBError, match="does not exist"):
        sphere_surface.to_vdb(tmp_path / "nope" / "out.vdb")
    with pytest.raises(VDBError, match="directory"):
        sphere_surface.to_vdb(tmp_path)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------ errors
def test_missing_bindings_say_how_to_install(sphere_surface: FluidSurface, tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "s.vdb"
    sphere_surface.to_vdb(path)
    monkeypatch.setitem(sys.modules, "openvdb", None)  # import raises ImportError
    monkeypatch.setitem(sys.modules, "pyopenvdb", None)
    with pytest.raises(VDBError, match="apt-get install python3-openvdb"):
        sphere_surface.to_vdb(tmp_path / "t.vdb")
    with pytest.raises(VDBError, match="openvdb"):
        FluidSurface.from_vdb(path)
    assert sorted(os.listdir(tmp_path)) == ["s.vdb"]


def test_read_errors(tmp_path: Path) -> None:
    with pytest.raises(VDBError, match="no such VDB file"):
        FluidSurface.from_vdb(tmp_path / "missing.vdb")
    text = tmp_path / "text.vdb"
    text.write_text("this is not a VDB file\n")
    with pytest.raises(VDBError, match="not a readable OpenVDB file"):
        FluidSurface.from_vdb(text)
    with pytest.raises(VDBError, match="not a regular file"):
        FluidSurface.from_vdb(tmp_path)

    vec = vdb.Vec3SGrid()
    vec.name = "velocity"
    only_vec = tmp_path / "vec.vdb"
    vdb.write(str(only_vec), [vec])
    with pytest.raises(VDBError, match="no float grid"):
        FluidSurface.from_vdb(only_vec)
    with pytest.raises(VDBError, match="not a FloatGrid"):
        FluidSurface.from_vdb(only_vec, name="velocity")

    fog = vdb.FloatGrid(0.0)
    fog.name = "density"
    fog.gridClass = vdb.GridClass.FOG_VOLUME
    fog.fill((0, 0, 0), (3, 3, 3), 1.0, True)
    fog_path = tmp_path / "fog.vdb"
    vdb.write(str(fog_path), [fog])
    with pytest.raises(VDBError, match="not a level set"):
        FluidSurface.from_vdb(fog_path)


def _level_set_with_transform(matrix) -> "vdb.FloatGrid":
    g = vdb.createLevelSetSphere(radius=6.0, center=(0.0, 0.0, 0.0), voxelSize=1.0, halfWidth=3.0)
    g.transform = vdb.createLinearTransform(matrix)
    return g


def test_transforms(tmp_path: Path) -> None:
    h = 0.5
    shifted = _level_set_with_transform([[h, 0, 0, 0], [0, h, 0, 0], [0, 0, h, 0], [3 * h, -2 * h, 0, 1]])
    plain = _level_set_with_transform([[h, 0, 0, 0], [0, h, 0, 0], [0, 0, h, 0], [0, 0, 0, 1]])
    vdb.write(str(tmp_path / "shifted.vdb"), [shifted])
    vdb.write(str(tmp_path / "plain.vdb"), [plain])
    a = FluidSurface.from_vdb(tmp_path / "plain.vdb")
    b = FluidSurface.from_vdb(tmp_path / "shifted.vdb")
    assert b.voxel_size == pytest.approx(h)
    pts = np.random.default_rng(2).uniform(-5, 5, (500, 3))
    # A whole number of voxels of translation moves the field by that much.
    np.testing.assert_allclose(b.sample(pts + [3 * h, -2 * h, 0]), a.sample(pts), atol=1e-6)

    bad = {
        "half_voxel": ([[h, 0, 0, 0], [0, h, 0, 0], [0, 0, h, 0], [h / 2, h / 2, h / 2, 1]], "whole number"),
        "non_uniform": ([[h, 0, 0, 0], [0, 2 * h, 0, 0], [0, 0, h, 0], [0, 0, 0, 1]], "not uniform"),
        "rotated": ([[0, h, 0, 0], [-h, 0, 0, 0], [0, 0, h, 0], [0, 0, 0, 1]], "rotates"),
    }
    for key, (matrix, message) in bad.items():
        p = tmp_path / f"{key}.vdb"
        vdb.write(str(p), [_level_set_with_transform(matrix)])
        with pytest.raises(VDBError, match=message):
            FluidSurface.from_vdb(p)


# ----------------------------------------------------------------- foreign level sets
def test_reads_a_level_set_made_from_polygons(tmp_path: Path) -> None:
    h = 0.02
    lo, hi = 0.1, 0.5
    corners = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], dtype=np.float32)
    # Quads of the cube, counter-clockwise seen from outside (index = 4x + 2y + z).
    quads = np.array(
        [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]], dtype=np.uint32
    )
    grid = vdb.FloatGrid.createLevelSetFromPolygons(
        corners, quads=quads, transform=vdb.createLinearTransform(voxelSize=h), halfWidth=3.0
    )
    grid.name = "cube"
    path = tmp_path / "cube.vdb"
    vdb.write(str(path), [grid])

    s = FluidSurface.from_vdb(path)
    assert s.voxel_size == pytest.approx(h)
    assert s.band == pytest.approx(3 * h, rel=1e-6)
    inside = np.random.default_rng(3).uniform(lo + 0.1, hi - 0.1, (300, 3))
    assert np.all(s.sample(inside) == pytest.approx(-s.band))
    assert np.all(s.sample([[0.0, 0.0, 0.0], [0.7, 0.3, 0.3], [0.3, 0.3, 0.55]]) > 0)
    # Near a face the field is the signed distance to it.
    z = np.array([0.47, 0.49, 0.51, 0.53])
    pts = np.stack([np.full(4, 0.3), np.full(4, 0.3), z], axis=1)
    np.testing.assert_allclose(s.sample(pts), z - hi, atol=0.05 * h)
    mesh = s.to_mesh()
    assert mesh.is_watertight() and mesh.is_edge_manifold() and mesh.is_vertex_manifold()


def test_reads_interior_stored_as_inactive_tiles(tmp_path: Path) -> None:
    # A big sphere: OpenVDB keeps its interior as inactive 128³ and 8³ tiles of -background.
    grid = vdb.createLevelSetSphere(radius=118.0, center=(192.0, 192.0, 192.0), voxelSize=1.0, halfWidth=3.0)
    grid.signedFloodFill()
    acc = grid.getConstAccessor()
    assert acc.getValueDepth((128, 128, 128)) == 1 and acc.getValue((128, 128, 128)) < 0
    # And a lone negative tile with no leaves at all, far from the sphere.
    grid.fill((1024, 0, 0), (1151, 127, 127), -3.0, False)
    path = tmp_path / "big.vdb"
    vdb.write(str(path), [grid])
    s = FluidSurface.from_vdb(path)
    assert s.sample([[192.0, 192.0, 192.0], [150.0, 170.0, 200.0], [1100.0, 60.0, 60.0]]) == pytest.approx(-3.0)
    assert s.sample([[5.0, 5.0, 5.0], [1200.0, 60.0, 60.0]]) == pytest.approx(3.0)
    # In the band it is the sphere's distance.
    d = np.random.default_rng(4).normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 192.0 + d * 119.0
    np.testing.assert_allclose(s.sample(pts), 1.0, atol=0.1)


def test_memory_budget_is_enforced(tmp_path: Path) -> None:
    grid = vdb.FloatGrid(1.0)
    grid.fill((0, 0, 0), (4095, 4095, 4095), -1.0, False)  # one root tile: 512³ blocks
    path = tmp_path / "huge.vdb"
    vdb.write(str(path), [grid])
    with pytest.raises(VDBError, match="memory budget"):
        FluidSurface.from_vdb(path)


def test_reads_openvdb_without_our_metadata_after_rewrite(tmp_path: Path) -> None:
    """Our own file, stripped of our metadata by re-saving through pyopenvdb, reads the same."""
    s = make_sphere_surface((0.2, 0.3, 0.25), 0.12, 0.01)
    p = tmp_path / "a.vdb"
    s.to_vdb(p)
    g = vdb.read(str(p), "surface")
    for key in ("o3d_fluidsurf_band", "band_voxels", "o3d_fluidsurf_version"):
        del g[key]
    q = tmp_path / "b.vdb"
    vdb.write(str(q), [g])
    back = FluidSurface.from_vdb(q)
    assert back.band == pytest.approx(s.band, rel=1e-7)
    nodes = all_nodes(s)
    np.testing.assert_array_equal(values_at_global(back, nodes), values_at_global(s, nodes))
