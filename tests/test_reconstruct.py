"""The engine end to end: input checks, budget, invariances, pruning, threads.

Tests with ``random_model`` check plumbing and invariances (which hold for any
weights); surface quality is measured with the shipped model in test_model.py.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import ball_particles

import o3d_fluidsurf as fs
import o3d_fluidsurf.engine.infer as infer_mod
import o3d_fluidsurf.engine.jobs as jobs_mod
import o3d_fluidsurf.engine.pruning as pruning_mod
import o3d_fluidsurf.engine.reconstruct as rec_mod
from o3d_fluidsurf.errors import InputError, InputTypeError, MemoryBudgetError
from o3d_fluidsurf.kernels.runtime import reference_kernels

DX = 0.05


@pytest.fixture(scope="module")
def ball_points():
    return ball_particles(2500, 0.3, seed=1)  # ≈ 2 ppc at Δx = 0.05


def test_accepts_open3d_clouds_and_arrays(ball_points, random_model):
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ball_points))
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(ball_points.astype(np.float32)))
    a = fs.reconstruct(ball_points, DX, model=random_model)
    b = fs.reconstruct(legacy, DX, model=random_model)
    c = fs.reconstruct(tensor, DX, model=random_model)
    np.testing.assert_array_equal(a.grid.data, b.grid.data)
    assert a.voxel_size == pytest.approx(DX / 2) and c.voxel_size == pytest.approx(DX / 2)
    assert np.abs(c.grid.data - a.grid.data).max() < 1e-3 * DX  # float32 input


@pytest.mark.parametrize(
    "points,exc,match",
    [
        (np.zeros((0, 3)), InputError, "empty"),
        (np.zeros((5, 2)), InputError, r"shape \(N, 3\)"),
        (np.zeros(3), InputError, r"shape \(N, 3\)"),
        (np.array([[0, 0, np.nan]]), InputError, "non-finite"),
        (np.array([[0, 0, np.inf], [1, 1, 1]]), InputError, "non-finite"),
        (np.array([["a", "b", "c"]]), InputTypeError, "real numbers"),
        ("points.ply", InputTypeError, "PointCloud"),
        (None, InputTypeError, "PointCloud"),
    ],
)
def test_bad_points_fail_early(points, exc, match, random_model):
    with pytest.raises(exc, match=match):
        fs.reconstruct(points, DX, model=random_model)


@pytest.mark.parametrize("vs", [0.0, -1.0, float("nan"), float("inf"), "0.1", True])
def test_bad_voxel_size(vs, ball_points, random_model):
    with pytest.raises((InputError, InputTypeError), match="voxel_size"):
        fs.reconstruct(ball_points, vs, model=random_model)


def test_bad_params_and_threads(ball_points, random_model):
    with pytest.raises(InputError, match="band"):
        fs.ReconstructionParams(band=0.5)
    with pytest.raises(InputError, match="tile_nodes"):
        fs.ReconstructionParams(tile_nodes=12)
    with pytest.raises(InputError, match="prune"):
        fs.ReconstructionParams(prune="sometimes")  # type: ignore[arg-type]
    with pytest.raises(InputTypeError, match="params"):
        fs.reconstruct(ball_points, DX, params={"band": 3}, model=random_model)  # type: ignore[arg-type]
    with pytest.raises(InputTypeError, match="threads"):
        fs.reconstruct(ball_points, DX, model=random_model, threads=0)
    with pytest.raises(InputError, match="device"):
        fs.reconstruct(ball_points, DX, model=random_model, device="tpu")  # type: ignore[arg-type]


def test_memory_budget_refused_up_front(random_model):
    rng = np.random.default_rng(0)
    spread = rng.uniform(0, 1000, (2000, 3))  # isolated particles over a kilometre
    with pytest.raises(MemoryBudgetError, match=r"GiB"):
        fs.reconstruct(spread, 0.01, model=random_model, params=fs.ReconstructionParams(memory_budget_bytes=2**30))
    with pytest.raises(MemoryBudgetError, match="span"):
        fs.reconstruct(np.array([[0, 0, 0], [1e4, 0, 0]]), 1e-4, model=random_model)


def test_suggest_voxel_size_gives_two_particles_per_cell():
    rng = np.random.default_rng(2)
    p = rng.uniform(0, 1, (40000, 3))  # 40000 particles per unit volume
    dx = fs.suggest_voxel_size(p)
    assert 40000 * dx**3 == pytest.approx(2.0, rel=0.15)
    g = (np.arange(30) + 0.5) / 30  # SPH-like lattice, 27000 per unit volume
    lattice = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    assert 27000 * fs.suggest_voxel_size(lattice, ppc=4.0) ** 3 == pytest.approx(4.0, rel=0.2)


def test_translation_by_whole_cells_translates_sample_exactly(ball_points, random_model):
    # Δx a power of two and a whole-cell shift: every coordinate stays exactly representable
    dx = 2.0**-4
    p = ball_particles(900, 0.5, seed=3)
    shift = np.array([7, -3, 12]) * dx
    a = fs.reconstruct(p, dx, model=random_model)
    b = fs.reconstruct(p + shift, dx, model=random_model)
    np.testing.assert_array_equal(a.grid.data, b.grid.data)
    np.testing.assert_array_equal(a.origin_index + np.array([14, -6, 24]), b.origin_index)
    # dyadic queries, so that q + shift is exact too
    q = np.round(np.random.default_rng(4).uniform(-0.7, 0.7, (3000, 3)) * 4096) / 4096
    np.testing.assert_array_equal(a.sample(q), b.sample(q + shift))


def test_far_from_origin_gives_the_same_surface(ball_points, random_model):
    far = np.array([1e5, -1e5, 1e5])
    a = fs.reconstruct(ball_points, DX, model=random_model)
    b = fs.reconstruct(ball_points + far, DX, model=random_model)
    q = np.random.default_rng(5).uniform(-0.4, 0.4, (3000, 3))
    # positions are only known to ~1e-11 at 1e5 m, so this is as exact as float64 allows
    np.testing.assert_allclose(a.sample(q), b.sample(q + far), atol=1e-6 * DX)
    lo, hi = b.bounds
    assert np.all(lo > far - 0.5) and np.all(hi < far + 0.5)


def test_threads_and_progress_do_not_change_values(ball_points, random_model, capsys):
    a = fs.reconstruct(ball_points, DX, model=random_model, threads=1)
    b = fs.reconstruct(ball_points, DX, model=random_model, threads=2, progress=True)
    np.testing.assert_allclose(a.grid.data, b.grid.data, atol=1e-6 * DX)
    assert "reconstruct" in capsys.readouterr().err


def test_neighbour_methods_agree(ball_points, random_model):
    a = fs.reconstruct(ball_points, DX, model=random_model)
    b = fs.reconstruct(ball_points, DX, model=random_model, params=fs.ReconstructionParams(neighbor_method="scipy"))
    np.testing.assert_allclose(a.grid.data, b.grid.data, atol=1e-5 * DX)


def test_result_object(ball_points, random_model):
    s = fs.reconstruct(ball_points, DX, model=random_model)
    st = s.stats
    assert st["particles"] == len(ball_points) and st["feature_voxel_size"] == DX
    assert set(st["timings_s"]) >= {"pruning", "neighbours", "features", "inference", "assemble"}
    assert np.all(np.abs(s.grid.data) <= s.band + 1e-7)
    far = s.sample(np.array([[5.0, 5.0, 5.0]]))
    assert far[0] == pytest.approx(s.band)
    origin, h, values = s.to_dense()
    assert h == s.voxel_size and values.ndim == 3
    # the dense array and sample() agree at nodes
    idx = np.array([[3, 4, 5], [10, 12, 9]])
    np.testing.assert_allclose(s.sample(origin + idx * h), values[tuple(idx.T)], atol=1e-6)


def test_no_doubling_gives_dx_spacing(ball_points, random_model):
    s = fs.reconstruct(ball_points, DX, model=random_model, params=fs.ReconstructionParams(doubling=False))
    assert s.voxel_size == pytest.approx(DX)
    d = fs.reconstruct(ball_points, DX, model=random_model)
    # the base stagger of the doubled grid is the undoubled grid
    nodes = np.random.default_rng(6).integers(-6, 6, (500, 3)) * DX
    np.testing.assert_allclose(s.sample(nodes), d.sample(nodes), atol=1e-6 * DX)


def test_network_workers_keep_the_kernel_thread_limit(monkeypatch):
    # numba's thread count is per thread: the network's worker threads must inherit
    # the limit reconstruct(threads=…) set, or kernels launched there use every core
    import numba

    import o3d_fluidsurf.structures.blocks as blocks

    pts = ball_particles(2500, 0.3, seed=1)
    seen = []
    original = blocks.BlockGrid.gather_boxes

    def spy(self, *args, **kwargs):
        seen.append(numba.get_num_threads())
        return original(self, *args, **kwargs)

    monkeypatch.setattr(blocks.BlockGrid, "gather_boxes", spy)
    import torch

    if torch.get_num_threads() < 2 or numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs two cores: the network runs in worker threads only then")
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        fs.reconstruct(pts, 0.05)  # threads=None: two network workers, the caller's kernel limit of 1
    finally:
        numba.set_num_threads(before)
    assert seen and set(seen) == {1}


@pytest.mark.parametrize("doubling", [True, False])
def test_compiled_job_kernels_match_numpy(doubling, monkeypatch, shipped_model_path):
    # the network's per-job label gather and store (numba) against their numpy twin, on
    # a scene with isolated particles and a body, so that single tiles and blocks of
    # eight tiles both run and the feature rule prunes

    rng = np.random.default_rng(12)
    pts = np.concatenate([ball_particles(24000, 0.45, seed=2), rng.uniform(-0.8, 0.8, (40, 3))])  # ~2 per cell
    # float32 pinned: this compares arithmetic paths (bfloat16's: tests/test_precision.py)
    params = fs.ReconstructionParams(doubling=doubling, precision="float32")
    model = fs.load_model(shipped_model_path)
    kinds = set()
    crops = set()
    plan = jobs_mod.plan_jobs

    def spy(*args):
        out = plan(*args)
        kinds.update(job.members.shape[1] for job in out)
        crops.update(job.crop for job in out if job.members.shape[1] == 1)
        return out

    monkeypatch.setattr(infer_mod, "plan_jobs", spy)
    a = fs.reconstruct(pts, 0.03, params=params, model=model, threads=1)
    assert kinds == {1, 2}  # single tiles and blocks of 2×2×2 tiles
    if doubling:
        assert (8, 8, 8) in crops and len(crops) > 1  # whole tiles and halves of tiles
    with reference_kernels():  # every stage on its numpy reference
        b = fs.reconstruct(pts, 0.03, params=params, model=model, threads=1)
    np.testing.assert_array_equal(a.grid.keys, b.grid.keys)
    # the whole pipeline on its references: feature sums in another order, the torch head
    np.testing.assert_allclose(a.grid.data, b.grid.data, rtol=0, atol=1e-5 * 0.03)
    for key in ("nodes_inferred", "nodes_computed", "nodes_pruned_inside", "nodes_pruned_outside"):
        assert a.stats[key] == b.stats[key]
    assert a.stats["nodes_pruned_inside"] > 0


def test_budget_checked_again_with_the_feature_blocks(random_model):
    # scattered particles: each needs its own feature blocks of all eight staggers, more
    # than the first estimate (one stagger per tile) counts; the second check must stop
    # the run before the feature grid is allocated

    from o3d_fluidsurf.engine import pruning
    from o3d_fluidsurf.structures.particles import grid_origin

    pts = np.random.default_rng(13).uniform(0, 400, (3000, 3))
    dx = 0.5
    u = (pts - grid_origin(pts, dx) * dx) / dx
    tiles = len(pruning.candidate_tiles(pruning.occupancy_grid(np.floor(2 * u).astype(np.int64)), 16, 8))
    params = fs.ReconstructionParams()
    first = rec_mod.estimate_memory(len(pts), tiles, params)
    assert rec_mod.estimate_memory(len(pts), tiles, params, feature_blocks=8 * tiles) > first
    with pytest.raises(MemoryBudgetError, match="feature blocks"):
        fs.reconstruct(pts, dx, model=random_model, params=fs.ReconstructionParams(memory_budget_bytes=first + 1))


def test_crops():
    infer = np.zeros((5, 8, 8, 8), bool)
    infer[0, 1, 2, 3] = True  # one node: 4 on every axis, from it
    infer[1, 5:, :, 6] = True  # x 5..7 (moved back to 4..7), whole y, z from 6 moved back to 4
    infer[2, 3:5, 0, 0] = True  # straddles the middle in x: still 4 wide
    infer[3, 0, 0, 0] = infer[3, 7, 0, 7] = True  # spans x and z
    lo, shape = jobs_mod.crops(infer)
    np.testing.assert_array_equal(shape, [[4, 4, 4], [4, 8, 4], [4, 4, 4], [8, 4, 8], [8, 8, 8]])
    np.testing.assert_array_equal(lo, [[1, 2, 3], [4, 0, 4], [3, 0, 0], [0, 0, 0], [0, 0, 0]])
    rng = np.random.default_rng(2)
    boxes = np.zeros((40, 16, 16, 16), bool)
    for b in boxes:  # random sub-boxes of a region, some sparse
        a, e = np.sort(rng.integers(0, 17, (2, 3)), axis=0)
        e = np.maximum(e, a + 1)
        b[a[0] : e[0], a[1] : e[1], a[2] : e[2]] = rng.random((e - a).tolist()) < 0.3
    for cases in (infer, boxes):
        lo, shape = jobs_mod.crops(cases)
        assert (shape % 4 == 0).all() and (lo >= 0).all() and (lo + shape <= cases.shape[1]).all()
        for i in range(len(cases)):  # every node to infer lies in its crop
            sel = cases[
                i,
                lo[i, 0] : lo[i, 0] + shape[i, 0],
                lo[i, 1] : lo[i, 1] + shape[i, 1],
                lo[i, 2] : lo[i, 2] + shape[i, 2],
            ]
            assert sel.sum() == cases[i].sum()
            if cases[i].any():  # and the crop is the span rounded up to 4
                span = [np.ptp(np.nonzero(cases[i])[a]) + 1 for a in range(3)]
                np.testing.assert_array_equal(shape[i], -(-np.asarray(span) // 4) * 4)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_cropped_boxes_give_the_values_of_whole_boxes(monkeypatch, shipped_model_path, precision):
    # the network on cropped tiles and regions (smaller dense-form boxes) against whole ones
    rng = np.random.default_rng(21)
    pts = np.concatenate([ball_particles(12000, 0.4, seed=5), rng.uniform(-0.7, 0.7, (30, 3))])
    params = fs.ReconstructionParams(precision=precision)
    model = fs.load_model(shipped_model_path)
    a = fs.reconstruct(pts, 0.03, params=params, model=model, threads=2)
    whole = jobs_mod.crops
    shapes = set()

    def no_crop(infer):
        lo, shape = whole(infer)
        shapes.update(map(tuple, shape.tolist()))
        return np.zeros_like(lo), np.full_like(shape, infer.shape[1])

    monkeypatch.setattr(jobs_mod, "crops", no_crop)
    b = fs.reconstruct(pts, 0.03, params=params, model=model, threads=2)
    assert any(max(sh) == 16 and min(sh) < 16 for sh in shapes)  # cropped regions were there
    assert a.stats["nodes_computed"] < b.stats["nodes_computed"]
    assert a.stats["nodes_inferred"] == b.stats["nodes_inferred"]
    np.testing.assert_array_equal(a.grid.keys, b.grid.keys)
    # the same arithmetic in boxes of another size: oneDNN's sums in another order
    np.testing.assert_allclose(a.grid.data, b.grid.data, rtol=0, atol=(2e-6 if precision == "float32" else 2e-3) * 0.03)


def test_stagger_flags_compiled_matches_numpy():
    rng = np.random.default_rng(3)
    labels = rng.choice(np.array([-1, 0, 1], np.int8), size=(7, 16, 16, 16), p=[0.45, 0.002, 0.548])
    labels[2] = 1
    fast = pruning_mod.stagger_flags(labels, 0)
    with reference_kernels():
        ref = pruning_mod.stagger_flags(labels, 0)
    np.testing.assert_array_equal(fast, ref)
    assert fast[0].any() and not fast[2].any()


def test_numpy_huge_pages_restored_after_reconstruct():
    from o3d_fluidsurf.kernels.memory import small_pages

    setter = np.core.multiarray._set_madvise_hugepage
    before = setter(True)
    try:
        seen = []
        with small_pages():
            seen.append(setter(False))  # off inside
            with small_pages():  # nested (another thread's reconstruction)
                pass
            seen.append(setter(False))  # still off after the inner one ends
        assert seen == [False, False]
        assert setter(True) is True  # restored
        fs.reconstruct(ball_particles(500, 0.3, seed=1), 0.05, threads=1)
        assert setter(True) is True
    finally:
        setter(before)


def test_compiled_conv0_path_matches_run_dense(monkeypatch, shipped_model_path):
    # bfloat16 on the CPU: conv0 and the crops in one compiled pass from the float32
    # boxes against numpy copies, torch's conversion and oneDNN's conv0 (run_dense)
    from o3d_fluidsurf.engine.network_stage import Network

    rng = np.random.default_rng(22)
    pts = np.concatenate([ball_particles(6000, 0.35, seed=6), rng.uniform(-0.6, 0.6, (25, 3))])
    params = fs.ReconstructionParams(precision="bfloat16")
    model = fs.load_model(shipped_model_path)
    used = []
    compiled = Network.compiled_conv0

    def spy(self):
        used.append(compiled.fget(self))
        return used[-1]

    monkeypatch.setattr(Network, "compiled_conv0", property(spy))
    a = fs.reconstruct(pts, 0.03, params=params, model=model, threads=2)
    assert used and all(used)
    monkeypatch.setattr(Network, "compiled_conv0", property(lambda self: False))
    b = fs.reconstruct(pts, 0.03, params=params, model=model, threads=2)
    np.testing.assert_array_equal(a.grid.keys, b.grid.keys)
    # products in tap order as in the AMX tiles: the same bits here; allow a bfloat16
    # rounding flip of conv0's output (its sums rounded in another order)
    np.testing.assert_allclose(a.grid.data, b.grid.data, rtol=0, atol=2e-3 * 0.03)
    assert np.mean(a.grid.data != b.grid.data) < 1e-3


def test_jobs_hold_at_most_batch_tiles_boxes():
    # small crops share jobs by nodes, but every box is gathered whole: the count is capped
    n = 100
    origins = np.zeros((n, 3), np.int64)
    members = np.arange(n)[:, None, None, None]
    lo = np.zeros((n, 3), np.int64)
    shape = np.tile([4, 4, 4], (n, 1))
    shape[:10] = 8
    jobs = jobs_mod._batched(origins, members, lo, shape, 32 * 512, 32)
    sizes = sorted((len(job.origins), job.crop) for job in jobs)
    assert sum(s for s, _ in sizes) == n and max(s for s, _ in sizes) <= 32
    assert all(crop in {(4, 4, 4), (8, 8, 8)} for _, crop in sizes)
    assert [s for s, c in sizes if c == (8, 8, 8)] == [10]
