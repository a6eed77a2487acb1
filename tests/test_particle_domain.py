"""The particle domain (``ReconstructionParams.particle_aabb``, ``--particle-aabb-min/max``)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ball_particles

import o3d_fluidsurf as fs
from o3d_fluidsurf.errors import InputError, InputTypeError, MemoryBudgetError
from o3d_fluidsurf.params import ReconstructionParams, check_aabb
from o3d_fluidsurf.structures.particles import crop_to_aabb

DX = 0.1
BOX = ((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6))


@pytest.fixture(scope="module")
def frame():
    return ball_particles(1000, 0.5, seed=3)  # a 1 m ball, ≈ 2 particles per cell at Δx = 0.1


def test_a_stray_particle_is_dropped_and_the_result_is_bit_identical(frame, random_model):
    stray = np.vstack([frame[:10], [[1e6, 1e6, 1e6]], frame[10:]])
    with pytest.raises(MemoryBudgetError, match="particle-aabb"):
        fs.reconstruct(stray, DX, model=random_model)  # the error names the fix
    params = ReconstructionParams(particle_aabb=BOX)
    cut = fs.reconstruct(stray, DX, params=params, model=random_model)
    ref = fs.reconstruct(frame, DX, model=random_model)
    assert cut.stats["particles_dropped"] == 1 and ref.stats["particles_dropped"] == 0
    assert cut.stats["particles"] == len(frame)
    np.testing.assert_array_equal(cut.grid.keys, ref.grid.keys)
    assert cut.grid.data.tobytes() == ref.grid.data.tobytes()
    np.testing.assert_array_equal(cut.origin_index, ref.origin_index)
    assert cut.voxel_size == ref.voxel_size
    # the suggested voxel size also comes from the kept particles only
    auto = fs.reconstruct(stray, params=params, model=random_model)
    assert auto.stats["feature_voxel_size"] == fs.suggest_voxel_size(frame)


def test_non_finite_particles_are_dropped_by_a_domain(frame, random_model):
    bad = frame.copy()
    bad[5] = np.nan
    bad[7, 1] = np.inf
    with pytest.raises(InputError, match="particle-aabb"):
        fs.reconstruct(bad, DX, model=random_model)
    kept, dropped = crop_to_aabb(bad, *BOX)
    assert dropped == 2 and kept.shape == (len(frame) - 2, 3)
    np.testing.assert_array_equal(kept, np.delete(frame, [5, 7], axis=0))


def test_boundary_is_kept_and_order_preserved():
    pts = np.array([[0.0, 0, 0], [1, 1, 1], [1.0000001, 0, 0], [0.5, 0.5, 0.5]])
    kept, dropped = crop_to_aabb(pts, (0, 0, 0), (1, 1, 1))
    assert dropped == 1
    np.testing.assert_array_equal(kept, pts[[0, 1, 3]])


@pytest.mark.parametrize(
    "lo,hi,match",
    [
        ((1, 0, 0), (0, 1, 1), "inverted or empty along x"),
        ((0, 0, 0), (1, 0, 1), "inverted or empty along y"),
        ((0, 0, float("nan")), (1, 1, 1), "finite"),
        ((0, 0, 0), (1, 1, float("inf")), "finite"),
        ((0, 0), (1, 1, 1), "three numbers"),
        (("a", 0, 0), (1, 1, 1), "three numbers"),
        ((True, 0, 0), (1, 1, 1), "three numbers"),
    ],
)
def test_bad_boxes(lo, hi, match):
    with pytest.raises(InputError, match=match):
        check_aabb(lo, hi, name="particle_aabb")
    with pytest.raises(InputError, match=match):
        ReconstructionParams(particle_aabb=(lo, hi))
    with pytest.raises(InputError, match=match):
        crop_to_aabb(np.zeros((3, 3)), lo, hi)


def test_bad_params_shapes():
    with pytest.raises(InputError, match="particle_aabb"):
        ReconstructionParams(particle_aabb=((0, 0, 0),))  # type: ignore[arg-type]
    with pytest.raises(InputTypeError, match="corner"):
        ReconstructionParams(particle_aabb=(1.0, 2.0))  # type: ignore[arg-type]
    p = ReconstructionParams(particle_aabb=([0, 0, 0], np.array([1, 2, 3])))  # type: ignore[arg-type]
    assert p.particle_aabb == ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0))
    assert p.as_dict()["particle_aabb"] == [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]
    hash(p)  # still a frozen, hashable dataclass


def test_empty_after_filtering(frame, random_model):
    params = ReconstructionParams(particle_aabb=((10, 10, 10), (11, 11, 11)))
    with pytest.raises(InputError, match="leaves no particle"):
        fs.reconstruct(frame, DX, params=params, model=random_model)


def test_bad_points_for_crop():
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        crop_to_aabb(np.zeros((4, 2)), *BOX)
    with pytest.raises(InputTypeError, match="real numbers"):
        crop_to_aabb(np.array([["a", "b", "c"]]), *BOX)


def test_a_sequence_given_a_domain_treats_every_frame_alike(tmp_path, frame, random_model, capsys):
    # two frames, one with a stray particle: with the domain both reconstruct, and the
    # stray frame's level set equals the clean one's; the log line names the drop
    from o3d_fluidsurf.cli import main
    from o3d_fluidsurf.formats.vdb_read import read_vdb

    pytest.importorskip("pyopenvdb", reason="OpenVDB bindings (python3-openvdb) not installed")
    model = tmp_path / "m.pt"
    fs.save_checkpoint(random_model, model)
    np.save(tmp_path / "f_1.npy", frame)
    np.save(tmp_path / "f_2.npy", np.vstack([frame, [[1e6, 1e6, 1e6]]]))
    argv = ["sequence", str(tmp_path / "f_{}.npy"), "-o", str(tmp_path / "s_{}.vdb"), "--voxel-size", str(DX)]
    argv += ["--model", str(model), "--no-progress", "--particle-aabb-min", "-0.6", "-0.6", "-0.6"]
    argv += ["--particle-aabb-max", "0.6", "0.6", "0.6"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "1 outside --particle-aabb dropped" in out and "0 outside --particle-aabb dropped" in out
    a, b = read_vdb(tmp_path / "s_1.vdb"), read_vdb(tmp_path / "s_2.vdb")
    np.testing.assert_array_equal(a.grid.keys, b.grid.keys)
    assert a.grid.data.tobytes() == b.grid.data.tobytes()


def test_sequence_bar_shows_done_skipped_failed_and_frames_per_second():
    from o3d_fluidsurf.cli.sequence import bar_postfix as _bar_postfix

    assert _bar_postfix({"done": 0, "skipped": 2, "failed": 0}, 3.0) == "0 done, 2 skipped, - frames/s"
    text = _bar_postfix({"done": 4, "skipped": 1, "failed": 2}, 10.0)
    assert text == "4 done, 1 skipped, 2 failed, 0.40 frames/s"
