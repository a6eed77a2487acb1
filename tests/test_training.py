"""Smoke test of the training recipe: generate a tiny dataset, train, loss goes down."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import generated_data, tiny_training

from training._pkg import load_checkpoint
from training.dataset import generate, generate_shard, load_spec, load_split

TINY = Path(__file__).resolve().parents[1] / "data_specs" / "tiny.yaml"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return generated_data(TINY, tmp_path_factory)


def test_dataset_is_deterministic_resumable_and_well_formed(tiny_data):
    spec = load_spec(TINY)
    a = generate_shard(spec, "val", 0)
    b = generate_shard(spec, "val", 0)
    np.testing.assert_array_equal(a["features"], b["features"])
    assert a["features"].shape == (256, 10, 10, 10) and a["targets"].shape == (256, 27)
    # centre node (index 13) within 2Δx, all 27 within 2 + √3
    assert np.abs(a["targets"][:, 13]).max() <= 2.0 + 1e-6
    assert np.abs(a["targets"]).max() <= 2.0 + np.sqrt(3) + 1e-6
    assert (a["features"] >= 0).all() and a["features"].max() < 2.0
    shard = tiny_data / "tiny" / "val" / "shard_00000.npz"
    np.testing.assert_array_equal(np.load(shard)["features"], a["features"])
    before = shard.stat().st_mtime_ns
    generate(TINY, tiny_data, jobs=1, progress=False)  # a rerun skips valid shards
    assert shard.stat().st_mtime_ns == before
    x, y = load_split(tiny_data, spec, "train")
    assert len(x) == 1024


def test_training_smoke_loss_goes_down(tiny_data, tmp_path):
    from training.train import train

    path = train(
        str(TINY),
        data_root=str(tiny_data),
        out=str(tmp_path / "run"),
        epochs=10,
        **tiny_training(batch=32, max_steps=300),
    )
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    first, last = hist[0], hist[-1]
    assert last["train_data"] < 0.5 * first["train_data"]
    assert last["val_data"] < first["val_data"]
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    model, meta = load_checkpoint(path)
    assert meta["spec"] == "tiny" and len(meta["spec_sha256"]) == 64 and model.channels == (4, 8, 8, 16)


def test_resumed_training_equals_uninterrupted(tiny_data, tmp_path):
    import torch

    from training.train import train

    kw = tiny_training(data_root=str(tiny_data), batch=64, threads=1)
    straight = train(str(TINY), out=str(tmp_path / "a"), epochs=2, **kw)
    train(str(TINY), out=str(tmp_path / "b"), epochs=1, **kw)  # stopped after epoch 1 …
    resumed = train(str(TINY), out=str(tmp_path / "b"), epochs=2, **kw)  # … and resumed
    a, b = load_checkpoint(straight)[0].state_dict(), load_checkpoint(resumed)[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
