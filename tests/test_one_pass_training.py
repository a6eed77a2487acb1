"""One-pass training data and a training smoke test of the head (issue #24), on data_specs/tiny_onepass.yaml."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import generated_data, tiny_training

from o3d_fluidsurf.engine.features import stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.model.one_pass import HEAD_ONE_PASS, HEAD_ONE_PASS_COARSE, STAGGERS, OnePassSDFNet
from training import sampling, shapes
from training._pkg import load_checkpoint
from training.dataset import (
    BLOCK_CELLS,
    _samples_from_body_one_pass,
    generate,
    generate_shard,
    load_spec,
    load_split,
)
from training.loss import FINE_OFFSETS

TINY = Path(__file__).resolve().parents[1] / "data_specs" / "tiny_onepass.yaml"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return generated_data(TINY, tmp_path_factory)


def test_one_pass_samples_are_the_engine_staggers_and_the_fine_targets():
    rng = np.random.default_rng(7)
    sphere = shapes.Sphere(np.array([0.3, -0.2, 0.45]), 5.3)
    particles = sampling.sample_particles(sphere, 1.0, 2.0, rng, method="tiled")
    spec = load_spec(TINY)
    feats, targets, centres = _samples_from_body_one_pass(spec, rng, particles, sphere, None, 6)
    assert feats.shape == (6, 8, 10, 10, 10) and targets.shape == (6, 216) and centres.shape == (6, 3)
    # channel k: the engine's stagger-k features over all blocks, bit for bit
    whole = stagger_features(particles, 1.0 / particle_density(particles))
    for k, abc in enumerate(STAGGERS):
        np.testing.assert_array_equal(feats[:, k], whole.stagger(abc).gather_boxes(centres - BLOCK_CELLS // 2, 10))
    # targets: the fine node 2n + (a, b, c) of node n = j + o sits at j + o + (a, b, c)/2
    fine = targets.reshape(6, 6, 6, 6)
    for a, b, c in STAGGERS:
        for o in ((-1, -1, -1), (0, 0, 0), (1, 0, -1)):
            want = sphere.sdf((centres + np.asarray(o) + 0.5 * np.asarray((a, b, c)))[:, :].astype(np.float64))
            got = fine[:, 2 * (o[0] + 1) + a, 2 * (o[1] + 1) + b, 2 * (o[2] + 1) + c]
            np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.abs(targets[:, 36 * 2 + 6 * 2 + 2]).max() <= 2.0 + 1e-6  # the centre node
    np.testing.assert_array_equal(FINE_OFFSETS[36 * 2 + 6 * 2 + 2], [0.0, 0.0, 0.0])


def test_one_pass_dataset_is_deterministic_resumable_and_well_formed(tiny_data):
    spec = load_spec(TINY)
    assert spec.one_pass and not load_spec(TINY.with_name("tiny_v2.yaml")).one_pass
    a = generate_shard(spec, "val", 0)
    shard = tiny_data / "tiny_onepass" / "val" / "shard_00000.npz"
    with np.load(shard) as z:
        np.testing.assert_array_equal(z["features"], a["features"])
        np.testing.assert_array_equal(z["targets"], a["targets"])
    assert a["features"].shape == (64, 8, 10, 10, 10) and a["targets"].shape == (64, 216)
    assert (a["features"] >= 0).all() and a["features"].max() < 2.5
    before = shard.stat().st_mtime_ns
    generate(TINY, tiny_data, jobs=1, progress=False)  # a rerun skips valid shards
    assert shard.stat().st_mtime_ns == before
    x8, y8 = load_split(tiny_data, spec, "train")
    x1, y1 = load_split(tiny_data, spec, "train", channels=1)
    assert x8.shape == (192, 8, 10, 10, 10) and x1.shape == (192, 1, 10, 10, 10) and x1.flags.c_contiguous
    np.testing.assert_array_equal(x1[:, 0], x8[:, 0])
    np.testing.assert_array_equal(y1, y8)


@pytest.mark.parametrize("inputs,head", [(8, HEAD_ONE_PASS), (1, HEAD_ONE_PASS_COARSE)])
def test_one_pass_training_smoke_loss_goes_down(tiny_data, tmp_path, inputs, head):
    from training.train import train

    path = train(
        str(TINY),
        data_root=str(tiny_data),
        out=str(tmp_path / "run"),
        **tiny_training(epochs=20, batch=32, max_steps=120, inputs=inputs, threads=1),
    )
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert hist[-1]["train_data"] < 0.5 * hist[0]["train_data"]
    assert hist[-1]["val_data"] < hist[0]["val_data"]
    model, meta = load_checkpoint(path, head)
    assert isinstance(model, OnePassSDFNet) and model.inputs == inputs
    assert meta["head"] == head and meta["inputs"] == inputs and meta["k_mode"] == "fine"
    assert meta["fine_outputs"] == 216 and meta["spec"] == "tiny_onepass"


def test_resumed_one_pass_training_equals_uninterrupted(tiny_data, tmp_path):
    import torch

    from training.train import train

    kw = tiny_training(data_root=str(tiny_data), batch=64, threads=1)
    straight = train(str(TINY), out=str(tmp_path / "a"), epochs=2, **kw)
    train(str(TINY), out=str(tmp_path / "b"), epochs=1, **kw)
    resumed = train(str(TINY), out=str(tmp_path / "b"), epochs=2, **kw)
    a, b = load_checkpoint(straight, None)[0].state_dict(), load_checkpoint(resumed, None)[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="different run"):  # another head is another run
        train(str(TINY), out=str(tmp_path / "b"), epochs=3, inputs=1, **kw)
