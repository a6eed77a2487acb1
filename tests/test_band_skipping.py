"""Band skipping (issue 17): surface-neutral against full inference, fallback, off path unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import o3d_fluidsurf as fs
from o3d_fluidsurf.engine import band_skip, pruning
from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.formats.particle_files import read_particles
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.structures.blocks import unpack_keys

DATA = Path(__file__).resolve().parent / "data"


def _nodes(surface):
    g = surface.grid
    return {tuple(int(v) for v in k): d for k, d in zip(unpack_keys(g.keys), g.data)}


def _in_band_error(a, b, band):
    """Largest |Δφ| over the nodes inside the band of either surface (world units)."""
    va, vb = _nodes(a), _nodes(b)
    fill = np.full((8, 8, 8), np.float32(band))
    worst = 0.0
    for k in set(va) | set(vb):
        x, y = va.get(k, fill), vb.get(k, fill)
        m = (np.abs(x) < band) | (np.abs(y) < band)
        if m.any():
            worst = max(worst, float(np.abs(x[m].astype(np.float64) - y[m]).max()))
    return worst


def _pair(points, band, threads=1, **on):
    off = fs.reconstruct(points, params=fs.ReconstructionParams(band=band, band_skipping=False), threads=threads)
    p_on = fs.ReconstructionParams(band=band, band_skipping=True, **on)
    return off, fs.reconstruct(points, params=p_on, threads=threads)


@pytest.fixture(scope="module")
def cube():
    return read_particles(DATA / "cube_2366_particles.vtk")


def test_band_4_skips_nothing_and_is_bit_identical(cube):
    """The network's values stay inside ±4Δx: at the default band nothing is skipped, the grid is the same bit for bit."""
    off, on = _pair(cube, 4.0)
    assert on.stats["nodes_band_skipped"] == 0
    assert "nodes_band_skipped" not in off.stats
    assert np.array_equal(off.grid.keys, on.grid.keys)
    assert np.array_equal(off.grid.data, on.grid.data)


@pytest.mark.parametrize("threads", [1, 2])
def test_band_skipping_is_surface_neutral(cube, threads):
    """At band 2: nodes skipped, in-band values within 1e-5·Δx of full inference, the same mesh within 1e-4·Δx."""
    off, on = _pair(cube, 2.0, threads=threads)
    dx = off.stats["feature_voxel_size"]
    assert on.stats["nodes_band_skipped"] > 0
    assert on.stats["nodes_inferred"] == off.stats["nodes_inferred"] - on.stats["nodes_band_skipped"]
    assert on.stats["nodes_pruned_inside"] == off.stats["nodes_pruned_inside"]
    assert on.stats["nodes_pruned_outside"] == off.stats["nodes_pruned_outside"]
    assert _in_band_error(off, on, 2.0 * dx) <= 1e-5 * dx
    m_off, m_on = off.to_mesh(), on.to_mesh()
    assert np.array_equal(np.asarray(m_off.triangles), np.asarray(m_on.triangles))
    assert np.abs(np.asarray(m_off.vertices) - np.asarray(m_on.vertices)).max() <= 1e-4 * dx


def test_fallback_recomputes_what_a_too_small_bound_skipped(cube):
    """With L far below the network's (≈1.8), the cheap test skips nodes inside the band; the fallback
    finds and recomputes them, and the result is again within 1e-5·Δx of full inference."""
    off, on = _pair(cube, 2.0, band_skip_lipschitz=0.05)
    dx = off.stats["feature_voxel_size"]
    assert on.stats["nodes_band_fallback"] > 0
    assert _in_band_error(off, on, 2.0 * dx) <= 1e-5 * dx


def test_band_skipping_on_the_numpy_reference():
    pts = read_particles(DATA / "free_particles_125_particles.vtk")
    with reference_kernels():
        off, on = _pair(pts, 1.5)
    dx = off.stats["feature_voxel_size"]
    assert _in_band_error(off, on, 1.5 * dx) <= 1e-5 * dx


def test_skip_stagger_reads_corners_across_tiles():
    """A fine node at the tile's +x face takes its second corner from the next tile; a missing tile is unknown."""
    t = 8
    tiles = np.array([[0, 0, 0], [1, 0, 0]], np.int64)
    e = 2 * t
    labels = np.zeros((2, e, e, e), np.int8)  # all INFER
    values = np.full((2, e, e, e), np.float32(10.0))
    halo = band_skip.coarse_halo(tiles, values, labels)
    assert halo[0, t, 0, 0] == 10.0  # from tile 1
    assert halo[1, t, 0, 0] == 0.0  # no tile at x = 2: unknown
    out, ins = band_skip.skip_stagger(halo, (1, 0, 0), labels, values, 4.0, 5.0)
    assert out[0].all() and not ins.any()
    assert out[1, : t - 1].all() and not out[1, t - 1].any()
    assert labels[0, 1, 0, 0] == pruning.OUTSIDE and values[0, 1, 0, 0] == 4.0
    assert labels[1, 2 * t - 1, 0, 0] == pruning.INFER


def test_band_skipping_params():
    with pytest.raises(InputTypeError):
        fs.ReconstructionParams(band_skipping=1)  # type: ignore[arg-type]
    with pytest.raises(InputError):
        fs.ReconstructionParams(band_skip_lipschitz=0.0)
    assert fs.ReconstructionParams().band_skipping is True
