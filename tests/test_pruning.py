"""Sparse blocks and pruning counts against brute force (docs/method.md §6)."""

from __future__ import annotations

import numpy as np
import pytest
from references import window_counts_reference

from o3d_fluidsurf.engine import pruning
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.structures.blocks import BlockGrid, pack_keys, unpack_keys


def test_pack_round_trip_and_order():
    rng = np.random.default_rng(0)
    c = rng.integers(-(2**20), 2**20, (1000, 3))
    np.testing.assert_array_equal(unpack_keys(pack_keys(c)), c)
    order = np.lexsort((c[:, 2], c[:, 1], c[:, 0]))
    assert (np.diff(pack_keys(c[order])) >= 0).all()


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
def test_gather_boxes_matches_dense(compiled, dtype):
    rng = np.random.default_rng(1)
    idx = np.unique(rng.integers(-20, 30, (3000, 3)), axis=0)
    vals = (rng.normal(size=len(idx)) * 10 + 50).astype(dtype)
    grid = BlockGrid.from_points(idx, vals, fill=7, dtype=dtype)
    dense = np.full((80, 80, 80), 7, dtype)
    dense[tuple((idx + 30).T)] = vals
    lows = rng.integers(-35, 35, (20, 3))
    with reference_kernels(not compiled):
        boxes = grid.gather_boxes(lows, 11)
    assert boxes.dtype == dtype
    for b, lo in zip(boxes, lows):
        ref = np.full((11, 11, 11), 7, dtype)
        a = np.maximum(lo + 30, 0)
        e = np.minimum(lo + 30 + 11, 80)
        ref[tuple(slice(x - l - 30, y - l - 30) for x, y, l in zip(a, e, lo))] = dense[
            tuple(slice(x, y) for x, y in zip(a, e))
        ]
        np.testing.assert_array_equal(b, ref)
    np.testing.assert_array_equal(grid.values_at(idx), vals)


