"""Pruning is an optimisation: pruned and unpruned runs give the same surface (docs/method.md §6).

Needs a network that produces a surface: the shipped model.
"""

from __future__ import annotations

import numpy as np
import pytest

import o3d_fluidsurf as fs

DX = 0.05


def _ball(ppc: float, seed: int) -> np.ndarray:
    from training.sampling import sample_particles
    from training.shapes import Sphere

    rng = np.random.default_rng(seed)
    return sample_particles(Sphere(np.array([0.013, -0.021, 0.007]), 0.5), DX, ppc, rng)


@pytest.mark.parametrize("ppc", [1, 2, 4, 8])
def test_pruned_equals_unpruned_near_the_zero_level_set(ppc, shipped_model_path):
    model = fs.load_model(shipped_model_path)
    pts = _ball(ppc, 40 + ppc)
    pruned = fs.reconstruct(pts, DX, model=model)
    full = fs.reconstruct(pts, DX, model=model, params=fs.ReconstructionParams(prune="none"))
    # every node of the unpruned band
    keys = full.grid.coords
    k, i, j, l = np.nonzero(np.abs(full.grid.data) < 2 * DX)
    nodes = keys[k] * 8 + np.stack([i, j, l], 1)
    a = full.grid.data[k, i, j, l]
    b = pruned.grid.values_at(nodes + full.origin_index - pruned.origin_index)
    # the same up to float rounding: the head's matrix products run on different sets
    # of rows with and without pruning, and BLAS may order a row's sums by the set's size
    # (seen: 1.2e-6 Δx, 8 float32 steps, on an AVX2-only CPU; the bound is 1e-4 Δx)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * DX)
    st = pruned.stats
    assert st["nodes_inferred"] < full.stats["nodes_inferred"]
    if ppc >= 2:
        assert st["nodes_pruned_inside"] > 0
    # and the mesh is the same (a vertex moves by Δφ over φ's change along its edge:
    # up to 2e-5 Δx seen on an AVX2-only CPU, where float32 sums are ordered differently)
    ma, mb = full.to_mesh(clean=False), pruned.to_mesh(clean=False)
    assert len(ma.vertices) == len(mb.vertices) and len(ma.triangles) == len(mb.triangles)
    np.testing.assert_allclose(
        np.sort(np.asarray(ma.vertices), axis=0), np.sort(np.asarray(mb.vertices), axis=0), atol=1e-4 * DX
    )