def _fine_cells(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(scale=5.0, size=(n, 3)) + 3.0
    return np.floor(2 * u).astype(np.int64)


def test_window_counts_match_brute_force():
    fine = _fine_cells(1500, 2)
    occ = pruning.occupancy_grid(fine)
    tile = 16
    tiles = pruning.candidate_tiles(occ, tile)
    rng = np.random.default_rng(3)
    pick = rng.choice(len(tiles), size=min(6, len(tiles)), replace=False)
    counts = pruning.window_counts(occ, tiles[pick], tile)
    for c, t in zip(counts, tiles[pick]):
        local = rng.integers(0, tile, (40, 3))
        ref = window_counts_reference(fine, t * tile + local)
        np.testing.assert_array_equal(c[tuple(local.T)], ref)
    padded = pruning.window_counts(occ, tiles[pick[:1]], tile, pad=3)
    np.testing.assert_array_equal(padded[0, 3:-3, 3:-3, 3:-3], counts[0])


def test_candidate_tiles_cover_every_node_that_sees_a_particle():
    fine = _fine_cells(300, 4)
    occ = pruning.occupancy_grid(fine)
    tile = 16
    tiles = {tuple(t) for t in pruning.candidate_tiles(occ, tile)}
    lo, hi = fine.min(0) - 10, fine.max(0) + 10
    rng = np.random.default_rng(5)
    nodes = rng.integers(lo, hi, (3000, 3))
    counts = window_counts_reference(fine, nodes)
    for n, c in zip(nodes, counts):
        if c > 0:
            assert tuple(np.floor_divide(n, tile)) in tiles


def test_classify_and_erosion():
    counts = np.zeros((1, 24, 24, 24), np.int32)
    counts[:, 2:22, 2:22, 2:22] = 10
    counts[:, 6:18, 6:18, 6:18] = 4000
    labels = pruning.classify(counts, 2000 / 4096)
    assert (labels[0, 0, 0, 0], labels[0, 3, 3, 3], labels[0, 10, 10, 10]) == (
        pruning.OUTSIDE,
        pruning.INFER,
        pruning.INSIDE,
    )


def test_label_tiles_keeps_inside_nodes_away_from_the_band():
    # a dense block of particles: deep nodes inside, and none pruned within the margin
    g = np.arange(0, 40)
    fine = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    occ = pruning.occupancy_grid(fine)
    tiles = pruning.candidate_tiles(occ, 16)
    margin = 4
    labels = np.concatenate(
        [pruning.label_tiles(occ, tiles[i : i + 1], 16, 2000 / 4096, margin) for i in range(len(tiles))]
    )
    raw = pruning.classify(pruning.window_counts(occ, tiles, 16), 2000 / 4096)
    assert (labels == pruning.INSIDE).sum() > 0
    assert ((labels == pruning.INSIDE) <= (raw == pruning.INSIDE)).all()  # erosion only removes
    # every inside node: all nodes within the margin are raw-inside (counts on the
    # padded box, which test_window_counts_match_brute_force checks against brute force)
    padded = pruning.window_counts(occ, tiles, 16, pad=margin)
    for lab, cnt in zip(labels, padded):
        for loc in np.argwhere(lab == pruning.INSIDE)[::7]:
            box = cnt[
                loc[0] : loc[0] + 2 * margin + 1, loc[1] : loc[1] + 2 * margin + 1, loc[2] : loc[2] + 2 * margin + 1
            ]
            assert (box > 2000).all()


@pytest.mark.parametrize("ppc", [1, 2, 8, 64])
@pytest.mark.parametrize("margin", [0, 1, 4])
def test_compiled_labels_match_numpy_reference(ppc, margin):
    # a blob with a ragged surface, at densities from sparse (no inside) to dense
    rng = np.random.default_rng(ppc * 10 + margin)
    n = int(ppc * 4 / 3 * np.pi * 12**3)
    p = rng.normal(size=(n, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * 12 * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    p += rng.normal(scale=1.0, size=p.shape) * (rng.uniform(size=(n, 1)) < 0.05)
    fine = np.floor(2 * p).astype(np.int64) + 3  # cells of Δx/2, off the block grid
    occ = pruning.occupancy_grid(fine)
    tiles = pruning.candidate_tiles(occ, 16, 8 + margin)
    with reference_kernels():
        ref = pruning.label_tiles(occ, tiles, 16, 2000 / 4096, margin)
    fast = pruning.label_tiles(occ, tiles, 16, 2000 / 4096, margin)
    np.testing.assert_array_equal(fast, ref)
    assert (ref == pruning.INFER).any() and (ref == pruning.OUTSIDE).any()
    if ppc >= 64:
        assert (ref == pruning.INSIDE).any()


@pytest.mark.parametrize("k", [0, 2])
def test_feature_inside_compiled_matches_numpy(k):
    rng = np.random.default_rng(11)
    tile = 8
    cells = rng.uniform(0.3, 1.0, (6, tile + 7 + 2 * k, tile + 7 + 2 * k, tile + 7 + 2 * k)).astype(np.float32)
    cells[2] = np.maximum(cells[2], 0.65)  # one box where every window passes
    a = pruning.feature_inside(cells, tile, 0.6)
    with reference_kernels():
        b = pruning.feature_inside(cells, tile, 0.6)
    np.testing.assert_array_equal(a, b)
    assert a[2].all() and a.shape == (6, tile, tile, tile)
    # brute force at a few nodes: the min over the node's widened window
    w = 8 + 2 * k
    for t, x, y, z in [(0, 0, 0, 0), (2, 7, 7, 7), (4, 3, 5, 1)]:
        assert a[t, x, y, z] == (cells[t, x : x + w, y : y + w, z : z + w].min() >= np.float32(0.6))


def test_serial_kernels_are_their_own_builds():
    # numba caches by function name: a serial twin must not load the parallel build
    # (launched from two threads at once, the workqueue layer aborts the process)
    import subprocess
    import sys

    import o3d_fluidsurf.kernels.blocks as _blocks
    import o3d_fluidsurf.kernels.pruning as _pruning
    import o3d_fluidsurf.kernels.runtime as _runtime

    if not _runtime.HAVE_NUMBA:
        pytest.skip("needs numba")
    for module, serial, parallel in [
        (_blocks, "gather_channel_boxes_serial", "_gather_channel_boxes_py"),
        (_pruning, "window_min_serial", "_window_min_py"),
    ]:
        kernel = getattr(module, serial)
        kernel = getattr(kernel, "dispatcher", kernel)  # under the SLP wrapper
        assert kernel.py_func.__qualname__ != getattr(module, parallel).__qualname__
        assert not kernel.targetoptions.get("parallel")
    code = """
import threading, numpy as np
from o3d_fluidsurf.structures.blocks import BlockGrid
g = BlockGrid.from_points(np.arange(300).reshape(100, 3), np.ones(100, np.float32), fill=0.0)
g.gather_boxes(np.zeros((4, 3), np.int64), 9)  # the parallel build first
def work():
    for _ in range(200):
        g.gather_boxes(np.zeros((4, 3), np.int64), 9, parallel=False)
ts = [threading.Thread(target=work) for _ in range(2)]
[t.start() for t in ts]; [t.join() for t in ts]
print("ok")
"""
    for _ in range(2):  # the second process loads both builds from the cache
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]


def test_slp_stays_on_when_numba_was_imported_first():
    # numba reloads its config from the environment at compile time when a NUMBA_*
    # variable changed (our threading-layer default, if numba came first): the SLP
    # switch must survive that, or a slower build lands in numba's cache for good
    import subprocess
    import sys

    code = """
import os
os.environ.pop("NUMBA_THREADING_LAYER", None)
import numba  # first, as a user's script may
from numba.core import codegen
seen = []
orig = codegen.CPUCodegen._pass_builder
def spy(self, **kw):
    seen.append(kw.get("slp_vectorize", numba.config.SLP_VECTORIZE))
    return orig(self, **kw)
codegen.CPUCodegen._pass_builder = spy
import o3d_fluidsurf.kernels.runtime as _runtime
import o3d_fluidsurf.kernels.features as _features
f = _runtime.with_slp(numba.njit(lambda x: x + 1))
assert f(1) == 2
print("SLP", int(max(seen)), "after", numba.config.SLP_VECTORIZE)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "SLP 1 after 0" in out.stdout, out.stdout


def test_feature_inside_wants_cubic_boxes():
    with pytest.raises(ValueError, match="cubic|E, E, E"):
        pruning.feature_inside(np.zeros((1, 22, 22, 30), np.float32), 8, 0.6)


@pytest.mark.parametrize("spread", [30, 10**6])
def test_occupancy_block_index_matches_unique(spread):
    # dense table (a compact cloud) and sorted keys (two far-apart clusters) give the same
    from o3d_fluidsurf.structures.blocks import pack_keys

    rng = np.random.default_rng(spread % 97)
    a = rng.integers(-spread // 2, spread // 2, (3000, 3))
    b = rng.integers(0, 20, (500, 3)) + spread * 7
    coords = np.concatenate([a, b, a[:10]])
    keys, inverse = pruning._block_index(coords)
    want_keys, want_inverse = np.unique(pack_keys(coords), return_inverse=True)
    np.testing.assert_array_equal(keys, want_keys)
    np.testing.assert_array_equal(inverse, want_inverse.reshape(-1))
    occ = pruning.occupancy_grid(coords * 3 + 1)
    assert np.all(np.diff(occ.keys) > 0) and int(occ.data.sum()) == len(np.unique(coords * 3 + 1, axis=0))


def test_wide_margins_do_not_overflow_the_counts():
    # erosion counts reach 2·margin + 1 and feature-rule counts w³: wide margins must not wrap
    g = np.arange(168)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    occ = pruning.occupancy_grid(np.stack([X.ravel(), Y.ravel(), Z.ravel()], -1))
    tiles = np.array([[5, 5, 5], [4, 5, 5]])
    for margin in (63, 64):
        a = pruning.label_tiles(occ, tiles, 16, 2000 / 4096, margin)
        with reference_kernels():
            b = pruning.label_tiles(occ, tiles, 16, 2000 / 4096, margin)
        np.testing.assert_array_equal(a, b)
        assert (a == pruning.INSIDE).any()
    cells = np.ones((1, 42, 42, 42), np.float32)
    cells.reshape(-1)[:65536] = 0.0  # exactly 2¹⁶ cells below the threshold in the one window
    for reference in (False, True):
        with reference_kernels(reference):
            assert not pruning.feature_inside(cells, 1, 0.6).any()
